"""Benchmark: the policy server under load, memory over a soak, and clients killed mid-request.

Serves a ``tiny``-preset saved policy with ``python -m sureflow_rl.serve`` in a subprocess on a
free loopback port (nothing leaves this machine) and drives it from this one process with
asyncio websocket connections (16 client processes on 2 cores would measure their own
contention, not the server). Every request draws from a pool of observations with their own
noise seeds whose in-process chunks are computed first; every reply is checked against its
request's chunk (``max_abs_err``, ``mismatches`` above 1e-4) and its request id.

* ``inprocess``: the same policy called in this process, one observation per call
  (``actor(td)``): requests per second and p50 / p99 latency, the reference of every ratio;
* ``load``: 1, 4 and 16 concurrent connections, each sending its next request when its reply
  arrives, for ``seconds`` or ``requests`` per level (whichever ends first): requests per second,
  p50 / p99 latency, the mean rows per forward the server ran (``mean_batch_rows``: dynamic
  batching at work) and ``rps_over_inprocess``;
* ``memory``: the server's resident memory (``VmRSS``) after 100 requests and after ``soak``
  requests (4 connections), and the growth between the two;
* ``faults``: 8 connections under load while, at random moments, one of them sends a request and
  aborts its TCP connection without reading the reply (a client killed mid-request) and a new
  connection takes its place; what was killed, how many replies the others got, whether every one
  of them answered its own request, and that the server still answers at the end.

Usage::

    python benchmarks/bench_serve.py [--quick | --tiny] [--json PATH] [--table PATH]
    python benchmarks/run.py --sections serve [--quick]

The full sizes (10,000 soak requests) take minutes; ``--quick`` well under one; ``--tiny`` is a
smoke test whose figures mean nothing.
"""
from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import random
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

_HERE = Path(__file__).resolve().parent
if str(_HERE) not in sys.path:
    sys.path.insert(0, str(_HERE))

from _timing import machine_info  # noqa: E402

from sureflow_rl import SUREFlowActor, SUREFlowConfig, load_policy, save_policy  # noqa: E402
from sureflow_rl.modules import LearnedTaskEncoder  # noqa: E402
from sureflow_rl.serve import pack, unpack  # noqa: E402

INSTRUCTION = "push the puck to the goal"
CONNECTIONS = (1, 4, 16)
MAX_BATCH = 16
POOL = 16
TOLERANCE = 1e-4
SIZES = {  # seconds / requests per load level, soak requests, fault-phase requests and kills
    "full": {"seconds": 30.0, "requests": 3000, "soak": 10_000, "fault_requests": 1500,
             "kills": 20, "inprocess": 300},
    "quick": {"seconds": 4.0, "requests": 300, "soak": 600, "fault_requests": 150, "kills": 4,
              "inprocess": 40},
    "tiny": {"seconds": 1.0, "requests": 20, "soak": 120, "fault_requests": 30, "kills": 2,
             "inprocess": 5},
}


# ---------------------------------------------------------------------------- the policy
def _save_policy(directory: Path) -> str:
    torch.manual_seed(0)
    cfg = SUREFlowConfig.preset("tiny")
    actor = SUREFlowActor(cfg, task_encoder=LearnedTaskEncoder([INSTRUCTION], 16))
    g = torch.Generator().manual_seed(1)
    actor.fit_normalization({"action": torch.rand(64, cfg.action_dim, generator=g) * 2 - 1,
                             ("observation", "state"): torch.randn(64, cfg.state_dim,
                                                                   generator=g)})
    return str(save_policy(actor.eval(), directory))


def _pool(actor) -> list[dict]:
    """Observations with their seeds, packed inputs and in-process chunks."""
    cfg, rng = actor.config, np.random.default_rng(0)
    pool = []
    for i in range(POOL):
        inputs = {"observation": {
            cam: rng.integers(0, 256, (3, cfg.image_size, cfg.image_size), dtype=np.uint8)
            for cam in cfg.cameras}, "language_instruction": INSTRUCTION}
        inputs["observation"]["state"] = rng.standard_normal(cfg.state_dim).astype(np.float32)
        actor.seed_noise([1000 + i])
        with torch.no_grad():
            chunk = actor(_tensordict(inputs))["vla_action", "chunk"][0].numpy()
        pool.append({"inputs": inputs, "seed": 1000 + i, "chunk": chunk})
    actor.seed_noise(None)
    return pool


def _tensordict(inputs: dict) -> TensorDict:
    data = {("observation", k): torch.from_numpy(v)[None]
            for k, v in inputs["observation"].items()}
    data["language_instruction"] = [inputs["language_instruction"]]
    return TensorDict(data, batch_size=[1])


def _inprocess(actor, pool: list[dict], n: int) -> dict:
    times = []
    with torch.no_grad():
        for i in range(n + 2):
            td = _tensordict(pool[i % POOL]["inputs"])
            t0 = time.perf_counter()
            actor(td)
            if i >= 2:  # two warm-up calls
                times.append(time.perf_counter() - t0)
    return {"requests": n, "rps": len(times) / sum(times), **_percentiles(times)}


def _percentiles(times: list[float]) -> dict:
    ms = 1e3 * np.asarray(times)
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "mean_ms": float(ms.mean())}


# ---------------------------------------------------------------------------- the server
class Server:
    """``python -m sureflow_rl.serve`` in a subprocess (its log in a file: never a full pipe)."""

    def __init__(self, policy: str, threads: int) -> None:
        self.log = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sureflow_rl.serve", policy, "--port", "0",
             "--max-batch", str(MAX_BATCH), "--threads", str(threads)],
            stdout=subprocess.DEVNULL, stderr=self.log)
        self.url = self._wait_for_url(120.0)

    def _wait_for_url(self, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            match = re.search(r"policy on (ws://\S+)", Path(self.log.name).read_text())
            if match:
                return match.group(1)
            if self.proc.poll() is not None:
                raise RuntimeError(f"the server exited: {Path(self.log.name).read_text()}")
            time.sleep(0.1)
        raise TimeoutError(f"the server did not start within {timeout} s")

    def rss_mb(self) -> float:
        """Resident memory (``VmRSS``, Linux); NaN where /proc is not there."""
        status = Path(f"/proc/{self.proc.pid}/status")
        if not status.exists():
            return float("nan")
        match = re.search(r"VmRSS:\s+(\d+) kB", status.read_text())
        return int(match.group(1)) / 1024 if match else float("nan")

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.log.close()
        os.unlink(self.log.name)


# ---------------------------------------------------------------------------- the clients
class Tally:
    """What the connections of one phase saw."""

    def __init__(self, budget: int, deadline: float) -> None:
        self.budget, self.deadline = budget, deadline
        self.latencies: list[float] = []
        self.batch_rows: list[int] = []
        self.max_err = self.elapsed = 0.0
        self.mismatches = self.errors = 0

    def take(self) -> bool:
        if self.budget <= 0 or time.perf_counter() > self.deadline:
            return False
        self.budget -= 1
        return True


_IDS = itertools.count()


async def _connect(url: str):
    from websockets.asyncio.client import connect

    ws = await connect(url, compression=None, max_size=None, proxy=None)
    unpack(await ws.recv())  # the announce message
    return ws


def _request(item: dict) -> tuple[int, bytes]:
    rid = next(_IDS)
    return rid, pack({"type": "infer", "id": rid, "inputs": item["inputs"],
                      "noise_seed": item["seed"]})


async def _exchange(ws, item: dict, tally: Tally) -> None:
    """One request and its checked reply."""
    rid, data = _request(item)
    t0 = time.perf_counter()
    await ws.send(data)
    reply = unpack(await ws.recv())
    tally.latencies.append(time.perf_counter() - t0)
    if reply.get("type") != "result" or reply.get("id") != rid:
        tally.errors += 1
        return
    err = float(np.abs(reply["action_chunk"] - item["chunk"]).max())
    tally.max_err = max(tally.max_err, err)
    tally.mismatches += err > TOLERANCE
    tally.batch_rows.append(int(reply["batch_rows"]))


async def _connection(url: str, pool: list[dict], tally: Tally, rng: random.Random) -> None:
    ws = await _connect(url)
    try:
        while tally.take():
            await _exchange(ws, rng.choice(pool), tally)
    finally:
        await ws.close()


async def _load(url: str, pool: list[dict], n: int, requests: int, seconds: float) -> Tally:
    tally = Tally(requests, time.perf_counter() + seconds)
    t0 = time.perf_counter()
    await asyncio.gather(*(_connection(url, pool, tally, random.Random(k)) for k in range(n)))
    tally.elapsed = time.perf_counter() - t0
    return tally


def _load_row(n: int, tally: Tally, inprocess_rps: float) -> dict:
    rps = len(tally.latencies) / tally.elapsed
    return {"connections": n, "requests": len(tally.latencies), "rps": rps,
            **_percentiles(tally.latencies),
            "mean_batch_rows": statistics.fmean(tally.batch_rows) if tally.batch_rows else 0.0,
            "rps_over_inprocess": rps / inprocess_rps, "max_abs_err": tally.max_err,
            "mismatches": tally.mismatches, "errors": tally.errors}


async def _soak(server: Server, pool: list[dict], total: int) -> dict:
    first = await _load(server.url, pool, 4, 100, 1e9)
    rss_100 = server.rss_mb()
    rest = await _load(server.url, pool, 4, total - 100, 1e9)
    rss_end = server.rss_mb()
    return {"requests": total, "rss_mb_after_100": rss_100, "rss_mb_after_soak": rss_end,
            "growth_mb": rss_end - rss_100,
            "mismatches": first.mismatches + rest.mismatches,
            "errors": first.errors + rest.errors}


async def _faults(url: str, pool: list[dict], requests: int, kills: int) -> dict:
    """8 connections under load; ``kills`` of them killed mid-request and replaced."""
    tally = Tally(requests, time.perf_counter() + 600.0)
    rng = random.Random(7)
    killed = {"connections": 0}

    async def victim() -> None:  # a request sent, the connection aborted before the reply
        ws = await _connect(url)
        await ws.send(_request(rng.choice(pool))[1])
        ws.transport.abort()
        killed["connections"] += 1

    async def killer() -> None:
        for _ in range(kills):
            await asyncio.sleep(rng.uniform(0.0, 0.5))
            await victim()
            # its place is taken by a new connection that goes on with the load
            tasks.append(asyncio.ensure_future(_connection(url, pool, tally, random.Random())))

    tasks = [asyncio.ensure_future(_connection(url, pool, tally, random.Random(k)))
             for k in range(8)]
    await killer()
    while tasks:
        await tasks.pop()
    after = Tally(1, time.perf_counter() + 60.0)
    await _connection(url, pool, after, random.Random(0))  # the server still answers
    return {"connections": 8, "killed_mid_request": killed["connections"],
            "replies": len(tally.latencies), "requests_sent": requests - tally.budget,
            "max_abs_err": tally.max_err, "mismatches": tally.mismatches,
            "errors": tally.errors, "answers_after": len(after.latencies) == 1
            and after.mismatches == 0 and after.errors == 0}


# ---------------------------------------------------------------------------- the run
def run(quick: bool = False, tiny: bool = False) -> dict:
    """Runs the serving benchmark; returns a JSON-serializable dict.

    Args:
        quick: short load levels, a 600-request soak.
        tiny: a few requests per phase (smoke test).
    """
    sizes = SIZES["tiny" if tiny else "quick" if quick else "full"]
    threads = torch.get_num_threads()
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        policy = _save_policy(Path(tmp) / "policy")
        actor = load_policy(policy)
        pool = _pool(actor)
        res: dict = {"preset": "tiny", "threads": threads, "max_batch": MAX_BATCH,
                     "batch_window_ms": 2.0, "tolerance": TOLERANCE, "sizes": sizes,
                     "inprocess": _inprocess(actor, pool, sizes["inprocess"])}
        server = Server(policy, threads)
        try:
            res["memory"] = asyncio.run(_soak(server, pool, sizes["soak"]))
            res["load"] = [
                _load_row(n, asyncio.run(_load(server.url, pool, n, sizes["requests"],
                                               sizes["seconds"])), res["inprocess"]["rps"])
                for n in CONNECTIONS]
            res["faults"] = asyncio.run(_faults(server.url, pool, sizes["fault_requests"],
                                                sizes["kills"]))
            res["server_alive"] = server.proc.poll() is None
        finally:
            server.close()
    res["seconds"] = time.perf_counter() - t_start
    return res


def table(res: dict) -> str:
    """The figures as Markdown (the ``--table`` file; :func:`print_table` prints it)."""
    ip, mem, f = res["inprocess"], res["memory"], res["faults"]
    lines = [
        f"Serving the {res['preset']} preset ({res['threads']} torch threads, max batch "
        f"{res['max_batch']}, batch window {res['batch_window_ms']} ms), one asyncio client "
        "process, loopback:",
        "",
        "| clients | requests | requests/s | p50 ms | p99 ms | rows per forward | "
        "requests/s over in-process | max abs err |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
        f"| in-process | {ip['requests']} | {ip['rps']:.1f} | {ip['p50_ms']:.1f} | "
        f"{ip['p99_ms']:.1f} | 1 | 1.00 | 0 |",
    ]
    for r in res["load"]:
        lines.append(
            f"| {r['connections']} | {r['requests']} | {r['rps']:.1f} | {r['p50_ms']:.1f} | "
            f"{r['p99_ms']:.1f} | {r['mean_batch_rows']:.1f} | {r['rps_over_inprocess']:.2f} | "
            f"{r['max_abs_err']:.1e} |")
    lines += [
        "",
        f"Server memory (VmRSS): {mem['rss_mb_after_100']:.1f} MB after 100 requests, "
        f"{mem['rss_mb_after_soak']:.1f} MB after {mem['requests']} "
        f"({mem['growth_mb']:+.1f} MB); mismatched replies: {mem['mismatches']}.",
        f"Faults: {f['killed_mid_request']} clients killed mid-request among {f['connections']} "
        f"under load; the others got {f['replies']} replies for {f['requests_sent']} requests, "
        f"{f['mismatches']} mismatched, {f['errors']} errors; the server answered afterwards: "
        f"{'yes' if f['answers_after'] else 'NO'}.",
    ]
    bad = sum(r["mismatches"] + r["errors"] for r in res["load"])
    if bad:
        lines.append(f"** {bad} load-phase replies did not match their requests **")
    return "\n".join(lines)


def print_table(res: dict) -> None:
    """Prints the serving figures."""
    print(table(res))


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short phases (well under 1 min)")
    parser.add_argument("--tiny", action="store_true", help="a few requests (smoke test)")
    parser.add_argument("--json", type=str, default=None,
                        help="write the results here (e.g. benchmarks/results/serve.json)")
    parser.add_argument("--table", type=str, default=None,
                        help="write the table here (e.g. benchmarks/results/serve.md)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from sureflow_rl._provenance import git_state

    state = git_state()
    res = {"command": " ".join(["python", *sys.argv]), "commit": state.commit,
           "dirty": state.dirty, "machine": machine_info(),
           **run(quick=args.quick, tiny=args.tiny)}
    print_table(res)
    for path, text in ((args.json, json.dumps(res, indent=2)), (args.table, table(res))):
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_text(text + "\n")
    return res


if __name__ == "__main__":
    main()

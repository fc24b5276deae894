"""Runs every SUREFlow benchmark, prints one table and writes one JSON file.

Sections (see ``docs/benchmarks.md`` for what each figure means):

* ``scan``, ``backbone``: :mod:`bench_scan` (selective scan implementations, Mamba vs Transformer);
* ``kernels``: :mod:`bench_kernels` (the fused scan kernels alone, forward and backward, for every
  ISA variant the machine builds, against the CPU's FMA limit); ``--baseline REV`` adds the
  kernels of another git revision to both;
* ``inference``: :mod:`bench_inference` (paper-preset action chunk latency, encode / flow /
  refine split, cached vs naive encoding, sampler-step overhead);
* ``train``: :mod:`bench_train` (training-step samples/s, paper and CPU presets);
* ``env``: :mod:`bench_env` (Meta-World steps/s, single / Serial / Parallel, policy in the loop);
* ``eval``: :mod:`bench_eval` (where a Meta-World evaluation step's time goes: physics, rendering
  per camera, env packing, TorchRL, policy encode / flow / refine; num_envs 1 and 4; actor at
  batch 4 vs 16; render sizes; renders with state only);
* ``shared``: :mod:`bench_shared` (training beside a competing busy process: fixed vs adaptive
  thread count, idle and loaded);
* ``machine``: cores, torch version and threads, device, load average (``noisy`` when the
  1-minute load average exceeds the core count).

Opt-in sections, run only when named in ``--sections`` (not by default):

* ``serve``: :mod:`bench_serve` (the policy server under 1 / 4 / 16 connections against the
  policy in-process, its memory over a soak, clients killed mid-request; it starts a server
  subprocess on a loopback port, and its full sizes take minutes);
* ``lerobot``: :mod:`bench_lerobot` (LeRobot frames decoded once at import against decoded from
  the videos at every training sample).

Every figure is a median over repeats after warm-up; comparisons are measured side by side in
the same run and reported as ratios.

Usage::

    python benchmarks/run.py [--quick] [--json PATH] [--sections inference train] [--threads N]
    python benchmarks/run.py --sections serve [--quick]
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time
from pathlib import Path

_HERE = Path(__file__).resolve().parent
if str(_HERE) not in sys.path:  # the bench_* modules and _timing live next to this file
    sys.path.insert(0, str(_HERE))

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from _timing import machine_info  # noqa: E402

_has_metaworld = importlib.util.find_spec("metaworld") is not None
SECTIONS = ("scan", "kernels", "inference", "train", "env", "eval", "shared")
# run only when asked for by name: not part of the default run (nor of its --quick timing)
EXTRA_SECTIONS = ("serve", "lerobot")
_has_serve = all(importlib.util.find_spec(m) is not None for m in ("websockets", "msgpack"))
_has_lerobot_io = all(importlib.util.find_spec(m) is not None for m in ("pyarrow", "av"))


def run_all(
    quick: bool = False, sections=SECTIONS, tiny: bool = False, env_parallel: bool = True,
    baseline: str | None = None,
) -> dict:
    """Runs the selected sections; returns the JSON-serializable results.

    Args:
        quick: the ``--quick`` sizes of every section.
        sections: any of ``"scan"`` (gives both ``scan`` and ``backbone``), ``"kernels"``,
            ``"inference"``, ``"train"``, ``"env"``, ``"eval"``, ``"shared"``, and the opt-in
            ``"serve"`` and ``"lerobot"``.
        tiny: tiny sizes for every section (for tests: the figures mean nothing).
        env_parallel: include ``ParallelEnv(2)`` in the ``env`` section.
        baseline: a git revision whose scan kernels the ``scan`` and ``kernels`` sections time
            too.
    """
    unknown = sorted(set(sections) - set(SECTIONS) - set(EXTRA_SECTIONS))
    if unknown:
        raise ValueError(f"Unknown benchmark sections {unknown}; valid: "
                         f"{list(SECTIONS + EXTRA_SECTIONS)}.")
    from sureflow_rl._provenance import git_state

    state = git_state()
    results: dict = {"machine": machine_info(), "quick": quick, "tiny": tiny, "seconds": {},
                     "command": " ".join(["python", *sys.argv]), "commit": state.commit,
                     "dirty": state.dirty}
    t_all = time.perf_counter()
    for name in SECTIONS + EXTRA_SECTIONS:
        if name not in sections:
            continue
        print(f"[benchmarks] {name} ...", file=sys.stderr, flush=True)  # progress (entry point)
        t0 = time.perf_counter()
        if name == "scan":
            import bench_scan

            raw = bench_scan.run(quick, tiny=tiny, baseline=baseline)
            results["scan"] = raw["scan"]
            results["backbone"] = raw["backbone"]
            results["scan_config"] = raw.get("config", {})
            results["scan_fused_kernels"] = raw.get("fused_kernels")
            results["scan_kernel"] = raw.get("kernel")
            if "note" in raw:
                results["scan_note"] = raw["note"]
        elif name == "kernels":
            import bench_kernels

            results["kernels"] = bench_kernels.run(quick, baseline=baseline, tiny=tiny)
        elif name == "inference":
            import bench_inference

            results["inference"] = bench_inference.run(quick, tiny=tiny)
        elif name == "train":
            import bench_train

            results["train"] = bench_train.run(quick, tiny=tiny)
        elif name == "shared":
            import bench_shared

            results["shared"] = bench_shared.run(quick, tiny=tiny)
        elif name == "env":
            if not _has_metaworld:
                results["env"] = {
                    "skipped": "metaworld not installed (pip install sureflow_rl[sim])"
                }
            else:
                import bench_env

                results["env"] = bench_env.run(quick, tiny=tiny, parallel=env_parallel)
        elif name == "eval":
            if not _has_metaworld:
                results["eval"] = {
                    "skipped": "metaworld not installed (pip install sureflow_rl[sim])"
                }
            else:
                import bench_eval

                results["eval"] = bench_eval.run(quick, tiny=tiny)
        elif name == "serve":
            if not _has_serve:
                results["serve"] = {
                    "skipped": "websockets / msgpack not installed (pip install sureflow_rl[serve])"
                }
            else:
                import bench_serve

                results["serve"] = bench_serve.run(quick, tiny=tiny)
        elif name == "lerobot":
            if not _has_lerobot_io:
                results["lerobot"] = {
                    "skipped": "pyarrow / av not installed (pip install sureflow_rl[lerobot])"
                }
            else:
                import bench_lerobot

                results["lerobot"] = bench_lerobot.run(quick, tiny=tiny)
        results["seconds"][name] = time.perf_counter() - t0
    results["seconds"]["total"] = time.perf_counter() - t_all
    results["machine"]["load_average_end"] = [float(x) for x in os.getloadavg()]
    return results


def print_table(res: dict) -> None:
    """Prints every section present in ``res``."""
    m = res["machine"]
    load = m["load_average"]
    flag = "  ** NOISY: load average > cores **" if m["noisy"] else ""
    print(
        f"machine: {m['device']}, {m['cores']} cores, torch {m['torch']} "
        f"({m['torch_threads']} threads), load average {load[0]:.2f}/{load[1]:.2f}/{load[2]:.2f} "
        f"at start, {m.get('load_average_end', [float('nan')])[0]:.2f} at end{flag}"
    )
    print(f"mode: {'quick' if res['quick'] else 'full'}{' (tiny)' if res.get('tiny') else ''}; "
          f"seconds: " + ", ".join(f"{k} {v:.0f}" for k, v in res["seconds"].items()))
    if "scan" in res:
        import bench_scan

        bench_scan._print_table({"config": res.get("scan_config", {}), "scan": res["scan"],
                                 "backbone": res["backbone"],
                                 "fused_kernels": res.get("scan_fused_kernels"),
                                 "kernel": res.get("scan_kernel"),
                                 **({"note": res["scan_note"]} if "scan_note" in res else {})})
    if "kernels" in res:
        import bench_kernels

        bench_kernels.print_table(res["kernels"])
    if "inference" in res:
        import bench_inference

        bench_inference.print_table(res["inference"])
    if "train" in res:
        import bench_train

        bench_train.print_table(res["train"])
    if "env" in res:
        if "skipped" in res["env"]:
            print(f"env: skipped: {res['env']['skipped']}")
        else:
            import bench_env

            bench_env.print_table(res["env"])
    if "eval" in res:
        if "skipped" in res["eval"]:
            print(f"eval: skipped: {res['eval']['skipped']}")
        else:
            import bench_eval

            bench_eval.print_table(res["eval"])
    if "shared" in res:
        import bench_shared

        bench_shared.print_table(res["shared"])
    if "serve" in res:
        if "skipped" in res["serve"]:
            print(f"serve: skipped: {res['serve']['skipped']}")
        else:
            import bench_serve

            bench_serve.print_table(res["serve"])
    if "lerobot" in res:
        if "skipped" in res["lerobot"]:
            print(f"lerobot: skipped: {res['lerobot']['skipped']}")
        else:
            import bench_lerobot

            bench_lerobot.print_table(res["lerobot"])


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="small sizes (< 3 min on 2 idle cores)"
    )
    parser.add_argument("--json", type=str, default="benchmark_results.json",
                        help="write the results here (default: ./benchmark_results.json)")
    parser.add_argument("--sections", nargs="+", default=list(SECTIONS),
                        choices=SECTIONS + EXTRA_SECTIONS,
                        help="default: all but the opt-in ones (serve, lerobot)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--tiny", action="store_true", help="tiny sizes (smoke test)")
    parser.add_argument("--baseline", default=None,
                        help="git revision whose scan kernels the kernels section times too")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    res = run_all(quick=args.quick, sections=args.sections, tiny=args.tiny,
                  baseline=args.baseline)
    print_table(res)
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(res, indent=2))
        print(f"wrote {path}")
    return res


if __name__ == "__main__":
    main()

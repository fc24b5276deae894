"""sureflow_rl.serve: the policy server, its clients and the wire format.

Servers run in this process (a background thread, a free loopback port) with a tiny saved
policy; the replies are compared with the same policy run in-process. The command line
(``python -m sureflow_rl.serve``, a subprocess) is in the slow tier.
"""
from __future__ import annotations

import pickle
import re
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("websockets")
pytest.importorskip("msgpack")

from websockets.exceptions import ConnectionClosed  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

from sureflow_rl import SUREFlowActor, SUREFlowConfig, load_policy, save_policy  # noqa: E402
from sureflow_rl.modules import LearnedTaskEncoder, chunk_executor  # noqa: E402
from sureflow_rl.serve import (  # noqa: E402
    PROTOCOL,
    PROTOCOL_VERSION,
    PolicyClient,
    PolicyServer,
    RemotePolicy,
    ServeError,
    WireError,
    pack,
    unpack,
)
from sureflow_rl.serve.schema import weights_fingerprint  # noqa: E402

TASKS = ["lift the block", "open the drawer"]
MAX_BATCH = 8
MAX_BYTES = 256 * 1024


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    # a shared 2-core machine: one thread keeps the forwards fast (no OpenMP barrier waits)
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


def _save(directory, **sampling) -> str:
    torch.manual_seed(0)
    actor = SUREFlowActor(SUREFlowConfig.preset("tiny"), task_encoder=LearnedTaskEncoder(TASKS, 16))
    g = torch.Generator().manual_seed(1)
    actor.fit_normalization({
        "action": torch.rand(50, 7, generator=g) * 4 - 2,
        ("observation", "state"): torch.randn(50, 9, generator=g) * 3 + 1,
    })
    if sampling:
        actor.set_sampling(**sampling)
    return str(save_policy(actor.eval(), directory))


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    return _save(tmp_path_factory.mktemp("policy"))


@pytest.fixture(scope="module")
def server(policy_dir):
    srv = PolicyServer(policy_dir, port=0, batch_window_ms=2.0, max_batch=MAX_BATCH,
                       max_message_bytes=MAX_BYTES).start()
    yield srv
    srv.stop()


@pytest.fixture
def reference(policy_dir):
    return load_policy(policy_dir)


def _observation(seed: int, rows: int | None = None) -> dict:
    """One observation (``rows=None``) or ``rows`` of them, as nested numpy maps."""
    g = np.random.default_rng(seed)
    lead = () if rows is None else (rows,)
    image = lambda: g.integers(0, 256, (*lead, 3, 32, 32), dtype=np.uint8)  # noqa: E731
    instructions = TASKS[seed % 2] if rows is None else [TASKS[(seed + i) % 2]
                                                         for i in range(rows)]
    return {"observation": {"image": image(), "wrist_image": image(),
                            "state": g.standard_normal((*lead, 9)).astype(np.float32)},
            "language_instruction": instructions}


def _tensordict(obs: dict) -> TensorDict:
    o = obs["observation"]
    single = o["state"].ndim == 1
    rows = 1 if single else o["state"].shape[0]
    add = (lambda a: torch.from_numpy(a)[None]) if single else torch.from_numpy
    text = obs["language_instruction"]
    return TensorDict({
        ("observation", "image"): add(o["image"]), ("observation", "wrist_image"):
        add(o["wrist_image"]), ("observation", "state"): add(o["state"]),
        "language_instruction": [text] if single else list(text),
    }, batch_size=[rows])


def _in_process(actor, obs: dict, seeds: list[int], index: int = 0) -> np.ndarray:
    """The chunks the in-process actor gives for ``obs`` at chunk ``index`` of ``seeds``."""
    actor.seed_noise(seeds)
    with torch.no_grad():
        for _ in range(index + 1):
            chunk = actor(_tensordict(obs))["vla_action", "chunk"]
    actor.seed_noise(None)
    return chunk.numpy()


def _valid(seed: int = 0) -> dict:
    return {"type": "infer", "inputs": _observation(seed), "noise_seed": seed}


def _works(url: str, reference, seed: int = 3) -> None:
    """A fresh client gets the in-process answer: the server is still serving."""
    with PolicyClient(url) as client:
        reply = client.infer(_observation(seed), noise_seed=seed)
    np.testing.assert_allclose(reply["action_chunk"], _in_process(reference, _observation(seed),
                                                                   [seed])[0], atol=1e-5)


# ---------------------------------------------------------------------------- the wire format
def test_codec_round_trips_the_numeric_dtypes():
    arrays = {str(dt): (np.arange(6) % 3).astype(dt).reshape(2, 3) for dt in
              (np.bool_, np.uint8, np.int16, np.int64, np.float16, np.float32, np.float64)}
    out = unpack(pack({"a": arrays, "big_endian": np.arange(3, dtype=">f4")}))
    for name, arr in arrays.items():
        assert out["a"][name].dtype == arr.dtype and np.array_equal(out["a"][name], arr)
    assert np.array_equal(out["big_endian"], np.arange(3)) and out["big_endian"].flags.writeable


@pytest.mark.parametrize("payload,match", [
    ({"__ndarray__": True, "dtype": "|O", "shape": [1], "data": b"\0" * 8}, "refused"),
    ({"__ndarray__": True, "dtype": "<f4", "shape": [3], "data": b"\0" * 8}, "needs 12 bytes"),
    ({"__ndarray__": True, "dtype": "(2,)<f4", "shape": [1], "data": b"\0" * 8}, "refused"),
    ({"__ndarray__": True, "dtype": "<f4", "shape": [-1], "data": b""}, "non-negative"),
])
def test_codec_refuses_what_is_not_a_plain_numeric_array(payload, match):
    import msgpack

    with pytest.raises(WireError, match=re.escape(match)):
        unpack(msgpack.packb({"x": payload}))


def test_codec_refuses_objects_and_extension_types():
    import msgpack

    with pytest.raises(TypeError, match="dtype object"):
        pack({"x": np.array([{}], dtype=object)})
    with pytest.raises(WireError, match="extension type 5"):
        unpack(msgpack.packb(msgpack.ExtType(5, b"x")))


# ---------------------------------------------------------------------------- announce, replies
def test_announce_describes_the_policy(server, reference):
    with PolicyClient(server.url) as client:
        hello = client.announce
    assert (hello["protocol"], hello["version"]) == (PROTOCOL, PROTOCOL_VERSION)
    assert hello["policy"]["config"] == reference.config.to_dict()
    assert hello["policy"]["weights_sha256"] == weights_fingerprint(reference)
    assert [(i["name"], i["shape"], i["dtypes"]) for i in hello["inputs"]] == [
        ("observation.image", [3, 32, 32], ["uint8", "float32"]),
        ("observation.wrist_image", [3, 32, 32], ["uint8", "float32"]),
        ("observation.state", [9], ["float32"]),
        ("language_instruction", [], ["str"])]
    assert hello["instructions"] == TASKS
    norm = hello["normalization"]
    assert norm["action"]["mode"] == "minmax" and norm["state"]["mode"] == "meanstd"
    np.testing.assert_allclose(norm["action"]["loc"], reference.action_normalizer.loc.numpy())
    assert hello["outputs"]["action_chunk"] == ["vla_action", "chunk"]
    assert sorted(hello["outputs"]["refinement"]) == sorted(
        k[-1] for k in reference.out_keys[2:])
    assert hello["sampling"]["flow_steps"] == reference.flow_steps
    assert (hello["max_batch"], hello["max_message_bytes"], hello["token_required"]) == (
        MAX_BATCH, MAX_BYTES, False)


@pytest.mark.parametrize("index", [0, 2])
def test_reply_equals_the_in_process_actor_for_the_same_seed(server, reference, index):
    obs = _observation(5)
    with PolicyClient(server.url) as client:
        reply = client.infer(obs, noise_seed=11, noise_index=index)
    assert reply["action_chunk"].shape == (10, 7) and reply["action"].shape == (7,)
    np.testing.assert_allclose(reply["action_chunk"], _in_process(reference, obs, [11], index)[0],
                               atol=1e-5)
    assert set(reply["refinement"]) >= {"fraction", "logvar_mean", "horizon"}


def test_batch_request_rows_equal_the_in_process_rows(server, reference):
    obs = _observation(6, rows=3)
    with PolicyClient(server.url) as client:
        reply = client.infer(obs, noise_seed=[1, 2, 3])
    assert reply["action_chunk"].shape == (3, 10, 7)
    np.testing.assert_allclose(reply["action_chunk"], _in_process(reference, obs, [1, 2, 3]),
                               atol=1e-5)


def test_renoise_refinement_draws_the_in_process_noise(tmp_path):
    # the "renoise" refinement draws K more chunks per call from each row's stream
    directory = _save(tmp_path, refine_method="renoise", refine_tau=-1.0)
    reference = load_policy(directory)
    obs = _observation(7)
    with PolicyServer(directory, port=0).start() as srv, PolicyClient(srv.url) as client:
        # index 1 first: replayed from a fresh generator; after index 0: from the cache
        replies = {i: client.infer(obs, noise_seed=4, noise_index=i)["action_chunk"]
                   for i in (1, 0)}
        replies["cached"] = client.infer(obs, noise_seed=4, noise_index=1)["action_chunk"]
    for i in (0, 1):
        np.testing.assert_allclose(replies[i], _in_process(reference, obs, [4], i)[0], atol=1e-5)
    np.testing.assert_array_equal(replies["cached"], replies[1])


def test_deterministic_noise_integrates_from_zero(server, reference):
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    obs = _observation(8)
    with PolicyClient(server.url) as client:
        reply = client.infer(obs, noise="deterministic")
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        expected = reference(_tensordict(obs))["vla_action", "chunk"][0].numpy()
    np.testing.assert_allclose(reply["action_chunk"], expected, atol=1e-5)


def test_concurrent_clients_are_batched_and_each_gets_its_own_answer(policy_dir, reference):
    n, rounds = 4, 2
    replies: dict[int, list] = {}
    barrier = threading.Barrier(n)

    def run(k):
        with PolicyClient(srv.url) as client:
            for r in range(rounds):
                barrier.wait()  # all clients send together: their requests share a batch
                replies.setdefault(k, []).append(
                    client.infer(_observation(10 + k), noise_seed=100 + k, noise_index=r))

    with PolicyServer(policy_dir, port=0, batch_window_ms=2000.0, max_batch=MAX_BATCH).start() \
            as srv:
        threads = [threading.Thread(target=run, args=(k,)) for k in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert srv.stats["batches"] < srv.stats["requests"] == n * rounds
    assert max(r["batch_rows"] for rs in replies.values() for r in rs) > 1
    for k in range(n):
        for r, reply in enumerate(replies[k]):
            expected = _in_process(reference, _observation(10 + k), [100 + k], r)[0]
            np.testing.assert_allclose(reply["action_chunk"], expected, atol=1e-4)


# ---------------------------------------------------------------------------- bad input
def _drop_state(m):
    del m["inputs"]["observation"]["state"]


def _set(path, value):
    def change(m):
        node = m
        for part in path[:-1]:
            node = node[part]
        node[path[-1]] = value(node[path[-1]]) if callable(value) else value
    return change


_BAD = {
    "missing key": (_drop_state, "observation.state", "[9]"),
    "wrong shape": (_set(["inputs", "observation", "state"], np.zeros(8, np.float32)),
                    "observation.state", "[9]"),
    "wrong dtype": (_set(["inputs", "observation", "image"],
                         lambda a: a.astype(np.int16)), "observation.image", "uint8 or float32"),
    "non-finite": (_set(["inputs", "observation", "state"],
                        np.full(9, np.nan, np.float32)), "observation.state", "finite"),
    "unknown instruction": (_set(["inputs", "language_instruction"], "fly to the moon"),
                            "language_instruction", "'lift the block'"),
    "rows disagree": (_set(["inputs", "observation", "state"], np.zeros((2, 9), np.float32)),
                      "observation.state", "one observation"),
    "too many rows": (_set(["inputs"], _observation(1, rows=MAX_BATCH + 1)), "inputs",
                      f"1 to {MAX_BATCH} rows"),
    "seed count": (_set(["noise_seed"], [1, 2]), "noise_seed", "1 int(s)"),
    "index without seed": (lambda m: (m.pop("noise_seed"), m.update(noise_index=1)),
                           "noise_index", "without noise_seed"),
    "noise mode": (_set(["noise"], "zero"), "noise", "'random'"),
    "version": (_set(["version"], PROTOCOL_VERSION + 1), "version", str(PROTOCOL_VERSION)),
    "inputs not a map": (_set(["inputs"], [1, 2]), "inputs", "a map"),
}


@pytest.mark.parametrize("case", list(_BAD))
def test_bad_request_gets_an_error_naming_the_key_and_the_server_goes_on(
        server, reference, case):
    change, key, expected = _BAD[case]
    message = {**_valid(), "version": PROTOCOL_VERSION, "noise": "random"}
    change(message)
    with PolicyClient(server.url) as client:
        with pytest.raises(ServeError) as info:
            client.request(message)
        assert info.value.key == key and expected in info.value.expected, info.value
        assert key in str(info.value)
        client.infer(_observation(0), noise_seed=0)  # the same connection goes on
    _works(server.url, reference)


@pytest.mark.parametrize("frame,match", [
    (b"\xc1 not msgpack", "not a msgpack message"),
    ("a text frame", "binary frame"),
    (pack({"type": "infer", "inputs": {"state": {"__ndarray__": True, "dtype": "|O",
                                                      "shape": [9], "data": b"\0" * 72}}}),
     "refused"),
    (pack([1, 2, 3]), "a msgpack map"),
])
def test_malformed_payload_gets_an_error_reply(server, reference, frame, match):
    with connect(server.url, proxy=None) as ws:
        unpack(ws.recv(timeout=10))  # the announce message
        ws.send(frame)
        reply = unpack(ws.recv(timeout=10))
    assert reply["type"] == "error" and reply["code"] == "malformed"
    assert match in reply["message"], reply
    _works(server.url, reference)


def test_client_leaving_mid_request_costs_the_others_nothing(server, reference):
    errors = server.stats["errors"]
    for _ in range(3):
        with connect(server.url, proxy=None) as ws:
            ws.recv(timeout=10)
            ws.send(pack({**_valid(9), "id": 1}))
        # closed without reading the reply
    _works(server.url, reference)
    assert server.stats["errors"] == errors


# ---------------------------------------------------------------------------- security, limits
def test_non_local_bind_without_token_is_refused(reference):
    with pytest.raises(ValueError, match="needs an API token"):
        PolicyServer(reference, host="0.0.0.0", port=0)
    PolicyServer(reference, host="0.0.0.0", port=0, token="secret")  # with one it is allowed


def test_wrong_or_missing_token_is_refused(policy_dir, reference):
    with PolicyServer(policy_dir, port=0, token="s3cret").start() as srv:
        for token in (None, "wrong"):
            with pytest.raises(PermissionError, match="401"):
                PolicyClient(srv.url, token=token)
        with PolicyClient(srv.url, token="s3cret") as client:
            assert client.announce["token_required"] is True
            client.infer(_observation(0), noise_seed=0)


def test_oversized_message_is_refused_and_the_server_goes_on(server, reference):
    with connect(server.url, proxy=None, max_size=None) as ws:
        ws.recv(timeout=10)
        ws.send(b"\0" * (MAX_BYTES + 1))
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=10)
    assert info.value.rcvd.code == 1009  # message too big
    _works(server.url, reference)


def test_client_checks_the_message_size_before_sending(server):
    with PolicyClient(server.url) as client:
        big = _observation(0, rows=MAX_BATCH)
        big["padding"] = np.zeros(MAX_BYTES, np.uint8)
        with pytest.raises(ValueError, match="max_message_bytes"):
            client.infer(big)


def test_idle_client_is_disconnected(policy_dir):
    with PolicyServer(policy_dir, port=0, idle_timeout=0.3).start() as srv:
        with connect(srv.url, proxy=None) as ws:
            ws.recv(timeout=10)
            t0 = time.perf_counter()
            with pytest.raises(ConnectionClosed) as info:
                ws.recv(timeout=10)
    assert info.value.rcvd.reason == "idle timeout" and time.perf_counter() - t0 < 5


# ---------------------------------------------------------------------------- RemotePolicy
def test_remote_policy_follows_the_actor_noise_protocol(server, reference):
    # rows 2 and 0 re-plan (noise_row names their streams), then row 1 alone
    seeds = [21, 22, 23]
    remote = RemotePolicy(server.url).seed_noise(seeds)
    reference.seed_noise(seeds)
    for rows in ([2, 0], [1], [0, 1, 2]):
        td = _tensordict(_observation(len(rows), rows=len(rows)))
        td.set("noise_row", torch.tensor(rows))
        with torch.no_grad():
            expected = reference(td.clone())
        got = remote(td.clone())
        for key in reference.out_keys:
            torch.testing.assert_close(got[key], expected[key], atol=1e-5, rtol=0,
                                       equal_nan=True)
    assert remote.in_keys == reference.in_keys and remote.out_keys == reference.out_keys


def test_remote_policy_pickles_without_its_connection(server, reference):
    remote = RemotePolicy(server.url).seed_noise([5])
    td = _tensordict(_observation(1))
    first = remote(td.clone())["vla_action", "chunk"]
    copy = pickle.loads(pickle.dumps(remote))
    assert copy._client is None  # connects where it runs
    second = copy(td.clone())["vla_action", "chunk"]  # the copy goes on with the stream
    np.testing.assert_allclose(first[0].numpy(), _in_process(reference, _observation(1), [5])[0],
                               atol=1e-5)
    np.testing.assert_allclose(second[0].numpy(),
                               _in_process(reference, _observation(1), [5], 1)[0], atol=1e-5)
    remote.close()


def test_remote_policy_asks_for_zero_noise_when_deterministic(server, reference):
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    remote = RemotePolicy(server.url).seed_noise([5])
    td = _tensordict(_observation(2))
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        expected = reference(td.clone())["vla_action", "chunk"]
        got = remote(td.clone())["vla_action", "chunk"]
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=0)
    # z = 0 drew nothing: the stream's first chunk is still to come
    np.testing.assert_allclose(remote(td.clone())["vla_action", "chunk"][0].numpy(),
                               _in_process(reference, _observation(2), [5])[0], atol=1e-5)


def test_remote_policy_reconnects_after_the_idle_timeout(policy_dir, reference):
    with PolicyServer(policy_dir, port=0, idle_timeout=0.3).start() as srv:
        remote = RemotePolicy(srv.url).seed_noise([5])
        td = _tensordict(_observation(1))
        remote(td.clone())
        deadline = time.monotonic() + 10
        while not remote._client.closed and time.monotonic() < deadline:
            time.sleep(0.1)  # the server closes the idle connection
        assert remote._client.closed
        second = remote(td.clone())["vla_action", "chunk"]
    np.testing.assert_allclose(second[0].numpy(),
                               _in_process(reference, _observation(1), [5], 1)[0], atol=1e-5)


@pytest.fixture(scope="module")
def metaworld_policy(tmp_path_factory):
    pytest.importorskip("metaworld")
    torch.manual_seed(0)
    cfg = SUREFlowConfig.preset("tiny", cameras=(), use_language=False, state_dim=39,
                                action_dim=4)
    actor = SUREFlowActor(cfg, state_key=("observation", "env_obs"))
    return str(save_policy(actor.eval(), tmp_path_factory.mktemp("metaworld")))


def test_metaworld_evaluation_through_the_server_equals_in_process(metaworld_policy):
    from sureflow_rl import evaluate

    kw = dict(episodes_per_task=3, max_steps=30, parallel=False, env_kwargs={"pixels": False})
    local = evaluate(chunk_executor(load_policy(metaworld_policy)), "metaworld", ["reach-v3"],
                     **kw).per_task["reach-v3"]
    with PolicyServer(metaworld_policy, port=0).start() as srv:
        remote = evaluate(chunk_executor(RemotePolicy(srv.url)), "metaworld", ["reach-v3"],
                          **kw).per_task["reach-v3"]
        assert srv.stats["requests"] >= 3  # every episode re-planned through the server
    assert (remote.seeds, remote.successes, remote.lengths) == (
        local.seeds, local.successes, local.lengths)


def test_metaworld_rollout_through_the_server_takes_the_in_process_actions(metaworld_policy):
    from torchrl.envs import SerialEnv
    from torchrl.modules import MultiStepActorWrapper

    from sureflow_rl.envs import make_metaworld_env

    def rollout(actor):
        # a batch of one env: MultiStepActorWrapper re-plans rows of a batched env
        env = SerialEnv(1, lambda: make_metaworld_env("reach-v3", pixels=False,
                                                      max_episode_steps=25))
        env.set_seed(3)
        actor.seed_noise([7])
        with torch.no_grad():
            return env.rollout(25, MultiStepActorWrapper(actor, n_steps=10))

    local = rollout(load_policy(metaworld_policy))
    with PolicyServer(metaworld_policy, port=0).start() as srv:
        remote = rollout(RemotePolicy(srv.url))
    torch.testing.assert_close(remote["action"], local["action"], atol=1e-5, rtol=0)
    torch.testing.assert_close(remote["next", "observation", "env_obs"],
                               local["next", "observation", "env_obs"], atol=1e-4, rtol=0)


# ---------------------------------------------------------------------------- the command line
def _start_cli(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sureflow_rl.serve", *args],
                            stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_command_line_serves_a_saved_policy(policy_dir, reference):
    proc = _start_cli(policy_dir, "--port", "0", "--threads", "1")
    try:
        url = None
        for line in proc.stderr:  # the log line says where it listens
            match = re.search(r"serving a \w+ policy on (ws://\S+)", line)
            if match:
                url = match.group(1)
                break
        assert url, "the server never said where it listens"
        _works(url, reference)
    finally:
        proc.terminate()
        proc.wait(60)
    assert proc.returncode == 0


@pytest.mark.slow
def test_command_line_refuses_a_non_local_bind_without_token(policy_dir, monkeypatch):
    monkeypatch.delenv("SUREFLOW_SERVE_TOKEN", raising=False)
    proc = _start_cli(policy_dir, "--host", "0.0.0.0", "--port", "0")
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and "needs an API token" in err

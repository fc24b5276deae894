"""SHA-256 digests of what collection and evaluation produce for a few named tasks and seeds.

They pin the behaviour of :func:`sureflow_rl.collect_demonstrations` and
:func:`sureflow_rl.evaluate`: a refactoring that must not change behaviour keeps every digest of
``tests/data/behaviour_hashes.json`` equal (``tests/test_behaviour_hashes.py`` recomputes them).

Each case hashes its parts separately, so that a difference is diagnosable: ``state`` (every
stored tensor but the camera images: states, actions, rewards, flags, episode / step indices),
``pixels`` (the camera images: a rendering difference across machines or MuJoCo builds shows here
only) and ``records`` (per-episode seeds, successes, lengths; per-task attempt counts). A learned
policy's ``actions`` are stored as values, not hashed, and compared at ``ACTION_TOLERANCE``: their
last bits depend on the CPU's vector width (the fused kernels' exp and reductions per ISA,
oneDNN's matmuls) and on the thread count, which a refactoring does not change.

Regenerate (only when a behaviour change is intended, and say so in the commit)::

    PYTHONPATH=$PWD MUJOCO_GL=egl python tests/_behaviour_hashes.py metaworld
    PYTHONPATH=$PWD MUJOCO_GL=egl .venv-libero/bin/python tests/_behaviour_hashes.py libero

Each writes its simulator's cases into ``tests/data/behaviour_hashes.json``.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from tensordict.nn import TensorDictModuleBase  # noqa: E402

HASHES_FILE = Path(__file__).parent / "data" / "behaviour_hashes.json"

METAWORLD_TASKS = ["reach-v3", "push-v3"]
# the tiny actor's actions under another kernel variant, the PyTorch scan or 2 threads differ by
# ~1 ulp (2.4e-7 at magnitudes up to 3.3); a behaviour change moves them by far more
ACTION_TOLERANCE = 1e-5
LIBERO_SUITE = "libero_spatial"


def _tensor_bytes(value: torch.Tensor) -> bytes:
    t = value.as_subclass(torch.Tensor).detach().cpu().contiguous()
    header = f"{t.dtype}|{tuple(t.shape)}|".encode()
    return header + t.reshape(-1).view(torch.uint8).numpy().tobytes()


def _is_pixel_key(key: tuple[str, ...] | str) -> bool:
    name = key[-1] if isinstance(key, tuple) else key
    return "image" in name


def tensordict_digests(td) -> dict[str, str]:
    """``{"state": ..., "pixels": ...}``: digests of the non-image and the image tensors of
    ``td`` (keys sorted, each hashed with its name, dtype and shape)."""
    digests = {"state": hashlib.sha256(), "pixels": hashlib.sha256()}
    keys = sorted(td.keys(True, True), key=lambda k: (k,) if isinstance(k, str) else k)
    for key in keys:
        part = "pixels" if _is_pixel_key(key) else "state"
        digests[part].update(repr(key).encode())
        digests[part].update(_tensor_bytes(td.get(key)))
    return {k: h.hexdigest() for k, h in digests.items()}


def records_digest(records: Any) -> str:
    return hashlib.sha256(json.dumps(records, sort_keys=True).encode()).hexdigest()


def _collection_case(summary) -> dict[str, Any]:
    ds = summary.dataset()
    records = {
        task: {
            "successes": s.successes,
            "attempts": s.attempts,
            "steps": s.steps,
        }
        for task, s in summary.per_task.items()
    }
    records["episode_lengths"] = [s.stop - s.start for s in ds.episode_slices()]
    return {**tensordict_digests(ds.data), "records": records_digest(records)}


def _evaluation_records(result) -> dict[str, Any]:
    return {
        task: {"seeds": r.seeds, "successes": r.successes, "lengths": r.lengths}
        for task, r in result.per_task.items()
    }


def _evaluation_case(result) -> dict[str, Any]:
    return {"records": records_digest(_evaluation_records(result))}


class _RecordActions(TensorDictModuleBase):
    """Runs ``policy`` and keeps every action it writes (the records alone say little of an
    untrained policy: every episode fails at the step cap)."""

    def __init__(self, policy) -> None:
        super().__init__()
        self.policy = policy
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)
        self.actions: list[torch.Tensor] = []

    def forward(self, tensordict):
        out = self.policy(tensordict)
        self.actions.append(out.get("action").detach().reshape(-1).clone())
        return out

    def values(self) -> list[list[float]]:
        """``[steps][action dims]`` (every env of a step in a row), as JSON floats."""
        return [a.tolist() for a in self.actions]


def _tiny_actor(dataset):
    """An untrained tiny SUREFlow actor on ``dataset``'s keys (weights from a fixed seed)."""
    from torchrl.modules import MultiStepActorWrapper

    from sureflow_rl import PolicySpec

    torch.manual_seed(0)
    spec = PolicySpec.from_dataset(dataset, preset="tiny")
    actor = spec.build()
    actor.fit_normalization(spec.normalization_stats(dataset))
    actor.eval()
    return MultiStepActorWrapper(actor, n_steps=actor.config.chunk)


def metaworld_cases() -> dict[str, dict[str, Any]]:
    """Meta-World: collection with pixels, the expert's and a tiny actor's evaluation records."""
    from sureflow_rl import collect_demonstrations, evaluate

    cases: dict[str, dict[str, Any]] = {}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the tiny actor's float reductions: one thread, one order
    try:
        with tempfile.TemporaryDirectory() as tmp:
            summary = collect_demonstrations(
                "metaworld", METAWORLD_TASKS, 2, Path(tmp) / "demos", pixels=True,
                image_size=32, seed=3, progress=False,
            )
            cases["metaworld_collect_px32_seed3"] = _collection_case(summary)
            expert = evaluate("expert", "metaworld", METAWORLD_TASKS, 3, seed=5,
                              env_kwargs={"pixels": False})
            cases["metaworld_evaluate_expert_seed5"] = _evaluation_case(expert)
            wrapper = _tiny_actor(summary.dataset())
            policy = _RecordActions(wrapper)
            tiny = evaluate(policy, "metaworld", ["reach-v3"], 2, seed=1, max_steps=24,
                            env_kwargs={"pixels": True, "image_size": 32},
                            render_interval=wrapper.n_steps)
            cases["metaworld_evaluate_tiny_actor_seed1"] = {
                **_evaluation_case(tiny), "actions": policy.values()
            }
    finally:
        torch.set_num_threads(threads)
    return cases


def libero_cases() -> dict[str, dict[str, Any]]:
    """LIBERO (its own venv): one expert demonstration with pixels, the expert from two of the
    suite's init states (it acts in one unbatched env, so not through ``evaluate``) and seeded
    random actions through ``evaluate`` from init states 0 and 1."""
    from sureflow_rl import collect_demonstrations, evaluate
    from sureflow_rl.collectors.libero_experts import check_libero_expert
    from sureflow_rl.envs.libero import list_libero_tasks

    task = list_libero_tasks(LIBERO_SUITE)[1]
    cases: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        summary = collect_demonstrations(
            "libero", [task], 1, Path(tmp) / "demos", pixels=True, image_size=16, seed=0,
            progress=False, env_kwargs={"suite": LIBERO_SUITE, "init_state_mode": "sampled"},
        )
        cases["libero_collect_px16_seed0"] = _collection_case(summary)
    check = check_libero_expert(task, LIBERO_SUITE, [0, 1], seed=0)
    cases["libero_expert_init_states_0_1"] = {"records": records_digest(
        {"init_states": check.init_states, "successes": check.successes,
         "lengths": check.lengths})}
    result = evaluate("random", "libero", [task], 2, seed=0, max_steps=20,
                      env_kwargs={"suite": LIBERO_SUITE, "pixels": False, "image_size": 16,
                                  "wrist_camera": None, "init_state_mode": "episode"})
    cases["libero_evaluate_random_seed0"] = _evaluation_case(result)
    return cases


CASES: dict[str, Callable[[], dict[str, dict[str, Any]]]] = {
    "metaworld": metaworld_cases,
    "libero": libero_cases,
}


def stored(simulator: str) -> dict[str, dict[str, Any]]:
    """The committed digests of ``simulator``'s cases."""
    return json.loads(HASHES_FILE.read_text())[simulator]


def main(argv: list[str]) -> None:
    simulator = argv[0] if argv else "metaworld"
    if simulator not in CASES:
        raise SystemExit(f"usage: _behaviour_hashes.py {{{','.join(CASES)}}}, got {simulator!r}")
    data = json.loads(HASHES_FILE.read_text()) if HASHES_FILE.is_file() else {}
    data[simulator] = CASES[simulator]()
    HASHES_FILE.parent.mkdir(parents=True, exist_ok=True)
    HASHES_FILE.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    sys.stdout.write(json.dumps(data[simulator], indent=2) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])

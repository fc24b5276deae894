"""Benchmark: Meta-World push-v3 steps/s with two 128x128 cameras (single / Serial / Parallel env,
and with a SUREFlow policy in the loop).

Every figure is the median over ``repeats`` rollouts (after one warm-up rollout) of
``env.rollout(steps, policy, break_when_any_done=False)``, all envs kept open and their rollouts
interleaved round by round (:func:`_timing.compare_ms`) so that they see the same load;
``frames_per_s`` counts env steps summed over the batch (``batch * steps / time``),
``batch_steps_per_s`` counts batched steps.

* ``single``: one env, random actions;
* ``serial2``: ``SerialEnv(2)``, random actions;
* ``parallel2``: ``ParallelEnv(2)`` (two worker processes), random actions; ``start_s`` is the time
  of its first reset (process spawn + env construction);
* ``policy_serial2``: ``SerialEnv(2)`` driven by a ``SUREFlowConfig.preset("cpu")`` actor (image
  size 128 to match the cameras, Meta-World's 4-d action and state) wrapped in
  ``torchrl.modules.MultiStepActorWrapper(actor, n_steps=chunk)``: one actor call per chunk of 10
  actions, executed open loop. ``policy_over_serial2`` is the slowdown vs ``serial2``.

Usage::

    python benchmarks/bench_env.py [--quick] [--json PATH]
"""
from __future__ import annotations

import argparse
import json
import os
import time
from functools import partial

os.environ.setdefault("MUJOCO_GL", "egl")

import torch

from sureflow_rl.envs import METAWORLD_INSTRUCTIONS, make_env
from sureflow_rl.modules import LearnedTaskEncoder, SUREFlowActor, SUREFlowConfig

try:
    from ._timing import compare_ms
except ImportError:  # run as a script from benchmarks/
    from _timing import compare_ms

TASK = "push-v3"


def _make(image_size: int, seed: int = 0):
    return make_env("metaworld", TASK, pixels=True, image_size=image_size, seed=seed)


def _batch(env) -> int:
    return env.batch_size.numel() if len(env.batch_size) else 1


def _rollout(env, policy, steps: int):
    return lambda: env.rollout(steps, policy, break_when_any_done=False)


def make_policy(image_size: int, tiny: bool = False):
    """The CPU-preset (or tiny) SUREFlow actor for Meta-World in a ``MultiStepActorWrapper``."""
    from torchrl.modules import MultiStepActorWrapper

    extra = {"chunk": 4} if tiny else {}
    cfg = SUREFlowConfig.preset(
        "tiny" if tiny else "cpu", image_size=image_size, action_dim=4, state_dim=4, **extra
    )
    instruction = METAWORLD_INSTRUCTIONS[TASK]
    encoder = LearnedTaskEncoder([instruction], cfg.task_embedding_dim)
    actor = SUREFlowActor(cfg, task_encoder=encoder)
    return MultiStepActorWrapper(actor.eval(), n_steps=cfg.chunk), cfg


def run(quick: bool = False, tiny: bool = False, parallel: bool = True) -> dict:
    """Runs the env benchmark; returns a JSON-serializable dict.

    Args:
        quick: 30 steps per rollout, 3 repeats (default: 200 steps, 3 repeats).
        tiny: 32 px cameras, 4 steps, 1 repeat, tiny-preset policy with chunk 4 (for tests).
        parallel: include ``ParallelEnv(2)`` (spawns two processes).
    """
    from torchrl.envs import ParallelEnv, SerialEnv

    torch.manual_seed(0)
    if tiny:
        size, steps, warmup, repeats = 32, 4, 0, 1
    else:
        size, steps, warmup, repeats = 128, (30 if quick else 200), 1, 3
    res: dict = {"task": TASK, "image_size": size, "cameras": 2, "repeats": repeats}
    t_start = time.perf_counter()
    envs = {}
    try:
        with torch.no_grad():
            envs["single"] = _make(size)
            envs["serial2"] = SerialEnv(2, [partial(_make, size, s) for s in range(2)])
            if parallel:
                envs["parallel2"] = ParallelEnv(
                    2, [partial(_make, size, s) for s in range(2)], mp_start_method="spawn"
                )
                t0 = time.perf_counter()
                envs["parallel2"].reset()  # spawns the workers and builds the envs
                res["parallel2_start_s"] = time.perf_counter() - t0
            policy, cfg = make_policy(size, tiny=tiny)
            # the policy runs whole chunks: round the rollout length up to a multiple of the chunk
            steps = max(cfg.chunk, -(-steps // cfg.chunk) * cfg.chunk)
            fns = {name: _rollout(env, None, steps) for name, env in envs.items()}
            fns["policy_serial2"] = _rollout(envs["serial2"], policy, steps)
            # all rollouts interleaved round by round so that they see the same machine load
            med, _ = compare_ms(fns, warmup, repeats)
            for name, ms in med.items():
                batch = _batch(envs["serial2" if name == "policy_serial2" else name])
                res[name] = {
                    "batch": batch,
                    "steps": steps,
                    "batch_steps_per_s": 1e3 * steps / ms,
                    "frames_per_s": 1e3 * batch * steps / ms,
                }
            res["policy_serial2"].update(
                preset="tiny" if tiny else "cpu",
                chunk=cfg.chunk,
                flow_steps=cfg.flow_steps,
                refine_steps=cfg.refine_steps,
            )
            res["policy_over_serial2"] = (
                res["serial2"]["frames_per_s"] / res["policy_serial2"]["frames_per_s"]
            )
            if parallel:
                res["parallel2"]["start_s"] = res.pop("parallel2_start_s")
                res["parallel_over_serial2"] = (
                    res["parallel2"]["frames_per_s"] / res["serial2"]["frames_per_s"]
                )
    finally:
        for env in envs.values():
            env.close()
    res["seconds"] = time.perf_counter() - t_start
    return res


def print_table(res: dict) -> None:
    """Prints the env figures."""
    print(f"env (Meta-World {res['task']}, 2 cameras {res['image_size']} px; "
          "frames/s = env steps/s summed over the batch)")
    for name in ("single", "serial2", "parallel2", "policy_serial2"):
        if name in res:
            r = res[name]
            extra = f" (start {r['start_s']:.1f} s)" if "start_s" in r else ""
            if name.startswith("policy"):
                extra = (f" ({r['preset']} preset, chunk {r['chunk']} open loop, "
                         f"{r['flow_steps']}+{r['refine_steps']} steps)")
            print(f"  {name:15s} {r['frames_per_s']:8.1f} frames/s{extra}")
    if "parallel_over_serial2" in res:
        print(f"  parallel2 / serial2: x{res['parallel_over_serial2']:.2f}")
    print(f"  serial2 / policy_serial2 (policy slowdown): x{res['policy_over_serial2']:.2f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--tiny", action="store_true", help="32 px, few steps (smoke test)")
    parser.add_argument("--no-parallel", action="store_true")
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    out = run(quick=args.quick, tiny=args.tiny, parallel=not args.no_parallel)
    print_table(out)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)

"""Benchmark: where the time of a LIBERO step and reset goes, and what the render options save.

Runs in the LIBERO venv (``bash scripts/libero_env.sh``):
:func:`sureflow_rl.envs.libero.make_libero_env` on LIBERO-Spatial task 0, random actions in
``[-1, 1]``, fixed init states (``init_state_mode="episode"``). Settings, interleaved round by
round (same machine load):

* ``128px``: agent view + wrist camera at 128 px rendered on every step (the paper's resolution;
  what a LIBERO evaluation costs without the options below);
* ``64px``: the same at 64 px (the ``cpu`` preset's resolution);
* ``64px_interval10``: 64 px rendered on the reset and every 10 steps (``render_interval=10``:
  what ``evaluate(render_interval="auto")`` picks for a policy executing chunks of 10; its
  outcomes equal rendering every step);
* ``no_render``: ``render_images=False`` (the scripted expert checks).

``step_ms`` is the median over ``repeats`` rounds of the mean time of ``steps`` env steps;
``reset_ms`` the median reset (a hard reset: LIBERO rebuilds the MuJoCo model), split with timers
on the instance's robosuite env into ``model_xml`` (``_load_model``: the scene's XML),
``sim_setup`` (``_initialize_sim``: ``MjSim`` with its render context and buffers),
``destroy`` (``_destroy_sim``: freeing the previous one, a ``gc.collect``) and ``settle`` (the 10
no-op settle steps), ``other`` the rest (robosuite's ``_reset_internal``, which creates an
offscreen render context for every new ``MjSim``, ~1 s; the init state; the observables);
``episode_s`` is a 150-step episode (reset + steps) and ``speedup_vs_128px``
its ratio to the ``128px`` one.

Usage::

    .venv-libero/bin/python benchmarks/bench_libero.py [--quick] [--json PATH]
"""
from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

_HERE = Path(__file__).resolve().parent
if str(_HERE) not in sys.path:
    sys.path.insert(0, str(_HERE))

import torch  # noqa: E402
from _timing import machine_info, section_main  # noqa: E402

SETTINGS = {
    "128px": {"image_size": 128},
    "64px": {"image_size": 64},
    "64px_interval10": {"image_size": 64, "render_interval": 10},
    "no_render": {"image_size": 64, "render_images": False},
}
EPISODE_STEPS = 150


def _timed(obj, name: str, acc: dict, key: str) -> None:
    """Wraps ``obj.name`` (on the instance) to add its wall time to ``acc[key]``."""
    fn = getattr(obj, name)

    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[key] = acc.get(key, 0.0) + time.perf_counter() - t0

    setattr(obj, name, wrapper)


def _make(setting: str):
    from sureflow_rl.envs.libero import make_libero_env

    env = make_libero_env(0, "libero_spatial", seed=0, init_state_mode="episode",
                          **SETTINGS[setting])
    acc: dict[str, float] = {}
    rs = env.robosuite_env
    for name, key in (("_load_model", "model_xml"), ("_initialize_sim", "sim_setup"),
                      ("_destroy_sim", "destroy")):
        _timed(rs, name, acc, key)
    return env, acc


def _reset(env, acc: dict, episode: int) -> dict:
    before = dict(acc)
    _timed(env._env, "step", acc, "settle")  # the settle steps: the env steps inside the reset
    env.set_episode_index(episode)
    t0 = time.perf_counter()
    td = env.reset()
    total = time.perf_counter() - t0
    del env._env.step  # back to the class' method
    parts = {k: 1e3 * (acc.get(k, 0.0) - before.get(k, 0.0))
             for k in ("model_xml", "sim_setup", "destroy", "settle")}
    # the rest: robosuite's _reset_internal (its offscreen render context for the new MjSim),
    # the init state, the observables
    parts["other"] = 1e3 * total - sum(parts.values())
    return {"td": td, "total_ms": 1e3 * total, **parts}


def run(quick: bool = False, tiny: bool = False) -> dict:
    repeats = 2 if (quick or tiny) else 4
    steps = 20 if tiny else (50 if quick else 100)
    envs = {s: _make(s) for s in SETTINGS}
    g = torch.Generator().manual_seed(0)
    step_ms: dict[str, list[float]] = {s: [] for s in SETTINGS}
    resets: dict[str, list[dict]] = {s: [] for s in SETTINGS}
    for r in range(repeats + 1):  # round 0 warms up
        actions = torch.rand(steps, 7, generator=g) * 2 - 1
        for s, (env, acc) in envs.items():
            res = _reset(env, acc, r)
            td = res.pop("td")
            t0 = time.perf_counter()
            for a in actions:
                td = env.step(td.set("action", a))["next"]
            if r:
                step_ms[s].append(1e3 * (time.perf_counter() - t0) / steps)
                resets[s].append(res)
    for env, _ in envs.values():
        env.close()
    out = {"settings": {k: dict(v) for k, v in SETTINGS.items()}, "steps": steps,
           "repeats": repeats, "machine": machine_info(), "results": {}}
    for s in SETTINGS:
        reset = {k: statistics.median(x[k] for x in resets[s]) for k in resets[s][0]}
        step = statistics.median(step_ms[s])
        out["results"][s] = {"step_ms": step, "steps_per_s": 1e3 / step, "reset_ms": reset,
                             "episode_s": (reset["total_ms"] + EPISODE_STEPS * step) / 1e3}
    base = out["results"]["128px"]["episode_s"]
    for s, r in out["results"].items():
        r["speedup_vs_128px"] = base / r["episode_s"]
    return out


def print_table(res: dict) -> None:
    print(f"LIBERO-Spatial task 0, {res['steps']} steps x {res['repeats']} rounds "
          f"(load {res['machine']['load_average'][0]:.2f})")
    print(f"{'setting':18s} {'step ms':>8s} {'steps/s':>8s} {'reset ms':>9s} {'xml':>6s} "
          f"{'sim':>6s} {'free':>6s} {'settle':>7s} {'other':>6s} {'ep (s)':>7s} {'x128px':>7s}")
    for s, r in res["results"].items():
        z = r["reset_ms"]
        print(f"{s:18s} {r['step_ms']:8.1f} {r['steps_per_s']:8.1f} {z['total_ms']:9.0f} "
              f"{z['model_xml']:6.0f} {z['sim_setup']:6.0f} {z['destroy']:6.0f} {z['settle']:7.0f} "
              f"{z['other']:6.0f} "
              f"{r['episode_s']:7.2f} {r['speedup_vs_128px']:7.2f}")


if __name__ == "__main__":
    section_main(__doc__, run, print_table)

"""Benchmark: where the time of one Meta-World evaluation step goes (issue 12).

Runs the evaluation path of the recipes -- :func:`sureflow_rl.evaluation.episodes.task_env` (a
``SerialEnv`` of ``num_envs`` copies under a ``TransformedEnv``, ``eval.parallel=false``) and
:func:`~sureflow_rl.evaluation.episodes.run_wave` (seeded per-row noise, ``env.rollout``) -- with
an untrained ``SUREFlowConfig.preset("cpu")`` actor (two cameras ``image`` + ``wrist_image`` at
64 px, Meta-World's 4-d state and action, chunk 10, 10 Euler + 3 refinement steps) inside a
``MultiStepActorWrapper`` (one actor call per chunk of 10 actions, open loop), and splits the wall
time of a wave with timers monkeypatched onto the *instances* of this benchmark (the library is not
changed):

* ``physics``: Meta-World's ``step`` (MuJoCo stepping + its reward / observation code, no
  rendering); ``mj_step`` is the ``do_simulation`` part of it (MuJoCo itself);
* ``render``: :class:`~sureflow_rl.envs._common.MujocoCameraRenderer` ``render`` (both cameras)
  inside the steps; ``render_<camera>`` is ``update_scene`` + ``mujoco.Renderer.render`` of that
  camera (``render_scene``: the ``update_scene`` part of both), ``render_post`` the upright flip
  and the tensor conversion (these three over every render, the resets' included);
* ``packing``: the rest of ``SimulatorEnv._step`` (action to numpy, the observation tensordict);
* ``reset``: ``SimulatorEnv._reset`` (Meta-World reset, ``mj_forward``, first render);
* ``policy``: the ``MultiStepActorWrapper`` call on every step; ``encode`` / ``flow`` (Euler
  integration) / ``refine`` (URFlow) are the actor's pieces on the re-planning steps (one in
  ``chunk``), ``policy_other`` the rest (noise, normalization, the wrapper's action queue);
* ``torchrl``: everything else -- ``SerialEnv`` / ``TransformedEnv`` (transforms: StepCounter,
  InitTracker, the instruction, StopAfterSuccess), ``env.rollout``, ``step_mdp``, the seeding.

Every figure is ms per *episode-step* (one env step of one episode: the wave's time divided by
``num_envs * steps``), the median over ``repeats`` waves after a warm-up wave, the ``num_envs``
settings interleaved round by round (same machine load); ``fraction_*`` are the parts' shares of
the wave's wall time. Besides:

* ``render_interval``: ``num_envs`` 4 with the envs rendering every step (``every_step``: the
  ``num_envs4`` figures) and every ``chunk`` steps from the reset (``every_chunk``:
  ``render_interval`` = the policy's chunk, what ``evaluate(render_interval="auto")`` picks for
  this policy; the frames in between repeat), a third setting in the same interleaved rounds,
  with the same split; ``speedup`` is the median over rounds of ``total(1) / total(chunk)``;
* ``policy_batch``: the actor alone (``compare_ms``) on batch 1 / 4 / 16 (refinement on) and 4
  with refinement off; ``tasks4x4_over_b16`` is 4 calls at batch 4 (4 tasks with 4 env copies
  each, one policy call per task) over one call at batch 16 (one batched call over the tasks);
* ``render_sizes``: one camera rendered at 64 / 128 / 256 px on the same scene (what a larger
  render would cost), and what the renderer actually renders (``frame_shape``, the offscreen
  buffer size, MSAA samples, the GL renderer);
* ``state_only``: render calls per env step with ``pixels=False`` (the ``state_only`` recipe) and
  with pixels on while the policy reads the state only.

Usage::

    python benchmarks/bench_eval.py [--quick] [--tiny] [--json PATH]
"""
from __future__ import annotations

import copy
import os
import statistics
import time
from collections import defaultdict
from contextlib import contextmanager

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from tensordict import TensorDict

from sureflow_rl.envs import METAWORLD_INSTRUCTIONS
from sureflow_rl.modules import LearnedTaskEncoder, SUREFlowActor, SUREFlowConfig

try:
    from ._timing import compare_ms, section_main
except ImportError:  # run as a script from benchmarks/
    from _timing import compare_ms, section_main

TASK = "push-v3"
#: four tasks for the batch-16 policy call (4 tasks x 4 env copies)
BATCH_TASKS = ("push-v3", "reach-v3", "drawer-open-v3", "button-press-v3")
PARTS = ("physics", "render", "packing", "reset", "policy", "torchrl")


def make_actor(tiny: bool = False, image_size: int = 64) -> SUREFlowActor:
    """The untrained ``cpu``-preset (or tiny) actor for Meta-World: 2 cameras, 4-d state/action."""
    extra = {"chunk": 4} if tiny else {}
    cfg = SUREFlowConfig.preset(
        "tiny" if tiny else "cpu", image_size=image_size, action_dim=4, state_dim=4, **extra
    )
    vocab = [METAWORLD_INSTRUCTIONS[t] for t in BATCH_TASKS]
    return SUREFlowActor(cfg, task_encoder=LearnedTaskEncoder(vocab, cfg.task_embedding_dim)).eval()


class _Timers:
    """Accumulated seconds and call counts per name."""

    def __init__(self) -> None:
        self.s: dict[str, float] = defaultdict(float)
        self.n: dict[str, int] = defaultdict(int)

    def clear(self) -> None:
        self.s.clear()
        self.n.clear()

    def wrap(self, name, fn):
        s, n = self.s, self.n

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                s[name] += time.perf_counter() - t0
                n[name] += 1

        return timed


def _base_envs(env):
    """The ``MetaWorldEnv`` of every row of a :func:`task_env` env."""
    out = []
    for sub in env.base_env._envs:
        while hasattr(sub, "base_env") and sub.base_env is not sub:
            sub = sub.base_env
        out.append(sub)
    return out


def _instrument_env(env, timers: _Timers) -> None:
    for base in _base_envs(env):
        mw = base._env
        mw.step = timers.wrap("physics", mw.step)
        mw.do_simulation = timers.wrap("mj_step", mw.do_simulation)
        object.__setattr__(base, "_step", timers.wrap("base_step", base._step))
        object.__setattr__(base, "_reset", timers.wrap("reset", base._reset))
        renderer = base._renderer
        if renderer is None:
            continue
        renderer.render = timers.wrap("render", renderer.render)
        mj = renderer._renderer
        current = {"cam": None}
        update_scene, mj_render = mj.update_scene, mj.render

        def scene(data, camera=None, scene_option=None, _u=update_scene, _c=current):
            _c["cam"] = camera
            t0 = time.perf_counter()
            _u(data, camera=camera, scene_option=scene_option)
            dt = time.perf_counter() - t0
            timers.s[f"render_{camera}"] += dt
            timers.s["scene"] += dt

        def draw(*args, _r=mj_render, _c=current, **kwargs):
            t0 = time.perf_counter()
            out = _r(*args, **kwargs)
            timers.s[f"render_{_c['cam']}"] += time.perf_counter() - t0
            timers.n[f"render_{_c['cam']}"] += 1
            return out

        mj.update_scene, mj.render = scene, draw


@contextmanager
def _instrument_actor(actor: SUREFlowActor, timers: _Timers):
    import sureflow_rl.modules.actor as actor_module

    # the sampler functions the actor module calls by name (any refinement method)
    names = {"euler_sample": "flow", "urflow_refine": "refine", "renoise_refine": "refine"}
    saved = {k: getattr(actor_module, k) for k in names if hasattr(actor_module, k)}
    for k, fn in saved.items():
        setattr(actor_module, k, timers.wrap(names[k], fn))
    actor.encode = timers.wrap("encode", actor.encode)
    actor.forward = timers.wrap("actor", actor.forward)
    try:
        yield
    finally:
        for k, fn in saved.items():
            setattr(actor_module, k, fn)
        del actor.encode, actor.forward


def _split(timers: _Timers, wall: float, rows: int, steps: int) -> dict:
    """ms per episode-step of every part and its fraction of ``wall``."""
    s = timers.s
    render = s["render"]  # every render, also those of the resets (inside ``reset`` below)
    env_side = s["base_step"] + s["reset"]
    parts = {
        "physics": s["physics"],
        "render": s["step_render"],
        "packing": s["base_step"] - s["physics"] - s["step_render"],
        "reset": s["reset"],
        "policy": s["policy"],
    }
    parts["torchrl"] = wall - env_side - s["policy"]
    sub = {
        "mj_step": s["mj_step"],
        "encode": s["encode"],
        "flow": s["flow"],
        "refine": s["refine"],
        "policy_other": s["policy"] - s["encode"] - s["flow"] - s["refine"],
        "render_scene": s["scene"],
        "render_post": render - sum(v for k, v in s.items() if k.startswith("render_")),
        **{k: v for k, v in s.items() if k.startswith("render_")},
    }
    per = rows * steps
    out = {f"{k}_ms": 1e3 * v / per for k, v in {**parts, **sub}.items()}
    out.update({f"fraction_{k}": v / wall for k, v in parts.items()})
    out["total_ms"] = 1e3 * wall / per
    out["actor_calls"] = float(timers.n["actor"])
    return out


def _time_waves(tiny: bool, settings: dict, steps: int, warmup: int, repeats: int) -> dict:
    """``settings``: name -> ``(num_envs, render_interval)``, ``"auto"`` the policy's chunk."""
    from torchrl.modules import MultiStepActorWrapper

    from sureflow_rl.evaluation.episodes import (
        EnvSpec,
        noise_modules,
        observation_interval,
        run_wave,
        task_env,
    )

    size = 32 if tiny else 64
    envs, timers, runs = {}, {}, {}
    actor = make_actor(tiny, size)
    policy = MultiStepActorWrapper(actor, n_steps=actor.config.chunk)
    seeded = noise_modules(policy)
    try:
        for name, (n, interval) in settings.items():
            interval = observation_interval(policy, "metaworld", interval)
            spec = EnvSpec("metaworld", {"pixels": True, "image_size": size}, max_steps=steps,
                           render_interval=interval)
            envs[name] = task_env(spec, TASK, n)
            timers[name] = _Timers()
            _instrument_env(envs[name], timers[name])
            runs[name] = {"num_envs": n, "render_interval": interval, "steps": steps}
        rounds: dict[str, list[dict]] = {name: [] for name in settings}
        for r in range(warmup + repeats):
            for name, (n, _) in settings.items():
                t = timers[name]
                t.clear()
                seeds = [1000 * r + k for k in range(n)]
                # the render of a step vs of a reset: count it while inside _step only
                inside = {"step": False}
                for base in _base_envs(envs[name]):
                    _mark_step_renders(base, t, inside)
                policy.forward = t.wrap("policy", type(policy).forward.__get__(policy))
                with _instrument_actor(actor, t):
                    t0 = time.perf_counter()
                    roll = run_wave(envs[name], policy, seeds, seeds, seeded=seeded,
                                    noise="random", steps=steps)
                    wall = time.perf_counter() - t0
                del policy.forward
                for base in _base_envs(envs[name]):
                    _unmark_step_renders(base)
                if r >= warmup:
                    rounds[name].append(_split(t, wall, n, roll.shape[-1]))
        for name in settings:
            keys = rounds[name][0].keys()
            med = {k: statistics.median(d.get(k, 0.0) for d in rounds[name]) for k in keys}
            med["episode_s"] = med["total_ms"] * steps / 1e3
            # every round's figures, to see the noise of a shared machine
            med["rounds_total_ms"] = [d["total_ms"] for d in rounds[name]]
            med["rounds_policy_ms"] = [d["policy_ms"] for d in rounds[name]]
            runs[name].update(med)
        runs["config"] = {
            "preset": "tiny" if tiny else "cpu", "image_size": size, "cameras": 2,
            "chunk": actor.config.chunk, "flow_steps": actor.flow_steps,
            "refine_steps": actor.refine_steps, "repeats": repeats,
        }
    finally:
        for env in envs.values():
            env.close()
    return runs


def _render_interval_summary(every_step: dict, every_chunk: dict) -> dict:
    """The two settings of one ``num_envs`` side by side; ``speedup`` per round, then median."""
    per_round = [a / b for a, b in zip(every_step["rounds_total_ms"],
                                       every_chunk["rounds_total_ms"])]
    return {
        "num_envs": every_chunk["num_envs"],
        "render_interval": every_chunk["render_interval"],
        "every_step": every_step,
        "every_chunk": every_chunk,
        "speedup": statistics.median(per_round),
        "rounds_speedup": per_round,
        "render_ms_saved": every_step["render_ms"] - every_chunk["render_ms"],
    }


def _mark_step_renders(base, timers: _Timers, inside: dict) -> None:
    step, renderer = base._step, base._renderer
    if renderer is None:
        return
    render = renderer.render

    def step_marked(td, _s=step):
        inside["step"] = True
        try:
            return _s(td)
        finally:
            inside["step"] = False

    def render_marked(_r=render):
        t0 = time.perf_counter()
        out = _r()
        if inside["step"]:
            timers.s["step_render"] += time.perf_counter() - t0
        return out

    object.__setattr__(base, "_bench_saved", (step, render))
    object.__setattr__(base, "_step", step_marked)
    renderer.render = render_marked


def _unmark_step_renders(base) -> None:
    saved = base.__dict__.pop("_bench_saved", None)
    if saved is not None:
        object.__setattr__(base, "_step", saved[0])
        base._renderer.render = saved[1]


def _observation(cfg: SUREFlowConfig, batch: int) -> TensorDict:
    g = torch.Generator().manual_seed(batch)
    size = cfg.image_size
    data = {("observation", cam): torch.randint(0, 256, (batch, 3, size, size),
                                                dtype=torch.uint8, generator=g)
            for cam in cfg.cameras}
    data[("observation", "state")] = torch.randn(batch, cfg.state_dim, generator=g)
    # a batch over several tasks' env copies: the rows carry the tasks' instructions
    data["language_instruction"] = [
        METAWORLD_INSTRUCTIONS[BATCH_TASKS[(b * len(BATCH_TASKS)) // batch]] for b in range(batch)
    ]
    return TensorDict(data, batch_size=[batch])


def _policy_batch(tiny: bool, warmup: int, repeats: int) -> dict:
    actor = make_actor(tiny, 32 if tiny else 64)
    obs = {b: _observation(actor.config, b) for b in (1, 4, 16)}

    def call(b, refine=True):
        def fn():
            return actor(obs[b].clone(), **({} if refine else {"refine_steps": 0}))
        return fn

    with torch.no_grad():
        med, _ = compare_ms({"b1": call(1), "b4": call(4), "b16": call(16),
                             "b4_norefine": call(4, False)}, warmup, repeats)
    chunk = actor.config.chunk
    out = {f"chunk_ms_{k}": v for k, v in med.items()}
    out.update({
        "chunk": chunk,
        "per_row_ms_b4": med["b4"] / 4,
        "per_row_ms_b16": med["b16"] / 16,
        # per episode-step: one call per chunk, shared by the batch's rows
        "per_episode_step_ms_b4": med["b4"] / (4 * chunk),
        "per_episode_step_ms_b16": med["b16"] / (16 * chunk),
        "tasks4x4_over_b16": 4 * med["b4"] / med["b16"],
        "refine_fraction_b4": 1 - med["b4_norefine"] / med["b4"],
    })
    return out


def _render_sizes(tiny: bool, warmup: int, repeats: int) -> dict:
    from sureflow_rl.envs import make_env
    from sureflow_rl.envs._common import MujocoCameraRenderer

    env = make_env("metaworld", TASK, pixels=True, image_size=32 if tiny else 64, seed=0)
    base = _base_envs_single(env)
    env.reset()
    out: dict = {}
    try:
        r = base._renderer
        frames = {}
        mj = r._renderer
        for cam in r.cameras:
            mj.update_scene(base._env.data, camera=cam, scene_option=r._option)
            frames[cam] = list(mj.render().shape)
        out["frame_shape"] = frames  # what mujoco renders, before the upright fix
        out["renderer_hw"] = [int(mj.height), int(mj.width)]
        out["offscreen_buffer_hw"] = [int(base._env.model.vis.global_.offheight),
                                      int(base._env.model.vis.global_.offwidth)]
        out["msaa_offsamples"] = int(base._env.model.vis.quality.offsamples)
        out["gl_renderer"] = _gl_renderer(mj)
        sizes = (32, 64) if tiny else (64, 128, 256)
        rs = {s: MujocoCameraRenderer(base._env.model, base._env.data, ["corner"], s)
              for s in sizes}
        # the same size in an offscreen buffer of that size (not the model's 640x480 one)
        small = copy.copy(base._env.model)
        small.vis.global_.offwidth = small.vis.global_.offheight = sizes[1]
        rs["buffer"] = MujocoCameraRenderer(small, base._env.data, ["corner"], sizes[1])
        out["small_buffer_hw"] = [int(small.vis.global_.offheight),
                                  int(small.vis.global_.offwidth)]
        fns = {f"{s}px": rs[s].render for s in sizes}
        fns[f"{sizes[1]}px_in_{sizes[1]}px_buffer"] = rs["buffer"].render
        med, ratios = compare_ms(fns, warmup, repeats)
        for r_ in rs.values():
            r_.close()
        out.update({f"render_ms_{k}": v for k, v in med.items()})
        out.update({f"ratio_{k}_over_{sizes[0]}px": v for k, v in ratios.items()})
        # Meta-World's own renderer object (gymnasium's MujocoRenderer; whether it draws: the
        # mjr_render calls of ``state_only``)
        out["metaworld_own_renderer"] = type(getattr(base._env, "mujoco_renderer", None)).__name__
    finally:
        env.close()
    return out


def _base_envs_single(env):
    while hasattr(env, "base_env") and env.base_env is not env:
        env = env.base_env
    return env


def _gl_renderer(mj) -> str:
    try:
        from OpenGL import GL

        mj._gl_context.make_current()
        name = GL.glGetString(GL.GL_RENDERER)
        return name.decode() if isinstance(name, bytes) else str(name)
    except Exception as err:  # informative only
        return f"unknown ({type(err).__name__})"


def _state_only(tiny: bool) -> dict:
    """Render calls per env step: ``pixels=False`` and pixels on with a state-only policy."""
    import mujoco

    from sureflow_rl.evaluation.episodes import EnvSpec, task_env

    counts = {"renderer": 0, "mjr_render": 0}
    saved_render, saved_mjr = mujoco.Renderer.render, mujoco.mjr_render

    def renderer_render(self, *a, **k):
        counts["renderer"] += 1
        return saved_render(self, *a, **k)

    def mjr_render(*a, **k):
        counts["mjr_render"] += 1
        return saved_mjr(*a, **k)

    steps = 4 if tiny else 20
    out = {}
    mujoco.Renderer.render, mujoco.mjr_render = renderer_render, mjr_render
    try:
        for name, pixels in (("pixels_false", False), ("pixels_true_state_policy", True)):
            env = task_env(EnvSpec("metaworld", {"pixels": pixels, "image_size": 64},
                                   max_steps=steps), TASK, 1)
            try:
                td = env.reset()
                counts.update(renderer=0, mjr_render=0)
                # a policy reading the state only: the zero action (Meta-World's 4-d action)
                env.rollout(steps, lambda td: td.set("action", torch.zeros(1, 4)),
                            tensordict=td, auto_reset=False, break_when_any_done=False)
                out[name] = {"render_calls_per_step": counts["renderer"] / steps,
                             "mjr_render_calls_per_step": counts["mjr_render"] / steps,
                             "has_renderer": _base_envs(env)[0]._renderer is not None}
            finally:
                env.close()
    finally:
        mujoco.Renderer.render, mujoco.mjr_render = saved_render, saved_mjr
    return out


def run(quick: bool = False, tiny: bool = False) -> dict:
    """Runs the eval benchmark; returns a JSON-serializable dict.

    Args:
        quick: 60-step waves, 3 repeats (default: 200 steps, one main-job episode, 5 repeats).
        tiny: tiny preset (chunk 4), 32 px, 8-step waves, 1 repeat (for tests).
    """
    torch.manual_seed(0)
    if tiny:
        steps, warmup, repeats, pol_reps = 8, 1, 1, 2
    elif quick:
        steps, warmup, repeats, pol_reps = 60, 1, 3, 10
    else:
        steps, warmup, repeats, pol_reps = 200, 1, 5, 20
    t0 = time.perf_counter()
    res: dict = {"task": TASK, "load_average_start": [float(x) for x in os.getloadavg()],
                 "torch_threads": torch.get_num_threads()}
    with torch.no_grad():
        # render_interval = the chunk at num_envs 4: a third setting in the same rounds
        settings = {"num_envs1": (1, 1), "num_envs4": (4, 1), "num_envs4_every_chunk": (4, "auto")}
        res.update(_time_waves(tiny, settings, steps, warmup, repeats))
        res["render_interval"] = _render_interval_summary(res["num_envs4"],
                                                          res.pop("num_envs4_every_chunk"))
        res["policy_batch"] = _policy_batch(tiny, 1, pol_reps)
        res["render_sizes"] = _render_sizes(tiny, 2, 5 if tiny else 50)
        res["state_only"] = _state_only(tiny)
    b = res["policy_batch"]
    for n in (1, 4):
        r = res[f"num_envs{n}"]
        # a batched policy over 4 tasks' copies (batch 16 instead of 4): per episode-step saving
        r["policy_saving_b16_ms"] = b["per_episode_step_ms_b4"] - b["per_episode_step_ms_b16"]
    res["load_average_end"] = [float(x) for x in os.getloadavg()]
    res["seconds"] = time.perf_counter() - t0
    return res


def print_table(res: dict) -> None:
    """Prints the eval figures."""
    c = res["config"]
    print(f"eval (Meta-World {res['task']}, {c['preset']} preset, 2 cameras {c['image_size']} px, "
          f"chunk {c['chunk']}, {c['flow_steps']}+{c['refine_steps']} steps; "
          "ms per episode-step, fraction of the wall time)")
    for n in (1, 4):
        r = res.get(f"num_envs{n}")
        if r is None:
            continue
        parts = ", ".join(f"{p} {r[f'{p}_ms']:.2f} ({100 * r[f'fraction_{p}']:.0f}%)"
                          for p in PARTS)
        print(f"  num_envs {n}: {r['total_ms']:.2f} ms/step ({r['episode_s']:.2f} s per "
              f"{r['steps']}-step episode): {parts}")
        cams = ", ".join(f"{k[7:-3]} {v:.2f}" for k, v in r.items()
                         if k.startswith("render_") and k.endswith("_ms") and k != "render_ms")
        print(f"    mj_step {r['mj_step_ms']:.2f}; render {cams}; policy: encode "
              f"{r['encode_ms']:.2f}, flow {r['flow_ms']:.2f}, refine {r['refine_ms']:.2f}, "
              f"other {r['policy_other_ms']:.2f}")
    ri = res.get("render_interval")
    if ri is not None:
        one, chunk = ri["every_step"], ri["every_chunk"]
        print(f"  render_interval {ri['render_interval']} (the chunk) vs 1 at num_envs "
              f"{ri['num_envs']}: {chunk['total_ms']:.2f} vs {one['total_ms']:.2f} ms/step, "
              f"speedup x{ri['speedup']:.2f}; render {chunk['render_ms']:.2f} vs "
              f"{one['render_ms']:.2f}, physics {chunk['physics_ms']:.2f} vs "
              f"{one['physics_ms']:.2f}, policy {chunk['policy_ms']:.2f} vs "
              f"{one['policy_ms']:.2f}, torchrl {chunk['torchrl_ms']:.2f} vs "
              f"{one['torchrl_ms']:.2f}")
    b = res["policy_batch"]
    print(f"  actor chunk ms: b1 {b['chunk_ms_b1']:.1f}, b4 {b['chunk_ms_b4']:.1f}, b16 "
          f"{b['chunk_ms_b16']:.1f} (b4 no refine {b['chunk_ms_b4_norefine']:.1f}); 4 x b4 / b16: "
          f"x{b['tasks4x4_over_b16']:.2f}; per episode-step b4 {b['per_episode_step_ms_b4']:.3f}"
          f" vs b16 {b['per_episode_step_ms_b16']:.3f} ms")
    s = res["render_sizes"]
    sizes = ", ".join(f"{k[10:]} {v:.2f} ms" for k, v in s.items() if k.startswith("render_ms_"))
    print(f"  renders {s['renderer_hw']} (frames {s['frame_shape']}; offscreen buffer "
          f"{s['offscreen_buffer_hw']}, MSAA {s['msaa_offsamples']}, GL {s['gl_renderer']}); "
          f"one camera: {sizes}")
    so = res["state_only"]
    print("  render calls per step: " + ", ".join(
        f"{k} {v['render_calls_per_step']:.0f} (+{v['mjr_render_calls_per_step']:.0f} mjr)"
        for k, v in so.items()))


if __name__ == "__main__":
    section_main(__doc__, run, print_table)

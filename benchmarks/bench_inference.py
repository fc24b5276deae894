"""Benchmark: time to produce one action chunk with the SUREFlow actor (paper preset, CPU).

Measures, for ``SUREFlowConfig.preset("paper")`` in eval mode (70 Euler steps + K=3 URFlow
refinement; fewer flow steps in ``--quick`` mode, reported as ``flow_steps``):

* ``chunk_ms_b1`` / ``chunk_ms_b16``: one full ``actor(td)`` call at batch 1 / 16, split into
  ``encode_ms`` (``actor.encode``), ``flow_ms`` (:func:`euler_sample` over ``actor.velocity``)
  and ``refine_ms`` (:func:`urflow_refine`) (suffix ``_b16`` for batch 16);
* ``naive_chunk_ms_b1`` vs ``cached_chunk_ms_b1``: the same sampler with the observation
  encoding recomputed inside every velocity call vs computed once, side by side, always at the
  preset's flow steps (70 for the paper preset, also in ``--quick``: the target is defined there);
* ``flow_step_ms`` (one ``actor.velocity`` call, which runs the velocity field's modules on
  tensors) vs ``network_forward_ms`` (one bare ``actor.network(x_t, t, ctx)``) at batch 1, side
  by side with ``flow_step_tensordict_ms`` (the same stages through the ``TensorDictSequential``:
  what the TensorDict dispatch costs over running the stages on tensors);
* ``compile_s``, ``flow_step_compiled_ms``, ``compiled_over_network``, ``compiled_chunk_ms_b1``:
  after ``actor.compile_velocity()`` (``torch.compile`` of the velocity field, one graph), the
  first call's time (compilation; inductor's on-disk cache makes later processes faster), one
  step vs the eager network side by side, and the caching comparison again with the compiled
  velocity field (``compiled_chunk_ms_b1``, ``compiled_naive_chunk_ms_b1``,
  ``compiled_naive_over_cached``; not in ``--tiny`` mode).

Usage::

    python benchmarks/bench_inference.py [--quick] [--json PATH]
"""
from __future__ import annotations

import time

import torch
from tensordict import TensorDict

from sureflow_rl.modules import LearnedTaskEncoder, SUREFlowActor, SUREFlowConfig
from sureflow_rl.modules.sampling import euler_sample, urflow_refine

try:
    from ._timing import compare_ms, section_main, time_ms
except ImportError:  # run as a script from benchmarks/
    from _timing import compare_ms, section_main, time_ms

_P = "_sureflow"
X_KEY, T_KEY, CTX_KEY = (_P, "x_t"), (_P, "t"), (_P, "context")
V_KEY, LV_KEY = (_P, "velocity"), (_P, "log_variance")
INSTRUCTION = "push the puck to the goal"


def make_observation(cfg: SUREFlowConfig, batch: int, seed: int = 0) -> TensorDict:
    """Synthetic observation tensordict (uint8 images, proprio, instruction) for ``cfg``."""
    g = torch.Generator().manual_seed(seed)
    size = cfg.image_size
    data = {
        ("observation", cam): torch.randint(
            0, 256, (batch, 3, size, size), dtype=torch.uint8, generator=g
        )
        for cam in cfg.cameras
    }
    if cfg.use_proprio:
        data[("observation", "state")] = torch.randn(batch, cfg.state_dim, generator=g)
    if cfg.use_language:
        data["language_instruction"] = [INSTRUCTION] * batch
    return TensorDict(data, batch_size=[batch])


def make_actor(cfg: SUREFlowConfig) -> SUREFlowActor:
    enc = LearnedTaskEncoder([INSTRUCTION], cfg.task_embedding_dim) if cfg.use_language else None
    return SUREFlowActor(cfg, task_encoder=enc).eval()


def _eta(actor: SUREFlowActor) -> float:
    k = actor.refine_steps
    return actor.refine_eta if actor.refine_eta is not None else 0.5 / max(k, 1)


def _from_any_ms(actor: SUREFlowActor, x: torch.Tensor, repeats: int) -> tuple[int, float]:
    """Outputs written per velocity call and the time of that many ``TensorDict.from_any``."""
    n_out = sum(len([k for k in m.out_keys if k != "_"]) for m in actor.velocity_field.module)

    def write():
        for _ in range(n_out):
            TensorDict.from_any(x)

    return n_out, time_ms(write, 2, repeats)


def run(quick: bool = False, tiny: bool = False) -> dict:
    """Runs the inference benchmark; returns a JSON-serializable dict.

    Args:
        quick: fewer repeats and 10 flow steps for the full-chunk figures.
        tiny: the ``"tiny"`` preset, batch 2 instead of 16 and 2 flow steps (for tests).
    """
    torch.manual_seed(0)
    cfg = SUREFlowConfig.preset("tiny" if tiny else "paper")
    actor = make_actor(cfg)
    if tiny:
        steps, big, (warmup, repeats), step_repeats = 1, 2, (0, 1), 3
        actor.set_sampling(refine_steps=1)
    elif quick:
        steps, big, (warmup, repeats), step_repeats = 10, 16, (1, 3), 20
    else:
        steps, big, (warmup, repeats), step_repeats = cfg.flow_steps, 16, (1, 5), 60
    actor.set_sampling(flow_steps=steps)
    k, tau, eta = actor.refine_steps, actor.refine_tau, _eta(actor)
    res: dict = {
        "preset": "tiny" if tiny else "paper",
        "flow_steps": steps,
        "paper_flow_steps": cfg.flow_steps,
        "refine_steps": k,
        "batch_large": big,
        "warmup": warmup,
        "repeats": repeats,
        "step_repeats": step_repeats,
    }
    t_start = time.perf_counter()
    with torch.no_grad():
        for batch, suffix in ((1, "_b1"), (big, "_b16")):
            td = make_observation(cfg, batch)
            noise = torch.randn(batch, cfg.chunk, cfg.action_dim)
            ctx = actor.encode(td)
            chunk = euler_sample(actor.velocity, noise, ctx, steps)
            res[f"chunk_ms{suffix}"] = time_ms(lambda: actor(td.clone()), warmup, repeats)
            split = "" if batch == 1 else suffix
            res[f"encode_ms{split}"] = time_ms(lambda: actor.encode(td), warmup, repeats)
            res[f"flow_ms{split}"] = time_ms(
                lambda: euler_sample(actor.velocity, noise, ctx, steps), warmup, repeats
            )
            res[f"refine_ms{split}"] = time_ms(
                lambda: urflow_refine(actor.velocity, chunk, ctx, k, tau, eta), warmup, repeats
            )

        # caching the observation encoding vs recomputing it every velocity call (batch 1), at
        # the preset's flow steps
        td = make_observation(cfg, 1)
        noise = torch.randn(1, cfg.chunk, cfg.action_dim)
        cache_steps = 2 if tiny else cfg.flow_steps

        def cached():
            c = actor.encode(td)
            a = euler_sample(actor.velocity, noise, c, cache_steps)
            return urflow_refine(actor.velocity, a, c, k, tau, eta)

        def naive_velocity(x_t, t, _context):
            return actor.velocity(x_t, t, actor.encode(td))

        def naive():
            c = actor.encode(td)  # same call count as `cached` outside the loop
            a = euler_sample(naive_velocity, noise, c, cache_steps)
            return urflow_refine(naive_velocity, a, c, k, tau, eta)

        med, ratio = compare_ms({"cached": cached, "naive": naive}, min(warmup, 1), repeats)
        res["caching_flow_steps"] = cache_steps
        res["cached_chunk_ms_b1"] = med["cached"]
        res["naive_chunk_ms_b1"] = med["naive"]
        res["naive_over_cached"] = ratio["naive"]

        # one sampler step vs one bare network forward (batch 1), and the TensorDict path
        ctx = actor.encode(td)
        x = torch.randn(1, cfg.chunk, cfg.action_dim)
        t = torch.full((1,), 0.5)

        def tensordict_step():
            out = actor.velocity_field(
                TensorDict({X_KEY: x, T_KEY: t, CTX_KEY: ctx}, batch_size=[1])
            )
            return out.get(V_KEY), out.get(LV_KEY, None)

        v_ref, s_ref = tensordict_step()
        v_new, s_new = actor.velocity(x, t, ctx)
        res["tensor_path_matches"] = bool(torch.equal(v_ref, v_new) and torch.equal(s_ref, s_new))
        fns = {
            "network": lambda: actor.network(x, t, ctx),
            "velocity": lambda: actor.velocity(x, t, ctx),
            "tensordict": tensordict_step,
        }
        med, ratio = compare_ms(fns, 3, step_repeats)
        res["network_forward_ms"] = med["network"]
        res["flow_step_ms"] = med["velocity"]
        res["flow_step_over_network"] = ratio["velocity"]
        res["flow_step_overhead_ms"] = med["velocity"] - med["network"]
        res["flow_step_tensordict_ms"] = med["tensordict"]
        res["tensordict_over_network"] = ratio["tensordict"]
        # torch.compile of the velocity field (one graph; the fused CPU kernels are custom ops)
        if not tiny:
            t0 = time.perf_counter()
            actor.compile_velocity()
            v_c, _ = actor.velocity(x, t, ctx)  # first call compiles
            res["compile_s"] = time.perf_counter() - t0
            res["compiled_max_abs_diff"] = (v_c - v_new).abs().max().item()
            med, ratio = compare_ms(
                {"network": lambda: actor.network(x, t, ctx),
                 "compiled": lambda: actor.velocity(x, t, ctx)}, 3, step_repeats
            )
            res["flow_step_compiled_ms"] = med["compiled"]
            res["compiled_over_network"] = ratio["compiled"]
            med, ratio = compare_ms({"cached": cached, "naive": naive}, min(warmup, 1), repeats)
            res["compiled_chunk_ms_b1"] = med["cached"]
            res["compiled_naive_chunk_ms_b1"] = med["naive"]
            res["compiled_naive_over_cached"] = ratio["naive"]
            res["compiled_chunk_flow_steps"] = cache_steps
        # where the TensorDict path's overhead goes: building the TensorDict, TensorDict.from_any
        # on every output (tensordict 0.14 runs importlib.util.find_spec("pandas") there), the
        # rest is the TensorDictSequential / TensorDictModule dispatch
        n_out, from_any = _from_any_ms(actor, x, step_repeats)
        res["td_outputs_per_step"] = n_out
        res["from_any_ms_per_step"] = from_any
        res["td_build_ms_per_step"] = time_ms(
            lambda: TensorDict({X_KEY: x, T_KEY: t, CTX_KEY: ctx}, batch_size=[1]), 2, step_repeats
        )
    res["seconds"] = time.perf_counter() - t_start
    return res


def print_table(res: dict) -> None:
    """Prints the inference figures."""
    b, preset_steps = res["batch_large"], res["paper_flow_steps"]
    print(
        f"inference ({res['preset']} preset, {res['flow_steps']} flow steps"
        f"{'' if res['flow_steps'] == res['paper_flow_steps'] else ' [preset: %d]' % preset_steps}"
        f" + K={res['refine_steps']})"
    )
    print(f"  chunk b1 {res['chunk_ms_b1']:9.1f} ms = encode {res['encode_ms']:.1f} + flow "
          f"{res['flow_ms']:.1f} + refine {res['refine_ms']:.1f}")
    print(f"  chunk b{b} {res['chunk_ms_b16']:8.1f} ms = encode {res['encode_ms_b16']:.1f} + flow "
          f"{res['flow_ms_b16']:.1f} + refine {res['refine_ms_b16']:.1f}")
    print(f"  naive (encode every step) b1 {res['naive_chunk_ms_b1']:.1f} ms vs cached "
          f"{res['cached_chunk_ms_b1']:.1f} ms at {res['caching_flow_steps']} flow steps: "
          f"x{res['naive_over_cached']:.2f} (target >= 5)")
    print(f"  flow step {res['flow_step_ms']:.2f} ms vs network "
          f"{res['network_forward_ms']:.2f} ms: x{res['flow_step_over_network']:.3f} "
          f"(target <= 1.3); TensorDict path {res['flow_step_tensordict_ms']:.2f} ms "
          f"x{res['tensordict_over_network']:.3f} (identical output: {res['tensor_path_matches']})")
    if "compile_s" in res:
        print(f"  torch.compile(velocity field): first call {res['compile_s']:.1f} s; step "
              f"{res['flow_step_compiled_ms']:.2f} ms, x{res['compiled_over_network']:.3f} the "
              f"eager network; chunk at {res['compiled_chunk_flow_steps']} steps "
              f"{res['compiled_chunk_ms_b1']:.1f} ms (eager {res['cached_chunk_ms_b1']:.1f} ms), "
              f"naive {res['compiled_naive_chunk_ms_b1']:.1f} ms: "
              f"x{res['compiled_naive_over_cached']:.2f}; "
              f"max |compiled - eager| {res['compiled_max_abs_diff']:.1e}")
    print(f"  TensorDict path overhead: build {res['td_build_ms_per_step']:.3f} ms, "
          f"TensorDict.from_any on {res['td_outputs_per_step']} outputs "
          f"{res['from_any_ms_per_step']:.3f} ms, rest = TensorDictSequential dispatch")


if __name__ == "__main__":
    section_main(__doc__, run, print_table)

"""SUREFlowActor: sampling, determinism, refinement, TorchRL integration, bad input."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule, set_interaction_type

from sureflow_rl.modules import LearnedTaskEncoder, SUREFlowActor, SUREFlowConfig

INSTR = "push the T-shaped block onto the target"


def make_actor(**kw):
    cfg = SUREFlowConfig.preset("tiny", **kw)
    enc = (
        LearnedTaskEncoder([INSTR, "lift the cube"], cfg.task_embedding_dim)
        if cfg.use_language else None
    )
    return SUREFlowActor(cfg, task_encoder=enc).eval()


def make_obs(cfg, batch=2, size=32):
    data = {
        ("observation", cam): torch.randint(0, 256, (batch, 3, size, size), dtype=torch.uint8)
        for cam in cfg.cameras
    }
    data[("observation", "state")] = torch.randn(batch, cfg.state_dim)
    data["language_instruction"] = [INSTR] * batch
    return TensorDict(data, batch_size=[batch])


def test_actor_outputs_and_keys():
    actor = make_actor()
    cfg = actor.config
    td = actor(make_obs(cfg))
    chunk = td["vla_action", "chunk"]
    assert chunk.shape == (2, cfg.chunk, cfg.action_dim)
    assert torch.equal(td["action"], chunk[:, 0])
    for name in ("fraction", "logvar_min", "logvar_mean", "logvar_max"):
        assert td["refinement", name].shape == (2,)
    assert ("vla_action", "chunk") in actor.out_keys and ("observation", "image") in actor.in_keys
    summary = actor.refinement_summary()
    assert set(summary) == {"fraction", "logvar_min", "logvar_mean", "logvar_max"}
    actor.reset_refinement_summary()
    assert actor.refinement_summary() == {}


def test_actor_unbatched_and_multidim_batch():
    actor = make_actor()
    td = make_obs(actor.config, batch=6).reshape(2, 3)
    out = actor(td)
    assert out["vla_action", "chunk"].shape == (2, 3, 10, 7)
    assert out["refinement", "fraction"].shape == (2, 3)
    single = make_obs(actor.config, batch=1)[0]
    assert actor(single)["vla_action", "chunk"].shape == (10, 7)


def test_same_seed_identical_chunk_and_deterministic_mode():
    actor = make_actor()
    obs = make_obs(actor.config)
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    a = actor(obs.clone(), generator=g1)["vla_action", "chunk"]
    b = actor(obs.clone(), generator=g2)["vla_action", "chunk"]
    assert torch.equal(a, b)
    c = actor(obs.clone(), generator=torch.Generator().manual_seed(8))["vla_action", "chunk"]
    assert not torch.equal(a, c)
    with set_interaction_type(InteractionType.DETERMINISTIC):
        d1 = actor(obs.clone())["vla_action", "chunk"]
        d2 = actor(obs.clone())["vla_action", "chunk"]
    assert torch.equal(d1, d2)
    zero_start = actor.sample(actor.encode(obs), noise=torch.zeros(2, 10, 7))[0]
    assert torch.allclose(actor.action_normalizer.unnormalize(zero_start), d1)


def _boost_logvar(actor, bias):
    with torch.no_grad():
        actor.network.heads.log_variance.bias.fill_(bias)


def test_refinement_only_where_uncertain_and_tau_inf_noop():
    actor = make_actor()
    obs = make_obs(actor.config)
    ctx = actor.encode(obs)
    noise = torch.randn(2, 10, 7)
    base, _ = actor.sample(ctx, noise=noise, refine_steps=0)
    inf, stats_inf = actor.sample(ctx, noise=noise, refine_tau=float("inf"))
    assert torch.equal(base, inf) and torch.all(stats_inf["fraction"] == 0)
    # make s > tau on dimension 0 only: refinement must touch only that dimension
    with torch.no_grad():
        head = actor.network.heads.log_variance
        head.weight.zero_()
        head.bias.copy_(torch.tensor([5.0, -5, -5, -5, -5, -5, -5]))
    refined, stats = actor.sample(ctx, noise=noise, refine_tau=0.9)
    base, _ = actor.sample(ctx, noise=noise, refine_steps=0)
    changed = refined != base
    assert changed[..., 0].all() and not changed[..., 1:].any()
    assert torch.allclose(stats["fraction"], torch.full((2,), 1 / 7))
    assert torch.allclose(stats["logvar_max"], torch.full((2,), 5.0))


def test_normalization_stored_and_applied():
    actor = make_actor()
    lo, hi = -torch.arange(1, 8).float(), torch.arange(1, 8).float() * 2
    actor.fit_normalization({
        "action": {"min": lo, "max": hi},
        ("observation", "state"): {"mean": torch.ones(9), "std": torch.full((9,), 2.0)},
    })
    sd = actor.state_dict()
    assert "action_normalizer.loc" in sd and "state_normalizer.scale" in sd
    fresh = make_actor()
    fresh.load_state_dict(sd)
    assert torch.equal(fresh.action_normalizer.scale, actor.action_normalizer.scale)
    ctx = actor.encode(make_obs(actor.config))
    y, _ = actor.sample(ctx, noise=torch.zeros(2, 10, 7), refine_steps=0)
    td = actor(make_obs(actor.config))
    assert td["vla_action", "chunk"].shape == (2, 10, 7)
    # unnormalize maps -1 / 1 to the min / max
    assert torch.allclose(actor.action_normalizer.unnormalize(-torch.ones(7)), lo)
    assert torch.allclose(actor.action_normalizer.unnormalize(torch.ones(7)), hi)
    with pytest.raises(KeyError, match="observation"):
        actor.fit_normalization({"action": {"min": lo, "max": hi}})


@pytest.mark.parametrize(
    "mutate, exc, match",
    [
        (lambda td: td.set(("observation", "image"),
                           torch.zeros(2, 3, 16, 16, dtype=torch.uint8)), ValueError, "'image'"),
        (lambda td: td.set(("observation", "image"),
                           torch.zeros(2, 32, 32, 3, dtype=torch.uint8)), ValueError, "'image'"),
        (lambda td: td.set(("observation", "wrist_image"),
                           torch.zeros(2, 3, 32, 32, dtype=torch.int32)),
         ValueError, "wrist_image"),
        (lambda td: td.set(("observation", "image"),
                           torch.full((2, 3, 32, 32), float("nan"))), ValueError, "'image'.*NaN"),
        (lambda td: td.set(("observation", "state"),
                           torch.full((2, 9), float("nan"))), ValueError, "'state'.*NaN"),
        (lambda td: td.set(("observation", "state"), torch.zeros(2, 5)), ValueError, "'state'"),
        (lambda td: td.exclude(("observation", "wrist_image")), KeyError, "wrist_image"),
        (lambda td: td.exclude("language_instruction"), KeyError, "language_instruction"),
    ],
)
def test_bad_input_names_key(mutate, exc, match):
    actor = make_actor()
    td = mutate(make_obs(actor.config))
    with pytest.raises(exc, match=match):
        actor(td)


def test_unknown_instruction_raises():
    actor = make_actor()
    td = make_obs(actor.config)
    td["language_instruction"] = ["open the drawer"] * 2
    with pytest.raises(KeyError, match="open the drawer"):
        actor(td)


def test_missing_task_encoder_is_an_error():
    with pytest.raises(ValueError, match="task_encoder"):
        SUREFlowActor(SUREFlowConfig.preset("tiny"))


def test_configurable_keys():
    cfg = SUREFlowConfig.preset("tiny", cameras=("agentview",), use_language=False)
    actor = SUREFlowActor(
        cfg,
        image_keys={"agentview": ("pixels", "agent")},
        state_key=("obs", "proprio"),
        action_chunk_key="my_chunk",
        action_key=("agent", "action"),
        refinement_key=("info", "urflow"),
    ).eval()
    td = TensorDict({
        ("pixels", "agent"): torch.zeros(3, 3, 32, 32, dtype=torch.uint8),
        ("obs", "proprio"): torch.zeros(3, 9),
    }, batch_size=[3])
    out = actor(td)
    assert out["my_chunk"].shape == (3, 10, 7) and out["agent", "action"].shape == (3, 7)
    assert out["info", "urflow", "fraction"].shape == (3,)


def test_backbone_replaceable_by_tensordict_module():
    cfg = SUREFlowConfig.preset("tiny", use_language=False)
    layer = torch.nn.TransformerEncoderLayer(cfg.d_model, 2, 64, batch_first=True)
    transformer = torch.nn.TransformerEncoder(layer, 1)
    backbone = TensorDictModule(
        transformer,
        in_keys=[SUREFlowActor.backbone_in_key],
        out_keys=[SUREFlowActor.backbone_out_key],
    )
    actor = SUREFlowActor(cfg, backbone=backbone).eval()
    td = actor(make_obs(cfg))
    assert td["vla_action", "chunk"].shape == (2, 10, 7)
    assert any(m is transformer for m in actor.velocity_field.modules())


def test_encoders_reusable_in_other_pipelines():
    actor = make_actor()
    td = actor.observation_encoder(make_obs(actor.config))
    context_shape = (2, actor.config.num_context_tokens, actor.config.d_model)
    assert td["_sureflow", "context"].shape == context_shape
    assert td["_sureflow", "token", "image"].shape == (2, actor.config.d_model)


def test_actor_in_multistep_wrapper_and_collector():
    from torchrl.collectors import Collector
    from torchrl.envs import InitTracker, SerialEnv, TransformedEnv
    from torchrl.envs.custom import ToyVLAEnv
    from torchrl.modules import MultiStepActorWrapper

    cfg = SUREFlowConfig.preset(
        "tiny", cameras=("image",), action_dim=4, state_dim=6, chunk=4, flow_steps=3
    )
    enc = LearnedTaskEncoder([INSTR], cfg.task_embedding_dim)
    actor = SUREFlowActor(cfg, task_encoder=enc).eval()
    calls = {"n": 0}
    actor.register_forward_hook(lambda *a: calls.__setitem__("n", calls["n"] + 1))
    policy = MultiStepActorWrapper(actor, n_steps=cfg.chunk)
    env = TransformedEnv(
        SerialEnv(2, lambda: ToyVLAEnv(image_shape=(3, 32, 32))), InitTracker()
    )
    collector = Collector(env, policy, frames_per_batch=16, total_frames=32)
    calls["n"] = 0  # the collector may probe the policy once at construction
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    batch = batches[0]
    assert batch.numel() == 16 and batch["action"].shape[-1] == 4
    # the state echoes the executed action: it must be the chunk entry for this step
    executed = batch["next", "observation", "state"][..., :4]
    assert torch.allclose(executed, batch["action"])
    assert calls["n"] == 32 // 2 // cfg.chunk  # one actor call per chunk per env batch
    # the cached chunk advances one action per step
    chunk = batch["vla_action", "chunk"]
    assert torch.allclose(batch["action"][:, 1], chunk[:, 1, 1])


@pytest.mark.parametrize("use_urflow", [True, False])
def test_velocity_tensor_path_equals_tensordict_path(use_urflow):
    actor = make_actor(use_urflow=use_urflow)
    assert actor._tensor_plan() is not None  # the default composition takes the tensor path
    ctx = actor.encode(make_obs(actor.config))
    x, t = torch.randn(2, actor.config.chunk, actor.config.action_dim), torch.rand(2)
    with torch.no_grad():
        v, s = actor.velocity(x, t, ctx)
        td = actor.velocity_field(
            TensorDict({("_sureflow", "x_t"): x, ("_sureflow", "t"): t,
                        ("_sureflow", "context"): ctx}, batch_size=[2])
        )
    assert torch.equal(v, td["_sureflow", "velocity"])
    if use_urflow:
        assert torch.equal(s, td["_sureflow", "log_variance"])
    else:
        assert s is None
    # a hook on a stage must be honoured: the TensorDict path is taken instead
    calls = []
    actor.velocity_field.module[2].register_forward_hook(lambda *a: calls.append(1))
    assert actor._tensor_plan() is None
    with torch.no_grad():
        v2, _ = actor.velocity(x, t, ctx)
    assert calls and torch.equal(v2, v)


@pytest.mark.slow  # compiles with inductor
def test_compile_velocity_matches_eager_and_falls_back():
    """torch.compile of the velocity field (one graph, fused CPU kernels as custom ops)."""
    actor = make_actor()
    ctx = actor.encode(make_obs(actor.config))
    x, t = torch.randn(2, actor.config.chunk, actor.config.action_dim), torch.rand(2)
    with torch.no_grad():
        v_ref, s_ref = actor.velocity(x, t, ctx)
        assert not actor.velocity_compiled
        actor.compile_velocity()
        assert actor.velocity_compiled
        v, s = actor.velocity(x, t, ctx)
    torch.testing.assert_close(v, v_ref, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(s, s_ref, rtol=1e-4, atol=1e-5)
    # a TensorDict hook registered afterwards is honoured (eager TensorDict path)
    calls = []
    actor.velocity_field.module[3].register_forward_hook(lambda *a: calls.append(1))
    with torch.no_grad():
        actor.velocity(x, t, ctx)
    assert calls and not actor.velocity_compiled
    with pytest.raises(ValueError, match="plain TensorDictModule"):
        actor.compile_velocity()


def test_seed_noise_per_row_generators():
    """seed_noise: each row draws from its own generator, whatever rows share the call."""
    actor = make_actor()
    obs = make_obs(actor.config, batch=3)
    seeds = [11, 12, 13]
    full = actor.seed_noise(seeds)(obs.clone())["vla_action", "chunk"]
    second = actor(obs.clone())["vla_action", "chunk"]  # each generator advanced by one chunk
    assert not torch.allclose(second, full)
    # row 2 alone (as a MultiStepActorWrapper passes the re-planning rows): its own first draw
    actor.seed_noise(seeds)
    sub = obs[2:].clone().set("noise_row", torch.tensor([2]))
    torch.testing.assert_close(actor(sub)["vla_action", "chunk"][0], full[2], rtol=1e-5, atol=1e-5)
    # then rows 0 and 2 together: row 0's first draw, row 2's second one
    both = obs[torch.tensor([0, 2])].clone().set("noise_row", torch.tensor([0, 2]))
    out = actor(both)["vla_action", "chunk"]
    torch.testing.assert_close(out[0], full[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out[1], second[2], rtol=1e-5, atol=1e-5)
    # deterministic modes still start from z = 0; an explicit generator wins over the rows
    with set_interaction_type(InteractionType.DETERMINISTIC):
        zero = actor(obs.clone())["vla_action", "chunk"]
    zero_start = actor.sample(actor.encode(obs), noise=torch.zeros(3, 10, 7))[0]
    torch.testing.assert_close(zero, actor.action_normalizer.unnormalize(zero_start))
    g_chunk = actor(obs.clone(), generator=torch.Generator().manual_seed(7))["vla_action", "chunk"]
    # seed_noise(None): back to the single generator, bit-identical for a seed
    actor.seed_noise(None)
    ref = actor(obs.clone(), generator=torch.Generator().manual_seed(7))["vla_action", "chunk"]
    assert torch.equal(g_chunk, ref)
    assert actor._row_generators is None


def test_seed_noise_bad_rows_name_the_key():
    actor = make_actor().seed_noise([1, 2])
    obs = make_obs(actor.config, batch=3)
    with pytest.raises(ValueError, match="noise_row"):
        actor(obs.clone())  # 3 rows, 2 generators, no row entry
    with pytest.raises(IndexError, match="noise_row"):
        actor(obs.clone().set("noise_row", torch.tensor([0, 1, 2])))
    with pytest.raises(ValueError, match="empty"):
        actor.seed_noise([])

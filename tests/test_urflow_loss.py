"""URFlowLoss: Alg. 1 lines 1-8, gradients, padding, keys, learning."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type

from sureflow_rl.modules import LearnedTaskEncoder, SUREFlowActor, SUREFlowConfig
from sureflow_rl.objectives import URFlowLoss


def make_batch(cfg, batch=4, pad=None):
    data = {
        ("observation", cam): torch.randint(0, 256, (batch, 3, 32, 32), dtype=torch.uint8)
        for cam in cfg.cameras
    }
    data[("observation", "state")] = torch.randn(batch, cfg.state_dim)
    data["language_instruction"] = ["a", "b"] * (batch // 2)
    data[("vla_action", "chunk")] = torch.rand(batch, cfg.chunk, cfg.action_dim) * 2 - 1
    data["action_is_pad"] = (
        torch.zeros(batch, cfg.chunk, dtype=torch.bool) if pad is None else pad
    )
    return TensorDict(data, batch_size=[batch])


def make_actor(**kw):
    cfg = SUREFlowConfig.preset("tiny", **kw)
    enc = LearnedTaskEncoder(["a", "b"], cfg.task_embedding_dim) if cfg.use_language else None
    return SUREFlowActor(cfg, task_encoder=enc)


def test_loss_matches_alg1_reference():
    actor = make_actor()
    loss = URFlowLoss(actor, lambda_u=0.01, generator=torch.Generator().manual_seed(3))
    data = make_batch(actor.config)
    out = loss(data)
    # recompute Alg. 1 by hand with the same random draws
    g = torch.Generator().manual_seed(3)
    a = data["vla_action", "chunk"]
    t = torch.rand(4, generator=g)
    z = torch.randn(a.shape, generator=g)
    x_t = (1 - t[:, None, None]) * a + t[:, None, None] * z
    ctx = actor.encode(data)
    v_hat, s_hat = actor.network(x_t, t, ctx)
    r = v_hat - (z - a)
    s = s_hat.clamp(-8, 8)
    assert torch.allclose(out["loss_flow_matching"], r.pow(2).mean(), atol=1e-6)
    l_u = (r.pow(2) / s.exp() + s).mean()
    assert torch.allclose(out["loss_uncertainty"], 0.01 * l_u, atol=1e-6)
    assert torch.allclose(out["uncertainty_unweighted"], l_u, atol=1e-6)
    for key in ("uncertainty_unweighted", "logvar_min", "logvar_max", "residual_norm"):
        assert not out[key].requires_grad


def test_every_parameter_gets_gradient():
    actor = make_actor()
    loss = URFlowLoss(actor)
    out = loss(make_batch(actor.config, batch=6))
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    total.backward()
    missing = [
        n for n, p in actor.named_parameters()
        if p.requires_grad and (p.grad is None or p.grad.abs().sum() == 0)
    ]
    assert not missing, f"no gradient for {missing}"
    assert actor.network.heads.log_variance.weight.grad.abs().sum() > 0


def test_padding_excluded():
    actor = make_actor()
    pad = torch.zeros(4, 10, dtype=torch.bool)
    pad[:, 5:] = True
    data = make_batch(actor.config, pad=pad)
    loss = URFlowLoss(actor, generator=torch.Generator().manual_seed(0))
    ref = loss(data)["loss_flow_matching"]
    corrupted = data.clone()
    corrupted["vla_action", "chunk"][:, 5:] = 1e3  # padded entries must not matter...
    loss.generator = torch.Generator().manual_seed(0)
    # ...except through MGAD/backbone mixing of x_t tokens; compare against the masked mean
    g = torch.Generator().manual_seed(0)
    a = actor.action_normalizer.normalize(corrupted["vla_action", "chunk"])
    t = torch.rand(4, generator=g)
    z = torch.randn(a.shape, generator=g)
    x_t = (1 - t[:, None, None]) * a + t[:, None, None] * z
    v_hat, _ = actor.network(x_t, t, actor.encode(corrupted))
    r2 = (v_hat - (z - a)).pow(2)
    out = loss(corrupted)["loss_flow_matching"]
    assert torch.allclose(out, r2[:, :5].mean(), atol=1e-5)
    assert torch.isfinite(ref)
    with pytest.raises(ValueError, match="action_is_pad"):
        bad = data.clone()
        bad["action_is_pad"] = torch.zeros(4, 3, dtype=torch.bool)
        loss(bad)


def test_set_keys_nested():
    actor = make_actor()
    loss = URFlowLoss(actor)
    loss.set_keys(action=("expert", "chunk"), pad_mask=("expert", "is_pad"))
    data = make_batch(actor.config)
    data["expert", "chunk"] = data.pop(("vla_action", "chunk"))
    data["expert", "is_pad"] = data.pop("action_is_pad")
    out = loss(data)
    assert torch.isfinite(out["loss_flow_matching"])
    assert ("expert", "chunk") in loss.in_keys
    with pytest.raises(KeyError, match="expert"):
        loss(data.exclude(("expert", "chunk")))


def test_bad_chunk_errors():
    actor = make_actor()
    loss = URFlowLoss(actor, check_values=True)
    data = make_batch(actor.config)
    data["vla_action", "chunk"] = torch.zeros(4, 5, 7)
    with pytest.raises(ValueError, match="chunk"):
        loss(data)
    data["vla_action", "chunk"] = torch.full((4, 10, 7), float("nan"))
    with pytest.raises(ValueError, match="non-finite values in action at key"):
        loss(data)
    loss.check_values = False  # value checks are opt-in (a host sync): NaN flows through
    assert loss(data)["loss_flow_matching"].isnan()


def test_lambda_warmup_schedule_and_step_buffer():
    actor = make_actor()
    loss = URFlowLoss(actor, lambda_u=0.1, warmup_steps=2, ramp_steps=4)
    assert [loss.lambda_u_at(s) for s in range(7)] == pytest.approx(
        [0, 0, 0.025, 0.05, 0.075, 0.1, 0.1]
    )
    data = make_batch(actor.config)
    out0 = loss(data)
    assert out0["loss_uncertainty"].item() == 0.0 and int(loss.step) == 1
    loss.set_step(10)
    assert loss(data)["lambda_u"].item() == pytest.approx(0.1)
    assert "step" in loss.state_dict()


def test_loss_decreases_and_overfits_single_chunk():
    torch.manual_seed(0)
    cfg = SUREFlowConfig.preset("tiny", cameras=(), use_language=False, flow_steps=10)
    actor = SUREFlowActor(cfg)
    loss = URFlowLoss(actor, generator=torch.Generator().manual_seed(1))
    target = torch.linspace(-0.8, 0.8, 70).reshape(1, 10, 7)
    data = TensorDict({
        ("observation", "state"): torch.zeros(8, 9),
        ("vla_action", "chunk"): target.expand(8, 10, 7).clone(),
        "action_is_pad": torch.zeros(8, 10, dtype=torch.bool),
    }, batch_size=[8])
    opt = torch.optim.Adam(actor.parameters(), lr=5e-3)
    losses = []
    for _ in range(150):
        out = loss(data)
        total = out["loss_flow_matching"] + out["loss_uncertainty"]
        opt.zero_grad()
        total.backward()
        opt.step()
        losses.append(out["loss_flow_matching"].item())
    assert sum(losses[-20:]) / 20 < 0.2 * sum(losses[:20]) / 20
    actor.eval()
    with set_interaction_type(InteractionType.RANDOM):
        out = actor(
            data[:4].exclude(("vla_action", "chunk")), generator=torch.Generator().manual_seed(0)
        )
    err = (out["vla_action", "chunk"] - target).abs().mean()
    assert err < 0.1, err

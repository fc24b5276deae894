"""Shapes, initialization and numerics of the small SUREFlow modules."""
from __future__ import annotations

import math

import pytest
import torch

from sureflow_rl.modules import (
    FCM,
    MGAD,
    Normalizer,
    SUREFlowConfig,
    SUREFlowNetwork,
    TimeEmbedding,
    URFlowHeads,
    urflow_refine,
    euler_sample,
)
from sureflow_rl.modules.time_embedding import sinusoidal_features


def test_time_embedding_shapes_and_scale():
    emb = TimeEmbedding(24, frequencies=16, scale=1000.0)
    t = torch.rand(5)
    out = emb(t)
    assert out.shape == (5, 24)
    assert torch.allclose(emb(t[:, None]), out)
    feats = sinusoidal_features(torch.tensor([0.0]), 16)
    # cos(0) = 1 for the first half, sin(0) = 0 for the second.
    assert torch.equal(feats, torch.cat([torch.ones(1, 8), torch.zeros(1, 8)], -1))
    # t is scaled by 1000 before the features: t=1e-3 equals features of 1.
    assert torch.allclose(
        emb.mlp[0](sinusoidal_features(torch.tensor([1.0]), 16)), emb.mlp[0](
            sinusoidal_features(torch.tensor([1e-3]) * 1000.0, 16))
    )
    with pytest.raises(ValueError, match="TimeEmbedding"):
        emb(torch.rand(2, 3))


def test_fcm_identity_at_init_and_learns():
    fcm = FCM(8)
    u, c = torch.randn(3, 5, 8), torch.randn(3, 8)
    assert torch.equal(fcm(u, c), u)
    assert torch.equal(fcm(u[:, 0], c), u[:, 0])
    # first token of a conditioning sequence is used
    assert torch.equal(fcm(u, torch.randn(3, 4, 8)), u)
    out = fcm(u, c)
    out.pow(2).sum().backward()
    assert fcm.gamma.weight.grad.abs().sum() > 0 and fcm.beta.weight.grad.abs().sum() > 0
    with torch.no_grad():
        fcm.gamma.bias.fill_(1.0)
        fcm.beta.bias.fill_(0.5)
    assert torch.allclose(fcm(u, c), u * 2 + 0.5)


def test_mgad_shapes_and_error():
    mgad = MGAD(32, num_queries=10, num_heads=4, ffn_dim=64)
    out = mgad(torch.randn(2, 10, 32), torch.randn(2, 5, 32), torch.randn(2, 32))
    assert out.shape == (2, 10, 32)
    layer = mgad.decoder.layers[0]
    assert layer.self_attn.num_heads == 4 and not layer.norm_first  # post-LN, 4 heads
    with pytest.raises(ValueError, match="10 action queries"):
        mgad(torch.randn(2, 9, 32), torch.randn(2, 5, 32), torch.randn(2, 32))


def test_heads_independent():
    heads = URFlowHeads(16, 7)
    v, s = heads(torch.randn(2, 10, 16))
    assert v.shape == s.shape == (2, 10, 7)
    assert heads.velocity.weight.data_ptr() != heads.log_variance.weight.data_ptr()
    v, s = URFlowHeads(16, 7, log_variance=False)(torch.randn(2, 10, 16))
    assert s is None


def test_normalizer_minmax_meanstd_roundtrip():
    data = torch.randn(100, 3) * torch.tensor([1.0, 5.0, 0.0]) + torch.tensor([0.0, 2.0, 3.0])
    norm = Normalizer(3, "minmax", name="action")
    norm.fit(data)
    y = norm.normalize(data)
    assert torch.allclose(y[:, :2].min(0).values, -torch.ones(2), atol=1e-5)
    assert torch.allclose(y[:, :2].max(0).values, torch.ones(2), atol=1e-5)
    assert torch.allclose(y[:, 2], torch.zeros(100))  # constant dim -> 0, no division by 0
    assert torch.allclose(norm.unnormalize(y), data, atol=1e-5)
    ms = Normalizer(3, "meanstd")
    ms.fit({"mean": data.mean(0), "std": data.std(0, unbiased=False)})
    assert torch.allclose(ms.normalize(data)[:, :2].mean(0), torch.zeros(2), atol=1e-5)
    # statistics are buffers: they travel in the state_dict
    other = Normalizer(3, "minmax")
    other.load_state_dict(norm.state_dict())
    assert bool(other.fitted) and torch.equal(other.scale, norm.scale)
    with pytest.raises(ValueError, match="action"):
        norm.normalize(torch.zeros(2, 4))
    with pytest.raises(KeyError, match="'max'"):
        Normalizer(3, "minmax").fit({"min": torch.zeros(3)})
    with pytest.raises(ValueError, match="Unknown normalization mode"):
        Normalizer(3, "zscore")


def _tiny_network(**kw):
    cfg = SUREFlowConfig.preset("tiny", **kw)
    return cfg, SUREFlowNetwork(cfg)


def test_network_shapes_and_switches():
    for kw in [
        {},
        {"use_fcm": False},
        {"use_mgad": False},
        {"use_proprio": False},
        {"use_language": False},
        {"cameras": ("image",)},
        {"cameras": ()},
    ]:
        cfg, net = _tiny_network(**kw)
        images = {c: torch.randint(0, 255, (3, 3, 32, 32), dtype=torch.uint8) for c in cfg.cameras}
        ctx = net.encode_observation(
            images, torch.randn(3, cfg.state_dim), torch.randn(3, cfg.task_embedding_dim)
        )
        assert ctx.shape == (3, cfg.num_context_tokens, cfg.d_model), kw
        v, s = net(torch.randn(3, cfg.chunk, cfg.action_dim), torch.rand(3), ctx)
        assert v.shape == s.shape == (3, cfg.chunk, cfg.action_dim), kw
    cfg, net = _tiny_network(use_urflow=False)
    ctx = net.encode_observation(
        {c: torch.zeros(1, 3, 32, 32) for c in cfg.cameras}, torch.zeros(1, 9), torch.zeros(1, 16)
    )
    v, s = net(torch.zeros(1, 10, 7), torch.zeros(1), ctx)
    assert s is None and net.heads.log_variance is None


def test_network_token_order_uses_time_first():
    cfg, net = _tiny_network()
    ctx = net.encode_observation(
        {c: torch.zeros(2, 3, 32, 32) for c in cfg.cameras}, torch.zeros(2, 9), torch.zeros(2, 16)
    )
    tokens, phi = net.flow_tokenizer(torch.zeros(2, 10, 7), torch.full((2,), 0.3), ctx)
    assert tokens.shape == (2, cfg.num_tokens, cfg.d_model)
    # FCM and the position embedding are identities at init: token 0 is phi(t), then context.
    assert torch.allclose(tokens[:, 0], phi)
    assert torch.allclose(tokens[:, 1 : 1 + ctx.shape[1]], ctx)


def test_network_bad_inputs():
    cfg, net = _tiny_network()
    with pytest.raises(KeyError, match="wrist_image"):
        net.encode_observation(
            {"image": torch.zeros(1, 3, 32, 32)}, torch.zeros(1, 9), torch.zeros(1, 16)
        )
    ctx = torch.zeros(1, cfg.num_context_tokens, cfg.d_model)
    with pytest.raises(ValueError, match="x_t must be"):
        net(torch.zeros(1, 9, 7), torch.zeros(1), ctx)
    with pytest.raises(ValueError, match="tokens"):
        net(torch.zeros(1, 10, 7), torch.zeros(1), ctx[:, :2])


def test_euler_sample_exact_on_constant_velocity():
    # For v(x, t) = z - a (constant), N Euler steps from z land exactly on a.
    a, z = torch.randn(2, 10, 3), torch.randn(2, 10, 3)
    calls = []

    def velocity(x, t, ctx):
        calls.append(float(t[0]))
        return z - a, None

    out = euler_sample(velocity, z, None, 7)
    assert torch.allclose(out, a, atol=1e-6)
    assert calls[0] == 1.0 and len(calls) == 7 and math.isclose(calls[-1], 1 / 7, rel_tol=1e-6)


def test_urflow_refine_only_uncertain_entries():
    actions = torch.randn(2, 4, 3)
    s_map = torch.full((2, 4, 3), -1.0)
    s_map[0, 1, 2] = 2.0
    s_map[1, 3, 0] = 1.0
    v_const = torch.full((2, 4, 3), 0.4)

    def velocity(x, t, ctx):
        assert torch.all(t == 0)
        return v_const, s_map

    out, stats = urflow_refine(velocity, actions, None, steps=3, tau=0.9, eta=0.5)
    changed = out != actions
    assert changed.sum() == 2 and changed[0, 1, 2] and changed[1, 3, 0]
    assert torch.allclose(out[0, 1, 2], actions[0, 1, 2] - 3 * 0.5 * 0.4)
    assert torch.allclose(stats["fraction"], torch.full((2,), 1 / 12))
    assert torch.allclose(stats["logvar_max"], torch.tensor([2.0, 1.0]))
    out_inf, stats_inf = urflow_refine(velocity, actions, None, steps=3, tau=float("inf"), eta=0.5)
    assert torch.equal(out_inf, actions) and torch.all(stats_inf["fraction"] == 0)
    # the mask is recomputed each iteration: an entry whose s drops below tau stops moving
    state = {"n": 0}

    def shrinking(x, t, ctx):
        state["n"] += 1
        s = s_map.clone()
        if state["n"] > 1:
            s[0, 1, 2] = 0.0
        return v_const, s

    out2, _ = urflow_refine(shrinking, actions, None, steps=3, tau=0.9, eta=0.5)
    assert torch.allclose(out2[0, 1, 2], actions[0, 1, 2] - 0.5 * 0.4)


def test_config_presets_and_roundtrip():
    for name in ("paper", "cpu", "tiny"):
        cfg = SUREFlowConfig.preset(name)
        assert SUREFlowConfig.from_dict(cfg.to_dict()) == cfg
    paper = SUREFlowConfig.preset("paper")
    assert (paper.d_model, paper.n_layers, paper.d_state, paper.chunk, paper.flow_steps) == (
        256, 5, 64, 10, 70)
    assert paper.refine_steps == 3 and paper.refine_tau == 0.9 and math.isclose(paper.eta, 0.5 / 3)
    with pytest.raises(ValueError, match="preset"):
        SUREFlowConfig.preset("huge")
    with pytest.raises(ValueError, match="bogus"):
        SUREFlowConfig.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match="d_model"):
        SUREFlowConfig(d_model=0)

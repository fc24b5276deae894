"""SUREFlowActor and URFlowLoss behave like TorchRL's own actors and losses.

Keys through ``set_keys`` end to end, output specs, ``select_out_keys``, ``[*B]`` batches,
reductions, TorchRL's ``BCLoss`` over the actor, the functional parameters of the loss and a
``torch.compile(fullgraph=True)`` training update (no host synchronization in the loss).
"""
from __future__ import annotations

import copy
import dataclasses
import json
import pickle
import time

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.data.vla import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, STATE_KEY
from torchrl.objectives import BCLoss

from sureflow_rl.modules import LearnedTaskEncoder, SUREFlowActor, SUREFlowConfig
from sureflow_rl.objectives import URFlowLoss

TASKS = ["a", "b"]


def make_actor(**kw):
    cfg = SUREFlowConfig.preset("tiny", **kw)
    enc = LearnedTaskEncoder(TASKS, cfg.task_embedding_dim) if cfg.use_language else None
    return SUREFlowActor(cfg, task_encoder=enc)


def make_data(cfg, batch=(4,), keys=None, pad_from=None):
    """A training batch of shape ``batch``; ``keys`` renames entries (field -> key)."""
    keys = keys or {}
    n = 1
    for b in batch:
        n *= b
    data = {
        keys.get(cam, ("observation", cam)): torch.randint(0, 256, (n, 3, 32, 32),
                                                           dtype=torch.uint8)
        for cam in cfg.cameras
    }
    data[keys.get("state", STATE_KEY)] = torch.randn(n, cfg.state_dim)
    data[keys.get("action", ACTION_CHUNK_KEY)] = torch.rand(n, cfg.chunk, cfg.action_dim)
    pad = torch.zeros(n, cfg.chunk, dtype=torch.bool)
    if pad_from is not None:
        pad[:, pad_from:] = True
    data[keys.get("pad_mask", ACTION_IS_PAD_KEY)] = pad
    data[keys.get("instruction", "language_instruction")] = [TASKS[i % 2] for i in range(n)]
    return TensorDict(data, batch_size=[n]).reshape(*batch)  # [n] -> [*batch]


# ---------------------------------------------------------------------------- actor
def test_actor_set_keys_renamed_keys_flow_end_to_end():
    actor = make_actor().eval()
    renamed = {
        "image": ("pixels", "agent"),
        "wrist_image": ("pixels", "wrist"),
        "state": ("obs", "proprio"),
        "instruction": "task",
        "action": ("agent", "action"),
        "action_chunk": ("plan", "chunk"),
        "refinement": ("info", "urflow"),
    }
    assert actor.set_keys(**renamed) is actor
    td = make_data(actor.config, keys=renamed)
    assert set(actor.in_keys) == {renamed[k] for k in ("image", "wrist_image", "state",
                                                        "instruction")}
    with torch.no_grad():
        out = actor(td.exclude(ACTION_CHUNK_KEY, ("plan", "chunk")))
    assert out["plan", "chunk"].shape == (4, 10, 7)
    assert torch.equal(out["agent", "action"], out["plan", "chunk"][:, 0])
    assert out["info", "urflow", "fraction"].shape == (4,)
    assert ACTION_CHUNK_KEY not in out.keys(True) and "refinement" not in out.keys()
    # a saved key set (JSON turns nested keys into lists) restores on a fresh actor
    saved = json.loads(json.dumps(dataclasses.asdict(actor.tensor_keys)))
    fresh = make_actor().set_keys(**saved)
    assert fresh.in_keys == actor.in_keys and fresh.out_keys == actor.out_keys
    assert dataclasses.asdict(fresh.tensor_keys) == dataclasses.asdict(actor.tensor_keys)
    with pytest.raises(ValueError, match="not an accepted key"):
        actor.set_keys(chunk_key="x")


def test_actor_extra_camera_gets_a_field():
    actor = make_actor(cameras=("agentview",))
    assert actor.tensor_keys.agentview == ("observation", "agentview")
    actor.set_keys(agentview=["pixels", "agent"])
    assert ("pixels", "agent") in actor.in_keys
    clone = pickle.loads(pickle.dumps(actor))  # the per-actor key class survives pickling
    assert clone.tensor_keys == actor.tensor_keys and clone.in_keys == actor.in_keys


def test_actor_spec_matches_forward_and_select_out_keys():
    actor = make_actor().eval()
    td = make_data(actor.config, batch=(3,)).exclude(ACTION_CHUNK_KEY)
    with torch.no_grad():
        out = actor(td.clone())
    spec = actor.spec
    assert set(spec.keys(True, True)) == set(actor.out_keys)
    assert spec.expand(3).is_in(out.select(*actor.out_keys))
    for key in actor.out_keys:
        assert spec[key].shape == out[key].shape[1:], key
    actor.select_out_keys(ACTION_CHUNK_KEY)
    assert actor.out_keys == [ACTION_CHUNK_KEY]
    assert list(actor.spec.keys(True, True)) == [ACTION_CHUNK_KEY]
    with torch.no_grad():
        sel = actor(td.clone())
    assert ACTION_CHUNK_KEY in sel.keys(True) and "action" not in sel.keys()
    assert "refinement" not in sel.keys()
    actor.reset_out_keys()
    assert "action" in actor.out_keys
    actor.select_out_keys(ACTION_CHUNK_KEY)
    actor.set_keys(action_chunk="plan")  # set_keys drops the selection made with old keys
    assert actor.out_keys[:2] == ["plan", "action"] and not actor._forward_hooks


def test_actor_spec_spares_the_collector_a_discovery_call():
    from torchrl.collectors import Collector
    from torchrl.data import Composite, Unbounded
    from torchrl.envs import EnvBase, InitTracker, TransformedEnv

    cfg = SUREFlowConfig.preset("tiny", cameras=(), use_language=False)

    class StateEnv(EnvBase):
        def __init__(self):
            super().__init__(batch_size=[])
            self.observation_spec = Composite(observation=Composite(state=Unbounded((9,))))
            self.action_spec = Unbounded((7,))
            self.reward_spec = Unbounded((1,))

        def _reset(self, td):
            return TensorDict({("observation", "state"): torch.zeros(9)}, [])

        def _step(self, td):
            return TensorDict({("observation", "state"): torch.zeros(9),
                               "reward": torch.zeros(1), "done": torch.zeros(1, dtype=bool),
                               "terminated": torch.zeros(1, dtype=bool)}, [])

        def _set_seed(self, seed):
            return seed

    actor = SUREFlowActor(cfg).eval().set_sampling(flow_steps=2)
    # TorchRL 0.15's collector warns when a policy's env lacks InitTracker (0.16 appends one)
    env = TransformedEnv(StateEnv(), InitTracker())
    collector = Collector(env, actor, frames_per_batch=3, total_frames=3)
    # constructing the collector made no sampling call: nothing was accumulated
    assert actor.refinement_summary() == {}
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["vla_action", "chunk"].shape == (3, 10, 7)
    assert actor.refinement_summary()["fraction"] >= 0


def test_actor_multidim_batch_matches_flat():
    actor = make_actor().eval()
    td = make_data(actor.config, batch=(2, 3)).exclude(ACTION_CHUNK_KEY)
    with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
        out = actor(td.clone(), generator=torch.Generator().manual_seed(0))
        flat = actor(td.reshape(-1).clone(), generator=torch.Generator().manual_seed(0))
    assert out["vla_action", "chunk"].shape == (2, 3, 10, 7)
    torch.testing.assert_close(out["vla_action", "chunk"].reshape(6, 10, 7),
                               flat["vla_action", "chunk"], rtol=0, atol=1e-6)
    torch.testing.assert_close(out["refinement", "logvar_max"].reshape(6),
                               flat["refinement", "logvar_max"], rtol=0, atol=1e-6)
    ctx = actor.encode(td)
    assert ctx.shape[:2] == (2, 3)


def test_actor_default_interaction_type():
    cfg = SUREFlowConfig.preset("tiny", use_language=False)
    actor = SUREFlowActor(cfg, default_interaction_type=InteractionType.DETERMINISTIC).eval()
    td = make_data(cfg, batch=(2,)).exclude(ACTION_CHUNK_KEY)
    with torch.no_grad():
        a = actor(td.clone())["vla_action", "chunk"]
        b = actor(td.clone())["vla_action", "chunk"]
        with set_interaction_type(InteractionType.RANDOM):
            c = actor(td.clone())["vla_action", "chunk"]
    assert torch.equal(a, b) and not torch.equal(a, c)
    with pytest.raises(ValueError, match="InteractionType"):
        SUREFlowActor(cfg, default_interaction_type="random")


def test_refinement_statistics_stay_on_device_until_summary():
    actor = make_actor().eval()
    td = make_data(actor.config, batch=(2,)).exclude(ACTION_CHUNK_KEY)
    with torch.no_grad(), set_interaction_type(InteractionType.DETERMINISTIC):
        out = actor(td.clone())
        actor(td.clone())
    assert all(isinstance(v, torch.Tensor) for v in actor._stats_sum.values())
    summary = actor.refinement_summary()
    assert summary["logvar_max"] == pytest.approx(float(out["refinement", "logvar_max"].mean()))


def test_bc_loss_over_the_actor_is_differentiable():
    cfg = SUREFlowConfig.preset("tiny", cameras=(), use_language=False)
    actor = SUREFlowActor(cfg).set_sampling(flow_steps=3)
    bc = BCLoss(actor, loss_function="l2")
    bc.set_keys(action=ACTION_CHUNK_KEY, pad_mask=ACTION_IS_PAD_KEY)
    data = make_data(cfg, batch=(4,), pad_from=7)
    loss = bc(data)["loss_bc"]
    assert loss.requires_grad
    loss.backward()
    assert actor.network.heads.velocity.weight.grad.abs().sum() > 0


# ---------------------------------------------------------------------------- loss
def test_loss_functional_parameters_are_the_actor_parameters():
    actor = make_actor()
    loss = URFlowLoss(actor)
    assert loss.actor_network is actor
    assert "actor" not in dict(loss.named_children())
    params = {id(p) for p in loss.actor_network_params.values(True, True)}
    assert {id(p) for p in actor.parameters()} <= params
    assert {id(p) for p in loss.parameters()} == {id(p) for p in actor.parameters()}


def test_loss_set_keys_end_to_end():
    actor = make_actor()
    renamed = {"state": ("obs", "proprio"), "image": ("pixels", "agent"),
               "wrist_image": ("pixels", "wrist"), "instruction": "task"}
    actor.set_keys(**renamed)
    loss = URFlowLoss(actor)
    loss.set_keys(action=("expert", "chunk"), pad_mask=("expert", "is_pad"))
    keys = {**renamed, "action": ("expert", "chunk"), "pad_mask": ("expert", "is_pad")}
    data = make_data(actor.config, keys=keys, pad_from=5)
    assert set(loss.in_keys) == set(actor.in_keys) | {("expert", "chunk"), ("expert", "is_pad")}
    out = loss(data)
    assert torch.isfinite(out["loss_flow_matching"])
    res = loss.flow_residuals(data)
    assert not res["valid"][:, 5:].any() and res["valid"][:, :5].all()
    with pytest.raises(KeyError, match="expert"):
        loss(data.exclude(("expert", "chunk")))
    loss.set_keys(pad_mask=None)
    assert loss.flow_residuals(data.exclude(("expert", "is_pad")))["valid"].all()


def test_loss_multidim_batch_matches_flat_and_reductions():
    actor = make_actor()
    data = make_data(actor.config, batch=(2, 3), pad_from=6)
    outs = {}
    for red in ("mean", "sum", "none"):
        for name, td in (("nd", data), ("flat", data.reshape(-1))):
            loss = URFlowLoss(actor, reduction=red, generator=torch.Generator().manual_seed(5))
            outs[red, name] = loss(td)
    for red in ("mean", "sum"):
        for key in ("loss_flow_matching", "loss_uncertainty", "logvar_max", "residual_norm"):
            torch.testing.assert_close(outs[red, "nd"][key], outs[red, "flat"][key],
                                       rtol=1e-6, atol=1e-6)
    none_nd = outs["none", "nd"]["loss_flow_matching"]
    assert none_nd.shape == (2, 3, 10, 7)
    none_flat = outs["none", "flat"]["loss_flow_matching"]
    torch.testing.assert_close(none_nd.reshape(6, 10, 7), none_flat)
    assert (none_nd[..., 6:, :] == 0).all()
    n_valid = 6 * 6 * 7
    torch.testing.assert_close(none_nd.sum(), outs["sum", "nd"]["loss_flow_matching"])
    torch.testing.assert_close(none_nd.sum() / n_valid, outs["mean", "nd"]["loss_flow_matching"])
    with pytest.raises(ValueError, match="reduction"):
        URFlowLoss(actor, reduction="max")


def test_flow_residuals_shapes_and_no_log_variance_head():
    actor = make_actor(use_urflow=False)
    loss = URFlowLoss(actor)
    res = loss.flow_residuals(make_data(actor.config, batch=(2, 2)),
                              generator=torch.Generator().manual_seed(0))
    assert res.batch_size == (2, 2) and res["residual"].shape == (2, 2, 10, 7)
    assert res["t"].shape == (2, 2) and res["valid"].shape == (2, 2, 10)
    assert "log_variance" not in res.keys()
    assert URFlowLoss(make_actor()).flow_residuals(
        make_data(actor.config))["log_variance"].shape == (4, 10, 7)


def test_lambda_u_schedule_tensor_matches_python():
    actor = make_actor()
    loss = URFlowLoss(actor, lambda_u=0.1, warmup_steps=2, ramp_steps=3)
    for step in range(8):
        loss.set_step(step)
        assert loss._lambda_u().float().item() == torch.tensor(loss.lambda_u_at(step)).item()


def _functional_adamw(params, state):
    """AdamW step without ``Optimizer.step``'s deliberate graph breaks (traceable)."""
    from torch.optim.adamw import adamw

    # eps = 1e-3: AdamW's first steps divide each gradient entry by its own magnitude, which
    # turns the ~1e-9 rounding noise of an entry whose exact gradient is 0 into a +-lr update;
    # a large eps keeps the parameter comparison a comparison of the gradients
    with torch.no_grad():
        adamw(params, [p.grad for p in params], state["m"], state["v"], [], state["step"],
              foreach=False, capturable=False, differentiable=False, fused=None,
              grad_scale=None, found_inf=None, has_complex=False, amsgrad=False,
              beta1=0.9, beta2=0.999, lr=1e-3, weight_decay=0.05, eps=1e-3, maximize=False)


def _make_update(loss, params, state):
    def update(batch):
        for p in params:
            p.grad = None
        out = loss(batch)
        total = out["loss_flow_matching"] + out["loss_uncertainty"]
        total.backward()
        _functional_adamw(params, state)
        return total.detach()

    return update


def compare_compiled_update(steps: int = 3) -> dict:
    """Runs the full update eagerly and as one compiled graph; the differences and timings.

    The whole update (loss forward + backward + AdamW step) is compiled with
    ``fullgraph=True``: any host synchronization in the loss forward (``.item()``,
    ``bool(tensor)``, data-dependent shapes) would break the graph and raise. ``t`` and ``z``
    come from the global RNG here: dynamo cannot trace an explicit ``torch.Generator``, and
    ``fallback_random`` makes inductor draw what eager draws.
    """
    torch.manual_seed(0)
    cfg = SUREFlowConfig.preset("tiny", cameras=(), use_language=False)
    actor0 = SUREFlowActor(cfg, check_values=False)
    data = make_data(cfg, batch=(4,), pad_from=8)
    runs = {}
    for mode in ("eager", "compiled"):
        actor = copy.deepcopy(actor0)
        loss = URFlowLoss(actor, lambda_u=0.01, warmup_steps=1, ramp_steps=2)
        params = [p for p in actor.parameters() if p.requires_grad]
        state = {"m": [torch.zeros_like(p) for p in params],
                 "v": [torch.zeros_like(p) for p in params],
                 "step": [torch.zeros(()) for _ in params]}
        update = _make_update(loss, params, state)
        if mode == "compiled":
            update = torch.compile(update, fullgraph=True)
        totals, times = [], []
        with torch._dynamo.config.patch(trace_autograd_ops=True), \
                torch._inductor.config.patch(fallback_random=True):
            for step in range(steps):
                torch.manual_seed(100 + step)
                t0 = time.perf_counter()
                totals.append(update(data))
                times.append(time.perf_counter() - t0)
        runs[mode] = (actor, torch.stack(totals), times)
    (ea, et, _), (ca, ct, ctimes) = runs["eager"], runs["compiled"]
    return {
        "loss_diff": (ct - et).abs().max().item(),
        "param_diff": max((p - q).abs().max().item()
                          for p, q in zip(ea.parameters(), ca.parameters())),
        "moved": max((p - q).abs().max().item()
                     for p, q in zip(actor0.parameters(), ca.parameters())),
        "compile_s": ctimes[0],
    }


@pytest.mark.slow
def test_compiled_full_update_matches_eager():
    res = compare_compiled_update(steps=3)
    assert res["loss_diff"] < 1e-5, res
    assert res["param_diff"] < 1e-5, res
    assert res["moved"] > 1e-4, res  # the parameters moved: the comparison is not vacuous

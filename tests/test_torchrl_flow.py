"""SUREFlow's velocity field under TorchRL's FlowMatchingPolicy (modules.torchrl_flow)."""
from __future__ import annotations

import pytest
import torch
from test_actor import make_actor, make_obs

from sureflow_rl.modules.torchrl_flow import SUREFlowVelocityNetwork, make_flow_matching_policy


@pytest.fixture
def actor():
    torch.manual_seed(0)
    actor = make_actor()
    # a normalization that maps the chunk outside [-1, 1]: TorchRL's clipping would show
    actor.fit_normalization({"action": torch.randn(64, 7) * 3,
                             ("observation", "state"): torch.randn(64, actor.config.state_dim)})
    return actor


def test_same_noise_gives_the_actor_chunk_with_refinement_off(actor):
    obs = make_obs(actor.config, batch=3)
    h, a = actor.config.chunk, actor.config.action_dim
    noise = torch.randn(3, h, a) * 2
    with torch.no_grad():
        expected = actor(obs.clone(), noise=noise, refine_steps=0)["vla_action", "chunk"]
        out = make_flow_matching_policy(actor)(obs.clone().set("noise", noise.flatten(1)))
    torch.testing.assert_close(out["vla_action", "chunk"], expected, atol=1e-5, rtol=0)
    assert torch.equal(out["action"], out["vla_action", "chunk"][:, 0])
    assert expected.abs().max() > 1  # unclipped


def test_refinement_differs_from_the_adapter(actor):
    """The adapter is the actor without refinement: with the head forcing refinement the
    actor's chunk moves, the adapter's does not."""
    with torch.no_grad():
        head = actor.network.heads.log_variance
        head.weight.zero_()
        head.bias.fill_(5.0)
    obs = make_obs(actor.config, batch=2)
    noise = torch.randn(2, actor.config.chunk, actor.config.action_dim)
    with torch.no_grad():
        refined = actor(obs.clone(), noise=noise)["vla_action", "chunk"]
        plain = actor(obs.clone(), noise=noise, refine_steps=0)["vla_action", "chunk"]
        out = make_flow_matching_policy(actor)(obs.clone().set("noise", noise.flatten(1)))
    torch.testing.assert_close(out["vla_action", "chunk"], plain, atol=1e-5, rtol=0)
    assert not torch.allclose(refined, plain, atol=1e-3)


def test_missing_noise_is_sampled(actor):
    with torch.no_grad():
        out = make_flow_matching_policy(actor)(make_obs(actor.config, batch=2))
    assert out["vla_action", "chunk"].shape == (2, actor.config.chunk, actor.config.action_dim)


def test_velocity_network_is_the_time_flipped_field(actor):
    obs = make_obs(actor.config, batch=2)
    context = actor.encode(obs)
    x = torch.randn(2, actor.config.chunk, actor.config.action_dim)
    t = torch.tensor([0.25, 0.75])
    with torch.no_grad():
        v, _ = actor.velocity(x, t, context)
        flipped = SUREFlowVelocityNetwork(actor)(
            torch.cat([context.flatten(1), x.flatten(1), (1 - t)[:, None]], -1))
    torch.testing.assert_close(flipped, -v.flatten(1))


def test_bad_width_is_named(actor):
    with pytest.raises(ValueError, match="inputs of width 5"):
        SUREFlowVelocityNetwork(actor)(torch.randn(2, 5))

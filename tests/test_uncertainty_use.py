"""Uses of the uncertainty beyond Alg. 1: best-of-N candidates, gated execution, the authors'
head (sureflow_rl.modules.uncertainty, gated_execution, heads, SUREFlowActor's sampler)."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.custom import ToyVLAEnv

from sureflow_rl.evaluation import RefinementTrace, evaluate
from sureflow_rl.modules import (
    GatedChunkWrapper,
    SUREFlowActor,
    SUREFlowConfig,
    chunk_executor,
    gate_horizon,
    sample_spread,
    select_candidates,
)


def tiny_actor(**overrides) -> SUREFlowActor:
    fields = {"use_language": False, "cameras": (), "state_dim": 3, "action_dim": 2, **overrides}
    cfg = SUREFlowConfig.preset("tiny", **fields)
    torch.manual_seed(0)
    return SUREFlowActor(cfg).eval()


def obs(rows, init=True, state=None):
    n = len(rows)
    return TensorDict({("observation", "state"): torch.randn(n, 3) if state is None else state,
                       "noise_row": torch.tensor(rows),
                       "is_init": torch.full((n, 1), init)}, batch_size=[n])


# ---------------------------------------------------------------------- scores and choices
def test_gate_horizon_stops_before_the_first_step_over_the_threshold():
    scores = torch.tensor([[0.0, 0.0, 5.0, 0.0], [0.0, 0.0, 0.0, 0.0], [5.0, 5.0, 5.0, 5.0]])
    assert gate_horizon(scores, 1.0).tolist() == [2, 4, 1]
    assert gate_horizon(scores, 1.0, min_steps=3).tolist() == [3, 4, 3]
    assert gate_horizon(scores, math.inf).tolist() == [4, 4, 4]


def test_gate_horizon_rejects_a_min_steps_past_the_chunk():
    with pytest.raises(ValueError, match="min_steps"):
        gate_horizon(torch.zeros(1, 4), 0.0, min_steps=5)


def test_sample_spread_is_the_log_variance_across_candidates():
    cand = torch.randn(6, 2, 3, 4)
    expected = cand.var(0, unbiased=False).mean(-1).log()
    assert torch.allclose(sample_spread(cand), expected)
    with pytest.raises(ValueError, match="N >= 2"):
        sample_spread(cand[:1])


def test_select_candidates_rules():
    cand = torch.tensor([[[[0.0]]], [[[1.0]]], [[[10.0]]]]).expand(3, 2, 1, 1).clone()
    logvar = torch.tensor([[[[1.0]]], [[[-1.0]]], [[[0.0]]]]).expand(3, 2, 1, 1)
    assert select_candidates(cand, "first").tolist() == [0, 0]
    assert select_candidates(cand, "lowest_logvar", logvar).tolist() == [1, 1]
    # the mean is 11/3: candidate 1 (1.0) is the closest
    assert select_candidates(cand, "closest_to_mean").tolist() == [1, 1]
    with pytest.raises(ValueError, match="log-variance head"):
        select_candidates(cand, "lowest_logvar")


# ---------------------------------------------------------------------- the actor's sampler
def test_first_of_n_draws_the_chunks_of_one_candidate():
    """Per-row noise: candidate 0 of N comes from the row's own stream, so executing the first
    candidate reproduces the one-candidate policy call after call (up to the rounding of the
    batched computation), also when only some rows re-plan."""
    actor = tiny_actor()
    calls = [obs([0, 1]), obs([1], init=False), obs([0, 1], init=False)]
    chunks = {}
    for n in (1, 4):
        actor.set_sampling(candidates=n).seed_noise([5, 6])
        with torch.no_grad():
            chunks[n] = [actor(td.clone())["vla_action", "chunk"] for td in calls]
    for one, first in zip(chunks[1], chunks[4]):
        assert torch.allclose(one, first, atol=1e-5)
    actor.set_sampling(candidates=4, candidate_selection="closest_to_mean").seed_noise([5, 6])
    with torch.no_grad():
        other = actor(calls[0].clone())["vla_action", "chunk"]
    assert not torch.allclose(other, chunks[1][0])


def test_lowest_logvar_executes_the_candidate_the_head_is_surest_of():
    actor = tiny_actor()
    ctx = torch.randn(2, actor.config.num_context_tokens, actor.config.d_model)
    z = torch.randn(4, 2, actor.config.chunk, actor.config.action_dim)
    actor.set_sampling(refine_steps=0)
    with torch.no_grad():
        single = [actor.sample(ctx, noise=z[c]) for c in range(4)]
        actor.set_sampling(candidates=4, candidate_selection="lowest_logvar")
        chunk, stats = actor.sample(ctx, noise=z[0], candidate_noise=z[1:])
    means = torch.stack([s["logvar_mean"] for _, s in single])  # [N, B]
    best = means.argmin(0)
    assert stats["candidate"].long().tolist() == best.tolist()
    for b in range(2):
        assert torch.allclose(chunk[b], single[int(best[b])][0][b], atol=1e-5)


def test_horizon_is_the_chunk_without_a_gate_and_follows_the_threshold():
    actor = tiny_actor()
    with torch.no_grad():
        td = actor(obs([0, 1]).exclude("noise_row"))
        assert td["refinement", "horizon"].tolist() == [10.0, 10.0]
        actor.set_sampling(gate="logvar", gate_threshold=-math.inf)
        assert actor(obs([0, 1]).exclude("noise_row"))["refinement", "horizon"].tolist() == [1, 1]
        actor.set_sampling(gate_threshold=math.inf)
        assert actor(obs([0]).exclude("noise_row"))["refinement", "horizon"].tolist() == [10.0]


def test_statistics_of_one_candidate_have_no_spread():
    actor = tiny_actor()
    with torch.no_grad():
        td = actor(obs([0]).exclude("noise_row"))
        assert math.isnan(td["refinement", "spread"].item())
        actor.set_sampling(candidates=3)
        td = actor(obs([0]).exclude("noise_row"))
    assert math.isfinite(td["refinement", "spread"].item())
    assert 0.0 <= td["refinement", "above_tau"].item() <= 1.0


def test_sampler_settings_that_cannot_work_are_rejected():
    actor = tiny_actor()
    with pytest.raises(ValueError, match="candidates >= 2"):
        actor.set_sampling(gate="spread")
    with pytest.raises(ValueError, match="Unknown gate"):
        actor.set_sampling(gate="entropy")
    assert actor.gate == "none"  # nothing was half set
    no_head = tiny_actor(use_urflow=False)
    with pytest.raises(ValueError, match="log-variance head"):
        no_head.set_sampling(candidate_selection="lowest_logvar", candidates=2)
    no_head.set_sampling(gate="spread", candidates=2)  # the spread needs no head


# ---------------------------------------------------------------------- gated execution
class _Planner(torch.nn.Module):
    """A chunking policy writing a fixed horizon per row (its state's first entry)."""

    in_keys = [("observation", "state")]
    out_keys = [("vla_action", "chunk"), ("refinement", "horizon")]

    def __init__(self):
        super().__init__()
        self.calls: list[int] = []

    def forward(self, td):
        n = td.shape[0]
        self.calls.append(n)
        td.set(("vla_action", "chunk"), torch.arange(10.0).view(1, 10, 1).expand(n, 10, 2))
        td.set(("refinement", "horizon"), td["observation", "state"][:, 0])
        return td


def test_gated_wrapper_replans_each_row_after_its_horizon():
    planner = _Planner()
    policy = GatedChunkWrapper(planner, n_steps=10, horizon_key=("refinement", "horizon"))
    td = TensorDict({("observation", "state"): torch.tensor([[2.0, 0, 0], [3.0, 0, 0]]),
                     "is_init": torch.ones(2, 1, dtype=torch.bool)}, batch_size=[2])
    executed = []
    for _ in range(6):
        td = policy(td)
        executed.append(td["action"][:, 0].tolist())
        td.set("is_init", torch.zeros(2, 1, dtype=torch.bool))
    # row 0 re-plans every 2 steps, row 1 every 3: each executes actions 0, 1(, 2) of its chunk
    assert [e[0] for e in executed] == [0, 1, 0, 1, 0, 1]
    assert [e[1] for e in executed] == [0, 1, 2, 0, 1, 2]
    assert planner.calls == [2, 1, 1, 1]  # steps 0 (both), 2 (row 0), 3 (row 1), 4 (row 0)


def test_chunk_executor_picks_the_gated_wrapper_only_with_a_gate():
    actor = tiny_actor()
    assert not isinstance(chunk_executor(actor), GatedChunkWrapper)
    assert isinstance(chunk_executor(actor.set_sampling(gate="logvar")), GatedChunkWrapper)


def test_a_gated_evaluation_records_the_steps_each_call_executed():
    actor = tiny_actor(chunk=4, state_dim=4).set_sampling(gate="logvar", gate_threshold=0.0)

    def make(task, seed):
        return ToyVLAEnv(action_dim=2, state_dim=4, success_steps=1000)

    with RefinementTrace(actor) as trace:
        result = evaluate(chunk_executor(actor), "toy", ["a"], 2, env_factory=make, max_steps=9)
    lengths = result.per_task["a"].lengths
    calls = trace.calls(1, 2, lengths, 4)
    assert any(s < 4 for e in calls for s in e["steps"])  # the gate cut some chunks short
    for episode, length in zip(calls, lengths):
        assert sum(episode["steps"]) == length
        assert all(1 <= s <= h for s, h in zip(episode["steps"], episode["horizon"]))


# ---------------------------------------------------------------------- the authors' head
def test_authors_head_reads_the_detached_velocity_and_is_frozen():
    actor = tiny_actor()
    ablation = actor.with_logvar_head("authors", seed=3)
    heads = ablation.network.heads
    assert not any(p.requires_grad for p in heads.log_variance.parameters())
    features = torch.randn(2, 10, actor.config.d_model, requires_grad=True)
    v, s = heads(features)
    assert torch.allclose(s, heads.log_variance(v.detach()))
    assert v.requires_grad and not s.requires_grad  # no gradient reaches anything through s
    # the velocity field is the trained one; the original actor is untouched
    assert torch.equal(heads.velocity.weight, actor.network.heads.velocity.weight)
    assert actor.config.logvar_head == "features"


def test_authors_head_seeds_draw_different_heads():
    actor = tiny_actor()
    w = [actor.with_logvar_head("authors", seed=s).network.heads.log_variance.weight
         for s in (0, 0, 1)]
    assert torch.equal(w[0], w[1]) and not torch.equal(w[0], w[2])


def test_authors_head_round_trips_through_a_saved_policy(tmp_path):
    ablation = tiny_actor().with_logvar_head("authors", seed=2)
    loaded = SUREFlowActor.from_pretrained(ablation.save_pretrained(tmp_path / "p"))
    assert loaded.config.logvar_head == "authors"
    assert torch.equal(loaded.network.heads.log_variance.weight,
                       ablation.network.heads.log_variance.weight)
    assert not loaded.network.heads.log_variance.weight.requires_grad


def test_a_model_without_the_head_gets_no_authors_head():
    with pytest.raises(ValueError, match="no log-variance head"):
        tiny_actor(use_urflow=False).with_logvar_head("authors")
    with pytest.raises(ValueError, match="logvar_head"):
        SUREFlowConfig.preset("tiny", logvar_head="random")

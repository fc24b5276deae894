"""RefinementTrace: the refined fraction of every planning call, per episode (Fig. 4b)."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from sureflow_rl.evaluation.refinement_trace import RefinementTrace
from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig


@pytest.fixture(scope="module")
def actor():
    cfg = SUREFlowConfig.preset("tiny", use_language=False, cameras=(), state_dim=3,
                                action_dim=2)
    return SUREFlowActor(cfg).eval()


def call(actor, rows, init, key="noise_row"):
    td = TensorDict({("observation", "state"): torch.randn(len(rows), 3),
                     key: torch.tensor(rows),
                     "is_init": torch.full((len(rows), 1), init)}, batch_size=[len(rows)])
    with torch.no_grad():
        return actor(td)["refinement", "fraction"].tolist()


def test_calls_map_to_episodes_by_wave_and_row(actor):
    with RefinementTrace(actor) as trace:
        w0 = [call(actor, [0, 1], True), call(actor, [0, 1], False), call(actor, [0, 1], False)]
        w1 = [call(actor, [0, 1], True), call(actor, [0, 1], False)]
    per = trace.per_episode(num_envs=2, episodes=3, lengths=[30, 12, 20], chunk=10)
    assert per[0] == [c[0] for c in w0]  # 30 steps: 3 calls
    assert per[1] == [c[1] for c in w0[:2]]  # 12 steps: the 2 calls made while it ran
    assert per[2] == [c[0] for c in w1]  # wave 1, row 0; row 1 is past `episodes`


def test_partial_replans_record_only_their_rows(actor):
    with RefinementTrace(actor) as trace:
        first = call(actor, [0, 1], True)
        second = call(actor, [1], False)
    per = trace.per_episode(num_envs=2, episodes=2, lengths=[20, 20], chunk=10)
    assert per == [[first[0]], [first[1], second[0]]]


def test_the_hook_is_removed_on_exit(actor):
    with RefinementTrace(actor) as trace:
        call(actor, [0], True)
    call(actor, [0], True)
    assert len(trace.waves) == 1 and len(trace.waves[0]) == 1


def test_missing_row_index_raises(actor):
    with RefinementTrace(actor), pytest.raises(KeyError, match="noise_row"):
        call(actor, [0], True, key="other")


def test_too_few_waves_raise(actor):
    with RefinementTrace(actor) as trace:
        call(actor, [0, 1], True)
    with pytest.raises(ValueError, match="episode 2 needs wave 1"):
        trace.per_episode(num_envs=2, episodes=3, lengths=[10, 10, 10], chunk=10)

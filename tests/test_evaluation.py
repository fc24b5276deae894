from __future__ import annotations

import json
import os
import time

import pytest
from tensordict.nn import TensorDictModule
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.custom import ToyVLAEnv
from torchrl.modules import MultiStepActorWrapper

from sureflow_rl.collectors.evaluation import EvaluationError, episode_seed, evaluate


def toy_env(task: str, seed: int):
    env = ToyVLAEnv(action_dim=2, state_dim=4, success_steps=3, seed=seed, image_shape=(3, 8, 8))
    return TransformedEnv(env, StepCounter(15))


class _CrashingToy(ToyVLAEnv):
    """Kills its worker process on the first step of the episode seeded with CRASH_SEED."""

    CRASH_SEED = episode_seed(0, 0, 1)

    def _set_seed(self, seed):
        super()._set_seed(seed)
        self.crash = seed == self.CRASH_SEED

    def _step(self, tensordict):
        if getattr(self, "crash", False):
            os._exit(3)
        return super()._step(tensordict)


class _HangingToy(ToyVLAEnv):
    def _step(self, tensordict):
        time.sleep(3600)


def hanging_env(task: str, seed: int):
    return _HangingToy(action_dim=2, state_dim=4, success_steps=3, image_shape=(3, 8, 8))


def crashing_env(task: str, seed: int):
    env = _CrashingToy(action_dim=2, state_dim=4, success_steps=3, image_shape=(3, 8, 8))
    return TransformedEnv(env, StepCounter(15))


def oracle():
    return TensorDictModule(lambda s: s[..., 2:4], in_keys=[("observation", "state")], out_keys=["action"])


def test_oracle_succeeds_random_fails(tmp_path):
    result = evaluate(oracle(), "toy", ["a", "b"], 4, env_factory=toy_env)
    assert result.success_rates == {"a": 1.0, "b": 1.0}
    assert result.per_task["a"].mean_length == 3.0  # stop_on_success
    rand = evaluate("random", "toy", ["a"], 4, env_factory=toy_env)
    assert rand.success_rate == 0.0 and rand.per_task["a"].mean_length == 15.0
    assert "a" in result.table() and "100.0" in result.table()
    result.to_json(tmp_path / "r.json")
    assert json.loads((tmp_path / "r.json").read_text())["per_task"]["b"]["success_rate"] == 1.0


def test_seeded_reproducibility_independent_of_num_envs():
    runs = [
        evaluate("random", "toy", ["a"], 5, env_factory=toy_env, stop_on_success=False),
        evaluate("random", "toy", ["a"], 5, env_factory=toy_env, stop_on_success=False),
    ]
    a, b = runs[0].per_task["a"], runs[1].per_task["a"]
    assert (a.seeds, a.successes, a.lengths) == (b.seeds, b.successes, b.lengths)
    # the episode seeds, hence the initial states, do not depend on how many envs run together:
    # the oracle reading the target gets the same outcome episode by episode
    one = evaluate(oracle(), "toy", ["a"], 5, env_factory=toy_env, seed=7)
    two = evaluate(oracle(), "toy", ["a"], 5, env_factory=toy_env, seed=7, num_envs=2, parallel=False)
    assert one.per_task["a"].seeds == two.per_task["a"].seeds
    assert one.per_task["a"].lengths == two.per_task["a"].lengths
    assert one.per_task["a"].seeds != evaluate(oracle(), "toy", ["a"], 5, env_factory=toy_env).per_task["a"].seeds


def test_multistep_actor_gets_init_tracker():
    def chunk_actor(state):
        return state[..., 2:4].unsqueeze(-2).expand(*state.shape[:-1], 4, 2).clone()

    actor = TensorDictModule(chunk_actor, in_keys=[("observation", "state")], out_keys=["action"])
    policy = MultiStepActorWrapper(actor, n_steps=4)
    result = evaluate(policy, "toy", ["a"], 3, env_factory=toy_env, num_envs=2, parallel=False)
    assert result.success_rate == 1.0


def test_parallel_matches_serial():
    kw = dict(env_factory=toy_env, num_envs=2, stop_on_success=False)
    par = evaluate("random", "toy", ["a"], 3, parallel=True, mp_start_method="fork", **kw)
    ser = evaluate("random", "toy", ["a"], 3, parallel=False, **kw)
    assert par.per_task["a"].seeds == ser.per_task["a"].seeds
    assert par.per_task["a"].lengths == ser.per_task["a"].lengths


def test_crashing_worker_is_reported():
    with pytest.raises(EvaluationError) as info:
        evaluate(oracle(), "toy", ["a"], 2, env_factory=crashing_env, num_envs=2, parallel=True,
                 step_timeout=30, mp_start_method="fork")
    err = info.value
    assert err.task == "a" and _CrashingToy.CRASH_SEED in err.seeds
    assert f"seed {_CrashingToy.CRASH_SEED}" in str(err) and "'a'" in str(err)


def test_metaworld_expert_vs_random():
    pytest.importorskip("metaworld")
    from sureflow_rl.collectors.experts import make_expert  # noqa: F401  (the expert exists)

    expert = evaluate("expert", "metaworld", ["assembly-v3"], 3, env_kwargs={"pixels": False})
    assert expert.success_rate >= 2 / 3
    assert "hard" in expert.group_success_rates()
    # seeded initial states: the time to success repeats episode by episode, whatever num_envs
    again = evaluate("expert", "metaworld", ["assembly-v3"], 3, env_kwargs={"pixels": False},
                     num_envs=2, parallel=False)
    assert again.per_task["assembly-v3"].lengths == expert.per_task["assembly-v3"].lengths
    rand = evaluate("random", "metaworld", ["assembly-v3"], 3, env_kwargs={"pixels": False},
                    max_steps=150)
    assert rand.success_rate == 0.0


def test_hanging_worker_times_out():
    t0 = time.perf_counter()
    with pytest.raises(EvaluationError, match=r"task 'a'.*time limit"):
        evaluate(oracle(), "toy", ["a"], 2, env_factory=hanging_env, num_envs=2, parallel=True,
                 step_timeout=2, mp_start_method="fork")
    assert time.perf_counter() - t0 < 30

from __future__ import annotations

import json
import os
import time

import traceback

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.custom import ToyVLAEnv
from torchrl.modules import MultiStepActorWrapper

from sureflow_rl.evaluation.runner import EvaluationError, episode_seed, evaluate
from sureflow_rl.envs.seeding import name_seed


def toy_env(task: str, seed: int):
    env = ToyVLAEnv(action_dim=2, state_dim=4, success_steps=3, seed=seed, image_shape=(3, 8, 8))
    return TransformedEnv(env, StepCounter(15))


class _CrashingToy(ToyVLAEnv):
    """Kills its worker process on the first step of the episode seeded with CRASH_SEED."""

    CRASH_SEED = name_seed(0, "a", "evaluate", 1)  # = episode_seed(0, "a", 1)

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
    return TensorDictModule(lambda s: s[..., 2:4], in_keys=[("observation", "state")],
                            out_keys=["action"])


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
    two = evaluate(oracle(), "toy", ["a"], 5, env_factory=toy_env, seed=7, num_envs=2,
                   parallel=False)
    assert one.per_task["a"].seeds == two.per_task["a"].seeds
    assert one.per_task["a"].lengths == two.per_task["a"].lengths
    other_seed = evaluate(oracle(), "toy", ["a"], 5, env_factory=toy_env)
    assert one.per_task["a"].seeds != other_seed.per_task["a"].seeds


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


def half_oracle():
    """Tracks the target when its first coordinate is positive: the outcome depends on the seed."""

    def act(s):
        return torch.where(s[..., 2:3] > 0, s[..., 2:4], torch.full_like(s[..., 2:4], 5.0))

    return TensorDictModule(act, in_keys=[("observation", "state")], out_keys=["action"])


# a deterministic policy object: the warning that its noise is not seeded does not apply
_NO_NOISE_WARNING = pytest.mark.filterwarnings(r"ignore:evaluate\(noise='random'\):UserWarning")


@_NO_NOISE_WARNING
def test_episode_seeds_follow_the_task_name_not_its_position():
    alone = evaluate(half_oracle(), "toy", ["b"], 6, env_factory=toy_env, seed=3).per_task["b"]
    listed = evaluate(half_oracle(), "toy", ["a", "b"], 6, env_factory=toy_env, seed=3,
                      num_envs=2, parallel=False).per_task["b"]
    assert alone.seeds == [name_seed(3, "b", "evaluate", i) for i in range(6)] == listed.seeds
    assert (alone.successes, alone.lengths) == (listed.successes, listed.lengths)
    assert True in alone.successes and False in alone.successes  # the seeds decide the outcome
    with pytest.raises(TypeError, match="task's name"):
        episode_seed(0, 1, 0)


# -- the policy's initial noise ---------------------------------------------------------------
_ACTIONS: dict[int, list[torch.Tensor]] = {}  # episode seed -> executed actions (SerialEnv only)


class _RecordingToy(ToyVLAEnv):
    """Logs every executed action under the seed of the running episode (in-process envs)."""

    def _set_seed(self, seed):
        super()._set_seed(seed)
        self.episode = seed

    def _step(self, tensordict):
        _ACTIONS.setdefault(self.episode, []).append(tensordict["action"].clone())
        return super()._step(tensordict)


def recording_env(task: str, seed: int):
    # a loose tolerance: an untrained actor succeeds at some steps, so the sampled actions decide
    # the successes and lengths (and the rows of a wave end at different steps)
    env = _RecordingToy(action_dim=2, state_dim=4, success_steps=1, success_tol=0.5,
                        image_shape=(3, 32, 32))
    return TransformedEnv(env, StepCounter(8))


def sureflow_policy():
    from torchrl.envs.custom.vla import _DEFAULT_INSTRUCTION

    from sureflow_rl.modules import LearnedTaskEncoder, SUREFlowActor, SUREFlowConfig

    torch.manual_seed(0)
    cfg = SUREFlowConfig.preset("tiny", cameras=("image",), action_dim=2, state_dim=4, chunk=4,
                                flow_steps=3)
    enc = LearnedTaskEncoder([_DEFAULT_INSTRUCTION], cfg.task_embedding_dim)
    actor = SUREFlowActor(cfg, task_encoder=enc).eval()
    return actor, MultiStepActorWrapper(actor, n_steps=cfg.chunk)


def _run_recorded(policy, episodes, **kw):
    _ACTIONS.clear()
    result = evaluate(policy, "toy", ["a"], episodes, env_factory=recording_env, parallel=False,
                      **kw)
    r = result.per_task["a"]
    return result, r, {s: torch.stack(_ACTIONS[s]) for s in r.seeds}


def test_sureflow_noise_is_seeded_per_episode_independent_of_num_envs():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    actor, policy = sureflow_policy()
    res1, one, act1 = _run_recorded(policy, 5, num_envs=1)  # the default: noise="random"
    res4, four, act4 = _run_recorded(policy, 5, num_envs=4)  # 2nd wave: 1 episode of 4 rows
    assert one.seeds == four.seeds
    assert (one.successes, one.lengths) == (four.successes, four.lengths)
    assert len(set(one.lengths)) > 1  # informative outcomes; episodes of a wave end apart
    for s in one.seeds:  # the same noise for each episode, whichever rows share its batch
        torch.testing.assert_close(act1[s], act4[s], rtol=1e-4, atol=1e-4)
    # the default samples: an episode's first action is not the one integrated from z = 0
    for s in one.seeds:
        env = recording_env("a", 0)
        env.set_seed(s)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            from_zero = actor(env.reset().unsqueeze(0))["action"][0]
        assert (act1[s][0] - from_zero).abs().max() > 1e-2
    assert res1.noise == res4.noise == "random" and res1.to_dict()["noise"] == "random"
    # it is noise: z = 0 integrates to other actions and other outcomes
    _, zero, act0 = _run_recorded(policy, 5, num_envs=4, noise="deterministic")
    assert zero.seeds == one.seeds and zero.lengths != one.lengths
    for s in one.seeds:
        n = min(len(act0[s]), len(act1[s]))
        assert (act1[s][:n] - act0[s][:n]).abs().max() > 1e-2
    # the harness leaves the actor as it was: no per-row generators afterwards
    assert actor._row_generators is None


def test_noise_setting_recorded_and_validated():
    res = evaluate(oracle(), "toy", ["a"], 1, env_factory=toy_env, noise="deterministic")
    assert res.to_dict()["noise"] == "deterministic" and res.success_rate == 1.0
    with pytest.raises(ValueError, match="noise"):
        evaluate(oracle(), "toy", ["a"], 1, env_factory=toy_env, noise="zero")
    # a policy object without per-episode noise seeding: said loudly with noise="random"
    with pytest.warns(UserWarning, match="not seeded per episode"):
        evaluate(oracle(), "toy", ["a"], 1, env_factory=toy_env, noise="random")


# -- a bug in the policy is the policy's exception, not a worker failure ----------------------
def _boom(state):
    _boom.calls += 1
    if _boom.calls >= 2:  # after one env step: the rollout is under way
        raise RuntimeError("boom")
    return state[..., 2:4]


@_NO_NOISE_WARNING
@pytest.mark.parametrize("num_envs,parallel", [(1, False), (2, True)])
def test_policy_error_propagates_unchanged(num_envs, parallel):
    _boom.calls = 0
    policy = TensorDictModule(_boom, in_keys=[("observation", "state")], out_keys=["action"])
    with pytest.raises(RuntimeError, match="^boom$") as info:
        evaluate(policy, "toy", ["a"], 2, env_factory=toy_env, num_envs=num_envs,
                 parallel=parallel, mp_start_method="fork", step_timeout=30)
    assert type(info.value) is RuntimeError  # not EvaluationError
    frames = [f.name for f in traceback.extract_tb(info.value.__traceback__)]
    assert frames[-1] == "_boom"


# -- the policy as a saved-policy directory; the run as a dataclass ---------------------------
def test_saved_policy_directory_evaluates_like_the_actor(tmp_path):
    from sureflow_rl.evaluation import SavedPolicy

    training = pytest.importorskip("sureflow_rl.training")
    if not hasattr(training, "save_policy"):
        pytest.skip("sureflow_rl.training has no save_policy")
    actor, policy = sureflow_policy()
    training.save_policy(actor, tmp_path / "policy")
    kw = dict(env_factory=recording_env, parallel=False)
    ref = evaluate(policy, "toy", ["a"], 4, **kw).per_task["a"]
    for source in (str(tmp_path / "policy"), tmp_path / "policy", SavedPolicy(tmp_path)):
        r = evaluate(source, "toy", ["a"], 4, num_envs=2, **kw).per_task["a"]
        assert (r.seeds, r.successes, r.lengths) == (ref.seeds, ref.successes, ref.lengths)
    with pytest.raises(FileNotFoundError, match="nope"):
        evaluate(str(tmp_path / "nope"), "toy", ["a"], 1, **kw)


def test_evaluate_task_runs_one_task_of_a_run():
    from sureflow_rl.evaluation import EnvSpec, EvaluationRun, evaluate_task

    run = EvaluationRun(oracle(), EnvSpec("toy", env_factory=toy_env), episodes=3, seed=2,
                        num_envs=2, parallel=False, noise="deterministic")
    one = evaluate_task(run, "b")
    ref = evaluate(oracle(), "toy", ["b"], 3, seed=2, env_factory=toy_env,
                   noise="deterministic").per_task["b"]
    assert (one.seeds, one.successes, one.lengths) == (ref.seeds, ref.successes, ref.lengths)
    with pytest.raises(ValueError, match="num_envs"):
        EvaluationRun(oracle(), EnvSpec("toy"), episodes=1, num_envs=0)


# -- the init state each episode started from, as the env reports it ---------------------------
class _InitStateToy(ToyVLAEnv):
    """Reports ``init_state_index`` like LIBERO's ``init_state_mode="episode"``: the episode
    index set by the harness modulo ``COUNT`` (-1 before any index is set)."""

    COUNT = 3

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        from torchrl.data import Unbounded

        self._episode: int | None = None
        self._index = -1
        self.observation_spec["init_state_index"] = Unbounded(shape=(), dtype=torch.int64)

    def set_episode_index(self, index: int) -> None:
        self._episode = int(index)

    def _reset(self, tensordict=None, **kwargs):
        self._index = -1 if self._episode is None else self._episode % self.COUNT
        return super()._reset(tensordict, **kwargs)

    def _obs(self, state):
        out = super()._obs(state)
        out["init_state_index"] = torch.tensor(self._index, dtype=torch.int64)
        return out


def init_state_env(task: str, seed: int):
    env = _InitStateToy(action_dim=2, state_dim=4, success_steps=3, image_shape=(3, 8, 8))
    return TransformedEnv(env, StepCounter(15))


@pytest.mark.parametrize("num_envs", [1, 2])
def test_evaluate_records_the_init_state_each_episode_reported(num_envs):
    result = evaluate(oracle(), "toy", ["a"], 5, env_factory=init_state_env, num_envs=num_envs,
                      parallel=False, noise="deterministic")
    r = result.per_task["a"]
    assert r.init_state_indices == [0, 1, 2, 0, 1]  # episode i: i % COUNT, one per episode
    assert result.to_dict()["per_task"]["a"]["init_state_indices"] == [0, 1, 2, 0, 1]


def test_evaluate_records_no_init_states_for_an_env_without_the_key():
    r = evaluate(oracle(), "toy", ["a"], 3, env_factory=toy_env, parallel=False,
                 noise="deterministic").per_task["a"]
    assert r.init_state_indices == [] and len(r.successes) == 3


def test_ray_episode_runner_reports_the_init_state():
    """The body of evaluate_on_ray's actor, run in this process (no Ray needed)."""
    from sureflow_rl.evaluation import EnvSpec
    from sureflow_rl.evaluation.ray import _EpisodeRunner

    runner = _EpisodeRunner(oracle(), EnvSpec("toy", env_factory=init_state_env),
                            noise="deterministic", num_threads=0)
    plain = _EpisodeRunner(oracle(), EnvSpec("toy", env_factory=toy_env),
                           noise="deterministic", num_threads=0)
    try:
        assert runner.run("a", 1, 2, episode=4)[3] == 1  # 4 % COUNT
        assert plain.run("a", 1, 2, episode=4)[3] is None
    finally:
        runner.close()
        plain.close()


def test_evaluation_leaves_the_thread_count_alone():
    """Closing a SerialEnv / ParallelEnv raises torch's thread count (TorchRL); an evaluation
    must leave the caller's, or every evaluation after the first computes with another one."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        evaluate(oracle(), "toy", ["a", "b"], 2, env_factory=toy_env, num_envs=2, parallel=False,
                 noise="deterministic")
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)

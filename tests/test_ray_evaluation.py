"""evaluate_on_ray: a local Ray cluster gives the same per-task outcomes as evaluate()."""
from __future__ import annotations

import pytest

from sureflow_rl.evaluation import ray as ray_evaluation
from sureflow_rl.evaluation.runner import EvaluationResult, episode_seed, evaluate
from sureflow_rl.evaluation.ray import evaluate_on_ray

TASKS = ["reach-v3", "push-v3"]
KWARGS = {"pixels": False}


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


def test_ray_matches_local_evaluation(local_ray):
    pytest.importorskip("metaworld")
    on_ray = evaluate_on_ray("expert", "metaworld", TASKS, 2, seed=3, num_workers=2, max_steps=150,
                             env_kwargs=KWARGS)
    assert isinstance(on_ray, EvaluationResult) and list(on_ray.per_task) == TASKS
    local = evaluate("expert", "metaworld", TASKS, 2, seed=3, num_envs=1, max_steps=150,
                     env_kwargs=KWARGS)
    for task in TASKS:
        r, ref = on_ray.per_task[task], local.per_task[task]
        assert r.seeds == [episode_seed(3, task, i) for i in range(2)] == ref.seeds
        assert r.successes == ref.successes and r.lengths == ref.lengths
    assert on_ray.success_rate == local.success_rate > 0  # the expert solves these tasks
    assert on_ray.group_success_rates() == local.group_success_rates()


def test_ray_evaluation_bad_arguments(local_ray):
    with pytest.raises(ValueError, match="num_workers"):
        evaluate_on_ray("expert", "metaworld", TASKS, 1, num_workers=0)
    with pytest.raises(TypeError, match="policy"):
        evaluate_on_ray(42, "metaworld", TASKS, 1)


def test_ray_custom_env_and_policy_factory(local_ray):
    """ToyVLAEnv (tracking mode) with an oracle for one task and a useless policy for the other."""
    import torch
    from tensordict.nn import TensorDictModule
    from torchrl.envs import StepCounter, TransformedEnv
    from torchrl.envs.custom import ToyVLAEnv

    def env_factory(task, seed):  # a closure: Ray pickles it by value
        return TransformedEnv(ToyVLAEnv(action_dim=2, state_dim=4, success_steps=2, seed=seed),
                              StepCounter(max_steps=8))

    def policy_factory(task, env):
        if task == "oracle":  # reads the target back from the state
            fn = lambda s: s[..., 2:4]  # noqa: E731
        else:  # constant action far from any target (targets lie in [-1, 1])
            fn = lambda s: torch.full_like(s[..., :2], 5.0)  # noqa: E731
        return TensorDictModule(fn, in_keys=[("observation", "state")], out_keys=["action"])

    res = evaluate_on_ray(policy_factory, "toy", ["oracle", "constant"], 2, seed=0, num_workers=1,
                          max_steps=8, env_factory=env_factory)
    assert res.per_task["oracle"].successes == [True, True]
    assert res.per_task["oracle"].lengths == [2, 2]  # success_steps=2: on target for 2 steps
    assert res.per_task["constant"].successes == [False, False]
    assert res.per_task["constant"].lengths == [8, 8]


def test_missing_ray_raises_importerror(monkeypatch):
    monkeypatch.setattr(ray_evaluation, "_has_ray", False)
    with pytest.raises(ImportError, match="pip install ray"):
        evaluate_on_ray("expert", "metaworld", TASKS, 1)


def _toy_sureflow():
    """A ToyVLAEnv factory and an untrained tiny SUREFlow actor for it (seeded)."""
    import torch
    from torchrl.envs import StepCounter, TransformedEnv
    from torchrl.envs.custom import ToyVLAEnv
    from torchrl.envs.custom.vla import _DEFAULT_INSTRUCTION

    from sureflow_rl.modules import LearnedTaskEncoder, SUREFlowActor, SUREFlowConfig

    def env_factory(task, seed):  # a closure: Ray pickles it by value. A loose tolerance: the
        # outcome depends on the sampled actions
        env = ToyVLAEnv(action_dim=2, state_dim=4, success_steps=1, success_tol=0.5,
                        image_shape=(3, 32, 32), seed=seed)
        return TransformedEnv(env, StepCounter(max_steps=8))

    torch.manual_seed(0)
    cfg = SUREFlowConfig.preset("tiny", cameras=("image",), action_dim=2, state_dim=4, chunk=4,
                                flow_steps=3)
    actor = SUREFlowActor(cfg, task_encoder=LearnedTaskEncoder([_DEFAULT_INSTRUCTION],
                                                          cfg.task_embedding_dim)).eval()
    return env_factory, actor


def test_ray_sureflow_noise_matches_local_evaluation(local_ray):
    """A SUREFlow actor samples z ~ N(0, I) seeded per episode: the same outcomes on Ray actors
    (one episode at a time) as in evaluate()'s waves; noise="deterministic" reaches the workers."""
    from torchrl.modules import MultiStepActorWrapper

    env_factory, actor = _toy_sureflow()
    policy = MultiStepActorWrapper(actor, n_steps=actor.config.chunk)
    kw = dict(seed=0, max_steps=8, env_factory=env_factory)
    outcomes = {}
    for noise in ("random", "deterministic"):
        on_ray = evaluate_on_ray(policy, "toy", ["a"], 6, num_workers=2, noise=noise, **kw)
        local = evaluate(policy, "toy", ["a"], 6, num_envs=3, parallel=False, noise=noise, **kw)
        r, ref = on_ray.per_task["a"], local.per_task["a"]
        assert r.seeds == ref.seeds
        assert (r.successes, r.lengths) == (ref.successes, ref.lengths)
        assert on_ray.to_dict()["noise"] == noise
        outcomes[noise] = r.lengths
    assert outcomes["random"] != outcomes["deterministic"]


def test_ray_loads_a_saved_policy_directory_in_the_workers(local_ray, tmp_path):
    """A path is shipped to the workers, each loads it with sureflow_rl.training.load_policy:
    the outcomes of the in-memory actor."""
    from torchrl.modules import MultiStepActorWrapper

    from sureflow_rl.evaluation import SavedPolicy
    from sureflow_rl.training import save_policy

    env_factory, actor = _toy_sureflow()
    save_policy(actor, tmp_path / "policy")
    kw = dict(seed=0, max_steps=8, env_factory=env_factory)
    local = evaluate(MultiStepActorWrapper(actor, n_steps=actor.config.chunk), "toy", ["a"], 4,
                     num_envs=2, parallel=False, **kw).per_task["a"]
    for source in (str(tmp_path / "policy"), SavedPolicy(tmp_path / "policy")):
        r = evaluate_on_ray(source, "toy", ["a"], 4, num_workers=2, **kw).per_task["a"]
        assert (r.seeds, r.successes, r.lengths) == (local.seeds, local.successes, local.lengths)

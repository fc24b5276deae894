from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch
from tensordict import TensorDict

from sureflow_rl.collectors.experts import make_expert


def _success_rate(env, policy, episodes: int, max_steps: int) -> float:
    successes = 0
    for _ in range(episodes):
        td = env.rollout(max_steps, policy)
        successes += int(td["next", "success"].any())
    return successes / episodes


@pytest.mark.parametrize("task", ["reach-v3", "push-v3", "drawer-open-v3"])
def test_metaworld_expert_success(task):
    pytest.importorskip("metaworld")
    from sureflow_rl.envs import make_env

    env = make_env("metaworld", task, pixels=False, terminate_on_success=True, seed=0)
    rate = _success_rate(env, make_expert("metaworld", task), episodes=10, max_steps=500)
    assert rate >= 0.9, f"{task}: {rate:.0%}"
    env.close()


def test_metaworld_expert_batched():
    pytest.importorskip("metaworld")
    from sureflow_rl.envs import make_env

    env = make_env("metaworld", "push-v3", pixels=False, seed=0)
    expert = make_expert("metaworld", "push-v3")
    obs = torch.stack([env.reset()["observation", "env_obs"] for _ in range(3)])
    batched = expert(TensorDict({("observation", "env_obs"): obs}, batch_size=[3]))["action"]
    assert batched.shape == (3, 4) and batched.dtype == torch.float32
    for i in range(3):
        single = expert(TensorDict({("observation", "env_obs"): obs[i]}, batch_size=[]))["action"]
        torch.testing.assert_close(batched[i], single)
    assert (batched.abs() <= 1).all()
    with pytest.raises(KeyError, match="env_obs"):
        expert(TensorDict({"foo": obs}, batch_size=[3]))


def test_metaworld_multitask_expert():
    pytest.importorskip("metaworld")
    from sureflow_rl.envs import make_env

    tasks = ["reach-v3", "push-v3"]
    envs = [make_env("metaworld", t, pixels=False, seed=0) for t in tasks]
    obs = torch.stack([e.reset()["observation", "env_obs"] for e in envs])
    multi = make_expert("metaworld", tasks)
    out = multi(TensorDict({("observation", "env_obs"): obs}, batch_size=[2]))["action"]
    for i, t in enumerate(tasks):
        single = make_expert("metaworld", t)(
            TensorDict({("observation", "env_obs"): obs[i]}, batch_size=[])
        )
        torch.testing.assert_close(out[i], single["action"])
    with pytest.raises(ValueError, match="leading batch"):
        multi(TensorDict({("observation", "env_obs"): obs[:1]}, batch_size=[1]))


@pytest.mark.parametrize("task,episodes", [("Lift", 3), ("Stack", 2)])
def test_robosuite_expert_success(task, episodes):
    pytest.importorskip("robosuite")
    from sureflow_rl.envs import make_env

    env = make_env("robosuite", task, pixels=False, terminate_on_success=True, seed=0)
    rate = _success_rate(
        env,
        make_expert("robosuite", task),
        episodes=episodes,
        max_steps=env.transform[0].max_steps,
    )
    assert rate >= 0.9, f"{task}: {rate:.0%}"
    env.close()


def test_make_expert_errors():
    with pytest.raises(ValueError, match="metaworld"):
        make_expert("dm_control", "cartpole-swingup")
    with pytest.raises(ValueError, match="Lift"):
        make_expert("robosuite", "Lfit")
    pytest.importorskip("metaworld")
    with pytest.raises(ValueError, match="push-v3"):
        make_expert("metaworld", "pussh-v3")

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

pytest.importorskip("robosuite")

from torchrl.envs.utils import check_env_specs

from sureflow_rl.envs import IMAGE_KEY, WRIST_IMAGE_KEY, list_tasks, make_env

SIZE = 64


@pytest.fixture(scope="module")
def lift_env():
    env = make_env(
        "robosuite", "Lift", pixels=True, image_size=SIZE, object_state=True, horizon=8, seed=0
    )
    yield env
    env.close()


def test_check_env_specs_lift(lift_env):
    check_env_specs(lift_env)
    td = lift_env.reset()
    for key in (IMAGE_KEY, WRIST_IMAGE_KEY):
        assert td[key].shape == (3, SIZE, SIZE) and td[key].dtype == torch.uint8
    state = td["observation", "state"]
    assert state.shape == (9,) and state.dtype == torch.float32
    assert td["observation", "object_state"].shape == (10,)
    # env_obs = state | object-state | joints: cube position at [9:12] (what RobosuiteLiftExpert
    # reads)
    torch.testing.assert_close(
        td["observation", "env_obs"][9:12], td["observation", "object_state"][:3]
    )
    assert td["language_instruction"] == "lift the red cube"
    assert lift_env.action_spec.shape == (7,)


def test_horizon_and_success(lift_env):
    td = lift_env.rollout(50)
    assert td.shape == (8,)
    assert td["next", "truncated"][-1].item() and td["next", "done"][-1].item()
    assert td["next", "success"].dtype == torch.bool and not td["next", "success"].any()


def test_agentview_upright(lift_env):
    # Upright agentview: the white table top fills the lower half, the darker wall/robot base the
    # upper.
    img = lift_env.reset()[IMAGE_KEY].float().mean(0)
    top, bottom = img[: SIZE // 2].mean().item(), img[SIZE // 2 :].mean().item()
    assert bottom > top + 20, (top, bottom)


def test_seeding_determinism(lift_env):
    lift_env.set_seed(3)
    a = lift_env.reset()
    lift_env.set_seed(3)
    b = lift_env.reset()
    torch.testing.assert_close(a["observation", "env_obs"], b["observation", "env_obs"])
    assert torch.equal(a[IMAGE_KEY], b[IMAGE_KEY])
    c = lift_env.reset()
    assert not torch.allclose(a["observation", "object_state"], c["observation", "object_state"])


def test_state_only_and_bad_task():
    env = make_env("robosuite", "Lift", pixels=False, seed=0)
    check_env_specs(env)
    assert IMAGE_KEY not in env.reset().keys(True)
    env.close()
    with pytest.raises(ValueError, match="Lift"):
        make_env("robosuite", "Lfit")
    assert "Stack" in list_tasks("robosuite")

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

pytest.importorskip("dm_control")

from torchrl.envs.utils import check_env_specs

from sureflow_rl.envs import IMAGE_KEY, WRIST_IMAGE_KEY, list_tasks, make_env

SIZE = 48


@pytest.fixture(scope="module")
def cartpole():
    env = make_env("dm_control", "cartpole-swingup", image_size=SIZE, seed=0)
    yield env
    env.close()


def test_check_env_specs_cartpole(cartpole):
    check_env_specs(cartpole)
    td = cartpole.reset()
    assert td[IMAGE_KEY].shape == (3, SIZE, SIZE) and td[IMAGE_KEY].dtype == torch.uint8
    assert WRIST_IMAGE_KEY not in td.keys(True)
    state = td["observation", "state"]
    assert state.shape == (5,) and state.dtype == torch.float32
    torch.testing.assert_close(td["observation", "state"], td["observation", "env_obs"])
    assert td["language_instruction"] == "swing the pole up and balance it on the cart"
    assert "pixels" not in td.keys() and "position" not in td.keys()
    rollout = cartpole.rollout(3)
    assert rollout["next", "success"].shape == (3, 1) and not rollout["next", "success"].any()
    assert cartpole.action_spec.dtype == torch.float32


def test_image_upright(cartpole):
    # Upright cartpole: the checkered floor (high row variance) is in the lower part of the frame,
    # the plain skybox at the top.
    img = cartpole.reset()[IMAGE_KEY].float().mean(0)
    q = SIZE // 4
    assert img[-q:].std(1).mean() > 3 * img[:q].std(1).mean()
    assert img[:q].mean() > img[-q:].mean()  # the sky is brighter than the floor


def test_seeding_determinism(cartpole):
    cartpole.set_seed(5)
    a = cartpole.reset()
    cartpole.set_seed(5)
    b = cartpole.reset()
    torch.testing.assert_close(a["observation", "state"], b["observation", "state"])
    assert torch.equal(a[IMAGE_KEY], b[IMAGE_KEY])


def test_state_only_max_steps_and_success_threshold():
    env = make_env(
        "dm_control",
        "reacher-easy",
        pixels=False,
        max_episode_steps=4,
        success_threshold=0.0,
        seed=0,
    )
    check_env_specs(env)
    td = env.rollout(10)
    assert td.shape == (4,) and td["next", "truncated"][-1].item()
    assert td["next", "success"].all()  # reward >= 0 always
    assert IMAGE_KEY not in td.keys(True)


def test_bad_task():
    with pytest.raises(ValueError, match="cartpole-swingup"):
        make_env("dm_control", "cartpole-swingupp")
    assert "reacher-easy" in list_tasks("dm_control")

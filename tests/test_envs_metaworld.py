from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from functools import partial

import numpy as np
import pytest
import torch

pytest.importorskip("metaworld")

from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from sureflow_rl.envs import (
    IMAGE_KEY,
    METAWORLD_GROUPS,
    METAWORLD_INSTRUCTIONS,
    WRIST_IMAGE_KEY,
    list_tasks,
    make_env,
)
from sureflow_rl.envs._common import camera_orientation, upright_image

SIZE = 48


@pytest.fixture(scope="module")
def pixel_env():
    env = make_env("metaworld", "push-v3", pixels=True, image_size=SIZE, object_state=True, seed=0)
    yield env
    env.close()


def test_check_env_specs_pixels(pixel_env):
    check_env_specs(pixel_env)
    td = pixel_env.reset()
    for key in (IMAGE_KEY, WRIST_IMAGE_KEY):
        assert td[key].shape == (3, SIZE, SIZE) and td[key].dtype == torch.uint8
    state, env_obs = td["observation", "state"], td["observation", "env_obs"]
    assert state.shape == (4,) and state.dtype == torch.float32
    assert env_obs.shape == (39,) and env_obs.dtype == torch.float32
    assert td["observation", "object_state"].shape == (17,)
    torch.testing.assert_close(td["observation", "state"], td["observation", "env_obs"][:4])
    assert td["language_instruction"] == "push the puck to the goal"
    rollout = pixel_env.rollout(3)
    success = rollout["next", "success"]
    assert success.dtype == torch.bool and success.shape == (3, 1)
    assert rollout["action"].dtype == torch.float32
    assert (rollout["action"].abs() <= 1).all()


def test_check_env_specs_state_only():
    env = make_env("metaworld", "reach-v3", pixels=False, seed=0)
    check_env_specs(env)
    td = env.reset()
    assert IMAGE_KEY not in td.keys(True) and WRIST_IMAGE_KEY not in td.keys(True)
    assert ("observation", "object_state") not in td.keys(True)


@pytest.mark.parametrize("task", ["push-v3", "drawer-open-v3", "shelf-place-v3"])
def test_agent_view_upright(task):
    # Upright "corner" view: the brown wooden table top fills the lower half, the grey wall the
    # upper.
    env = make_env("metaworld", task, pixels=True, image_size=64, wrist_camera=None, seed=0)
    img = env.reset()[IMAGE_KEY].int()
    r, g, b = img
    wood = ((r > g + 15) & (g > b + 10)).float()
    top, bottom = wood[:32].mean().item(), wood[32:].mean().item()
    assert bottom > 0.2 and bottom > 2 * top, (top, bottom)
    env.close()


def test_agent_view_not_mirrored():
    # The corner camera is rolled 180 degrees: the fix is a rotation, not a vertical flip (which
    # would mirror left/right). Check the red robot's pixels lie on the side where the robot base
    # projects.
    env = make_env("metaworld", "reach-v3", pixels=True, image_size=64, wrist_camera=None, seed=0)
    img = env.reset()[IMAGE_KEY].int()
    base = env.base_env._env
    model, data = base.model, base.data
    assert camera_orientation(model, data, "corner") == "rot180"
    assert camera_orientation(model, data, "gripperPOV") == "none"
    cam = model.camera("corner").id
    rot = data.cam_xmat[cam].reshape(3, 3)
    right_upright = -rot[:, 0]  # rolled camera: the upright image's right is the camera's -x
    if _has_body(model, "right_arm_base_link"):
        p_base = data.body("right_arm_base_link").xpos
    else:
        p_base = np.zeros(3)
    side = np.sign(np.dot(p_base - data.cam_xpos[cam], right_upright))
    r, g, b = img
    red = (r > 100) & (g < 60) & (b < 60)
    cols = torch.nonzero(red)[:, 1].float()
    assert cols.numel() > 20
    assert np.sign(cols.mean().item() - 31.5) == side
    env.close()


def _has_body(model, name):
    import mujoco

    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) >= 0


def test_upright_image_helper():
    img = np.arange(6).reshape(2, 3, 1)
    assert upright_image(img, "flipud")[0, 0, 0] == 3
    assert upright_image(img, "rot180")[0, 0, 0] == 5
    with pytest.raises(ValueError, match="orientation"):
        upright_image(img, "sideways")


def test_seeding_determinism(pixel_env):
    pixel_env.set_seed(7)
    a = pixel_env.reset()
    pixel_env.set_seed(7)
    b = pixel_env.reset()
    torch.testing.assert_close(a["observation", "env_obs"], b["observation", "env_obs"])
    assert torch.equal(a[IMAGE_KEY], b[IMAGE_KEY])
    pixel_env.set_seed(8)
    c = pixel_env.reset()
    assert not torch.allclose(a["observation", "env_obs"], c["observation", "env_obs"])
    # consecutive resets re-sample the object / goal
    d = pixel_env.reset()
    assert not torch.allclose(c["observation", "env_obs"], d["observation", "env_obs"])


def test_max_episode_steps():
    env = make_env("metaworld", "reach-v3", pixels=False, max_episode_steps=6, seed=0)
    td = env.rollout(20)
    assert td.shape == (6,)
    assert td["next", "truncated"][-1].item() and not td["next", "terminated"].any()
    assert td["next", "done"][-1].item() and not td["next", "done"][:-1].any()


def test_parallel_env_two_tasks():
    tasks = ["reach-v3", "push-v3"]
    penv = ParallelEnv(
        2, [partial(make_env, "metaworld", t, pixels=True, image_size=32) for t in tasks]
    )
    try:
        penv.set_seed(0)
        td = penv.rollout(3)
        assert td.shape == (2, 3)
        assert td["next", IMAGE_KEY].shape == (2, 3, 3, 32, 32)
        instr = td["language_instruction"]
        assert instr[0][0] == METAWORLD_INSTRUCTIONS["reach-v3"]
        assert instr[1][0] == METAWORLD_INSTRUCTIONS["push-v3"]
    finally:
        penv.close()


def test_bad_task_name():
    with pytest.raises(ValueError, match="push-v3"):
        make_env("metaworld", "psh-v3")
    with pytest.raises(ValueError, match="valid simulators"):
        make_env("isaac", "push-v3")


def test_task_lists():
    assert {k: len(v) for k, v in METAWORLD_GROUPS.items()} == {
        "easy": 28,
        "medium": 11,
        "hard": 6,
        "very_hard": 5,
    }
    all_tasks = list_tasks("metaworld")
    assert len(all_tasks) == 50
    assert sorted(sum(METAWORLD_GROUPS.values(), [])) == sorted(all_tasks)
    assert list_tasks("metaworld", "hard") == METAWORLD_GROUPS["hard"]
    import metaworld

    assert set(all_tasks) == set(metaworld.env_dict.ALL_V3_ENVIRONMENTS)
    assert all(
        isinstance(METAWORLD_INSTRUCTIONS[t], str) and METAWORLD_INSTRUCTIONS[t] for t in all_tasks
    )
    with pytest.raises(ValueError, match="group"):
        list_tasks("metaworld", "impossible")
    # short names are accepted
    env = make_env("metaworld", "reach", pixels=False)
    assert env.base_env.task == "reach-v3"

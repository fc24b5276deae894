"""SimulatorEnv on a fake simulator: specs, packing, done flags, transform stack, close."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.data.vla import IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY
from torchrl.envs.utils import check_env_specs

from sureflow_rl.envs import ENV_OBS_KEY, OBJECT_STATE_KEY, WRIST_IMAGE_KEY
from sureflow_rl.envs.base import SimulatorEnv, check_episode_steps, with_schema_transforms

SIZE = 8


class _FakeRenderer:
    """Frames whose every pixel is the camera's index plus the simulator's step count."""

    def __init__(self, sim: _FakeSim, cameras: list[str]) -> None:
        self.sim, self.cameras, self.closed = sim, cameras, False

    def render(self) -> dict[str, torch.Tensor]:
        return {
            cam: torch.full((3, SIZE, SIZE), i + self.sim.t, dtype=torch.uint8)
            for i, cam in enumerate(self.cameras)
        }

    def close(self) -> None:
        self.closed = True


class _FakeSim:
    """Raw observation ``[t, a_0, a_1, 10 + t]``; success from step 3 on."""

    def __init__(self) -> None:
        self.t, self.closed, self.last_action = 0, False, None

    def raw(self) -> np.ndarray:
        a = np.zeros(2) if self.last_action is None else self.last_action
        return np.array([self.t, a[0], a[1], 10 + self.t], dtype=np.float64)


class FakeEnv(SimulatorEnv):
    action_dtype = np.float64

    def __init__(self, *, seed: int | None = None, **options) -> None:
        super().__init__(camera="front", wrist_camera="hand", **options)
        self._env = _FakeSim()
        if self.pixels:
            self._renderer = _FakeRenderer(self._env, list(self.image_cameras.values()))
        self._init_specs(state_dim=2, env_obs_dim=4, action_dim=2, object_state_dim=1, seed=seed)
        self.seeds = [] if seed is None else [seed]

    def _reset_simulator(self):
        self._env.t, self._env.last_action = 0, None
        return self._env.raw(), False

    def _step_simulator(self, action):
        self._env.t += 1
        self._env.last_action = action
        return self._env.raw(), float(self._env.t), False, False, self._env.t >= 3

    def _vectors(self, raw):
        env_obs = torch.as_tensor(raw, dtype=torch.float32)
        return env_obs[1:3].clone(), env_obs

    def _object_state(self, raw, env_obs):
        return env_obs[3:].clone()

    def _set_seed(self, seed):
        if not hasattr(self, "seeds"):
            self.seeds = []
        self.seeds.append(seed)

    def _close_simulator(self):
        self._env.closed = True


def test_specs_and_packing():
    env = FakeEnv(pixels=True, image_size=SIZE, object_state=True)
    check_env_specs(env)
    obs_spec = env.observation_spec
    assert obs_spec[IMAGE_KEY].shape == (3, SIZE, SIZE) and obs_spec[IMAGE_KEY].dtype == torch.uint8
    assert obs_spec[WRIST_IMAGE_KEY].shape == (3, SIZE, SIZE)
    assert obs_spec[STATE_KEY].shape == (2,) and obs_spec[ENV_OBS_KEY].shape == (4,)
    assert obs_spec[OBJECT_STATE_KEY].shape == (1,)
    assert env.action_spec.shape == (2,) and env.action_spec.dtype == torch.float32
    assert (env.action_spec.space.low == -1).all() and (env.action_spec.space.high == 1).all()
    assert env.full_done_spec["done"].dtype == torch.bool

    td = env.reset()
    assert not td["success"].item() and not td["done"].item()
    td["action"] = torch.tensor([0.5, -0.25])
    nxt = env.step(td)["next"]
    # the action reached the simulator in its dtype and came back as the state
    assert env._env.last_action.dtype == np.float64
    torch.testing.assert_close(nxt[STATE_KEY], torch.tensor([0.5, -0.25]))
    torch.testing.assert_close(nxt[ENV_OBS_KEY], torch.tensor([1.0, 0.5, -0.25, 11.0]))
    torch.testing.assert_close(nxt[OBJECT_STATE_KEY], torch.tensor([11.0]))
    # agent view at IMAGE_KEY, wrist view at WRIST_IMAGE_KEY
    assert (nxt[IMAGE_KEY] == 1).all() and (nxt[WRIST_IMAGE_KEY] == 2).all()
    assert nxt["reward"].dtype == torch.float32 and nxt["reward"].item() == 1.0


def test_state_only_and_no_wrist():
    env = FakeEnv(pixels=False)
    check_env_specs(env)
    keys = env.reset().keys(True)
    assert IMAGE_KEY not in keys and WRIST_IMAGE_KEY not in keys and OBJECT_STATE_KEY not in keys
    assert env.image_cameras == {}


def test_success_terminates_only_when_asked():
    env = FakeEnv(pixels=False)
    td = env.rollout(5)
    assert td["next", "success"].squeeze(-1).tolist() == [False, False, True, True, True]
    assert not td["next", "done"].any()
    env = FakeEnv(pixels=False, terminate_on_success=True)
    td = env.rollout(5)
    assert td.shape == (3,) and td["next", "terminated"][-1].item() and td["next", "done"][-1]


def test_schema_transforms_and_seed():
    env = with_schema_transforms(FakeEnv(pixels=False), "do it", max_steps=2, seed=4)
    check_env_specs(env)
    assert env.base_env.seeds[-1] == 4
    td = env.rollout(10)
    assert td.shape == (2,) and td["next", "truncated"][-1].item()
    assert td[0][INSTRUCTION_KEY] == "do it"
    assert td["next", "step_count"].squeeze(-1).tolist() == [1, 2]


def test_close_frees_renderer_and_simulator():
    env = FakeEnv(pixels=True, image_size=SIZE)
    renderer, sim = env._renderer, env._env
    env.close()
    assert renderer.closed and sim.closed and env._renderer is None


def test_options_and_errors():
    options, rest = SimulatorEnv.split_options({"image_size": 4, "device": "cpu", "robots": "x"})
    assert options == {"image_size": 4, "device": "cpu"} and rest == {"robots": "x"}
    with pytest.raises(ValueError, match="max_episode_steps"):
        check_episode_steps(0)

    class NoObjects(FakeEnv):
        def _init_specs(self, **kwargs):
            kwargs.pop("object_state_dim")
            super()._init_specs(**kwargs)

    with pytest.raises(ValueError, match="no object state"):
        NoObjects(pixels=False, object_state=True)

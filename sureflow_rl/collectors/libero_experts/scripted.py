"""What the joint and the push experts share (:class:`_ScriptedExpert`: the env, the episode
starts, the phase bookkeeping) and their phases (:data:`JOINT_PHASES`)."""

from __future__ import annotations

import numpy as np
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from sureflow_rl.collectors.libero_experts.scene import (
    GAIN,
    TRAVEL_GAIN,
    _ROT_SCALE,
    _episode_env,
    _set_up_expert,
    _rotvec,
    _Scene,
    _write_action,
)
from sureflow_rl.envs._common import ACTION_KEY

#: Phases of :class:`LiberoJointExpert` and :class:`LiberoPushExpert`, in order.
JOINT_PHASES = ("approach", "descend", "grasp", "move", "release", "retreat")


class _ScriptedExpert(TensorDictModuleBase):
    """What the LIBERO experts other than :class:`LiberoPickPlaceExpert` share: the env, the
    episode starts and the phase bookkeeping."""

    phases = JOINT_PHASES
    hover = 0.10  # above the first waypoint before descending (m)
    xy_tol = 0.01
    z_tol = 0.008
    rot_tol = 0.08  # rad
    close_steps = 10
    release_steps = 6
    stall_steps = 6
    phase_timeout = 80  # steps in one moving phase before moving on
    wrist_margin = 0.4  # rad from the last wrist joint's limit: the hand turned by 180 degrees

    def __init__(self, env, goal, *, out_key: NestedKey = ACTION_KEY,
                 is_init_key: NestedKey = "is_init", gain: float = GAIN,
                 travel_gain: float = TRAVEL_GAIN):
        super().__init__()
        _set_up_expert(self, env, goal, out_key, is_init_key, gain, travel_gain)
        self.reset()

    def reset(self) -> None:
        """Starts the next call from the first phase (a new episode)."""
        self._starts.forget()
        self._restart()

    def _restart(self) -> None:
        self._scene = None
        self._phase, self._count = 0, 0
        self._hold_z = None
        self._prev, self._stalled = None, 0

    @property
    def phase(self) -> str:
        """The current phase's name (one of :attr:`phases`)."""
        return self.phases[self._phase]

    def released(self) -> bool:
        """Whether the hand has let go and risen (the next goal of a sequence may start)."""
        if self._scene is None:
            return True
        return self.phase == "retreat" and self._hold_z is not None and (
            self._scene.eef[2] >= self._hold_z + 0.5 * self.hover)

    def _goto(self, scene: _Scene, goal: np.ndarray, rot: np.ndarray, grip: float) -> np.ndarray:
        gain = self.travel_gain if self.phase in ("approach", "retreat") else self.gain
        delta = np.clip(gain * (goal - scene.eef), -1.0, 1.0)
        rot_delta = np.clip(_rotvec(rot @ scene.eef_rot.T) / _ROT_SCALE, -1.0, 1.0)
        return np.concatenate([delta, rot_delta, [grip]])

    def _stall(self, value: np.ndarray, tol: float = 1e-3) -> bool:
        """Whether ``value`` (a position, a joint) stopped changing for ``stall_steps`` steps."""
        value = np.atleast_1d(np.asarray(value, dtype=float))
        if self._prev is not None and float(np.abs(value - self._prev).max()) < tol:
            self._stalled += 1
        else:
            self._stalled = 0
        self._prev = value
        return self._stalled >= self.stall_steps

    def _next(self, phase: int) -> None:
        self._phase, self._count = phase, 0
        self._prev, self._stalled = None, 0

    def _travel(self, scene: _Scene, point: np.ndarray, rot: np.ndarray, grip: float,
                over: float | None = None):
        """Approach: above ``point`` at no lower height than the hand's (nor than ``over``
        until it is there: a part the way crosses), turned to ``rot``; the action and whether
        it has arrived."""
        eef = scene.eef
        goal = point + np.array([0.0, 0.0, self.hover])
        if np.linalg.norm((eef - goal)[:2]) > 0.03:
            goal[2] = max(goal[2], eef[2])  # never sweep down through the scene
            if over is not None:
                goal[2] = max(goal[2], over)
        rot_err = np.linalg.norm(_rotvec(rot @ scene.eef_rot.T))
        arrived = (np.linalg.norm((eef - goal)[:2]) < self.xy_tol
                   and abs(eef[2] - goal[2]) < 0.02 and rot_err < self.rot_tol)
        return self._goto(scene, goal, rot, grip), arrived or self._count > 2 * self.phase_timeout

    def _make_scene(self, rs) -> _Scene:
        raise NotImplementedError

    def _act(self, scene: _Scene) -> np.ndarray:
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        rs = _episode_env(self, tensordict)
        if self._scene is None:
            self._scene = self._make_scene(rs)
        self._count += 1
        return _write_action(tensordict, self.out_keys[0], self._act(self._scene))

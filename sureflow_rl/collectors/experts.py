"""Scripted experts as TorchRL policies (demonstration collection, sanity checks of the envs).

Every expert is a :class:`~tensordict.nn.TensorDictModuleBase` that reads the raw simulator
observation ``("observation", "env_obs")`` written by :func:`sureflow_rl.envs.make_env` and writes
``"action"`` in ``[-1, 1]``; it accepts tensordicts of any batch shape (``[]``, ``[B]``,
``[B, T]``).

- :class:`MetaWorldExpert`: wraps Meta-World's own hand-written policies (``metaworld.policies``),
  which are stateless functions of the 39-d observation.
- :class:`RobosuiteLiftExpert` / :class:`RobosuiteStackExpert`: scripted OSC_POSE pick (and place)
  state machines; their phase is per batch element and resets where ``"is_init"`` is True
  (written by :class:`~torchrl.envs.InitTracker`) — call :meth:`reset` when using them without
  it.
"""
from __future__ import annotations

import importlib.util
import logging
import warnings
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from sureflow_rl.envs._common import ACTION_KEY, ENV_OBS_KEY, check_task_name

logger = logging.getLogger(__name__)

_has_metaworld = importlib.util.find_spec("metaworld") is not None


def _flat_obs(tensordict: TensorDictBase, key: NestedKey) -> tuple[np.ndarray, torch.Tensor]:
    obs = tensordict.get(key, None)
    if obs is None:
        raise KeyError(
            f"Expert needs the raw simulator observation under {key!r} (make_env always writes "
            f"('observation', 'env_obs')); tensordict has keys {list(tensordict.keys(True, True))}."
        )
    return obs.detach().reshape(-1, obs.shape[-1]).cpu().numpy().astype(np.float64), obs


class MetaWorldExpert(TensorDictModuleBase):
    """Meta-World's scripted policy for ``task`` as a TorchRL policy.

    Args:
        task: Meta-World task name (``"push-v3"``; ``"push"`` accepted), or a list of task names,
            one per element of the leading batch dimension (e.g. a ``ParallelEnv`` over different
            tasks).
        in_key: raw 39-d observation key (default ``("observation", "env_obs")``).
        out_key: action key (default ``"action"``).

    Examples:
        >>> from sureflow_rl.envs import make_env
        >>> env = make_env("metaworld", "reach-v3", pixels=False, seed=0)
        >>> td = env.rollout(150, MetaWorldExpert("reach-v3"))
        >>> bool(td["next", "success"].any())
        True
    """

    def __init__(
        self,
        task: str | Sequence[str],
        *,
        in_key: NestedKey = ENV_OBS_KEY,
        out_key: NestedKey = ACTION_KEY,
    ):
        if not _has_metaworld:
            raise ImportError("Meta-World is not installed: `pip install sureflow_rl[sim]`.")
        from metaworld.policies import ENV_POLICY_MAP

        from sureflow_rl.envs.metaworld import normalize_metaworld_task

        super().__init__()
        tasks = [task] if isinstance(task, str) else list(task)
        if not tasks:
            raise ValueError("MetaWorldExpert needs at least one task.")
        self.tasks = [normalize_metaworld_task(t) for t in tasks]
        self.task = self.tasks[0] if isinstance(task, str) else list(self.tasks)
        self.in_keys = [in_key]
        self.out_keys = [out_key]
        self._policies = [ENV_POLICY_MAP[t]() for t in self.tasks]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        flat, obs = _flat_obs(tensordict, self.in_keys[0])
        if len(self._policies) == 1:
            policies = self._policies * flat.shape[0]
        else:
            if obs.ndim < 2 or obs.shape[0] != len(self._policies):
                raise ValueError(
                    f"MetaWorldExpert got {len(self._policies)} tasks but {self.in_keys[0]!r} "
                    f"has shape {tuple(obs.shape)}: the leading batch dimension must be "
                    f"{len(self._policies)}."
                )
            per_env = flat.shape[0] // len(self._policies)
            policies = [p for p in self._policies for _ in range(per_env)]
        with warnings.catch_warnings():
            # metaworld.policies.move() warns when its gain saturates the action; we clip on
            # purpose.
            warnings.filterwarnings(
                "ignore", message="Constant\\(s\\) may be too high", category=UserWarning
            )
            actions = np.stack(
                [np.clip(p.get_action(o), -1.0, 1.0) for p, o in zip(policies, flat)]
            )
        action = torch.as_tensor(actions, dtype=torch.float32, device=obs.device)
        tensordict.set(self.out_keys[0], action.reshape(*obs.shape[:-1], action.shape[-1]))
        return tensordict


class _RobosuitePickExpert(TensorDictModuleBase):
    """Shared OSC_POSE pick state machine.

    Position deltas only, orientation kept, gripper -1 open / +1 close.

    ``env_obs`` layout (see :data:`sureflow_rl.envs.robosuite.ROBOSUITE_STATE_KEYS`): eef pos [0:3],
    eef quat [3:7], gripper qpos [7:9], then the task's ``object-state`` entries.
    """

    #: phases: 0 above object, 1 descend, 2 close, 3 lift, 4 move above target, 5 lower,
    #: 6 release, 7 retreat
    hover = 0.10
    grasp_depth = 0.0
    close_steps = 12
    release_steps = 8
    gain = 12.0
    xy_tol = 0.006
    z_tol = 0.008

    def __init__(self, *, in_key: NestedKey = ENV_OBS_KEY, out_key: NestedKey = ACTION_KEY,
                 is_init_key: NestedKey = "is_init", lift_height: float = 0.12):
        super().__init__()
        self.in_keys = [in_key, is_init_key]
        self.out_keys = [out_key]
        self.lift_height = float(lift_height)
        self._phase: np.ndarray | None = None
        self._count: np.ndarray | None = None
        self._z0: np.ndarray | None = None

    def reset(self, batch: int | None = None) -> None:
        """Forgets the phase of every (``batch=None``) episode."""
        self._phase = None if batch is None else np.zeros(batch, dtype=np.int64)
        self._count = None if batch is None else np.zeros(batch, dtype=np.int64)
        self._z0 = None if batch is None else np.full(batch, np.nan)

    def _object_pos(self, o: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _target_pos(self, o: np.ndarray) -> np.ndarray | None:
        return None

    def _act_one(self, i: int, o: np.ndarray) -> np.ndarray:
        eef = o[0:3]
        obj = self._object_pos(o)
        if np.isnan(self._z0[i]):
            self._z0[i] = obj[2]
        phase = self._phase[i]
        grip = -1.0
        goal = eef.copy()
        if phase == 0:  # above the object
            goal = obj + np.array([0.0, 0.0, self.hover])
            if np.linalg.norm((eef - goal)[:2]) < self.xy_tol and abs(eef[2] - goal[2]) < 0.02:
                phase = 1
        if phase == 1:  # descend, open
            goal = obj + np.array([0.0, 0.0, self.grasp_depth])
            if abs(eef[2] - goal[2]) < self.z_tol:
                phase, self._count[i] = 2, 0
        if phase == 2:  # close the gripper in place
            goal = obj + np.array([0.0, 0.0, self.grasp_depth])
            grip = 1.0
            self._count[i] += 1
            if self._count[i] >= self.close_steps:
                phase = 3
        if phase == 3:  # lift
            grip = 1.0
            target = self._target_pos(o)
            goal = np.array([eef[0], eef[1], self._z0[i] + self.lift_height])
            if target is not None and eef[2] > self._z0[i] + self.lift_height - 0.02:
                phase = 4
        if phase == 4:  # carry above the target
            grip = 1.0
            target = self._target_pos(o)
            goal = target + np.array([0.0, 0.0, self.hover])
            goal[2] = max(goal[2], self._z0[i] + self.lift_height)
            if np.linalg.norm((eef - goal)[:2]) < self.xy_tol:
                phase = 5
        if phase == 5:  # lower onto the target
            grip = 1.0
            target = self._target_pos(o)
            goal = target + np.array([0.0, 0.0, self.place_height])
            if abs(eef[2] - goal[2]) < self.z_tol:
                phase, self._count[i] = 6, 0
        if phase == 6:  # release
            grip = -1.0
            self._count[i] += 1
            if self._count[i] >= self.release_steps:
                phase = 7
        if phase == 7:  # retreat upwards
            goal = eef + np.array([0.0, 0.0, 0.05])
        self._phase[i] = phase
        delta = np.clip(self.gain * (goal - eef), -1.0, 1.0)
        return np.concatenate([delta, np.zeros(3), [grip]])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        flat, obs = _flat_obs(tensordict, self.in_keys[0])
        n = flat.shape[0]
        if self._phase is None or self._phase.shape[0] != n:
            self.reset(n)
        is_init = tensordict.get(self.in_keys[1], None)
        if is_init is not None:
            init = is_init.detach().reshape(-1).cpu().numpy().astype(bool)
            if init.shape[0] == n:
                self._phase[init] = 0
                self._count[init] = 0
                self._z0[init] = np.nan
        actions = np.stack([self._act_one(i, flat[i]) for i in range(n)])
        action = torch.as_tensor(actions, dtype=torch.float32, device=obs.device)
        tensordict.set(self.out_keys[0], action.reshape(*obs.shape[:-1], action.shape[-1]))
        return tensordict


class RobosuiteLiftExpert(_RobosuitePickExpert):
    """Scripted OSC_POSE expert for robosuite ``Lift``: move above the cube, descend, grasp, lift.

    Reads ``("observation", "env_obs")`` (cube position at ``[9:12]``) and ``"is_init"``.

    Examples:
        >>> from sureflow_rl.envs import make_env
        >>> env = make_env("robosuite", "Lift", pixels=False, seed=0)
        >>> td = env.rollout(60, RobosuiteLiftExpert())
        >>> bool(td["next", "success"].any())
        True
    """

    def _object_pos(self, o: np.ndarray) -> np.ndarray:
        return o[9:12]


class RobosuiteStackExpert(_RobosuitePickExpert):
    """Scripted OSC_POSE expert for robosuite ``Stack``: pick cube A and place it on cube B.

    Reads ``("observation", "env_obs")``: cubeA pos ``[9:12]``, cubeB pos ``[16:19]``.
    """

    place_height = 0.05

    def __init__(self, **kwargs):
        kwargs.setdefault("lift_height", 0.10)
        super().__init__(**kwargs)

    def _object_pos(self, o: np.ndarray) -> np.ndarray:
        return o[9:12]

    def _target_pos(self, o: np.ndarray) -> np.ndarray:
        return o[16:19]


_ROBOSUITE_EXPERTS = {"Lift": RobosuiteLiftExpert, "Stack": RobosuiteStackExpert}


def make_expert(simulator: str, task: str, **kwargs) -> TensorDictModuleBase:
    """Scripted expert for ``task`` (Meta-World: all 50 tasks; robosuite: Lift, Stack; LIBERO:
    single pick-and-place goals, which needs ``env=`` the LIBERO env it acts in, see
    :class:`~sureflow_rl.collectors.libero_experts.LiberoPickPlaceExpert`).

    Examples:
        >>> make_expert("metaworld", "push-v3").task
        'push-v3'
    """
    sim = str(simulator).lower().replace("-", "").replace("_", "")
    if sim == "metaworld":
        return MetaWorldExpert(task, **kwargs)
    if sim == "robosuite":
        name = check_task_name("robosuite expert", task, list(_ROBOSUITE_EXPERTS))
        return _ROBOSUITE_EXPERTS[name](**kwargs)
    if sim == "libero":
        from sureflow_rl.collectors.libero_experts import make_libero_expert

        return make_libero_expert(task, **kwargs)
    raise ValueError(
        f"No scripted expert for simulator {simulator!r}; experts exist for 'metaworld', "
        "'robosuite' and 'libero'."
    )


__all__ = ["MetaWorldExpert", "RobosuiteLiftExpert", "RobosuiteStackExpert", "make_expert"]

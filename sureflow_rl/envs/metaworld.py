"""Meta-World (v3, Sawyer) as a TorchRL env with the SUREFlow key schema.

The base :class:`MetaWorldEnv` is a :class:`~sureflow_rl.envs.base.SimulatorEnv` around the
goal-observable Meta-World task class (goal and object pose re-sampled at every reset from the
env's seeded RNG, the usual protocol of imitation-learning papers on Meta-World). We do not go
through ``gym.make`` + ``GymWrapper`` because (i) the MT1 observation space declares ``[0, 0]``
bounds for the goal entries it fills (``check_env_specs`` fails), (ii) its task sampler draws from
a fixed list of 50 goals, and (iii) we render two cameras per step at our own resolution with the
fast settings. :func:`make_metaworld_env` adds TorchRL transforms:
:class:`~torchrl.envs.StepCounter` (episode length, ``truncated``),
:class:`~torchrl.envs.InitTracker` and the language instruction.
"""
from __future__ import annotations

import importlib.util
from collections.abc import Sequence

import numpy as np
import torch
from torchrl.envs import TransformedEnv

from sureflow_rl.envs._common import check_task_name
from sureflow_rl.envs.base import SimulatorEnv, check_episode_steps, with_schema_transforms

_has_metaworld = importlib.util.find_spec("metaworld") is not None

#: Meta-World v3 tasks by difficulty (Seo et al. 2022 grouping, as used by the SUREFlow paper).
METAWORLD_GROUPS: dict[str, list[str]] = {
    "easy": [
        f"{n}-v3"
        for n in (
            "button-press", "button-press-topdown", "button-press-topdown-wall",
            "button-press-wall", "coffee-button", "dial-turn", "door-close", "door-lock",
            "door-open", "door-unlock", "drawer-close", "drawer-open", "faucet-close",
            "faucet-open", "handle-press", "handle-press-side", "handle-pull", "handle-pull-side",
            "lever-pull", "plate-slide", "plate-slide-back", "plate-slide-back-side",
            "plate-slide-side", "reach", "reach-wall", "window-close", "window-open",
            "peg-unplug-side",
        )
    ],
    "medium": [
        f"{n}-v3"
        for n in (
            "basketball", "bin-picking", "box-close", "coffee-pull", "coffee-push", "hammer",
            "peg-insert-side", "push-wall", "soccer", "sweep", "sweep-into",
        )
    ],
    "hard": [
        f"{n}-v3"
        for n in ("assembly", "hand-insert", "pick-out-of-hole", "pick-place", "push", "push-back")
    ],
    "very_hard": [
        f"{n}-v3"
        for n in ("shelf-place", "disassemble", "stick-pull", "stick-push", "pick-place-wall")
    ],
}

#: One natural-language instruction per Meta-World task.
METAWORLD_INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "pick up the basketball and dunk it into the hoop",
    "bin-picking-v3": "pick up the cube from one bin and place it into the other bin",
    "box-close-v3": "pick up the lid and place it on the box to close it",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button behind the wall from the top",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "press the button behind the wall",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "rotate the dial 180 degrees",
    "disassemble-v3": "pick the nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by rotating the lock clockwise",
    "door-open-v3": "open the door with the revolving joint",
    "door-unlock-v3": "unlock the door by rotating the lock counter-clockwise",
    "hand-insert-v3": "insert the gripper into the hole",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "pull the drawer open",
    "faucet-open-v3": "rotate the faucet handle counter-clockwise to open it",
    "faucet-close-v3": "rotate the faucet handle clockwise to close it",
    "hammer-v3": "hammer the nail into the wall",
    "handle-press-side-v3": "press the handle down sideways",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up sideways",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "pick-place-wall-v3": "pick up the puck, bypass the wall and place it at the goal",
    "pick-out-of-hole-v3": "pick up the puck out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "plate-slide-v3": "slide the plate into the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-back-v3": "slide the plate out of the cabinet",
    "plate-slide-back-side-v3": "slide the plate sideways out of the cabinet",
    "peg-insert-side-v3": "insert the peg sideways into the hole",
    "peg-unplug-side-v3": "unplug the peg sideways",
    "soccer-v3": "kick the soccer ball into the goal",
    "stick-push-v3": "grasp the stick and use it to push the box to the goal",
    "stick-pull-v3": "grasp the stick and use it to pull the box to the goal",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck past the wall to the goal",
    "push-back-v3": "push the puck back to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach the goal position behind the wall",
    "shelf-place-v3": "pick up the puck and place it onto the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
}

METAWORLD_TASKS: list[str] = sorted(METAWORLD_INSTRUCTIONS)

#: Meta-World observation layout (39-d): hand xyz (3), gripper opening (1), object 1 pos+quat (7),
#: object 2 pos+quat (7), the same 18 entries at the previous step, goal xyz (3).
_STATE_SLICE = slice(0, 4)
_OBJECT_SLICES = (slice(4, 18), slice(36, 39))
METAWORLD_OBS_DIM = 39
METAWORLD_OBJECT_STATE_DIM = 17
METAWORLD_MAX_EPISODE_STEPS = 500


def _require_metaworld() -> None:
    if not _has_metaworld:
        raise ImportError(
            "Meta-World is not installed: `pip install sureflow_rl[sim]` "
            "(or `pip install metaworld`)."
        )


def normalize_metaworld_task(task: str) -> str:
    """Returns the canonical ``"<name>-v3"`` task name, raising a ``ValueError`` with close matches.

    Examples:
        >>> normalize_metaworld_task("push")
        'push-v3'
    """
    if not isinstance(task, str):
        raise ValueError(f"Meta-World task must be a str, got {type(task).__name__}.")
    name = task
    if name.endswith("-goal-observable"):
        name = name[: -len("-goal-observable")]
    if not name.endswith("-v3") and f"{name}-v3" in METAWORLD_INSTRUCTIONS:
        name = f"{name}-v3"
    return check_task_name("metaworld", name, METAWORLD_TASKS)


class MetaWorldEnv(SimulatorEnv):
    """A single Meta-World v3 task as a TorchRL env.

    A base env without an episode limit: see :func:`make_metaworld_env`.
    Emits ``("observation", "state")`` (hand xyz + gripper opening, float32 [4]),
    ``("observation", "env_obs")`` (the full 39-d Meta-World observation, float32),
    optionally ``("observation", "object_state")`` (objects pos+quat and goal, float32 [17]),
    ``("observation", "image")`` / ``("observation", "wrist_image")`` (uint8 [3, H, W], upright)
    when ``pixels=True``, ``"success"`` (bool [1]), ``"reward"``, ``"done"``, ``"terminated"``,
    ``"truncated"``; packing and specs are :class:`~sureflow_rl.envs.base.SimulatorEnv`'s.

    Args:
        task: Meta-World task name (``"push-v3"``; ``"push"`` is accepted).
        camera: agent-view camera (``"corner"``, rotated upright).
        wrist_camera: wrist camera (``"gripperPOV"``); ``None`` to render only the agent view.
        seed: initial seed (otherwise call :meth:`set_seed`).
        **options: the :class:`~sureflow_rl.envs.base.SimulatorEnv` options (``pixels``,
            ``image_size``, ``camera_orientations``, ``object_state``, ``terminate_on_success``,
            ``render_interval``, ``device``).

    Examples:
        >>> env = MetaWorldEnv("reach-v3", pixels=False, seed=0)
        >>> env.rollout(3)["next", "observation", "env_obs"].shape
        torch.Size([3, 39])
    """

    def __init__(
        self,
        task: str,
        *,
        camera: str = "corner",
        wrist_camera: str | None = "gripperPOV",
        seed: int | None = None,
        **options,
    ) -> None:
        _require_metaworld()
        self.task = normalize_metaworld_task(task)
        super().__init__(camera=camera, wrist_camera=wrist_camera, **options)
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        env_cls = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{self.task}-goal-observable"]
        self._env = env_cls(seed=0 if seed is None else seed)
        # Re-sample goal / object positions at every reset from the env's own seeded RNG (the class
        # freezes them after __init__, and unseeded sampling would draw from the global numpy RNG).
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        # Episode length is enforced by StepCounter; Meta-World would raise past max_path_length.
        self._env.max_path_length = np.iinfo(np.int64).max
        self._start_renderer(self._env.model, self._env.data)
        self._init_specs(
            state_dim=_STATE_SLICE.stop - _STATE_SLICE.start,
            env_obs_dim=METAWORLD_OBS_DIM,
            action_dim=4,
            object_state_dim=METAWORLD_OBJECT_STATE_DIM,
            seed=seed,
        )

    def _vectors(self, raw: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        raw32 = torch.as_tensor(np.asarray(raw, dtype=np.float32))
        return raw32[_STATE_SLICE].clone(), raw32

    def _object_state(self, raw: np.ndarray, env_obs: torch.Tensor) -> torch.Tensor:
        return torch.cat([env_obs[s] for s in _OBJECT_SLICES])

    def _reset_simulator(self) -> tuple[np.ndarray, bool]:
        raw, _ = self._env.reset()
        if self._renderer is not None:
            import mujoco

            # Meta-World's reset sets qpos / qvel without recomputing the kinematics the renderer
            # reads: without this the reset frame shows some bodies where the previous episode
            # left them (an episode's first image then depended on the env's history)
            mujoco.mj_forward(self._env.model, self._env.data)
        return raw, False

    def _step_simulator(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, bool]:
        raw, reward, terminated, truncated, info = self._env.step(action)
        return raw, reward, terminated, truncated, bool(info.get("success", 0.0))

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        # SawyerXYZEnv.seed re-creates np_random (used for the goal / object re-sampling) and seeds
        # the action / observation / goal spaces.
        self._env.seed(int(seed))


def make_metaworld_env(
    task: str,
    *,
    max_episode_steps: int = METAWORLD_MAX_EPISODE_STEPS,
    instruction: str | None = None,
    seed: int | None = None,
    **options,
) -> TransformedEnv:
    """Meta-World task with the SUREFlow keys, episode limit and language instruction.

    Args:
        task: Meta-World task name, e.g. ``"push-v3"`` (see :data:`METAWORLD_TASKS`).
        max_episode_steps: episode length (``truncated`` after this many steps; Meta-World: 500).
        instruction: override the task's instruction (:data:`METAWORLD_INSTRUCTIONS`).
        seed: seed the env.
        **options: :class:`MetaWorldEnv` options: ``pixels`` (default True: emit
            ``("observation", "image")`` and ``("observation", "wrist_image")``), ``image_size``
            (square, default 128), ``camera`` (default ``"corner"``; any of topview,
            corner..corner4, behindGripper), ``wrist_camera`` (default ``"gripperPOV"``, ``None``
            for none), ``camera_orientations`` (override the automatic upright fix per camera:
            ``"none"`` / ``"flipud"`` / ``"rot180"``), ``object_state`` (emit
            ``("observation", "object_state")``: objects pos+quat, goal, 17-d),
            ``terminate_on_success`` (end the episode, ``terminated``, at the first success),
            ``render_interval`` (render every this many steps from the reset, stale frames in
            between: for chunk-executing policies only, see
            :class:`~sureflow_rl.envs.base.SimulatorEnv`), ``device``.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = make_metaworld_env("push-v3", pixels=True, image_size=64, seed=0)
        >>> check_env_specs(env)
        >>> td = env.reset()
        >>> td["observation", "image"].shape, td["language_instruction"]
        (torch.Size([3, 64, 64]), 'push the puck to the goal')
    """
    max_episode_steps = check_episode_steps(max_episode_steps)
    base = MetaWorldEnv(task, **options)
    instruction = METAWORLD_INSTRUCTIONS[base.task] if instruction is None else instruction
    return with_schema_transforms(base, instruction, max_steps=max_episode_steps, seed=seed)


def list_metaworld_tasks(group: str | None = None) -> list[str]:
    """Meta-World v3 task names: all, or one difficulty group.

    Groups: ``easy``, ``medium``, ``hard``, ``very_hard`` (:data:`METAWORLD_GROUPS`).
    """
    if group is None:
        return list(METAWORLD_TASKS)
    key = group.replace(" ", "_").replace("-", "_").lower()
    if key not in METAWORLD_GROUPS:
        raise ValueError(f"Unknown Meta-World group {group!r}; valid: {list(METAWORLD_GROUPS)}.")
    return list(METAWORLD_GROUPS[key])


def metaworld_camera_names() -> Sequence[str]:
    """The cameras of the Meta-World Sawyer scene."""
    return ("topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV")

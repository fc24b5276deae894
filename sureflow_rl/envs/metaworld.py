"""Meta-World (v3, Sawyer) as a TorchRL env with the SUREFlow key schema.

The base :class:`MetaWorldEnv` is a custom :class:`~torchrl.envs.EnvBase` around the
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
import logging
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, StepCounter, TransformedEnv

from sureflow_rl.envs._common import (
    SUCCESS_KEY,
    LanguageInstruction,
    MujocoCameraRenderer,
    Orientation,
    check_task_name,
)

logger = logging.getLogger(__name__)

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


class MetaWorldEnv(EnvBase):
    """A single Meta-World v3 task as a TorchRL env.

    A base env without an episode limit: see :func:`make_metaworld_env`.
    Emits ``("observation", "state")`` (hand xyz + gripper opening, float32 [4]),
    ``("observation", "env_obs")`` (the full 39-d Meta-World observation, float32),
    optionally ``("observation", "object_state")`` (objects pos+quat and goal, float32 [17]),
    ``("observation", "image")`` / ``("observation", "wrist_image")`` (uint8 [3, H, W], upright)
    when ``pixels=True``, ``"success"`` (bool [1]), ``"reward"``, ``"done"``, ``"terminated"``,
    ``"truncated"``.

    Args:
        task: Meta-World task name (``"push-v3"``; ``"push"`` is accepted).
        pixels: render the two cameras.
        image_size: square image resolution.
        camera: agent-view camera (``"corner"``, rotated upright).
        wrist_camera: wrist camera (``"gripperPOV"``); ``None`` to render only the agent view.
        object_state: also emit the privileged object state.
        terminate_on_success: set ``terminated`` when the task succeeds.
        seed: initial seed (otherwise call :meth:`set_seed`).
        device: device of the output tensordicts.

    Examples:
        >>> env = MetaWorldEnv("reach-v3", pixels=False, seed=0)
        >>> env.rollout(3)["next", "observation", "env_obs"].shape
        torch.Size([3, 39])
    """

    def __init__(
        self,
        task: str,
        *,
        pixels: bool = True,
        image_size: int = 128,
        camera: str = "corner",
        wrist_camera: str | None = "gripperPOV",
        camera_orientations: dict[str, Orientation] | None = None,
        object_state: bool = False,
        terminate_on_success: bool = False,
        seed: int | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        _require_metaworld()
        self.task = normalize_metaworld_task(task)
        super().__init__(device=device, batch_size=torch.Size([]))
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        env_cls = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{self.task}-goal-observable"]
        self._env = env_cls(seed=0 if seed is None else seed)
        # Re-sample goal / object positions at every reset from the env's own seeded RNG (the class
        # freezes them after __init__, and unseeded sampling would draw from the global numpy RNG).
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        # Episode length is enforced by StepCounter; Meta-World would raise past max_path_length.
        self._env.max_path_length = np.iinfo(np.int64).max
        self.pixels = bool(pixels)
        self.image_size = int(image_size)
        self.camera = camera
        self.wrist_camera = wrist_camera
        self.object_state = bool(object_state)
        self.terminate_on_success = bool(terminate_on_success)
        self._renderer = None
        if self.pixels:
            cams = [camera] + ([wrist_camera] if wrist_camera is not None else [])
            self._renderer = MujocoCameraRenderer(
                self._env.model,
                self._env.data,
                cams,
                self.image_size,
                orientations=camera_orientations,
            )
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    # -- specs -------------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        obs = {
            "state": Unbounded(shape=(4,), dtype=torch.float32, device=self.device),
            "env_obs": Unbounded(
                shape=(METAWORLD_OBS_DIM,), dtype=torch.float32, device=self.device
            ),
        }
        if self.object_state:
            obs["object_state"] = Unbounded(
                shape=(METAWORLD_OBJECT_STATE_DIM,), dtype=torch.float32, device=self.device
            )
        if self.pixels:
            img = Bounded(
                low=0, high=255, shape=(3, self.image_size, self.image_size), dtype=torch.uint8,
                device=self.device,
            )
            obs["image"] = img
            if self.wrist_camera is not None:
                obs["wrist_image"] = img.clone()
        self.observation_spec = Composite(
            observation=Composite(obs, device=self.device),
            success=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            device=self.device,
        )
        self.action_spec = Bounded(
            low=-1.0, high=1.0, shape=(4,), dtype=torch.float32, device=self.device
        )
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            device=self.device,
        )

    # -- helpers -----------------------------------------------------------------------------------
    def _observation(self, raw: np.ndarray) -> TensorDict:
        raw32 = torch.as_tensor(np.asarray(raw, dtype=np.float32))
        obs = {"state": raw32[_STATE_SLICE].clone(), "env_obs": raw32}
        if self.object_state:
            obs["object_state"] = torch.cat([raw32[s] for s in _OBJECT_SLICES])
        if self._renderer is not None:
            frames = self._renderer.render()
            obs["image"] = frames[self.camera]
            if self.wrist_camera is not None:
                obs["wrist_image"] = frames[self.wrist_camera]
        return TensorDict(obs, batch_size=[])

    # -- EnvBase API -------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        raw, _ = self._env.reset()
        if self._renderer is not None:
            import mujoco

            # Meta-World's reset sets qpos / qvel without recomputing the kinematics the renderer
            # reads: without this the reset frame shows some bodies where the previous episode
            # left them (an episode's first image then depended on the env's history)
            mujoco.mj_forward(self._env.model, self._env.data)
        false = torch.zeros(1, dtype=torch.bool)
        out = TensorDict(
            {
                "observation": self._observation(raw),
                SUCCESS_KEY: false.clone(),
                "done": false.clone(),
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=[],
        )
        return out.to(self.device) if self.device != out.device else out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float32)
        raw, reward, terminated, truncated, info = self._env.step(action)
        success = bool(info.get("success", 0.0))
        terminated = bool(terminated) or (self.terminate_on_success and success)
        truncated = bool(truncated)
        out = TensorDict(
            {
                "observation": self._observation(raw),
                "reward": torch.tensor([float(reward)], dtype=torch.float32),
                SUCCESS_KEY: torch.tensor([success]),
                "done": torch.tensor([terminated or truncated]),
                "terminated": torch.tensor([terminated]),
                "truncated": torch.tensor([truncated]),
            },
            batch_size=[],
        )
        return out.to(self.device) if self.device != out.device else out

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        # SawyerXYZEnv.seed re-creates np_random (used for the goal / object re-sampling) and seeds
        # the action / observation / goal spaces.
        self._env.seed(int(seed))

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()
        super().close(raise_if_closed=raise_if_closed)


def make_metaworld_env(
    task: str,
    *,
    pixels: bool = True,
    image_size: int = 128,
    camera: str = "corner",
    wrist_camera: str | None = "gripperPOV",
    camera_orientations: dict[str, Orientation] | None = None,
    object_state: bool = False,
    max_episode_steps: int = METAWORLD_MAX_EPISODE_STEPS,
    terminate_on_success: bool = False,
    instruction: str | None = None,
    seed: int | None = None,
    device: torch.device | str = "cpu",
) -> TransformedEnv:
    """Meta-World task with the SUREFlow keys, episode limit and language instruction.

    Args:
        task: Meta-World task name, e.g. ``"push-v3"`` (see :data:`METAWORLD_TASKS`).
        pixels: emit ``("observation", "image")`` and ``("observation", "wrist_image")``.
        image_size: square image resolution (default 128).
        camera: agent-view camera (default ``"corner"``; any of topview, corner..corner4,
            behindGripper).
        wrist_camera: wrist camera (default ``"gripperPOV"``), ``None`` for none.
        camera_orientations: override the automatic upright fix per camera (``"none"`` /
            ``"flipud"`` / ``"rot180"``).
        object_state: emit ``("observation", "object_state")`` (objects pos+quat, goal: 17-d).
        max_episode_steps: episode length (``truncated`` after this many steps; Meta-World: 500).
        terminate_on_success: end the episode (``terminated``) at the first success.
        instruction: override the task's instruction (:data:`METAWORLD_INSTRUCTIONS`).
        seed: seed the env.
        device: output device.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = make_metaworld_env("push-v3", pixels=True, image_size=64, seed=0)
        >>> check_env_specs(env)
        >>> td = env.reset()
        >>> td["observation", "image"].shape, td["language_instruction"]
        (torch.Size([3, 64, 64]), 'push the puck to the goal')
    """
    if max_episode_steps is None or int(max_episode_steps) < 1:
        raise ValueError(f"max_episode_steps must be a positive int, got {max_episode_steps!r}.")
    base = MetaWorldEnv(
        task,
        pixels=pixels,
        image_size=image_size,
        camera=camera,
        wrist_camera=wrist_camera,
        camera_orientations=camera_orientations,
        object_state=object_state,
        terminate_on_success=terminate_on_success,
        device=device,
    )
    instruction = METAWORLD_INSTRUCTIONS[base.task] if instruction is None else instruction
    env = TransformedEnv(
        base,
        Compose(
            StepCounter(max_steps=int(max_episode_steps)),
            InitTracker(),
            LanguageInstruction(instruction),
        ),
    )
    if seed is not None:
        env.set_seed(seed)
    return env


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

"""robosuite (1.5, Panda + OSC_POSE) as a TorchRL env with the SUREFlow key schema.

:class:`RobosuiteEnv` is a custom :class:`~torchrl.envs.EnvBase`: TorchRL has no robosuite
wrapper, and robosuite's own gym wrapper flattens every observation into one vector. Cameras are
rendered by :class:`~sureflow_rl.envs._common.MujocoCameraRenderer` straight from robosuite's
``MjModel`` with the fast settings (robosuite's renderer keeps MSAA, shadows and reflections, and
returns OpenGL bottom-up frames); ``mujoco.Renderer`` frames are already upright. The horizon is
enforced by TorchRL's :class:`~torchrl.envs.StepCounter` (robosuite runs with
``ignore_done=True``).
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

_has_robosuite = importlib.util.find_spec("robosuite") is not None

#: One instruction per robosuite (single-arm and two-arm) task.
ROBOSUITE_INSTRUCTIONS: dict[str, str] = {
    "Lift": "lift the red cube",
    "Stack": "stack the red cube on top of the green cube",
    "NutAssembly": "fit the square nut onto the square peg and the round nut onto the round peg",
    "NutAssemblySingle": "fit the nut onto its peg",
    "NutAssemblySquare": "fit the square nut onto the square peg",
    "NutAssemblyRound": "fit the round nut onto the round peg",
    "PickPlace": "place each object into its bin",
    "PickPlaceSingle": "place the object into its bin",
    "PickPlaceMilk": "pick up the milk carton and place it into its bin",
    "PickPlaceBread": "pick up the bread and place it into its bin",
    "PickPlaceCereal": "pick up the cereal box and place it into its bin",
    "PickPlaceCan": "pick up the can and place it into its bin",
    "Door": "open the door",
    "Wipe": "wipe the markings off the table",
    "ToolHang": "insert the hook into the stand and hang the tool on it",
    "TwoArmLift": "lift the pot with both arms",
    "TwoArmPegInHole": "insert the peg into the hole",
    "TwoArmHandover": "hand the hammer over to the other arm",
    "TwoArmTransport": "transport the hammer from one bin to the other",
}

#: Proprio (``("observation", "state")``, 9-d): robot0 eef position, eef quaternion (xyzw),
#: gripper qpos.
ROBOSUITE_STATE_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
#: ``("observation", "env_obs")`` = state keys, then robosuite's ``object-state``, then these.
ROBOSUITE_EXTRA_KEYS = ("robot0_joint_pos", "robot0_joint_vel", "robot0_gripper_qvel")
ROBOSUITE_DEFAULT_HORIZON = {"Lift": 200, "Stack": 300}


def _require_robosuite() -> None:
    if not _has_robosuite:
        raise ImportError(
            "robosuite is not installed: `pip install sureflow_rl[sim]` (robosuite>=1.5.2,<1.6)."
        )


def list_robosuite_tasks() -> list[str]:
    """Names of the robosuite environments.

    ``robosuite.ALL_ENVIRONMENTS``, or the built-in instruction table without robosuite.
    """
    if _has_robosuite:
        import robosuite

        return sorted(robosuite.ALL_ENVIRONMENTS)
    return sorted(ROBOSUITE_INSTRUCTIONS)


class RobosuiteEnv(EnvBase):
    """A robosuite task (Panda, OSC_POSE) as a TorchRL base env.

    No horizon here: see :func:`make_robosuite_env`. Emits ``("observation", "state")`` (float32
    [9]: eef pos, eef quat, gripper qpos), ``("observation", "env_obs")`` (float32: state,
    object-state, joint pos/vel, gripper qvel — what the scripted experts read), optionally
    ``("observation", "object_state")``, and with ``pixels=True`` ``("observation", "image")``
    (agentview) and ``("observation", "wrist_image")`` (robot0_eye_in_hand), uint8 [3, H, W],
    upright. ``"success"`` is ``env._check_success()``.

    Args:
        task: robosuite env name (``"Lift"``, ``"Stack"``, ...).
        robots: robot name(s) (default ``"Panda"``).
        controller: arm controller type (default ``"OSC_POSE"``, delta actions in [-1, 1]).
        pixels: render the cameras.
        image_size: square image size.
        camera: agent-view camera (``"agentview"``).
        wrist_camera: wrist camera (``"robot0_eye_in_hand"``), ``None`` for none.
        object_state: emit ``("observation", "object_state")``.
        control_freq: control frequency (Hz).
        reward_shaping: dense reward.
        terminate_on_success: set ``terminated`` on success.
        seed: seed.
        device: output device.
        **suite_kwargs: forwarded to ``robosuite.make``.
    """

    def __init__(
        self,
        task: str,
        *,
        robots: str | Sequence[str] = "Panda",
        controller: str = "OSC_POSE",
        pixels: bool = True,
        image_size: int = 128,
        camera: str = "agentview",
        wrist_camera: str | None = "robot0_eye_in_hand",
        camera_orientations: dict[str, Orientation] | None = None,
        object_state: bool = False,
        control_freq: int = 20,
        reward_shaping: bool = False,
        terminate_on_success: bool = False,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        **suite_kwargs,
    ) -> None:
        _require_robosuite()
        import robosuite
        from robosuite.controllers import load_composite_controller_config

        self.task = check_task_name("robosuite", task, list_robosuite_tasks())
        super().__init__(device=device, batch_size=torch.Size([]))
        robot_list = [robots] if isinstance(robots, str) else list(robots)
        # The robot's own default composite config (Panda: BASIC with one OSC_POSE arm, nothing
        # else: the generic "BASIC" file also declares torso/head/legs parts and warns about each
        # of them).
        config = load_composite_controller_config(controller=None, robot=robot_list[0])
        arms = [k for k in ("right", "left") if k in config["body_parts"]]
        for arm in arms:
            if config["body_parts"][arm]["type"] != controller:
                config["body_parts"][arm]["type"] = controller
        self._env = robosuite.make(
            self.task,
            robots=robot_list if len(robot_list) > 1 else robot_list[0],
            controller_configs=config,
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            use_object_obs=True,
            ignore_done=True,  # StepCounter owns the horizon
            hard_reset=False,  # keep one MjModel, so the renderer stays valid across resets
            reward_shaping=reward_shaping,
            control_freq=control_freq,
            seed=seed,
            **suite_kwargs,
        )
        self.pixels = bool(pixels)
        self.image_size = int(image_size)
        self.camera = camera
        self.wrist_camera = wrist_camera
        self.object_state = bool(object_state)
        self.terminate_on_success = bool(terminate_on_success)
        raw = self._env.reset()
        self._obj_dim = int(np.asarray(raw.get("object-state", np.zeros(0))).shape[-1])
        self._renderer = None
        if self.pixels:
            cams = [camera] + ([wrist_camera] if wrist_camera is not None else [])
            self._renderer = MujocoCameraRenderer(
                self._env.sim.model._model,
                self._env.sim.data._data,
                cams,
                self.image_size,
                orientations=camera_orientations,
                hidden_geom_groups=(0,),  # collision meshes, as robosuite's own renderer
            )
        low, high = self._env.action_spec
        self._action_dim = int(np.asarray(low).shape[-1])
        self._env_obs_dim = int(self._env_obs(raw).shape[-1])
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    # -- helpers -----------------------------------------------------------------------------------
    @staticmethod
    def _cat(raw: dict, keys: Sequence[str]) -> np.ndarray:
        missing = [k for k in keys if k not in raw]
        if missing:
            raise KeyError(f"robosuite observation lacks {missing}; it has {sorted(raw)}.")
        return np.concatenate([np.asarray(raw[k], dtype=np.float32).reshape(-1) for k in keys])

    def _env_obs(self, raw: dict) -> np.ndarray:
        obj = np.asarray(raw.get("object-state", np.zeros(0)), dtype=np.float32).reshape(-1)
        return np.concatenate(
            [self._cat(raw, ROBOSUITE_STATE_KEYS), obj, self._cat(raw, ROBOSUITE_EXTRA_KEYS)]
        )

    def _observation(self, raw: dict) -> TensorDict:
        env_obs = torch.from_numpy(self._env_obs(raw))
        obs = {"state": env_obs[:9].clone(), "env_obs": env_obs}
        if self.object_state:
            obs["object_state"] = env_obs[9 : 9 + self._obj_dim].clone()
        if self._renderer is not None:
            frames = self._renderer.render()
            obs["image"] = frames[self.camera]
            if self.wrist_camera is not None:
                obs["wrist_image"] = frames[self.wrist_camera]
        return TensorDict(obs, batch_size=[])

    def _make_specs(self) -> None:
        d = self.device
        obs = {
            "state": Unbounded(shape=(9,), dtype=torch.float32, device=d),
            "env_obs": Unbounded(shape=(self._env_obs_dim,), dtype=torch.float32, device=d),
        }
        if self.object_state:
            obs["object_state"] = Unbounded(shape=(self._obj_dim,), dtype=torch.float32, device=d)
        if self.pixels:
            img = Bounded(
                0, 255, shape=(3, self.image_size, self.image_size), dtype=torch.uint8, device=d
            )
            obs["image"] = img
            if self.wrist_camera is not None:
                obs["wrist_image"] = img.clone()
        self.observation_spec = Composite(
            observation=Composite(obs, device=d),
            success=Categorical(2, shape=(1,), dtype=torch.bool, device=d),
            device=d,
        )
        self.action_spec = Bounded(
            -1.0, 1.0, shape=(self._action_dim,), dtype=torch.float32, device=d
        )
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=d)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool, device=d),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=d),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool, device=d),
            device=d,
        )

    # -- EnvBase API -------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        raw = self._env.reset()
        false = torch.zeros(1, dtype=torch.bool)
        out = TensorDict(
            {
                "observation": self._observation(raw),
                SUCCESS_KEY: torch.tensor([bool(self._env._check_success())]),
                "done": false.clone(),
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=[],
        )
        return out.to(self.device) if self.device != out.device else out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        raw, reward, _, _ = self._env.step(action)
        success = bool(self._env._check_success())
        terminated = self.terminate_on_success and success
        out = TensorDict(
            {
                "observation": self._observation(raw),
                "reward": torch.tensor([float(reward)], dtype=torch.float32),
                SUCCESS_KEY: torch.tensor([success]),
                "done": torch.tensor([terminated]),
                "terminated": torch.tensor([terminated]),
                "truncated": torch.zeros(1, dtype=torch.bool),
            },
            batch_size=[],
        )
        return out.to(self.device) if self.device != out.device else out

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        # The placement samplers and robot.reset hold a reference to env.rng: reseed it in place.
        self._env.rng.bit_generator.state = np.random.default_rng(int(seed)).bit_generator.state

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()
        super().close(raise_if_closed=raise_if_closed)


def make_robosuite_env(
    task: str,
    *,
    pixels: bool = True,
    image_size: int = 128,
    camera: str = "agentview",
    wrist_camera: str | None = "robot0_eye_in_hand",
    object_state: bool = False,
    horizon: int | None = None,
    max_episode_steps: int | None = None,
    robots: str | Sequence[str] = "Panda",
    controller: str = "OSC_POSE",
    instruction: str | None = None,
    seed: int | None = None,
    device: torch.device | str = "cpu",
    **kwargs,
) -> TransformedEnv:
    """robosuite task with the SUREFlow keys, horizon (``StepCounter``) and instruction.

    Args:
        task: robosuite env name (``"Lift"``, ``"Stack"``, ...).
        pixels: emit agentview / eye-in-hand images.
        image_size: square image size (default 128).
        camera: agent camera (``agentview``; also frontview, birdview, sideview, robot0_robotview).
        wrist_camera: wrist camera (``robot0_eye_in_hand``).
        object_state: emit ``("observation", "object_state")`` (robosuite ``object-state``).
        horizon: episode length (default: Lift 200, Stack 300, others 500); ``max_episode_steps``
            is an alias.
        robots: robot (default Panda).
        controller: arm controller (default OSC_POSE).
        instruction: override the instruction of :data:`ROBOSUITE_INSTRUCTIONS`.
        seed: seed.
        device: output device.
        **kwargs: forwarded to :class:`RobosuiteEnv` / ``robosuite.make``.

    Examples:
        >>> env = make_robosuite_env("Lift", image_size=64, seed=0)
        >>> env.reset()["observation", "image"].shape
        torch.Size([3, 64, 64])
    """
    if horizon is not None and max_episode_steps is not None and horizon != max_episode_steps:
        raise ValueError(f"horizon={horizon} and max_episode_steps={max_episode_steps} disagree.")
    horizon = horizon if horizon is not None else max_episode_steps
    base = RobosuiteEnv(
        task,
        robots=robots,
        controller=controller,
        pixels=pixels,
        image_size=image_size,
        camera=camera,
        wrist_camera=wrist_camera,
        object_state=object_state,
        device=device,
        **kwargs,
    )
    horizon = ROBOSUITE_DEFAULT_HORIZON.get(base.task, 500) if horizon is None else int(horizon)
    if horizon < 1:
        raise ValueError(f"horizon must be a positive int, got {horizon}.")
    if instruction is None:
        instruction = ROBOSUITE_INSTRUCTIONS.get(base.task, f"solve the {base.task} task")
    env = TransformedEnv(
        base,
        Compose(StepCounter(max_steps=horizon), InitTracker(), LanguageInstruction(instruction)),
    )
    if seed is not None:
        env.set_seed(seed)
    return env

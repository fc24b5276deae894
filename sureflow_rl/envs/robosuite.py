"""robosuite (1.5, Panda + OSC_POSE) as a TorchRL env with the SUREFlow key schema.

:class:`RobosuiteEnv` is a :class:`~sureflow_rl.envs.base.SimulatorEnv`: TorchRL has no robosuite
wrapper, and robosuite's own gym wrapper flattens every observation into one vector. Cameras are
rendered by :class:`~sureflow_rl.envs._common.MujocoCameraRenderer` straight from robosuite's
``MjModel`` with the fast settings (robosuite's renderer keeps MSAA, shadows and reflections, and
returns OpenGL bottom-up frames); ``mujoco.Renderer`` frames are already upright. The horizon is
enforced by TorchRL's :class:`~torchrl.envs.StepCounter` (robosuite runs with
``ignore_done=True``).
"""
from __future__ import annotations

import importlib.util
from collections.abc import Sequence

import numpy as np
import torch
from torchrl.envs import TransformedEnv

from sureflow_rl.envs._common import check_task_name
from sureflow_rl.envs.base import SimulatorEnv, check_episode_steps, with_schema_transforms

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
_STATE_DIM = 9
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


class RobosuiteEnv(SimulatorEnv):
    """A robosuite task (Panda, OSC_POSE) as a TorchRL base env.

    No horizon here: see :func:`make_robosuite_env`. Emits ``("observation", "state")`` (float32
    [9]: eef pos, eef quat, gripper qpos), ``("observation", "env_obs")`` (float32: state,
    object-state, joint pos/vel, gripper qvel — what the scripted experts read), optionally
    ``("observation", "object_state")``, and with ``pixels=True`` ``("observation", "image")``
    (agentview) and ``("observation", "wrist_image")`` (robot0_eye_in_hand), uint8 [3, H, W],
    upright. ``"success"`` is ``env._check_success()``. Packing and specs are
    :class:`~sureflow_rl.envs.base.SimulatorEnv`'s.

    Args:
        task: robosuite env name (``"Lift"``, ``"Stack"``, ...).
        robots: robot name(s) (default ``"Panda"``).
        controller: arm controller type (default ``"OSC_POSE"``, delta actions in [-1, 1]).
        camera: agent-view camera (``"agentview"``).
        wrist_camera: wrist camera (``"robot0_eye_in_hand"``), ``None`` for none.
        control_freq: control frequency (Hz).
        reward_shaping: dense reward.
        seed: seed.
        **kwargs: the :class:`~sureflow_rl.envs.base.SimulatorEnv` options (``pixels``,
            ``image_size``, ``camera_orientations``, ``object_state``, ``terminate_on_success``,
            ``render_interval``, ``device``); the others are forwarded to ``robosuite.make``.
    """

    action_dtype = np.float64

    def __init__(
        self,
        task: str,
        *,
        robots: str | Sequence[str] = "Panda",
        controller: str = "OSC_POSE",
        camera: str = "agentview",
        wrist_camera: str | None = "robot0_eye_in_hand",
        control_freq: int = 20,
        reward_shaping: bool = False,
        seed: int | None = None,
        **kwargs,
    ) -> None:
        _require_robosuite()
        import robosuite
        from robosuite.controllers import load_composite_controller_config

        self.task = check_task_name("robosuite", task, list_robosuite_tasks())
        options, suite_kwargs = self.split_options(kwargs)
        super().__init__(camera=camera, wrist_camera=wrist_camera, **options)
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
        raw = self._env.reset()
        self._obj_dim = int(np.asarray(raw.get("object-state", np.zeros(0))).shape[-1])
        # collision meshes (group 0) hidden, as robosuite's own renderer does
        self._start_renderer(
            self._env.sim.model._model, self._env.sim.data._data, hidden_geom_groups=(0,)
        )
        low, _ = self._env.action_spec
        self._init_specs(
            state_dim=_STATE_DIM,
            env_obs_dim=int(self._env_obs(raw).shape[-1]),
            action_dim=int(np.asarray(low).shape[-1]),
            object_state_dim=self._obj_dim,
            seed=seed,
        )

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

    def _vectors(self, raw: dict) -> tuple[torch.Tensor, torch.Tensor]:
        env_obs = torch.from_numpy(self._env_obs(raw))
        return env_obs[:_STATE_DIM].clone(), env_obs

    def _object_state(self, raw: dict, env_obs: torch.Tensor) -> torch.Tensor:
        return env_obs[_STATE_DIM : _STATE_DIM + self._obj_dim].clone()

    def _reset_simulator(self) -> tuple[dict, bool]:
        return self._env.reset(), bool(self._env._check_success())

    def _step_simulator(self, action: np.ndarray) -> tuple[dict, float, bool, bool, bool]:
        raw, reward, _, _ = self._env.step(action)
        # ignore_done=True: robosuite never ends an episode itself
        return raw, reward, False, False, bool(self._env._check_success())

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        # The placement samplers and robot.reset hold a reference to env.rng: reseed it in place.
        self._env.rng.bit_generator.state = np.random.default_rng(int(seed)).bit_generator.state


def make_robosuite_env(
    task: str,
    *,
    horizon: int | None = None,
    max_episode_steps: int | None = None,
    instruction: str | None = None,
    seed: int | None = None,
    **kwargs,
) -> TransformedEnv:
    """robosuite task with the SUREFlow keys, horizon (``StepCounter``) and instruction.

    Args:
        task: robosuite env name (``"Lift"``, ``"Stack"``, ...).
        horizon: episode length (default: Lift 200, Stack 300, others 500); ``max_episode_steps``
            is an alias.
        max_episode_steps: alias of ``horizon``.
        instruction: override the instruction of :data:`ROBOSUITE_INSTRUCTIONS`.
        seed: seed.
        **kwargs: forwarded to :class:`RobosuiteEnv` / ``robosuite.make``: ``pixels`` (default
            True: agentview / eye-in-hand images), ``image_size`` (square, default 128),
            ``camera`` (``agentview``; also frontview, birdview, sideview, robot0_robotview),
            ``wrist_camera`` (``robot0_eye_in_hand``), ``object_state`` (emit
            ``("observation", "object_state")``: robosuite ``object-state``), ``robots``
            (default Panda), ``controller`` (default OSC_POSE), ``render_interval`` (render
            every this many steps from the reset, stale frames in between: for chunk-executing
            policies only, see :class:`~sureflow_rl.envs.base.SimulatorEnv`), ``device``, ...

    Examples:
        >>> env = make_robosuite_env("Lift", image_size=64, seed=0)
        >>> env.reset()["observation", "image"].shape
        torch.Size([3, 64, 64])
    """
    if horizon is not None and max_episode_steps is not None and horizon != max_episode_steps:
        raise ValueError(f"horizon={horizon} and max_episode_steps={max_episode_steps} disagree.")
    horizon = horizon if horizon is not None else max_episode_steps
    base = RobosuiteEnv(task, **kwargs)
    if horizon is None:
        horizon = ROBOSUITE_DEFAULT_HORIZON.get(base.task, 500)
    horizon = check_episode_steps(horizon, "horizon")
    if instruction is None:
        instruction = ROBOSUITE_INSTRUCTIONS.get(base.task, f"solve the {base.task} task")
    return with_schema_transforms(base, instruction, max_steps=horizon, seed=seed)

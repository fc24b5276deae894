"""One base for the simulator envs that emit the SUREFlow observation schema.

:class:`SimulatorEnv` owns what every such env does the same way: the specs, packing one
simulator observation into the schema (camera images uint8 ``[3, H, W]`` at
``("observation", <camera>)``, proprio at ``("observation", "state")``, the full simulator vector
at ``("observation", "env_obs")``, optionally ``("observation", "object_state")``), the reset /
step tensordicts (``"success"``, ``"done"``, ``"terminated"``, ``"truncated"``), ``close`` and,
through :func:`with_schema_transforms`, the transform stack of the factories (``StepCounter``,
``InitTracker``, the language instruction). A subclass supplies the simulator calls, the camera
names and the state vectors.
"""
from __future__ import annotations

import inspect
import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, StepCounter, TransformedEnv
from torchrl.envs.transforms import Transform

from sureflow_rl.envs._common import (
    ACTION_KEY,
    ENV_OBS_KEY,
    IMAGE_KEY,
    OBJECT_STATE_KEY,
    OBSERVATION_KEY,
    STATE_KEY,
    SUCCESS_KEY,
    WRIST_IMAGE_KEY,
    LanguageInstruction,
    MujocoCameraRenderer,
    Orientation,
)


class SimulatorEnv(EnvBase):
    """Base of a single (unbatched) simulator env in the SUREFlow observation schema.

    Emits ``("observation", "state")`` and ``("observation", "env_obs")`` (float32), optionally
    ``("observation", "object_state")`` (float32), with ``pixels=True``
    ``("observation", "image")`` (``camera``) and ``("observation", "wrist_image")``
    (``wrist_camera``, unless ``None``), uint8 ``[3, H, W]``, and ``"success"``, ``"reward"``,
    ``"done"``, ``"terminated"``, ``"truncated"`` (``[1]``). Actions are float32 in ``[-1, 1]``.

    A subclass calls ``super().__init__`` first, then builds its simulator (kept in ``self._env``),
    :meth:`_start_renderer` and :meth:`_init_specs`, and implements:

    * :meth:`_reset_simulator` and :meth:`_step_simulator`: the simulator calls;
    * :meth:`_vectors`: ``(state, env_obs)`` float32 tensors of one raw observation;
    * :meth:`_object_state` when it supports ``object_state=True``;
    * :meth:`~torchrl.envs.EnvBase._set_seed`.

    ``self._renderer`` is ``None`` or any object whose ``render()`` returns
    ``{camera name: uint8 [3, H, W]}`` (:class:`~sureflow_rl.envs._common.MujocoCameraRenderer`)
    and which has a ``close()``.

    Args:
        pixels: render the cameras.
        image_size: square image resolution.
        camera: agent-view camera, written at ``("observation", "image")``.
        wrist_camera: wrist camera, written at ``("observation", "wrist_image")``; ``None`` for
            none.
        camera_orientations: override the automatic upright fix per camera (``"none"`` /
            ``"flipud"`` / ``"rot180"``, see :func:`~sureflow_rl.envs._common.upright_image`).
        object_state: also emit ``("observation", "object_state")``.
        terminate_on_success: set ``terminated`` when the task succeeds.
        render_interval: render the cameras at the reset and at the steps whose count since the
            reset is a multiple of it; the other steps repeat the last rendered frames (same
            shape and dtype). Those frames are **stale**: use it only for a policy that reads the
            images every ``render_interval`` steps from the reset (chunked open-loop execution,
            e.g. a ``MultiStepActorWrapper`` re-planning every ``render_interval`` actions),
            never for videos or a policy that reads images at every step. Physics, state
            vectors, rewards and success do not depend on it. Default 1: every step.
        device: device of the output tensordicts.

    Examples:
        >>> import numpy as np, torch
        >>> class Drift(SimulatorEnv):
        ...     # a point that moves by the action; reward = -distance to the origin
        ...     def __init__(self):
        ...         super().__init__(pixels=False)
        ...         self._pos = np.zeros(2, dtype=np.float32)
        ...         self._init_specs(state_dim=2, env_obs_dim=2, action_dim=2)
        ...     def _reset_simulator(self):
        ...         self._pos[:] = 0
        ...         return self._pos.copy(), False
        ...     def _step_simulator(self, action):
        ...         self._pos += action
        ...         return self._pos.copy(), -float(np.linalg.norm(self._pos)), False, False, False
        ...     def _vectors(self, raw):
        ...         t = torch.from_numpy(raw)
        ...         return t.clone(), t
        ...     def _set_seed(self, seed):
        ...         pass
        ...     def _close_simulator(self):
        ...         pass
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = Drift()
        >>> check_env_specs(env)
        >>> env.rollout(3)["next", "observation", "state"].shape
        torch.Size([3, 2])
    """

    #: numpy dtype of the action handed to :meth:`_step_simulator`.
    action_dtype: type = np.float32

    def __init__(
        self,
        *,
        pixels: bool = True,
        image_size: int = 128,
        camera: str | None = None,
        wrist_camera: str | None = None,
        camera_orientations: dict[str, Orientation] | None = None,
        object_state: bool = False,
        terminate_on_success: bool = False,
        render_interval: int = 1,
        device: torch.device | str = "cpu",
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([]))
        self.render_interval = check_render_interval(render_interval)
        self.pixels = bool(pixels)
        self.image_size = int(image_size)
        self.camera = camera
        self.wrist_camera = wrist_camera
        self.camera_orientations = camera_orientations
        self.object_state = bool(object_state)
        self.terminate_on_success = bool(terminate_on_success)
        self._renderer = None
        self._steps_since_reset = 0
        self._frames: dict[str, torch.Tensor] | None = None  # the last rendered frames

    @staticmethod
    def split_options(kwargs: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        """Splits keyword arguments into the base's options and the others.

        Examples:
            >>> SimulatorEnv.split_options({"pixels": False, "control_freq": 20})
            ({'pixels': False}, {'control_freq': 20})
        """
        names = set(inspect.signature(SimulatorEnv.__init__).parameters) - {"self"}
        options = {k: v for k, v in kwargs.items() if k in names}
        return options, {k: v for k, v in kwargs.items() if k not in options}

    @property
    def image_cameras(self) -> dict[tuple[str, str], str]:
        """``{image key: camera name}`` of the rendered cameras (empty when ``pixels=False``)."""
        if not self.pixels:
            return {}
        cams = {IMAGE_KEY: self.camera}
        if self.wrist_camera is not None:
            cams[WRIST_IMAGE_KEY] = self.wrist_camera
        return cams

    # -- for the subclass' __init__ ----------------------------------------------------------------
    def _start_renderer(self, model, data, hidden_geom_groups: Sequence[int] = ()) -> None:
        """Renders :attr:`image_cameras` of a MuJoCo ``model`` / ``data`` (nothing if no pixels)."""
        if self.pixels:
            self._renderer = MujocoCameraRenderer(
                model,
                data,
                list(self.image_cameras.values()),
                self.image_size,
                orientations=self.camera_orientations,
                hidden_geom_groups=hidden_geom_groups,
            )

    def _init_specs(
        self,
        *,
        state_dim: int,
        env_obs_dim: int,
        action_dim: int,
        object_state_dim: int | None = None,
        seed: int | None = None,
    ) -> None:
        """Builds the specs, then seeds the env when ``seed`` is given.

        Args:
            state_dim: size of ``("observation", "state")``.
            env_obs_dim: size of ``("observation", "env_obs")``.
            action_dim: size of the action, bounded in ``[-1, 1]``.
            object_state_dim: size of ``("observation", "object_state")`` (with
                ``object_state=True``).
            seed: seed passed to :meth:`set_seed`.
        """
        d = self.device

        def vector(dim: int) -> Unbounded:
            return Unbounded(shape=(int(dim),), dtype=torch.float32, device=d)

        def flag() -> Categorical:
            return Categorical(2, shape=(1,), dtype=torch.bool, device=d)

        spec = Composite({OBSERVATION_KEY: Composite(device=d), SUCCESS_KEY: flag()}, device=d)
        spec[STATE_KEY] = vector(state_dim)
        spec[ENV_OBS_KEY] = vector(env_obs_dim)
        if self.object_state:
            if object_state_dim is None:
                raise ValueError(f"{type(self).__name__} has no object state.")
            spec[OBJECT_STATE_KEY] = vector(object_state_dim)
        for key in self.image_cameras:
            spec[key] = Bounded(
                low=0, high=255, shape=(3, self.image_size, self.image_size), dtype=torch.uint8,
                device=d,
            )
        self.observation_spec = spec
        self.action_spec = Bounded(
            low=-1.0, high=1.0, shape=(int(action_dim),), dtype=torch.float32, device=d
        )
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=d)
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), device=d)
        if seed is not None:
            self.set_seed(seed)

    # -- what a subclass supplies ------------------------------------------------------------------
    def _reset_simulator(self) -> tuple[Any, bool]:
        """Resets the simulator: ``(raw observation, success)``."""
        raise NotImplementedError

    def _step_simulator(self, action: np.ndarray) -> tuple[Any, float, bool, bool, bool]:
        """Steps the simulator: ``(raw observation, reward, terminated, truncated, success)``."""
        raise NotImplementedError

    def _vectors(self, raw) -> tuple[torch.Tensor, torch.Tensor]:
        """``(state, env_obs)``, float32 CPU tensors of one raw observation."""
        raise NotImplementedError

    def _object_state(self, raw, env_obs: torch.Tensor) -> torch.Tensor:
        """The privileged object state (float32), read when ``object_state=True``."""
        raise NotImplementedError

    def _close_simulator(self) -> None:
        """Frees the simulator (default: ``self._env.close()``)."""
        self._env.close()

    # -- packing -----------------------------------------------------------------------------------
    def _observation(self, raw) -> TensorDict:
        """The schema tensordict (``"observation"`` entry) of one raw observation."""
        state, env_obs = self._vectors(raw)
        obs = {STATE_KEY: state, ENV_OBS_KEY: env_obs}
        if self.object_state:
            obs[OBJECT_STATE_KEY] = self._object_state(raw, env_obs)
        if self._renderer is not None:
            # Rendering is most of a pixel step: skip it at the steps a chunked policy does not
            # read (render_interval), repeating the last frames there
            if self._frames is None or self._steps_since_reset % self.render_interval == 0:
                self._frames = self._renderer.render()
            for key, cam in self.image_cameras.items():
                # copies when frames repeat: editing one step's image leaves the other steps alone
                frame = self._frames[cam]
                obs[key] = frame if self.render_interval == 1 else frame.clone()
        return TensorDict(obs, batch_size=[])

    def _pack(self, raw, entries: dict[str, torch.Tensor]) -> TensorDictBase:
        out = self._observation(raw).update(entries)
        return out.to(self.device) if self.device != out.device else out

    # -- EnvBase API -------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        raw, success = self._reset_simulator()
        self._steps_since_reset = 0
        false = torch.zeros(1, dtype=torch.bool)
        return self._pack(
            raw,
            {
                SUCCESS_KEY: torch.tensor([bool(success)]),
                "done": false.clone(),
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(ACTION_KEY).detach().cpu().numpy().astype(self.action_dtype)
        raw, reward, terminated, truncated, success = self._step_simulator(action)
        self._steps_since_reset += 1
        success = bool(success)
        terminated = bool(terminated) or (self.terminate_on_success and success)
        truncated = bool(truncated)
        return self._pack(
            raw,
            {
                "reward": torch.tensor([float(reward)], dtype=torch.float32),
                SUCCESS_KEY: torch.tensor([success]),
                "done": torch.tensor([terminated or truncated]),
                "terminated": torch.tensor([terminated]),
                "truncated": torch.tensor([truncated]),
            },
        )

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._close_simulator()
        super().close(raise_if_closed=raise_if_closed)


def check_episode_steps(value: int, name: str = "max_episode_steps") -> int:
    """``int(value)``, raising a ``ValueError`` unless it is a positive int.

    Examples:
        >>> check_episode_steps(500)
        500
    """
    if value is None or int(value) < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}.")
    return int(value)


def check_render_interval(value: int) -> int:
    """``value``, raising a ``ValueError`` naming ``render_interval`` unless it is an int >= 1.

    Examples:
        >>> check_render_interval(10)
        10
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"render_interval must be an int >= 1, got {value!r}.")
    return int(value)


def with_schema_transforms(
    base: EnvBase,
    instruction: str,
    *,
    max_steps: int | None = None,
    seed: int | None = None,
    before: Sequence[Transform] = (),
    after: Sequence[Transform] = (),
) -> TransformedEnv:
    """Wraps ``base`` in the transform stack of the env factories, then seeds it.

    The stack is ``before``, :class:`~torchrl.envs.StepCounter` (``truncated`` after
    ``max_steps``; ``None`` counts steps only), :class:`~torchrl.envs.InitTracker`,
    :class:`~sureflow_rl.envs._common.LanguageInstruction` (``instruction``), ``after``.

    Args:
        base: the base env.
        instruction: the language instruction.
        max_steps: episode length.
        seed: seed passed to ``set_seed`` when given.
        before: transforms applied before the stack (closest to ``base``).
        after: transforms applied after it.

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> env = with_schema_transforms(GymEnv("Pendulum-v1"), "swing up", max_steps=4, seed=0)
        >>> td = env.rollout(10)
        >>> td.shape, td[0]["language_instruction"]
        (torch.Size([4]), 'swing up')
    """
    transforms = [
        *before,
        StepCounter(max_steps=max_steps),
        InitTracker(),
        LanguageInstruction(instruction),
        *after,
    ]
    env = TransformedEnv(base, Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env

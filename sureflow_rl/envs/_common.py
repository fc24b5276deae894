"""Shared helpers of the simulator envs.

Key schema, fast MuJoCo rendering, image orientation, task lookup and the language-instruction
transform. The base class of the simulator envs is :class:`sureflow_rl.envs.base.SimulatorEnv`;
everything simulator-specific lives in :mod:`sureflow_rl.envs.metaworld`,
:mod:`sureflow_rl.envs.robosuite` and :mod:`sureflow_rl.envs.dm_control`.
"""
from __future__ import annotations

import atexit
import contextlib
import difflib
import os
import weakref
from collections.abc import Iterator, Sequence
from typing import Literal

# MuJoCo reads MUJOCO_GL when it is first imported: set a headless default before anything
# imports it.
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch
from tensordict import NonTensorData, TensorDictBase
from torchrl.data import Composite, NonTensor
from torchrl.data.vla import ACTION_KEY, IMAGE_KEY, INSTRUCTION_KEY, OBSERVATION_KEY, STATE_KEY
from torchrl.envs.transforms import Transform

# TorchRL VLA key schema (docs/CONTRIBUTING.md): torchrl.data.vla names the keys it defines; the
# others sit next to them under "observation".
WRIST_IMAGE_KEY = (OBSERVATION_KEY, "wrist_image")
OBJECT_STATE_KEY = (OBSERVATION_KEY, "object_state")
ENV_OBS_KEY = (OBSERVATION_KEY, "env_obs")
LANGUAGE_KEY = INSTRUCTION_KEY
SUCCESS_KEY = "success"
#: int64 scalar: the suite init state the episode started from (LIBERO), ``-1`` for none (a
#: sampled placement); the evaluation harnesses record it per episode when an env emits it.
INIT_STATE_INDEX_KEY = "init_state_index"

#: How a raw rendered frame must be re-oriented to be upright.
#: ``"none"``: already upright; ``"flipud"``: bottom-up row order (OpenGL buffers, robosuite's own
#: camera observations); ``"rot180"``: the camera itself is rolled by 180 degrees (Meta-World
#: ``corner*``: their "up" axis points to the floor), so both axes must be flipped — a vertical
#: flip alone would mirror the scene left/right.
Orientation = Literal["none", "flipud", "rot180"]


def upright_image(image: np.ndarray, orientation: Orientation) -> np.ndarray:
    """Re-orients an ``[H, W, C]`` frame so that it is upright.

    Args:
        image: the frame, ``[H, W, C]``.
        orientation: one of ``"none"``, ``"flipud"``, ``"rot180"`` (see :data:`Orientation`).

    Examples:
        >>> import numpy as np
        >>> img = np.arange(4).reshape(2, 2, 1)
        >>> upright_image(img, "rot180")[..., 0].tolist()
        [[3, 2], [1, 0]]
    """
    if orientation == "none":
        return image
    if orientation == "flipud":
        return image[::-1]
    if orientation == "rot180":
        return image[::-1, ::-1]
    raise ValueError(f"orientation must be one of 'none', 'flipud', 'rot180', got {orientation!r}.")


def camera_orientation(model, data, camera: str) -> Orientation:
    """Tells from a camera's pose whether its frames come out upside down.

    A MuJoCo camera's image "up" direction is the second column of ``data.cam_xmat``; when it
    points downwards (negative world z) the camera is rolled over and its frames need a 180 degree
    rotation.

    Args:
        model: the ``mujoco.MjModel``.
        data: the ``mujoco.MjData`` (after ``mj_forward``).
        camera: the camera name.
    """
    import mujoco

    cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam_id < 0:
        raise KeyError(f"Camera {camera!r} not in the model; available: {camera_names(model)}.")
    up = np.asarray(data.cam_xmat[cam_id]).reshape(3, 3)[:, 1]
    return "rot180" if up[2] < 0 else "none"


def camera_names(model) -> list[str]:
    """Names of all the cameras of a ``mujoco.MjModel``."""
    return [model.camera(i).name for i in range(model.ncam)]


def apply_fast_render_settings(model, height: int | None = None, width: int | None = None) -> None:
    """Model-level fast CPU render settings (CONTRIBUTING.md: no MSAA, no shadows, no reflections).

    ``offsamples = 0`` turns the 4x multisampled offscreen buffer off (it must be set before the
    rendering context is created); the light / material edits are the model-level equivalent of the
    shadow and reflection scene flags for renderers whose scene we do not own (dm_control).

    Args:
        model: the ``mujoco.MjModel`` to modify in place.
        height: grow the offscreen buffer to at least this height.
        width: grow the offscreen buffer to at least this width.
    """
    model.vis.quality.offsamples = 0
    if height is not None:
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(height))
    if width is not None:
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(width))


def disable_shadows_and_reflections(model) -> None:
    """Turns shadows and reflections off in the model itself (for renderers we cannot configure)."""
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0.0


def _make_mujoco_renderer(model, height: int, width: int):
    """``mujoco.Renderer`` on the GL backend named by ``MUJOCO_GL`` (default ``egl``).

    MuJoCo picks its GL backend once, when it is first imported; when that happened before this
    module set ``MUJOCO_GL=egl`` (torchrl imports mujoco), it falls back to GLFW, which needs an X
    display. We then build the renderer on an EGL context instead (MuJoCo offers no argument for
    that).
    """
    import mujoco
    from mujoco import gl_context

    wanted = os.environ.get("MUJOCO_GL", "egl").lower().strip()
    current = getattr(gl_context.GLContext, "__module__", "") or ""
    if wanted in ("egl", "osmesa") and not current.endswith(wanted):
        if wanted == "egl":
            from mujoco.egl import GLContext
        else:
            from mujoco.osmesa import GLContext
        original = gl_context.GLContext
        gl_context.GLContext = GLContext
        try:
            return mujoco.Renderer(model, height=height, width=width)
        finally:
            gl_context.GLContext = original
    return mujoco.Renderer(model, height=height, width=width)


class MujocoCameraRenderer:
    """Renders a few named MuJoCo cameras with the fast settings.

    Frames come out as upright uint8 ``[3, H, W]`` tensors. We wrap :class:`mujoco.Renderer` by
    hand because neither Meta-World nor robosuite let us render two cameras at a chosen resolution
    with shadows, reflections and MSAA off.

    Args:
        model: the ``mujoco.MjModel``.
        data: the ``mujoco.MjData``.
        cameras: camera names to render.
        height: image height.
        width: image width (defaults to ``height``).
        orientations: per-camera orientation fix (see :func:`upright_image`); by default it is
            read from the camera pose with :func:`camera_orientation`.
        hidden_geom_groups: geom groups not to draw (robosuite: ``(0,)``, its collision meshes,
            hidden by robosuite's own renderer too; also ~1.5x faster).

    Examples:
        >>> import mujoco
        >>> m = mujoco.MjModel.from_xml_string(
        ...     "<mujoco><worldbody><camera name='c' pos='0 0 1'/><geom size='1 1 .1' type='box'/>"
        ...     "</worldbody></mujoco>")
        >>> d = mujoco.MjData(m); mujoco.mj_forward(m, d)
        >>> r = MujocoCameraRenderer(m, d, ["c"], 32)
        >>> r.render()["c"].shape
        torch.Size([3, 32, 32])
    """

    def __init__(
        self,
        model,
        data,
        cameras: Sequence[str],
        height: int,
        width: int | None = None,
        orientations: dict[str, Orientation] | None = None,
        hidden_geom_groups: Sequence[int] = (),
    ) -> None:
        import mujoco

        width = height if width is None else width
        self.model = model
        self.data = data
        self.cameras = list(cameras)
        available = camera_names(model)
        for cam in self.cameras:
            if cam not in available:
                raise KeyError(f"Camera {cam!r} not in the model; available: {available}.")
        apply_fast_render_settings(model, height, width)
        self._renderer = _make_mujoco_renderer(model, height, width)
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._option = mujoco.MjvOption()
        for group in hidden_geom_groups:
            if not 0 <= int(group) < len(self._option.geomgroup):
                raise ValueError(f"hidden_geom_groups entries must be in [0, 6), got {group}.")
            self._option.geomgroup[int(group)] = 0
        # Free the GL context before interpreter teardown (EGL errors out when it is freed
        # afterwards).
        atexit.register(_close_weak, weakref.ref(self))
        mujoco.mj_forward(model, data)
        orientations = dict(orientations or {})
        self.orientations = {
            cam: orientations.get(cam, camera_orientation(model, data, cam)) for cam in self.cameras
        }

    def render(self) -> dict[str, torch.Tensor]:
        """Renders every camera of the current ``data``: ``{camera: uint8 [3, H, W]}``."""
        out = {}
        for cam in self.cameras:
            self._renderer.update_scene(self.data, camera=cam, scene_option=self._option)
            frame = upright_image(self._renderer.render(), self.orientations[cam])
            out[cam] = torch.from_numpy(np.ascontiguousarray(frame.transpose(2, 0, 1)))
        return out

    def close(self) -> None:
        """Frees the GL context."""
        renderer = getattr(self, "_renderer", None)
        if renderer is not None:
            renderer.close()
            self._renderer = None


def _close_weak(ref) -> None:
    obj = ref()
    if obj is not None:
        obj.close()


@contextlib.contextmanager
def keep_thread_count() -> Iterator[None]:
    """Restores torch's intra-op thread count on exit.

    TorchRL's ``SerialEnv`` / ``ParallelEnv`` change the parent's thread count: ``ParallelEnv``
    sets it to ``max(1, n - workers)`` when it starts its workers, and both set it to
    ``min(n at torchrl import, n + workers)`` when they close. Without this, a process that asked
    for 1 thread evaluates with 2 after its first evaluation closed its envs, and its
    floating-point reductions (hence its statistics and weights) change with it.

    Examples:
        >>> before = torch.get_num_threads()
        >>> with keep_thread_count():
        ...     torch.set_num_threads(before + 1)
        >>> torch.get_num_threads() == before
        True
    """
    threads = torch.get_num_threads()
    try:
        yield
    finally:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)


def check_task_name(simulator: str, task: str, valid: Sequence[str]) -> str:
    """Raises a ``ValueError`` naming close matches when ``task`` is not one of ``valid``.

    Examples:
        >>> check_task_name("metaworld", "push-v3", ["push-v3", "reach-v3"])
        'push-v3'
    """
    if task in valid:
        return task
    close = difflib.get_close_matches(task, list(valid), n=5, cutoff=0.5)
    hint = f" Did you mean one of {close}?" if close else ""
    raise ValueError(
        f"Unknown {simulator} task {task!r}.{hint} Valid tasks: {sorted(valid)}."
    )


class LanguageInstruction(Transform):
    """Writes a constant natural-language instruction at reset and at every step.

    The instruction is a ``NonTensorData`` str. TorchRL has no transform that adds a constant
    non-tensor entry, hence this small one.

    Args:
        instruction: the instruction string.
        out_key: where to write it (default ``"language_instruction"``).

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), LanguageInstruction("swing up"))
        >>> env.reset()["language_instruction"]
        'swing up'
    """

    def __init__(self, instruction: str, out_key=LANGUAGE_KEY) -> None:
        if not isinstance(instruction, str) or not instruction:
            raise ValueError(f"instruction must be a non-empty str, got {instruction!r}.")
        super().__init__(in_keys=[], out_keys=[out_key])
        self.instruction = instruction

    def _write(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(
            self.out_keys[0],
            NonTensorData(
                self.instruction, batch_size=tensordict.batch_size, device=tensordict.device
            ),
        )
        return tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._write(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.out_keys[0]] = NonTensor(
            shape=observation_spec.shape,
            device=observation_spec.device,
            example_data=self.instruction,
        )
        return observation_spec


__all__ = [
    "ACTION_KEY",
    "ENV_OBS_KEY",
    "IMAGE_KEY",
    "INSTRUCTION_KEY",
    "LANGUAGE_KEY",
    "OBJECT_STATE_KEY",
    "OBSERVATION_KEY",
    "STATE_KEY",
    "SUCCESS_KEY",
    "WRIST_IMAGE_KEY",
    "LanguageInstruction",
    "MujocoCameraRenderer",
    "Orientation",
    "apply_fast_render_settings",
    "camera_names",
    "camera_orientation",
    "check_task_name",
    "disable_shadows_and_reflections",
    "keep_thread_count",
    "upright_image",
]

"""dm_control suite tasks through TorchRL's ``DMControlWrapper`` with the SUREFlow key schema.

Pipeline (TorchRL transforms): ``DoubleToFloat`` → ``CatTensors`` (the observation dict,
flattened, into ``("observation", "env_obs")`` and ``("observation", "state")``) →
``PermuteTransform`` + ``RenameTransform`` (``"pixels"`` [H, W, 3] → ``("observation", "image")``
uint8 [3, H, W]) → ``StepCounter`` / ``InitTracker`` →
:class:`~sureflow_rl.envs._common.LanguageInstruction` (the stack of
:func:`~sureflow_rl.envs.base.with_schema_transforms`, shared with the other envs) →
:class:`RewardThresholdSuccess`.

dm_control has no wrist camera (the SUREFlow wrist branch must be disabled), and suite tasks define
no success: ``"success"`` is False unless ``success_threshold`` is given (success = ``reward >=
success_threshold``, e.g. 1.0 for the sparse ``reacher``/``ball_in_cup`` rewards). The
``dm_control.manipulation`` (composer, Jaco arm) tasks load offline, but TorchRL's
``DMControlWrapper`` only accepts ``dm_control.rl.control.Environment``; they are not exposed
here.
"""
from __future__ import annotations

import importlib.util

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import (
    CatTensors,
    DoubleToFloat,
    PermuteTransform,
    RenameTransform,
    TransformedEnv,
)
from torchrl.envs.transforms import Transform

from sureflow_rl.envs._common import (
    ENV_OBS_KEY,
    IMAGE_KEY,
    STATE_KEY,
    SUCCESS_KEY,
    apply_fast_render_settings,
    check_task_name,
    disable_shadows_and_reflections,
)
from sureflow_rl.envs.base import check_episode_steps, with_schema_transforms

_has_dm_control = importlib.util.find_spec("dm_control") is not None

#: Instructions for the dm_control suite domains (the suite has no language; these describe the
#: goal).
DM_CONTROL_INSTRUCTIONS: dict[str, str] = {
    "acrobot": "swing the acrobot up and balance it",
    "ball_in_cup": "swing the ball into the cup",
    "cartpole": "swing the pole up and balance it on the cart",
    "cheetah": "run forward",
    "dog": "make the dog move",
    "finger": "spin the body with the finger",
    "fish": "swim the fish to the target",
    "hopper": "hop forward",
    "humanoid": "make the humanoid move",
    "humanoid_CMU": "make the humanoid move",
    "lqr": "bring the system to the origin",
    "manipulator": "bring the object to the target",
    "pendulum": "swing the pendulum up and balance it",
    "point_mass": "move the point mass to the target",
    "quadruped": "make the quadruped move",
    "reacher": "reach the target with the arm",
    "stacker": "stack the boxes",
    "swimmer": "swim to the target",
    "walker": "make the walker move",
}
_TASK_INSTRUCTIONS = {
    ("cartpole", "balance"): "balance the pole on the cart",
    ("cartpole", "balance_sparse"): "balance the pole on the cart",
    ("finger", "turn_easy"): "turn the body to the target with the finger",
    ("finger", "turn_hard"): "turn the body to the target with the finger",
    ("walker", "stand"): "stand up",
    ("walker", "walk"): "walk forward",
    ("walker", "run"): "run forward",
    ("hopper", "stand"): "stand up",
    ("humanoid", "stand"): "stand up",
    ("humanoid", "walk"): "walk forward",
    ("humanoid", "run"): "run forward",
    ("quadruped", "walk"): "walk forward",
    ("quadruped", "run"): "run forward",
    ("quadruped", "escape"): "escape from the terrain",
    ("quadruped", "fetch"): "fetch the ball",
    ("manipulator", "bring_ball"): "bring the ball to the target",
    ("manipulator", "insert_ball"): "insert the ball into the basket",
    ("manipulator", "insert_peg"): "insert the peg into the hole",
    ("manipulator", "bring_peg"): "bring the peg to the target",
}


def _require_dm_control() -> None:
    if not _has_dm_control:
        raise ImportError(
            "dm_control is not installed: `pip install sureflow_rl[sim]` (dm-control>=1.0.20)."
        )


def list_dm_control_tasks() -> list[str]:
    """``"domain-task"`` names of every dm_control suite task.

    For example ``cartpole-swingup``, ``reacher-easy``, ...
    """
    _require_dm_control()
    from dm_control import suite

    return sorted(f"{d}-{t}" for d, t in suite.ALL_TASKS)


def _split_task(task: str) -> tuple[str, str]:
    valid = list_dm_control_tasks()
    name = task.replace("/", "-")
    if name not in valid:
        # domain names contain "_" but never "-": accept "cartpole_swingup"-style names too.
        for cand in valid:
            if cand.replace("-", "_") == name:
                name = cand
                break
    name = check_task_name("dm_control", name, valid)
    domain, task_name = name.split("-", 1)
    return domain, task_name


class RewardThresholdSuccess(Transform):
    """Writes ``"success"`` (bool [1]): ``reward >= threshold``.

    ``"success"`` is always False when ``threshold`` is None.

    dm_control suite tasks define no success signal; TorchRL's ``SuccessReward`` goes the other way
    (success → reward), hence this transform.

    Args:
        threshold: reward threshold, or ``None`` for "never successful".
        in_key: reward key.
        out_key: success key.
    """

    def __init__(
        self, threshold: float | None = None, in_key="reward", out_key=SUCCESS_KEY
    ) -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.threshold = None if threshold is None else float(threshold)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        tensordict_reset.set(
            self.out_keys[0],
            torch.zeros(
                (*tensordict_reset.batch_size, 1),
                dtype=torch.bool,
                device=tensordict_reset.device,
            ),
        )
        return tensordict_reset

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward = next_tensordict.get(self.in_keys[0])
        if self.threshold is None:
            success = torch.zeros_like(reward, dtype=torch.bool)
        else:
            success = reward >= self.threshold
        next_tensordict.set(self.out_keys[0], success.reshape(*next_tensordict.batch_size, 1))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.out_keys[0]] = Categorical(
            2, shape=(*observation_spec.shape, 1), dtype=torch.bool, device=observation_spec.device
        )
        return observation_spec

    def transform_reward_spec(self, reward_spec):
        return reward_spec


def make_dm_control_env(
    task: str,
    *,
    pixels: bool = True,
    image_size: int = 128,
    camera: int | str = 0,
    max_episode_steps: int | None = None,
    frame_skip: int = 1,
    success_threshold: float | None = None,
    instruction: str | None = None,
    seed: int | None = None,
    device: torch.device | str = "cpu",
    **task_kwargs,
) -> TransformedEnv:
    """A dm_control suite task with the SUREFlow keys.

    Args:
        task: ``"domain-task"`` (``"cartpole-swingup"``, ``"reacher-easy"``, see
            :func:`list_dm_control_tasks`).
        pixels: render ``("observation", "image")`` (uint8 [3, H, W]); no wrist camera exists.
        image_size: square image size (default 128).
        camera: dm_control camera id or name (default 0).
        max_episode_steps: episode length (default: the suite's own time limit, 1000 steps for
            most).
        frame_skip: action repeat (TorchRL ``frame_skip``).
        success_threshold: success = ``reward >= success_threshold``; ``None``: never successful.
        instruction: override the domain's instruction.
        seed: seed (``env.set_seed`` reseeds the task RNG).
        device: output device.
        **task_kwargs: forwarded to ``suite.load(..., task_kwargs=...)``.

    Examples:
        >>> env = make_dm_control_env("cartpole-swingup", image_size=64, seed=0)
        >>> td = env.reset()
        >>> td["observation", "image"].shape, td["observation", "state"].shape
        (torch.Size([3, 64, 64]), torch.Size([5]))
    """
    _require_dm_control()
    from dm_control import suite
    from dm_control.suite.wrappers import pixels as dm_pixels
    from torchrl.envs import DMControlWrapper

    domain, task_name = _split_task(task)
    task_kwargs = dict(task_kwargs)
    task_kwargs.setdefault("random", seed)
    dm_env = suite.load(domain, task_name, task_kwargs=task_kwargs)
    obs_keys = list(dm_env.observation_spec().keys())
    if pixels:
        # The render context is created at the first render (pixels.Wrapper renders once to build
        # its spec): set the fast settings on the model before that. dm_control owns its MjvScene,
        # so shadows and reflections are switched off in the model itself.
        model = dm_env.physics.model
        apply_fast_render_settings(model, image_size, image_size)
        disable_shadows_and_reflections(model)
        dm_env = dm_pixels.Wrapper(
            dm_env,
            pixels_only=False,
            render_kwargs={
                "height": int(image_size),
                "width": int(image_size),
                "camera_id": camera,
            },
        )
    base = DMControlWrapper(dm_env, frame_skip=frame_skip, device=device)
    transforms = [
        DoubleToFloat(),
        CatTensors(in_keys=obs_keys, out_key=ENV_OBS_KEY, del_keys=False),
        CatTensors(in_keys=obs_keys, out_key=STATE_KEY, del_keys=True),
    ]
    if pixels:
        transforms += [
            PermuteTransform(dims=[-1, -3, -2], in_keys=["pixels"], out_keys=["pixels"]),
            RenameTransform(in_keys=["pixels"], out_keys=[IMAGE_KEY]),
        ]
    if max_episode_steps is not None:
        max_episode_steps = check_episode_steps(max_episode_steps)
    if instruction is None:
        instruction = _TASK_INSTRUCTIONS.get(
            (domain, task_name), DM_CONTROL_INSTRUCTIONS.get(domain)
        )
        instruction = instruction or f"solve {domain} {task_name}"
    return with_schema_transforms(
        base,
        instruction,
        max_steps=max_episode_steps,
        seed=seed,
        before=transforms,
        after=[RewardThresholdSuccess(success_threshold)],
    )


__all__ = [
    "DM_CONTROL_INSTRUCTIONS",
    "RewardThresholdSuccess",
    "list_dm_control_tasks",
    "make_dm_control_env",
]

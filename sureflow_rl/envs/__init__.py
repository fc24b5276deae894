"""Simulator envs with the SUREFlow / TorchRL VLA key schema.

One factory, :func:`make_env`, for every simulator (Meta-World, robosuite, dm_control, LIBERO).
Meta-World and robosuite envs are :class:`~sureflow_rl.envs.base.SimulatorEnv` subclasses.
See ``docs/envs.md`` for keys, cameras, options and measured speeds.
"""
from __future__ import annotations

from torchrl.envs import EnvBase

from sureflow_rl.envs._common import (
    ENV_OBS_KEY,
    IMAGE_KEY,
    INIT_STATE_INDEX_KEY,
    LANGUAGE_KEY,
    OBJECT_STATE_KEY,
    STATE_KEY,
    SUCCESS_KEY,
    WRIST_IMAGE_KEY,
    LanguageInstruction,
)
from sureflow_rl.envs.base import SimulatorEnv, with_schema_transforms
from sureflow_rl.envs.metaworld import (
    METAWORLD_GROUPS,
    METAWORLD_INSTRUCTIONS,
    METAWORLD_TASKS,
    MetaWorldEnv,
    make_metaworld_env,
)

SIMULATORS = ("metaworld", "robosuite", "dm_control", "libero")

_ALIASES = {
    "metaworld": "metaworld",
    "meta-world": "metaworld",
    "meta_world": "metaworld",
    "robosuite": "robosuite",
    "dm_control": "dm_control",
    "dmc": "dm_control",
    "dm-control": "dm_control",
    "libero": "libero",
}


def _canonical_simulator(simulator: str) -> str:
    key = str(simulator).lower()
    if key not in _ALIASES:
        raise ValueError(f"Unknown simulator {simulator!r}; valid simulators: {list(SIMULATORS)}.")
    return _ALIASES[key]


def make_env(simulator: str, task: str, **options) -> EnvBase:
    """Builds a TorchRL env for ``task`` in ``simulator`` with the SUREFlow keys.

    Args:
        simulator: ``"metaworld"``, ``"robosuite"``, ``"dm_control"`` or ``"libero"``.
        task: the task name (``"push-v3"``, ``"Lift"``, ``"cartpole-swingup"``, ...).
        **options: simulator options (``pixels``, ``image_size``, ``max_episode_steps``,
            ``seed``, ...): see :func:`~sureflow_rl.envs.metaworld.make_metaworld_env`,
            :func:`~sureflow_rl.envs.robosuite.make_robosuite_env`,
            :func:`~sureflow_rl.envs.dm_control.make_dm_control_env`.

    Examples:
        >>> env = make_env("metaworld", "push-v3", pixels=False, seed=0)
        >>> env.rollout(2)["next", "observation", "state"].shape
        torch.Size([2, 4])
    """
    sim = _canonical_simulator(simulator)
    if sim == "metaworld":
        return make_metaworld_env(task, **options)
    if sim == "robosuite":
        from sureflow_rl.envs.robosuite import make_robosuite_env

        return make_robosuite_env(task, **options)
    if sim == "dm_control":
        from sureflow_rl.envs.dm_control import make_dm_control_env

        return make_dm_control_env(task, **options)
    # LIBERO lives in its own virtual environment (robosuite 1.4): imported only when asked for.
    from sureflow_rl.envs.libero import make_libero_env

    if "pixels" in options:
        # the other simulators' switch for images: LIBERO always has its image keys, pixels=False
        # renders nothing into them (render_images=False)
        pixels = bool(options.pop("pixels"))
        if "render_images" in options and bool(options["render_images"]) != pixels:
            raise ValueError(
                f"make_env('libero'): pixels={pixels} contradicts "
                f"render_images={options['render_images']}."
            )
        options["render_images"] = pixels
    return make_libero_env(task, **options)


def list_tasks(simulator: str, group: str | None = None) -> list[str]:
    """Task names of a simulator.

    ``group`` selects a Meta-World difficulty group (:data:`METAWORLD_GROUPS`) or a LIBERO suite
    (``"libero_spatial"``, ...); robosuite and dm_control have no groups.

    Examples:
        >>> len(list_tasks("metaworld")), len(list_tasks("metaworld", "hard"))
        (50, 6)
    """
    sim = _canonical_simulator(simulator)
    if sim == "metaworld":
        from sureflow_rl.envs.metaworld import list_metaworld_tasks

        return list_metaworld_tasks(group)
    if sim == "libero":
        from sureflow_rl.envs.libero import list_libero_tasks

        return list_libero_tasks() if group is None else list_libero_tasks(group)
    if group is not None:
        raise ValueError(
            f"Task groups exist for Meta-World and LIBERO only, got group={group!r} for {sim}."
        )
    if sim == "robosuite":
        from sureflow_rl.envs.robosuite import list_robosuite_tasks

        return list_robosuite_tasks()
    from sureflow_rl.envs.dm_control import list_dm_control_tasks

    return list_dm_control_tasks()


__all__ = [
    "ENV_OBS_KEY",
    "IMAGE_KEY",
    "INIT_STATE_INDEX_KEY",
    "LANGUAGE_KEY",
    "OBJECT_STATE_KEY",
    "STATE_KEY",
    "SUCCESS_KEY",
    "WRIST_IMAGE_KEY",
    "LanguageInstruction",
    "METAWORLD_GROUPS",
    "METAWORLD_INSTRUCTIONS",
    "METAWORLD_TASKS",
    "MetaWorldEnv",
    "SIMULATORS",
    "SimulatorEnv",
    "list_tasks",
    "make_env",
    "make_metaworld_env",
    "with_schema_transforms",
]

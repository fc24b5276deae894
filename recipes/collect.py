"""Collect scripted-expert demonstrations into the per-task demonstration cache (docs/data.md).

Each task is stored once under ``<out_dir>/<simulator>/<task>/<request>/``; tasks already cached
with the same request are reused, so any task list collects only what is missing.
``export_dir=DIR`` also writes the multi-task dataset of ``env.tasks`` as one dataset directory
(for ``dataset.source=dir`` of recipes/train.py or ``calibration.dataset_dir`` of recipes/eval.py);
``lerobot_dir=DIR`` writes it as a LeRobot v3.0 dataset (mp4 videos; ``dataset.source=lerobot``).

Examples:
    python recipes/collect.py env.simulator=metaworld env.tasks=[reach-v3,push-v3] \\
        demos_per_task=10
    python recipes/collect.py env.simulator=robosuite env.tasks=[Lift] demos_per_task=5
    python recipes/collect.py env.tasks=[reach-v3,push-v3] lerobot_dir=/tmp/mw_lerobot
    # dm_control has no scripted expert: random-policy episodes, no success filter
    python recipes/collect.py env.simulator=dm_control env.tasks=[cartpole-swingup] policy=random \\
        require_success=false stop_after_success=null env.max_episode_steps=200
"""
from __future__ import annotations

import logging
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import hydra
from omegaconf import DictConfig, OmegaConf

from sureflow_rl.collectors import collect_demonstrations

log = logging.getLogger("collect")


@hydra.main(config_path=".", config_name="collect", version_base="1.3")
def main(cfg: DictConfig) -> None:
    sim = str(cfg.env.simulator).lower().replace("-", "_")
    if sim in ("dm_control", "dmc") and cfg.policy == "expert":
        raise ValueError(
            "dm_control has no scripted expert: collect with policy=random require_success=false "
            "stop_after_success=null (or plug your own policy through "
            "collect_demonstrations(policy=...))."
        )
    env_kwargs = OmegaConf.to_container(cfg.env.kwargs, resolve=True) or {}
    summary = collect_demonstrations(
        cfg.env.simulator,
        list(cfg.env.tasks),
        int(cfg.demos_per_task),
        cfg.out_dir,
        pixels=bool(cfg.env.pixels),
        image_size=int(cfg.env.image_size),
        seed=int(cfg.seed),
        num_envs=int(cfg.num_envs),
        max_attempts_factor=float(cfg.max_attempts_factor),
        progress=bool(cfg.progress),
        stop_after_success=cfg.stop_after_success,
        require_success=bool(cfg.require_success),
        policy=str(cfg.policy),
        parallel=bool(cfg.parallel),
        max_episode_steps=cfg.env.max_episode_steps,
        env_kwargs=env_kwargs,
        overwrite=bool(cfg.overwrite),
        mp_start_method=cfg.mp_start_method,
    )
    print(summary.table())
    for task, stats in summary.per_task.items():
        print(f"{task}: {stats.path or '(no episode kept, nothing cached)'}")
    if cfg.export_dir:
        dataset = summary.export(cfg.export_dir, overwrite=bool(cfg.overwrite))
        print(f"multi-task dataset of {dataset.tasks}: {dataset.path}")
    if cfg.lerobot_dir:
        from sureflow_rl.data.lerobot import export_lerobot

        path = export_lerobot(summary.dataset(), cfg.lerobot_dir, overwrite=bool(cfg.overwrite))
        print(f"LeRobot v3.0 dataset of {list(cfg.env.tasks)}: {path}")


if __name__ == "__main__":
    main()

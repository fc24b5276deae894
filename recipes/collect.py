"""Collect scripted-expert demonstrations into a dataset directory (see docs/data.md).

Examples:
    python recipes/collect.py env.simulator=metaworld env.tasks=[reach-v3,push-v3] demos_per_task=10 out_dir=/tmp/demos
    python recipes/collect.py env.simulator=robosuite env.tasks=[Lift] demos_per_task=5 out_dir=/tmp/lift
    # dm_control has no scripted expert: random-policy episodes, no success filter
    python recipes/collect.py env.simulator=dm_control env.tasks=[cartpole-swingup] policy=random \\
        require_success=false stop_after_success=null env.max_episode_steps=200 out_dir=/tmp/dmc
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
            "stop_after_success=null (or plug your own policy through collect_demonstrations(policy=...))."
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


if __name__ == "__main__":
    main()

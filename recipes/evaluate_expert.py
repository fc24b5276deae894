"""Evaluate the scripted expert (or a random baseline) and print the per-task success table.

Examples:
    python recipes/evaluate_expert.py env.tasks=[reach-v3,assembly-v3] episodes_per_task=10
    python recipes/evaluate_expert.py env.simulator=robosuite env.tasks=[Lift] \
        episodes_per_task=5 max_steps=200
"""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import hydra
from omegaconf import DictConfig, OmegaConf

from sureflow_rl.evaluation.runner import evaluate


@hydra.main(config_path=".", config_name="evaluate_expert", version_base="1.3")
def main(cfg: DictConfig) -> None:
    env_kwargs = OmegaConf.to_container(cfg.env.kwargs, resolve=True) or {}
    env_kwargs.update(pixels=bool(cfg.env.pixels))
    if cfg.env.pixels:
        env_kwargs["image_size"] = int(cfg.env.image_size)
    result = evaluate(
        str(cfg.policy),
        cfg.env.simulator,
        list(cfg.env.tasks),
        int(cfg.episodes_per_task),
        seed=int(cfg.seed),
        num_envs=int(cfg.num_envs),
        parallel=bool(cfg.parallel),
        max_steps=cfg.max_steps,
        video_dir=cfg.video_dir,
        env_kwargs=env_kwargs,
        step_timeout=float(cfg.step_timeout),
        stop_on_success=bool(cfg.stop_on_success),
        mp_start_method=cfg.mp_start_method,
        progress=True,
    )
    print(result.table())
    if cfg.json:
        result.to_json(cfg.json)


if __name__ == "__main__":
    main()

"""SUREFlow offline imitation training + evaluation (the main job).

    python recipes/train.py                                  # CPU main job (Meta-World, 5 tasks)
    python recipes/train.py env.tasks=[reach-v3] train.steps=200 out_dir=/tmp/run
    python recipes/train.py state_only=true                  # state-only variant
    python recipes/train.py resume=true out_dir=outputs/main # continue an interrupted run
    torchrun --nproc_per_node=2 recipes/train.py ...         # DDP (train.batch_size is per rank)
    torchrun --nnodes=2 --node_rank=0 --nproc_per_node=8 --rdzv_backend=c10d \
        --rdzv_endpoint=HOST:29500 recipes/train.py ...      # multi-node (docs/scale_out.md)

Writes under ``out_dir``: ``checkpoints/ckpt_<step>.pt`` (atomic training checkpoints: model,
EMA, optimizer, scheduler, normalization, config, RNG and sampler state; docs/policy.md),
``policy/`` (the trained EMA policy as a saved-policy directory: ``sureflow_rl.load_policy``),
``logs/`` (TorchRL logger), ``results.json``, ``results.csv`` and PNG plots.
"""
from __future__ import annotations

import time

import hydra
import utils  # recipes/utils.py: the script's directory is on sys.path
from omegaconf import DictConfig

from sureflow_rl.training import distributed as dist_utils

@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    t_start = time.perf_counter()
    trainer = utils.make_trainer(cfg)  # a sureflow_rl.training.Trainer
    t_train = time.perf_counter()
    trainer.train()
    train_time = time.perf_counter() - t_train
    if not trainer.is_main:  # DDP: rank 0 evaluates and writes the results
        dist_utils.cleanup()
        return
    if not cfg.eval.get("enabled", True):
        print(f"trained {trainer.step} steps in {train_time:.0f} s (eval.enabled=false: no "
              f"evaluation); policy in {trainer.out_dir / 'policy'}")
        dist_utils.cleanup()
        return
    results = trainer.evaluate(train_time,
                               compare_refinement=bool(cfg.eval.compare_refinement))
    results["wall_time_s"] = time.perf_counter() - t_start
    utils.write_outputs(trainer.out_dir, results, trainer.history)
    print(utils.format_table(results))
    print(f"wall time {results['wall_time_s']:.0f} s (training {train_time:.0f} s); "
          f"results in {trainer.out_dir}")
    dist_utils.cleanup()


if __name__ == "__main__":
    # A utils.ConfigError is reported by hydra as one "Error executing job" message (exit code 1).
    main()

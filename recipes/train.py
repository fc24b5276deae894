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

import contextlib
import json
import logging
import time
from pathlib import Path

import hydra
import torch
import utils  # recipes/utils.py: the script's directory is on sys.path
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from sureflow_rl.collectors.statistics import compare_evaluations
from sureflow_rl.training import (
    CheckpointManager,
    make_ema,
    restore_training_state,
    save_policy,
    training_state,
)
from sureflow_rl.training import distributed as dist_utils

log = logging.getLogger("sureflow_rl.train")


class Trainer:
    """Holds everything one training run needs; ``run()`` trains, checkpoints and evaluates."""

    def __init__(self, cfg: DictConfig) -> None:
        self.cfg = cfg
        self.threads = utils.set_threads(cfg)  # an adaptive thread count, or None (fixed)
        torch.manual_seed(int(cfg.seed))
        self.out_dir = Path(cfg.out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.device = utils.resolve_device(cfg.device)
        # DDP (train.distributed, auto = on under torchrun): one process per GPU (cuda:LOCAL_RANK,
        # NCCL) or per CPU process (Gloo); rank 0 alone logs, checkpoints and evaluates
        self.distributed = utils.resolve_distributed(cfg)
        if self.distributed:
            self.device = dist_utils.init_distributed(device=self.device)
        self.is_main = dist_utils.is_main_process()
        self.tasks = utils.resolve_tasks(cfg)
        with dist_utils.main_process_first():  # rank 0 collects / imports the demos first
            self.dataset = utils.make_dataset(cfg, self.tasks)
        self.actor, self.spec = utils.make_actor(cfg, self.dataset, self.device)
        self.rb, self.rb_generator = utils.make_replay_buffer(cfg, self.dataset, self.spec)
        self.loss = utils.make_loss(cfg, self.actor)
        # DDP wraps the loss module (it holds the actor's parameters, convert_to_functional):
        # construction broadcasts rank 0's weights, backward() averages the gradients
        self.loss_ddp = (dist_utils.wrap_ddp(self.loss, self.device) if self.distributed
                         else self.loss)
        self.optim, self.sched = utils.make_optimizer(cfg, self.actor)
        self.ema = make_ema(self.actor, float(cfg.train.ema_decay))
        self.ckpt = CheckpointManager(
            self.out_dir / "checkpoints", keep=int(cfg.train.keep_checkpoints)
        )
        self.logger = utils.make_logger(cfg) if self.is_main else None
        self.step = 0
        self.history: list[dict] = []
        self.update = self._update
        if cfg.train.compile:
            self.update = torch.compile(self._update)
        if cfg.resume:
            self._resume()
            dist_utils.assert_same_on_all_ranks(self.step, "resumed step")

    # ------------------------------------------------------------------ state
    def _stateful(self) -> dict:
        return {"actor": self.actor, "ema": self.ema, "optimizer": self.optim,
                "scheduler": self.sched, "loss": self.loss}

    def _generators(self) -> dict:
        return {"loss": self.loss.generator, "replay_buffer": self.rb_generator}

    def state(self) -> dict:
        """The training checkpoint (``sureflow_rl.training.training_state``)."""
        return training_state(
            self.step,
            stateful=self._stateful(),
            generators=self._generators(),
            replay_buffer=self.rb,
            policy_spec=self.spec.to_dict(),
            config=OmegaConf.to_container(self.cfg, resolve=True),
            history=self.history,
        )

    def _resume(self) -> None:
        payload = self.ckpt.load_latest(map_location=self.device)
        if payload is None:
            log.info(
                "resume=true but no checkpoint in %s: starting from scratch", self.ckpt.directory
            )
            return
        self.step = restore_training_state(
            payload, stateful=self._stateful(), generators=self._generators(),
            replay_buffer=self.rb,
        )
        self.history = list(payload.get("history", []))
        log.info("resumed from %s at step %d", payload["_path"], self.step)

    def save_policy(self) -> Path:
        """Writes the EMA policy (what ``evaluate`` runs) to ``out_dir/policy/``."""
        return save_policy(
            self.ema.module, self.out_dir / "policy", spec=self.spec,
            metadata={"step": self.step, "use_ema": True,
                      "config": OmegaConf.to_container(self.cfg, resolve=True)},
        )

    # ------------------------------------------------------------------ training
    def _update(self, batch):
        cfg = self.cfg
        amp = bool(cfg.train.amp) and self.device.type == "cuda"
        # DDP: the loss's t / z draws are the global batch's draws, sliced for this rank
        noise = (dist_utils.shard_random(self.loss.generator) if self.distributed
                 else contextlib.nullcontext())
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=amp), noise:
            losses = self.loss_ddp(batch)
            total = losses["loss_flow_matching"] + losses["loss_uncertainty"]
        if self.distributed:
            # the losses are means over this rank's valid (non-padded) chunk entries: reweight so
            # that the rank-averaged gradient is the gradient of the global-batch mean
            pad_key = self.loss.tensor_keys.pad_mask
            pad = batch.get(pad_key, None) if pad_key is not None else None
            n_valid = (~pad).sum() if pad is not None else batch.numel() * self.actor.config.chunk
            total = total * dist_utils.shard_loss_weight(n_valid).to(total.device)
        self.optim.zero_grad(set_to_none=True)
        total.backward()  # under DDP: the gradients are averaged over the ranks here
        grad_norm = torch.nn.utils.clip_grad_norm_(
            self.actor.parameters(),
            float(cfg.optim.grad_clip) if cfg.optim.grad_clip else float("inf"),
        )
        self.optim.step()
        return losses.detach(), grad_norm.detach()

    def train(self, until: int | None = None) -> None:
        """Trains to ``train.steps`` (or to step ``until``, for evaluations along the way: the
        schedules still span ``train.steps``); checkpoints the stop step, and writes the policy
        at the end."""
        cfg = self.cfg
        total_steps = int(cfg.train.steps)
        stop = total_steps if until is None else min(int(until), total_steps)
        self.actor.train()
        bar = tqdm(range(self.step, stop), initial=self.step, total=total_steps,
                   desc="train", dynamic_ncols=True, disable=not self.is_main)
        t_log, n_log = time.perf_counter(), 0
        for _ in bar:
            batch = self.rb.sample().to(self.device)
            losses, grad_norm = self.update(batch)
            self.sched.step()
            self.ema.update_parameters(self.actor)
            self.step += 1
            if self.threads is not None and self.device.type == "cpu":
                self.threads.tick()
            n_log += batch.shape[0] * dist_utils.world_size()  # global samples; losses: rank 0's
            if self.step % int(cfg.train.log_every) == 0 or self.step == total_steps:
                dt = time.perf_counter() - t_log
                row = {k: float(v) for k, v in losses.items()}
                row.update(step=self.step, grad_norm=float(grad_norm),
                           lr=self.sched.get_last_lr()[0],
                           samples_per_s=n_log / max(dt, 1e-9))
                self.history.append(row)
                if self.logger is not None:
                    for k, v in row.items():
                        if k != "step":
                            self.logger.log_scalar(f"train/{k}", v, step=self.step)
                bar.set_postfix(fm=f"{row['loss_flow_matching']:.3f}",
                                s_max=f"{row['logvar_max']:.2f}",
                                sps=f"{row['samples_per_s']:.0f}")
                t_log, n_log = time.perf_counter(), 0
            if self.is_main and cfg.train.ckpt_every and self.step % int(cfg.train.ckpt_every) == 0:
                self.ckpt.save(self.step, self.state())
            if (self.is_main and cfg.train.eval_every and self.step % int(cfg.train.eval_every) == 0
                    and self.step < total_steps):
                res = utils.evaluate_actor(self.ema.module, cfg, self.tasks,
                                           episodes=min(5, cfg.eval.episodes_per_task))
                if self.logger is not None:
                    self.logger.log_scalar("eval/success_rate", res.success_rate, step=self.step)
                self.actor.train()
        if self.is_main and (
            not self.ckpt.checkpoints()
            or not self.ckpt.checkpoints()[-1].name.endswith(f"{self.step:09d}.pt")
        ):
            self.ckpt.save(self.step, self.state())
        if self.is_main and self.step == total_steps:
            self.save_policy()

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, train_time: float) -> dict:
        cfg = self.cfg
        policy = self.ema.module
        t0 = time.perf_counter()
        on = utils.evaluate_actor(policy, cfg, self.tasks, refine=True)
        off = (utils.evaluate_actor(policy, cfg, self.tasks, refine=False)
               if cfg.eval.compare_refinement else None)
        eval_time = time.perf_counter() - t0
        tasks = {}
        for name in self.tasks:
            r_on = on.per_task[name]
            entry = {"success_rate": r_on.success_rate, "episodes": len(r_on.successes),
                     "mean_length": r_on.mean_length}
            if off is not None:
                entry["success_rate_no_refine"] = off.per_task[name].success_rate
            tasks[name] = entry
        results = {
            "tasks": tasks,
            "mean_success_rate": on.success_rate,
            "groups": on.group_success_rates(),
            "refinement": on.refinement,
            "noise": on.noise,
            "train_steps": self.step,
            "train_time_s": train_time,
            "eval_time_s": eval_time,
            "policy": self.spec.to_dict(),
        }
        # per-episode outcomes (seeds, successes, lengths) of both settings, and their paired
        # comparison: the same episode seeds, so refinement on vs off is a paired test
        results["episodes"] = {"refine": on.to_dict()["per_task"]}
        if off is not None:
            results["mean_success_rate_no_refine"] = off.success_rate
            results["groups_no_refine"] = off.group_success_rates()
            results["episodes"]["no_refine"] = off.to_dict()["per_task"]
            results["refinement_comparison"] = compare_evaluations(on, off)
        return results


def write_outputs(out_dir: Path, results: dict, history: list[dict]) -> None:
    (out_dir / "results.json").write_text(json.dumps(results, indent=2))
    with open(out_dir / "results.csv", "w") as f:
        f.write("task,success_rate,success_rate_no_refine,episodes\n")
        for name, r in results["tasks"].items():
            f.write(f"{name},{r['success_rate']:.4f},"
                    f"{r.get('success_rate_no_refine', float('nan')):.4f},{r['episodes']}\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["tasks"])
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(names)), 3.5))
    x = range(len(names))
    on = [results["tasks"][n]["success_rate"] for n in names]
    ax.bar([i - 0.2 for i in x], on, 0.4, label="URFlow refinement on")
    if "mean_success_rate_no_refine" in results:
        off = [results["tasks"][n]["success_rate_no_refine"] for n in names]
        ax.bar([i + 0.2 for i in x], off, 0.4, label="refinement off")
    ax.set_xticks(list(x), names, rotation=30, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / "success.png", dpi=120)
    plt.close(fig)
    if history:
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
        steps = [h["step"] for h in history]
        axes[0].semilogy(steps, [h["loss_flow_matching"] for h in history])
        axes[0].set_title("flow-matching loss")
        axes[1].plot(steps, [h["logvar_min"] for h in history], label="s_min")
        axes[1].plot(steps, [h["logvar_max"] for h in history], label="s_max")
        axes[1].set_title("predicted log-variance")
        axes[1].legend()
        for a in axes:
            a.set_xlabel("step")
        fig.tight_layout()
        fig.savefig(out_dir / "training.png", dpi=120)
        plt.close(fig)


def format_table(results: dict) -> str:
    lines = [f"{'task':28s} {'SR (refine)':>12s} {'SR (no refine)':>15s} {'episodes':>9s}"]
    for name, r in results["tasks"].items():
        off = r.get("success_rate_no_refine")
        lines.append(f"{name:28s} {r['success_rate']:12.2f} "
                     f"{'' if off is None else f'{off:.2f}':>15s} {r['episodes']:9d}")
    off = results.get("mean_success_rate_no_refine")
    lines.append(f"{'mean':28s} {results['mean_success_rate']:12.3f} "
                 f"{'' if off is None else f'{off:.3f}':>15s}")
    cmp = results.get("refinement_comparison")
    if cmp is not None:
        o = cmp["overall"]
        lines.append(
            f"refinement on - off: {o['difference']:+.3f} (95% CI {o['difference_ci'][0]:+.3f} "
            f"to {o['difference_ci'][1]:+.3f}, paired over {o['n']} episodes; discordant "
            f"{o['discordant'][0]} / {o['discordant'][1]}, exact McNemar p = {o['mcnemar_p']:.3g})"
        )
    return "\n".join(lines)


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    t_start = time.perf_counter()
    trainer = Trainer(cfg)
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
    results = trainer.evaluate(train_time)
    results["wall_time_s"] = time.perf_counter() - t_start
    write_outputs(trainer.out_dir, results, trainer.history)
    print(format_table(results))
    print(f"wall time {results['wall_time_s']:.0f} s (training {train_time:.0f} s); "
          f"results in {trainer.out_dir}")
    dist_utils.cleanup()


if __name__ == "__main__":
    # A utils.ConfigError is reported by hydra as one "Error executing job" message (exit code 1).
    main()

"""The offline imitation training loop: :class:`Trainer`.

A :class:`Trainer` is built from its parts (the actor, its loss, the demonstration replay buffer,
the optimizer and learning-rate schedule) and runs the loop every recipe shares: sample a batch,
update, step the schedule, update the EMA copy, log, checkpoint (atomic, resumable: see
:mod:`sureflow_rl.training.checkpoint`), and write the EMA policy as a saved-policy directory
(:func:`~sureflow_rl.training.save_policy`) when it reaches its last step. Under DDP
(:mod:`sureflow_rl.training.distributed`) rank 0 alone logs, checkpoints and evaluates.

The training recipe (``recipes/train.py``) builds a trainer from its hydra config with
``recipes/utils.py``'s ``make_trainer``.
"""
from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from sureflow_rl.training import distributed as dist_utils
from sureflow_rl.training.checkpoint import (
    CheckpointManager,
    restore_training_state,
    training_state,
)
from sureflow_rl.training.ema import make_ema
from sureflow_rl.training.saved_policy import PolicySpec, save_policy

__all__ = ["Trainer"]

log = logging.getLogger("sureflow_rl.train")

#: ``evaluate_fn(policy, refine=..., episodes=...)``: an evaluation result with
#: ``success_rate``, ``per_task``, ``refinement``, ``noise``, ``group_success_rates()`` and
#: ``to_dict()`` (what the evaluation harness's ``evaluate`` returns).
EvaluateFn = Callable[..., Any]


class Trainer:
    """Trains a :class:`~sureflow_rl.modules.SUREFlowActor` on demonstrations.

    ``run`` of a training job is :meth:`train` (to ``steps``, or to an intermediate step for
    evaluations along the way), then :meth:`evaluate` with refinement on and off on the same
    episode seeds. :meth:`resume` continues from the newest checkpoint in
    ``out_dir/checkpoints``; the loss's and the replay buffer's generators are part of the
    checkpoint, so a resumed run draws the same batches and noise as an uninterrupted one.

    Args:
        actor: the policy to train (its normalization already fitted).
        loss: its loss module (:class:`~sureflow_rl.objectives.URFlowLoss`), returning
            ``loss_flow_matching`` and ``loss_uncertainty`` (summed into the objective) and
            ``logvar_min`` / ``logvar_max``.
        replay_buffer: samples training batches (``replay_buffer.sample()``).
        optimizer: steps ``actor``'s parameters.
        scheduler: learning-rate schedule stepped once per update (``None``: a constant rate).
        spec: the :class:`~sureflow_rl.training.PolicySpec` of ``actor`` (saved with it).
        steps: the number of updates of the whole run (the schedules span it).
        out_dir: the run directory (``checkpoints/``, ``policy/``).
        tasks: the task names (kept for the records of the run).
        device: where batches go (default: the device of ``actor``'s parameters).
        replay_buffer_generator: the ``torch.Generator`` the replay buffer samples with, saved in
            the checkpoint (TorchRL has ``set_rng`` but no getter).
        ema_decay: decay of the EMA copy (``ema.module``: what is saved and evaluated).
        keep_checkpoints: how many checkpoints to keep.
        log_every: log a history row every this many steps (and at the last step).
        ckpt_every: checkpoint every this many steps (0: only when :meth:`train` stops).
        grad_clip: gradient-norm clip (``None`` or 0: no clipping; the norm is still logged).
        amp: bfloat16 autocast (CUDA only).
        compile: ``torch.compile`` the update step.
        distributed: wrap the loss in DDP (the process group must be initialised: see
            :func:`~sureflow_rl.training.distributed.init_distributed`).
        logger: a TorchRL logger (``log_scalar``) or ``None``.
        threads: an :class:`~sureflow_rl.training.AdaptiveThreadCount` ticked per CPU step.
        evaluate_fn: ``evaluate_fn(policy, refine=bool, episodes=int | None)``, used by
            :meth:`evaluate` and every ``eval_every`` steps.
        eval_every: evaluate (``eval_episodes`` per task) every this many steps (0: never).
        eval_episodes: episodes per task of the evaluations along the way.
        config: the training config as a plain dict (saved in checkpoints and the policy).
        progress: show a progress bar.
        on_checkpoint: called with the trainer after each checkpoint is written (e.g. to write
            a run's wall-time log, so that a run killed later keeps the time up to it).

    Attributes:
        train_time_s: wall time of the updates up to :attr:`step` (evaluations along the way
            excluded), summed over the runs resumed from: checkpoints carry it. Steps redone
            after a killed run count once, from the checkpoint they resume.
        untimed_steps: the first steps whose time is unknown (a checkpoint written without
            ``train_time_s``); 0 when every step is timed.

    Examples:
        Two updates of a tiny policy on a small demonstration dataset:

        >>> import tempfile
        >>> import torch
        >>> from sureflow_rl.data import DemonstrationDataset, make_demo_replay_buffer
        >>> from sureflow_rl.objectives import URFlowLoss
        >>> from sureflow_rl.training import PolicySpec, Trainer
        >>> ds = DemonstrationDataset.load(f"{demo_dir}/pick")
        >>> spec = PolicySpec.from_dataset(ds, preset="tiny")
        >>> actor = spec.build()
        >>> actor.fit_normalization(spec.normalization_stats(ds))
        >>> rb = make_demo_replay_buffer(
        ...     ds, batch_size=4, chunk=spec.config.chunk,
        ...     observation_keys=[*spec.image_keys.values(), spec.state_key])
        >>> trainer = Trainer(actor, URFlowLoss(actor), rb,
        ...                   torch.optim.AdamW(actor.parameters(), lr=1e-4), spec=spec, steps=2,
        ...                   out_dir=tempfile.mkdtemp(), log_every=1, progress=False)
        >>> trainer.train()
        >>> trainer.step, [row["step"] for row in trainer.history]
        (2, [1, 2])
        >>> sorted(p.name for p in (trainer.out_dir / "policy").iterdir())
        ['config.json', 'model.safetensors']
    """

    def __init__(
        self,
        actor: torch.nn.Module,
        loss: torch.nn.Module,
        replay_buffer,
        optimizer: torch.optim.Optimizer,
        scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
        *,
        spec: PolicySpec,
        steps: int,
        out_dir: str | os.PathLike,
        tasks: Sequence[str] = (),
        device: str | torch.device | None = None,
        replay_buffer_generator: torch.Generator | None = None,
        ema_decay: float = 0.995,
        keep_checkpoints: int = 3,
        log_every: int = 100,
        ckpt_every: int = 0,
        grad_clip: float | None = None,
        amp: bool = False,
        compile: bool = False,
        distributed: bool = False,
        logger=None,
        threads=None,
        evaluate_fn: EvaluateFn | None = None,
        eval_every: int = 0,
        eval_episodes: int = 5,
        config: Mapping[str, Any] | None = None,
        progress: bool = True,
        on_checkpoint: Callable[[Trainer], None] | None = None,
    ) -> None:
        if int(steps) < 1:
            raise ValueError(f"steps={steps}: a run trains at least one step.")
        if int(log_every) < 1:
            raise ValueError(f"log_every={log_every}: must be >= 1.")
        if eval_every and evaluate_fn is None:
            raise ValueError(f"eval_every={eval_every} needs an evaluate_fn.")
        self.actor = actor
        self.loss = loss
        self.rb = replay_buffer
        self.rb_generator = replay_buffer_generator
        self.optim = optimizer
        self.sched = (scheduler if scheduler is not None
                      else torch.optim.lr_scheduler.LambdaLR(optimizer, lambda _: 1.0))
        self.spec = spec
        self.total_steps = int(steps)
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.tasks = list(tasks)
        self.device = (torch.device(device) if device is not None
                       else next(actor.parameters()).device)
        self.distributed = bool(distributed)
        self.is_main = dist_utils.is_main_process()
        # DDP wraps the loss module (it holds the actor's parameters, convert_to_functional):
        # construction broadcasts rank 0's weights, backward() averages the gradients
        self.loss_ddp = dist_utils.wrap_ddp(loss, self.device) if self.distributed else loss
        self.ema = make_ema(actor, float(ema_decay))
        self.ckpt = CheckpointManager(self.out_dir / "checkpoints", keep=int(keep_checkpoints))
        self.log_every = int(log_every)
        self.ckpt_every = int(ckpt_every or 0)
        self.grad_clip = float(grad_clip) if grad_clip else None
        self.amp = bool(amp)
        self.logger = logger if self.is_main else None
        self.threads = threads
        self.evaluate_fn = evaluate_fn
        self.eval_every = int(eval_every or 0)
        self.eval_episodes = int(eval_episodes)
        self.config = dict(config) if config is not None else {}
        self.progress = bool(progress)
        self.on_checkpoint = on_checkpoint
        self.step = 0
        self.train_time_s = 0.0
        self.untimed_steps = 0
        self.history: list[dict] = []
        self.update = torch.compile(self._update) if compile else self._update

    # ------------------------------------------------------------------ state
    def _stateful(self) -> dict:
        return {"actor": self.actor, "ema": self.ema, "optimizer": self.optim,
                "scheduler": self.sched, "loss": self.loss}

    def _generators(self) -> dict:
        return {"loss": getattr(self.loss, "generator", None), "replay_buffer": self.rb_generator}

    def state(self) -> dict:
        """The training checkpoint (:func:`~sureflow_rl.training.training_state`)."""
        return training_state(
            self.step,
            stateful=self._stateful(),
            generators=self._generators(),
            replay_buffer=self.rb,
            policy_spec=self.spec.to_dict(),
            config=self.config,
            history=self.history,
            train_time_s=self.train_time_s,
            untimed_steps=self.untimed_steps,
        )

    def resume(self) -> int:
        """Restores the newest readable checkpoint of ``out_dir/checkpoints`` (a corrupt newest
        one is skipped); returns the step it continues from (0: none found, a fresh start)."""
        payload = self.ckpt.load_latest(map_location=self.device)
        if payload is None:
            log.info("resume=true but no checkpoint in %s: starting from scratch",
                     self.ckpt.directory)
            return self.step
        self.step = restore_training_state(
            payload, stateful=self._stateful(), generators=self._generators(),
            replay_buffer=self.rb,
        )
        self.history = list(payload.get("history", []))
        if "train_time_s" in payload:
            self.train_time_s = float(payload["train_time_s"])
            self.untimed_steps = int(payload.get("untimed_steps", 0))
        else:  # written before checkpoints carried it: the time of its steps is not known
            self.train_time_s, self.untimed_steps = 0.0, self.step
            log.warning("%s does not record the training time of its %d steps: train_time_s "
                        "counts the steps after them only", payload["_path"], self.step)
        log.info("resumed from %s at step %d", payload["_path"], self.step)
        return self.step

    def save_policy(self) -> Path:
        """Writes the EMA policy (what :meth:`evaluate` runs) to ``out_dir/policy/``."""
        return save_policy(
            self.ema.module, self.out_dir / "policy", spec=self.spec,
            metadata={"step": self.step, "use_ema": True, "config": self.config},
        )

    # ------------------------------------------------------------------ training
    def _update(self, batch):
        amp = self.amp and self.device.type == "cuda"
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
            self.actor.parameters(), self.grad_clip if self.grad_clip else float("inf"),
        )
        self.optim.step()
        return losses.detach(), grad_norm.detach()

    def train(self, until: int | None = None) -> None:
        """Trains to ``steps`` (or to step ``until``, for evaluations along the way: the
        schedules still span ``steps``); checkpoints the stop step, and writes the policy at
        the last step."""
        total_steps = self.total_steps
        stop = total_steps if until is None else min(int(until), total_steps)
        self.actor.train()
        bar = tqdm(range(self.step, stop), initial=self.step, total=total_steps,
                   desc="train", dynamic_ncols=True,
                   disable=not (self.is_main and self.progress))
        t_log, n_log = time.perf_counter(), 0
        t_mark = t_log  # train_time_s is counted up to here
        for _ in bar:
            batch = self.rb.sample().to(self.device)
            losses, grad_norm = self.update(batch)
            self.sched.step()
            self.ema.update_parameters(self.actor)
            self.step += 1
            if self.threads is not None and self.device.type == "cpu":
                self.threads.tick()
            n_log += batch.shape[0] * dist_utils.world_size()  # global samples; losses: rank 0's
            if self.step % self.log_every == 0 or self.step == total_steps:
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
            now = time.perf_counter()
            self.train_time_s, t_mark = self.train_time_s + now - t_mark, now
            if self.is_main and self.ckpt_every and self.step % self.ckpt_every == 0:
                self._checkpoint()
            if (self.is_main and self.eval_every and self.step % self.eval_every == 0
                    and self.step < total_steps):
                res = self.evaluate_fn(self.ema.module, refine=True, episodes=self.eval_episodes)
                if self.logger is not None:
                    self.logger.log_scalar("eval/success_rate", res.success_rate, step=self.step)
                self.actor.train()
                t_mark = time.perf_counter()  # the evaluation is not training time
        if self.is_main and (
            not self.ckpt.checkpoints()
            or not self.ckpt.checkpoints()[-1].name.endswith(f"{self.step:09d}.pt")
        ):
            self._checkpoint()
        if self.is_main and self.step == total_steps:
            self.save_policy()

    def _checkpoint(self) -> None:
        self.ckpt.save(self.step, self.state())
        if self.on_checkpoint is not None:
            self.on_checkpoint(self)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, train_time: float, *, compare_refinement: bool = True) -> dict:
        """Evaluates the EMA policy with refinement on (and off, on the same episode seeds,
        when ``compare_refinement``); returns the run's results (per task, per group, the
        per-episode outcomes and the paired comparison of the two settings)."""
        # the comparison lives with the evaluation statistics; imported here so that training
        # alone does not import the evaluation harness
        from sureflow_rl.evaluation.statistics import compare_evaluations

        if self.evaluate_fn is None:
            raise ValueError("Trainer.evaluate needs the trainer's evaluate_fn (None given).")
        policy = self.ema.module
        t0 = time.perf_counter()
        on = self.evaluate_fn(policy, refine=True, episodes=None)
        off = self.evaluate_fn(policy, refine=False, episodes=None) if compare_refinement else None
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

"""Builders for the SUREFlow training / evaluation recipes (TorchRL sota-implementations layout).

``make_dataset``, ``make_replay_buffer``, ``make_actor``, ``make_loss``, ``make_optimizer``,
``make_logger``, ``make_trainer``, ``make_eval_policy`` and ``evaluate_actor`` take the hydra
config and call the package's public API; the training loop, the policy description, the
saved-policy format, the training checkpoint schema and the run records live in the package
(``sureflow_rl.training.Trainer``, ``sureflow_rl.PolicySpec``, ``save_policy`` / ``load_policy``
/ ``load_trained_policy``, ``sureflow_rl.training.training_state``,
``sureflow_rl.training.run_records``). This is the one module a recipe imports besides the
package: recipes never import one another.
"""
from __future__ import annotations

import difflib
import json
import logging
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from sureflow_rl.data import (
    DemonstrationDataset,
    make_demo_replay_buffer,
)
from sureflow_rl.modules import SUREFlowActor
from sureflow_rl.training import PolicySpec, Trainer, load_trained_policy
from sureflow_rl.training.run_records import ConfigError, SeedLogs, read_json, write_json

log = logging.getLogger("sureflow_rl.recipes")


def _container(node: Any) -> dict[str, Any]:
    if node is None:
        return {}
    if isinstance(node, DictConfig):
        return dict(OmegaConf.to_container(node, resolve=True))
    return dict(node)


# ---------------------------------------------------------------------------- basics
def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device={name!r} requested but CUDA is not available.")
    return device


def resolve_tasks(cfg: DictConfig) -> list[str]:
    """The task list of ``env.tasks`` / ``env.group``, validated against the simulator."""
    from sureflow_rl.envs import list_tasks

    simulator = cfg.env.simulator
    group = cfg.env.get("group")
    if group:
        try:
            return list(list_tasks(simulator, group=group))
        except (ValueError, KeyError) as err:
            raise ConfigError(f"env.group={group!r}: {err}") from err
    tasks = list(cfg.env.tasks or [])
    if not tasks:
        raise ConfigError("env.tasks is empty (give env.tasks=[...] or env.group=...).")
    if simulator in ("metaworld", "robosuite", "dm_control"):
        known = list(list_tasks(simulator))
        for task in tasks:
            if task not in known:
                close = difflib.get_close_matches(task, known, n=3)
                raise ConfigError(
                    f"env.tasks: unknown {simulator} task {task!r}"
                    + (f"; did you mean {close}?" if close else f"; valid: {known[:8]}...")
                )
    return tasks


def env_kwargs(cfg: DictConfig) -> dict[str, Any]:
    kwargs = _container(cfg.env.get("kwargs"))
    if cfg.env.simulator != "libero":  # LIBERO always renders both cameras
        kwargs.setdefault("pixels", not cfg.state_only)
    if not cfg.state_only:
        kwargs.setdefault("image_size", int(cfg.env.image_size))
    return kwargs


def collection_env_kwargs(cfg: DictConfig) -> dict[str, Any]:
    """The demonstration envs' ``make_env`` options: ``env.kwargs`` (the evaluation envs'),
    overridden by ``dataset.env_kwargs`` (LIBERO: ``init_state_mode: sampled``, so that no
    demonstration starts from an evaluation init state). Part of the demonstration cache key."""
    return {**_container(cfg.env.get("kwargs")), **_container(cfg.dataset.get("env_kwargs"))}


# ---------------------------------------------------------------------------- data
def make_dataset(cfg: DictConfig, tasks: Sequence[str]) -> DemonstrationDataset:
    """Generates (or reuses) scripted demonstrations, imports HDF5 files, or loads a directory.

    ``source=scripted``: ``dataset.dir`` is the per-task demonstration cache (null: the user
    cache, ``~/.cache/sureflow_rl/demos``; any task list reuses the tasks already there and
    collects the others); the result is the multi-task dataset over
    ``tasks`` in that order (``task_id`` = index in ``tasks``), concatenated in RAM when
    ``dataset.in_memory`` (the replay buffer copies it to RAM anyway), memory-mapped otherwise.
    """
    source = cfg.dataset.source
    if source == "scripted":
        summary = collect_scripted(cfg, tasks)
        return summary.dataset(in_memory=bool(cfg.dataset.in_memory))
    if source in ("hdf5", "dir", "lerobot") and not cfg.dataset.dir:
        raise ConfigError(f"dataset.source={source} needs dataset.dir (a dataset directory).")
    if source == "hdf5":
        from sureflow_rl.data.hdf5 import import_hdf5

        src = cfg.dataset.hdf5_dir
        if not src or not Path(src).is_dir():
            raise ConfigError(f"dataset.hdf5_dir={src!r} is not a directory of HDF5 files.")
        out = Path(cfg.dataset.dir)
        if not (out / "metadata.json").exists():
            import_hdf5(src, out)
        return DemonstrationDataset.load(out)
    if source == "dir":
        path = Path(cfg.dataset.dir)
        if not path.is_dir():
            raise ConfigError(f"dataset.dir={str(path)!r} does not exist.")
        return DemonstrationDataset.load(path)
    if source == "lerobot":
        return lerobot_dataset(cfg, tasks)
    raise ConfigError(f"dataset.source={source!r}; valid: scripted, hdf5, dir, lerobot.")


def lerobot_dataset(cfg: DictConfig, tasks: Sequence[str]) -> DemonstrationDataset:
    """``dataset.source=lerobot``: the LeRobot v3.0 dataset ``dataset.dir``, imported once (frames
    at ``env.image_size``) into ``dataset.import_dir`` (null: the user cache); its tasks must be
    the env's."""
    from sureflow_rl.data.lerobot import load_or_import_lerobot

    path = Path(cfg.dataset.dir)
    if not (path / "meta" / "info.json").is_file():
        raise ConfigError(f"dataset.dir={str(path)!r} is not a LeRobot dataset "
                          "(no meta/info.json).")
    key_map = {column: tuple(key) if isinstance(key, (list, tuple)) else key
               for column, key in _container(cfg.dataset.get("lerobot_key_map")).items()} or None
    size = None if cfg.state_only else int(cfg.env.image_size)
    dataset = load_or_import_lerobot(path, cfg.dataset.get("import_dir"), key_map,
                                     image_size=size)
    if set(dataset.tasks) != set(tasks):
        raise ConfigError(f"dataset.dir={str(path)!r} holds tasks {dataset.tasks}, the env "
                          f"{list(tasks)}: set env.tasks to the dataset's.")
    return dataset


def scripted_request(cfg: DictConfig):
    """The :class:`~sureflow_rl.collectors.CollectionRequest` of ``cfg``'s scripted
    demonstrations (what decides the data, hence the per-task cache entries)."""
    from sureflow_rl.collectors import CollectionRequest

    return CollectionRequest(
        cfg.env.simulator, int(cfg.dataset.demos_per_task), pixels=not cfg.state_only,
        image_size=int(cfg.env.image_size), seed=int(cfg.seed),
        stop_after_success=cfg.dataset.stop_after_success,
        max_episode_steps=cfg.env.max_episode_steps, env_kwargs=collection_env_kwargs(cfg),
    )


def collect_scripted(cfg: DictConfig, tasks: Sequence[str]):
    """Collects (or reuses from the cache ``dataset.dir``; null: the user cache) the scripted
    demonstrations of
    ``tasks`` that ``make_dataset`` trains on; returns the ``CollectionSummary``."""
    from sureflow_rl.collectors import CollectionOptions, collect_request

    options = CollectionOptions(num_envs=int(cfg.dataset.num_envs),
                                task_workers=int(cfg.dataset.get("task_workers", 1)))
    # dataset.dir None: the user cache (sureflow_rl.collectors.cache.default_cache_dir)
    summary = collect_request(scripted_request(cfg), list(tasks), cfg.dataset.dir, options)
    log.info("demonstrations:\n%s", summary.table())
    return summary


def demonstrations_id(cfg: DictConfig, tasks: Sequence[str]) -> dict[str, str] | None:
    """Per task, the name of the demonstration cache entry ``cfg`` trains on (the digest of
    its request: expert version, seeds, sizes, ...), computed without collecting anything;
    None for a dataset that is not scripted."""
    from sureflow_rl.collectors.cache import entry_path

    if cfg.dataset.source != "scripted":
        return None
    request = scripted_request(cfg)
    return {str(t): entry_path(Path(), request.task_request(str(t))).name for t in tasks}


# ---------------------------------------------------------------------------- policy
def policy_spec(cfg: DictConfig, dataset: DemonstrationDataset) -> PolicySpec:
    """The :class:`~sureflow_rl.PolicySpec` of ``cfg.model`` / ``cfg.state_only`` on ``dataset``."""
    try:
        return PolicySpec.from_dataset(
            dataset,
            preset=cfg.model.preset,
            task_encoder=cfg.model.task_encoder,
            task_encoder_kwargs=_container(cfg.model.task_encoder_kwargs),
            state_only=bool(cfg.state_only),
            overrides=_container(cfg.model.overrides),
        )
    except ValueError as err:
        raise ConfigError(f"model / state_only: {err}") from err


def make_actor(cfg: DictConfig, dataset: DemonstrationDataset, device: torch.device):
    """The actor, its normalization fitted on the dataset (stored in the actor's buffers)."""
    spec = policy_spec(cfg, dataset)
    actor = spec.build()
    actor.fit_normalization(spec.normalization_stats(dataset))
    return actor.to(device), spec


def make_replay_buffer(cfg: DictConfig, dataset: DemonstrationDataset, spec: PolicySpec):
    """The replay buffer and the ``torch.Generator`` it samples with (seeded ``cfg.seed``).

    The generator is returned for the training checkpoint (TorchRL has ``set_rng`` but no
    getter); it draws the same stream as ``make_demo_replay_buffer(seed=cfg.seed)``.
    """
    from sureflow_rl.training.distributed import shard_replay_buffer

    keys = [*spec.image_keys.values(), spec.state_key]
    rb = make_demo_replay_buffer(
        dataset,
        batch_size=int(cfg.train.batch_size),
        chunk=int(spec.config.chunk),
        observation_keys=keys,
        in_memory=bool(cfg.dataset.in_memory),
    )
    # DDP (a no-op in a single process): train.batch_size is the per-rank batch; every rank draws
    # the global batch of world_size * batch_size with the same seeded generator and keeps its slice
    rb = shard_replay_buffer(rb)
    generator = torch.Generator().manual_seed(int(cfg.seed))
    rb.set_rng(generator)
    return rb, generator


def make_loss(cfg: DictConfig, actor: SUREFlowActor):
    from sureflow_rl.objectives import URFlowLoss

    return URFlowLoss(
        actor,
        lambda_u=float(cfg.loss.lambda_u),
        warmup_steps=int(cfg.loss.warmup_steps),
        ramp_steps=int(cfg.loss.ramp_steps),
        generator=torch.Generator(device=next(actor.parameters()).device).manual_seed(
            int(cfg.seed) + 1
        ),
    )


def _no_decay(name: str, param: torch.nn.Parameter) -> bool:
    return (
        param.ndim < 2
        or getattr(param, "_no_weight_decay", False)
        or name.endswith(("position_embedding", "queries"))
        or "task_encoder" in name
    )


def make_optimizer(cfg: DictConfig, actor: SUREFlowActor):
    """AdamW (no weight decay on norms, biases, SSM A/D, embeddings) + LR schedule."""
    from sureflow_rl.training import make_lr_scheduler

    decay, no_decay = [], []
    for name, p in actor.named_parameters():
        if p.requires_grad:
            (no_decay if _no_decay(name, p) else decay).append(p)
    optim = torch.optim.AdamW(
        [
            {"params": decay, "weight_decay": float(cfg.optim.weight_decay)},
            {"params": no_decay, "weight_decay": 0.0},
        ],
        lr=float(cfg.optim.lr),
        betas=tuple(cfg.optim.betas),
    )
    sched = make_lr_scheduler(
        optim, int(cfg.train.steps), cfg.optim.schedule, warmup_steps=int(cfg.optim.warmup_steps)
    )
    return optim, sched


def make_logger(cfg: DictConfig):
    from torchrl.record.loggers import get_logger

    backend = cfg.logger.backend
    if not backend:
        return None
    kwargs = {}
    if backend == "wandb":
        kwargs["project"] = cfg.logger.project
    return get_logger(
        backend, logger_name=str(Path(cfg.out_dir) / "logs"), experiment_name="train", **kwargs
    )


# ---------------------------------------------------------------------------- evaluation
def make_eval_policy(actor: SUREFlowActor, replan_interval: int | None = None):
    """The actor executing whole chunks (or re-planning every ``replan_interval`` actions, or
    where its gate says: ``sureflow_rl.modules.chunk_executor``).

    The evaluation harness finds the actor inside the wrapper and seeds its noise per episode
    (``SUREFlowActor.seed_noise``); the wrapper passes the row index entry on with the rows it
    re-plans.
    """
    from sureflow_rl.modules import chunk_executor

    return chunk_executor(actor, replan_interval)


def evaluate_actor(
    actor: SUREFlowActor,
    cfg: DictConfig,
    tasks: Sequence[str],
    *,
    refine: bool = True,
    seed: int | None = None,
    episodes: int | None = None,
    max_steps: int | None = None,
    replan_interval: int | None = None,
):
    """Runs the evaluation harness on ``tasks`` with refinement on or off (same seeds).

    ``cfg.eval.noise``: ``random`` (the paper's ``z ~ N(0, I)``; the harness seeds each
    episode's noise through ``actor.seed_noise``, so the outcomes do not depend on
    ``eval.num_envs``) or ``deterministic`` (``z = 0``).
    """
    from sureflow_rl.evaluation.runner import NOISE_MODES, evaluate

    noise = cfg.eval.get("noise")
    if noise not in NOISE_MODES:
        raise ConfigError(
            f"eval.noise={noise!r}; valid: {', '.join(NOISE_MODES)} (a checkpoint whose config "
            "has no eval.noise was evaluated with z = 0: noise=deterministic)."
        )
    seed = int(cfg.seed) if seed is None else int(seed)
    actor.eval()
    if cfg.eval.get("compile_velocity", False) and not actor.velocity_compiled:
        actor.compile_velocity()
    saved = actor.refine_steps
    if not refine:
        actor.set_sampling(refine_steps=0)
    actor.reset_refinement_summary()
    try:
        result = evaluate(
            make_eval_policy(
                actor,
                replan_interval if replan_interval is not None else cfg.eval.replan_interval,
            ),
            cfg.env.simulator,
            list(tasks),
            int(cfg.eval.episodes_per_task if episodes is None else episodes),
            seed=seed + 10_000,
            num_envs=int(cfg.eval.num_envs),
            parallel=bool(cfg.eval.parallel),
            max_steps=int(cfg.eval.max_steps if max_steps is None else max_steps),
            env_kwargs=env_kwargs(cfg),
            video_dir=str(Path(cfg.out_dir) / "videos") if cfg.eval.video else None,
            noise=noise,
        )
    finally:
        actor.refine_steps = saved
    result.refinement = actor.refinement_summary()
    return result


def resolve_distributed(cfg: DictConfig) -> bool:
    """``train.distributed``: ``auto`` (DDP under torchrun with WORLD_SIZE > 1), true or false."""
    from sureflow_rl.training.distributed import launched_with_torchrun

    value = cfg.train.get("distributed", "auto")
    under_torchrun = launched_with_torchrun()
    if value is None or value == "auto":
        return under_torchrun
    if value is True or value == "true":
        if "RANK" not in os.environ:
            raise ConfigError(
                "train.distributed=true but RANK/WORLD_SIZE are not set: launch with "
                "`torchrun --nproc_per_node=N recipes/train.py ...`."
            )
        return True
    if value is False or value == "false":
        if under_torchrun:
            raise ConfigError(
                f"train.distributed=false under torchrun (WORLD_SIZE={os.environ['WORLD_SIZE']}): "
                "every rank would train its own copy into the same out_dir; use "
                "train.distributed=auto."
            )
        return False
    raise ConfigError(f"train.distributed={value!r}; valid: auto, true, false.")


def set_threads(cfg: DictConfig):
    """``train.num_threads``: ``auto`` (an :class:`~sureflow_rl.training.AdaptiveThreadCount`,
    returned for the training loop to ``tick()``), ``0`` (torch's default) or a fixed count."""
    from sureflow_rl.training import AdaptiveThreadCount

    os.environ.setdefault("MUJOCO_GL", "egl")
    value = cfg.train.get("num_threads", "auto")
    if value == "auto":
        return AdaptiveThreadCount()
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ConfigError(f"train.num_threads={value!r}; valid: auto, 0 (torch default), N >= 1.")
    if value > 0:
        torch.set_num_threads(value)
    return None


# ---------------------------------------------------------------------------- training
def make_trainer(cfg: DictConfig, on_checkpoint=None) -> Trainer:
    """The :class:`~sureflow_rl.training.Trainer` of ``cfg`` (``recipes/config.yaml``'s
    schema): threads, seed, device, DDP, tasks, dataset, actor, replay buffer, loss, optimizer,
    logger and evaluation; resumed from ``out_dir/checkpoints`` when ``cfg.resume``.
    ``on_checkpoint`` is the trainer's (called after each checkpoint)."""
    from sureflow_rl.training import distributed as dist_utils

    threads = set_threads(cfg)  # an adaptive thread count, or None (fixed)
    torch.manual_seed(int(cfg.seed))
    Path(cfg.out_dir).mkdir(parents=True, exist_ok=True)
    device = resolve_device(cfg.device)
    # DDP (train.distributed, auto = on under torchrun): one process per GPU (cuda:LOCAL_RANK,
    # NCCL) or per CPU process (Gloo); rank 0 alone logs, checkpoints and evaluates
    distributed = resolve_distributed(cfg)
    if distributed:
        device = dist_utils.init_distributed(device=device)
    tasks = resolve_tasks(cfg)
    with dist_utils.main_process_first():  # rank 0 collects / imports the demos first
        dataset = make_dataset(cfg, tasks)
    actor, spec = make_actor(cfg, dataset, device)
    rb, rb_generator = make_replay_buffer(cfg, dataset, spec)
    loss = make_loss(cfg, actor)
    optim, sched = make_optimizer(cfg, actor)

    def evaluate_fn(policy, *, refine: bool = True, episodes: int | None = None):
        return evaluate_actor(policy, cfg, tasks, refine=refine, episodes=episodes)

    trainer = Trainer(
        actor, loss, rb, optim, sched, spec=spec, steps=int(cfg.train.steps),
        out_dir=cfg.out_dir, tasks=tasks, device=device, replay_buffer_generator=rb_generator,
        ema_decay=float(cfg.train.ema_decay), keep_checkpoints=int(cfg.train.keep_checkpoints),
        log_every=int(cfg.train.log_every), ckpt_every=int(cfg.train.ckpt_every or 0),
        grad_clip=float(cfg.optim.grad_clip) if cfg.optim.grad_clip else None,
        amp=bool(cfg.train.amp), compile=bool(cfg.train.compile), distributed=distributed,
        logger=make_logger(cfg) if dist_utils.is_main_process() else None, threads=threads,
        evaluate_fn=evaluate_fn, eval_every=int(cfg.train.eval_every or 0),
        eval_episodes=min(5, int(cfg.eval.episodes_per_task)),
        config=OmegaConf.to_container(cfg, resolve=True), on_checkpoint=on_checkpoint,
    )
    if cfg.resume:
        trainer.resume()
        dist_utils.assert_same_on_all_ranks(trainer.step, "resumed step")
    return trainer


def finished_run(marker: Path, config: dict[str, Any]) -> dict[str, Any] | None:
    """The entry a finished run wrote to ``marker`` (JSON with a ``"config"``) if it was trained
    from ``config``, else None (no marker, or another config: the run is trained again)."""
    if not marker.is_file():
        return None
    previous = json.loads(marker.read_text())
    return previous if previous.get("config") == config else None


def train_and_evaluate(cfg: DictConfig) -> tuple[Trainer, dict[str, Any], float]:
    """The main job's run of ``cfg`` in this process: trains (resuming when ``cfg.resume``),
    evaluates with refinement on (and off when ``eval.compare_refinement``) and writes the run's
    outputs (:func:`write_outputs`); returns the trainer, the results and the seconds from
    set-up (demonstrations, model) to the end of training."""
    t0 = time.perf_counter()
    trainer = make_trainer(cfg)
    trainer.train()
    train_time = time.perf_counter() - t0
    results = trainer.evaluate(train_time, compare_refinement=bool(cfg.eval.compare_refinement))
    write_outputs(trainer.out_dir, results, trainer.history)
    return trainer, results, train_time


def write_outputs(out_dir: Path, results: dict, history: list[dict]) -> None:
    """``results.json``, ``results.csv``, ``success.png`` (95% intervals) and ``training.png``
    of a training run (``recipes/train.py``, ``recipes/ablations.py``)."""
    from sureflow_rl.plots import plot_success, plot_training

    (out_dir / "results.json").write_text(json.dumps(results, indent=2))
    with open(out_dir / "results.csv", "w") as f:
        f.write("task,success_rate,success_rate_no_refine,episodes\n")
        for name, r in results["tasks"].items():
            f.write(f"{name},{r['success_rate']:.4f},"
                    f"{r.get('success_rate_no_refine', float('nan')):.4f},{r['episodes']}\n")
    plot_success(out_dir / "success.png", results)
    plot_training(out_dir / "training.png", history)


def format_table(results: dict) -> str:
    """The per-task table printed after a training run, with the paired comparison of
    refinement on and off."""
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


# ---------------------------------------------------------------------------- benchmark runs
def check_stages(cfg: DictConfig, stages: tuple[str, ...]) -> None:
    """``cfg.preset`` (if the config has presets) is one of ``cfg.presets`` and every
    ``cfg.stages`` entry one of ``stages``."""
    if "presets" in cfg and cfg.preset not in cfg.presets:
        raise ConfigError(f"preset={cfg.preset!r}; valid: {list(cfg.presets)}.")
    for stage in cfg.stages:
        if stage not in stages:
            raise ConfigError(f"stages: unknown stage {stage!r}; valid: {stages}.")


def table1_train_config(cfg: DictConfig, seed: int, name: str, tasks: Sequence[str], steps: int,
                        model_overrides: dict[str, Any]) -> DictConfig:
    """The training config of one policy of the Meta-World Table I protocol
    (``recipes/metaworld_table1.yaml`` as ``cfg``): the base config, the preset, the protocol,
    ``model.overrides`` (e.g. ``{"use_urflow": False}``); its ``out_dir`` is
    ``<work_dir>/seed<seed>/<name>``."""
    from hydra import compose

    preset = cfg.presets[cfg.preset]
    tcfg = compose(config_name=cfg.train_config_name, overrides=list(cfg.train_overrides))
    fields = {
        **OmegaConf.to_container(preset.train, resolve=True),
        "seed": int(seed), "out_dir": str(Path(cfg.work_dir) / f"seed{int(seed)}" / name),
        "resume": True, "state_only": False,
        "env.simulator": "metaworld", "env.group": None, "env.tasks": list(tasks),
        "env.max_episode_steps": int(cfg.demos_max_steps),
        "dataset.source": "scripted", "dataset.dir": cfg.demos_dir,
        "dataset.demos_per_task": int(cfg.demos_per_task),
        "train.steps": int(steps), "train.eval_every": 0, "logger.backend": "csv",
        "eval.episodes_per_task": int(cfg.eval.episodes),
        "eval.max_steps": int(cfg.eval.max_steps), "eval.num_envs": int(cfg.eval.num_envs),
        "eval.noise": "random", "eval.video": False, "eval.replan_interval": None,
    }
    for key, value in fields.items():
        OmegaConf.update(tcfg, key, value, force_add=True)
    for key, value in model_overrides.items():
        OmegaConf.update(tcfg, f"model.overrides.{key}", value, force_add=True)
    return tcfg


def libero_train_config(cfg: DictConfig, seed: int, suite: str, tasks: Sequence[str]) -> DictConfig:
    """The training config of a suite's policy in the LIBERO protocol
    (``recipes/libero_suite.yaml`` as ``cfg``): the base config, the preset, LIBERO; its
    ``out_dir`` is ``<work_dir>/seed<seed>/<suite>``."""
    from hydra import compose

    from sureflow_rl.envs.libero import LIBERO_MAX_EPISODE_STEPS

    preset = cfg.presets[cfg.preset]
    tcfg = compose(config_name=cfg.train_config_name, overrides=list(cfg.train_overrides))
    budget = int(LIBERO_MAX_EPISODE_STEPS[suite])  # the demonstrations' episode limit
    fields = {
        **OmegaConf.to_container(preset.train, resolve=True),
        "seed": int(seed), "out_dir": str(Path(cfg.work_dir) / f"seed{int(seed)}" / suite),
        "resume": True, "state_only": False,
        "env.simulator": "libero", "env.group": None, "env.tasks": list(tasks),
        "env.max_episode_steps": budget,
        # evaluation episode i starts from the suite's init state i
        "env.kwargs": {"suite": suite, "init_state_mode": "episode"},
        "dataset.source": "scripted", "dataset.dir": cfg.demos_dir,
        "dataset.demos_per_task": int(cfg.demos_per_task),
        "dataset.env_kwargs": {"init_state_mode": "sampled"},
        "dataset.num_envs": 1,  # the expert reads its env's simulator
        "dataset.task_workers": int(cfg.collect_workers),  # several tasks at once instead
        "dataset.stop_after_success": None,  # LIBERO ends an episode at its success
        "model.task_encoder": "minilm",  # offline weights; LIBERO-PRO rewords the tasks
        "train.steps": int(preset.train_steps), "train.eval_every": 0,
        "logger.backend": "csv",
        "eval.episodes_per_task": int(cfg.eval.episodes),
        "eval.num_envs": int(cfg.eval.num_envs),
        "eval.max_steps": int(cfg.eval.max_steps or budget),
        "eval.noise": "random", "eval.video": False, "eval.replan_interval": None,
    }
    for key, value in fields.items():
        OmegaConf.update(tcfg, key, value, force_add=True, merge=False)
    return tcfg


def trained_actor(logs: SeedLogs, name: str, tcfg: DictConfig, steps: int,
                  task_encoder: str = "saved"):
    """The policy ``name`` trained to ``steps``: loaded when ``logs`` says it is done and its
    saved policy exists (``task_encoder`` as in ``load_trained_policy``: ``"original"`` embeds
    instructions it was not trained on), else trained (resuming from its newest checkpoint) and
    logged. ``tcfg.out_dir`` is claimed for ``tcfg``'s demonstrations first
    (:func:`claim_out_dir`): a policy or checkpoint trained on others is never loaded."""
    data = demonstrations_id(tcfg, tcfg.env.tasks)
    claim_out_dir(Path(tcfg.out_dir), data)
    policy_dir = Path(tcfg.out_dir) / "policy"
    entry = logs.training.get(name)
    if entry and entry["steps"] == steps and (policy_dir / "config.json").is_file():
        actor, _ = load_trained_policy(policy_dir, task_encoder=task_encoder)
        return actor
    trainer = make_trainer(tcfg, on_checkpoint=lambda _: logs.flush())
    trainer.train()
    logs.log_training(name, trainer, demonstrations=data)
    return trainer.ema.module


#: ``<out_dir>/<DEMONSTRATIONS_MARKER>``: the demonstrations a run's checkpoints and policy
#: were trained on (:func:`demonstrations_id`).
DEMONSTRATIONS_MARKER = "demonstrations.json"


def claim_out_dir(out_dir: Path, data: dict[str, str] | None) -> None:
    """Records in ``out_dir`` that its checkpoints and policy are trained on ``data``, or checks
    that they are. Recipes share training directories in the user cache (the URFlow study
    trains into the benchmark recipe's), so a directory's policy may come from other
    demonstrations than a run asks for (an earlier expert version, other counts).

    Raises:
        ConfigError: ``out_dir`` holds checkpoints or a policy trained on other
            demonstrations, or on demonstrations it does not record.
    """
    if data is None:
        return
    marker = out_dir / DEMONSTRATIONS_MARKER
    found = read_json(marker, {}).get("demonstrations")
    trained = any((out_dir / "checkpoints").glob("*.pt")) or (out_dir / "policy").exists()
    if found is None and not trained:
        write_json(marker, {"demonstrations": data})
        return
    if found != data:
        what = "does not record its demonstrations" if found is None else (
            f"was trained on other demonstrations ({marker}: "
            f"{sorted(set(found.items()) - set(data.items()))[:3]} ...)")
        raise ConfigError(
            f"{out_dir} holds checkpoints or a policy that {what}; this run trains on "
            f"{sorted(data.items())[:3]} ...: move it away or set work_dir to another "
            "directory (nothing was loaded or overwritten).")


def evaluate_record(actor: SUREFlowActor, tcfg: DictConfig, task: str, *, refine: bool,
                    episodes: int | None = None, eval_seed: int | None = None,
                    replan_interval: int | None = None, calls: bool = False, **fields):
    """Evaluates ``actor`` on ``task`` (:func:`evaluate_actor`) with the refinement trace
    recorded; ``fields`` are the record's identity (model, kind, group, seed, setting, ...).

    ``eval_seed`` replaces the training seed as the base of the episode seeds (held-out episodes
    for tuning), ``replan_interval`` the config's; ``calls`` also records every planning call's
    statistics (``EvaluationRecord.calls``) and the actor's time (``policy_time_s``).

    The record also carries the git commit of the package source and whether it was dirty
    (:func:`sureflow_rl._provenance.git_state`, computed once per process) and the init state
    of every episode as the env reported it (empty for envs that report none)."""
    from sureflow_rl._provenance import git_state
    from sureflow_rl.evaluation.refinement_trace import RefinementTrace
    from sureflow_rl.evaluation.records import EvaluationRecord

    t0 = time.perf_counter()
    with RefinementTrace(actor) as trace:
        res = evaluate_actor(actor, tcfg, [task], refine=refine, episodes=episodes,
                             seed=eval_seed, replan_interval=replan_interval)
    r = res.per_task[task]

    def trace_args():  # the steps between calls: the interval, else the whole chunk
        interval = replan_interval or tcfg.eval.get("replan_interval") or actor.config.chunk
        return int(tcfg.eval.num_envs), len(r.seeds), r.lengths, int(interval)

    extra, refined = {}, []
    if calls:
        per_call = trace.calls(*trace_args())
        extra = {"calls": per_call, "policy_time_s": trace.call_time_s,
                 "policy_calls": trace.n_calls}
        refined = [ep["fraction"] for ep in per_call] if refine else []
    elif refine:
        refined = trace.per_episode(*trace_args())
    return EvaluationRecord(
        task=task, episode_seeds=list(r.seeds), successes=list(r.successes),
        lengths=list(r.lengths), refinement=dict(res.refinement), refinement_trace=refined,
        time_s=time.perf_counter() - t0, max_steps=int(tcfg.eval.max_steps),
        render_interval=int(res.render_interval), commit=git_state().commit,
        dirty=git_state().dirty, init_state_indices=list(r.init_state_indices), **extra,
        **fields,
    )

"""Scripted-expert demonstration collection into a :mod:`sureflow_rl.data.storage` dataset.

:func:`collect_demonstrations` runs, task by task, a TorchRL :class:`~torchrl.collectors.Collector`
with the scripted expert as its policy over one env or a ``ParallelEnv`` / ``SerialEnv`` of
``num_envs`` differently seeded copies. The collector yields *complete* trajectories
(``trajs_per_batch=1, traj_format="cat"``); an episode is kept when it succeeds at any step
(failed attempts are counted, not stored) until ``demos_per_task`` are kept or
``max_attempts_factor * demos_per_task`` attempts are spent. With ``stop_after_success=k`` the
episode is truncated ``k`` steps after its first success (:class:`StopAfterSuccess`), so a
Meta-World demo is "reach success + k steps" instead of 500 steps.

Collecting again with the same request (simulator, tasks, demos, pixels, resolution, cameras,
seed, ...) reuses the dataset on disk; a partial / corrupt directory or a different request raises
an error naming the directory (``overwrite=True`` redoes it).
"""
from __future__ import annotations

import functools
import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import ExplorationType

from sureflow_rl.data.storage import (
    DemonstrationDataset,
    DemonstrationDatasetError,
    DemonstrationWriter,
    dataset_status,
)

logger = logging.getLogger(__name__)

__all__ = [
    "CollectionSummary",
    "StopAfterSuccess",
    "TaskCollectionStats",
    "collect_demonstrations",
    "make_collection_policy",
    "task_seed",
]

# Fields of the request that must match for a dataset on disk to be reused.
_REQUEST_FIELDS = (
    "simulator",
    "tasks",
    "demos_per_task",
    "pixels",
    "image_size",
    "seed",
    "stop_after_success",
    "require_success",
    "policy",
    "max_episode_steps",
    "env_kwargs",
)


def task_seed(seed: int, task_index: int, worker: int = 0) -> int:
    """Seed of env copy ``worker`` for the ``task_index``-th task (distinct across tasks/workers)."""
    return int(seed) + 100_003 * int(task_index) + 1_009 * int(worker)


class StopAfterSuccess(Transform):
    """Truncate an episode ``steps`` steps after its first success.

    Sets ``("next", "truncated")`` (when the env has it) and ``("next", "done")`` once ``steps``
    steps have elapsed since ``success`` first turned True (``steps=0``: at the success step).
    TorchRL has no such transform (``StepCounter`` truncates on a fixed length only). Meant for a
    single (unbatched) env; wrap each worker of a batched env.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.custom import ToyVLAEnv
        >>> env = TransformedEnv(ToyVLAEnv(success_steps=1), StopAfterSuccess(0))
    """

    def __init__(self, steps: int, success_key: str = "success") -> None:
        super().__init__()
        if steps < 0:
            raise ValueError(f"StopAfterSuccess: steps must be >= 0, got {steps}.")
        self.steps = int(steps)
        self.success_key = success_key
        self._since: int = -1

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._since = -1
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        success = next_tensordict.get(self.success_key, None)
        if success is None:
            raise KeyError(
                f"StopAfterSuccess: the env does not emit {self.success_key!r}; it needs a success flag."
            )
        if self._since >= 0:
            self._since += 1
        elif bool(success.any()):
            self._since = 0
        if self._since >= self.steps:
            done = next_tensordict.get("done")
            next_tensordict.set("done", torch.ones_like(done))
            if "truncated" in next_tensordict.keys():
                trunc = next_tensordict.get("truncated")
                terminated = next_tensordict.get("terminated", torch.zeros_like(trunc))
                next_tensordict.set("truncated", ~terminated)
        return next_tensordict


@dataclass
class TaskCollectionStats:
    """Per-task collection outcome."""

    successes: int = 0
    attempts: int = 0
    steps: int = 0  # stored steps (kept episodes)
    env_steps: int = 0  # all executed env steps (kept + failed episodes)
    time_s: float = 0.0

    @property
    def failures(self) -> int:
        return self.attempts - self.successes

    @property
    def steps_per_s(self) -> float:
        return self.env_steps / self.time_s if self.time_s > 0 else float("nan")

    @property
    def success_rate(self) -> float:
        return self.successes / self.attempts if self.attempts else float("nan")


@dataclass
class CollectionSummary:
    """What :func:`collect_demonstrations` did (or found on disk, ``reused=True``)."""

    path: str
    per_task: dict[str, TaskCollectionStats] = field(default_factory=dict)
    reused: bool = False

    def table(self) -> str:
        header = f"{'task':<28} {'demos':>6} {'attempts':>8} {'kept%':>8} {'steps':>8} {'steps/s':>8} {'time[s]':>8}"
        lines = [header, "-" * len(header)]
        for task, s in self.per_task.items():
            lines.append(
                f"{task:<28} {s.successes:>6d} {s.attempts:>8d} {100 * s.success_rate:>8.1f} "
                f"{s.steps:>8d} {s.steps_per_s:>8.1f} {s.time_s:>8.1f}"
            )
        tag = " (reused from disk)" if self.reused else ""
        lines.append(f"dataset: {self.path}{tag}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "reused": self.reused,
            "per_task": {
                t: {**asdict(s), "failures": s.failures, "steps_per_s": s.steps_per_s}
                for t, s in self.per_task.items()
            },
        }


class _RandomPolicy(TensorDictModuleBase):
    """Seeded uniform random actions within the env's (bounded) action spec.

    For simulators without a scripted expert (dm_control); the spec's own ``rand`` draws from the
    global RNG, hence the dedicated generator.
    """

    def __init__(self, action_spec, seed: int = 0) -> None:
        super().__init__()
        self.in_keys = []
        self.out_keys = ["action"]
        space = getattr(action_spec, "space", None)
        if space is None or not hasattr(space, "low"):
            raise ValueError(f"policy='random' needs a bounded action spec, got {action_spec}.")
        self.register_buffer("low", torch.as_tensor(space.low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(space.high, dtype=torch.float32))
        self._generator = torch.Generator()
        self._generator.manual_seed(int(seed))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = self.low.shape
        if shape[: tensordict.batch_dims] != tensordict.batch_size:
            shape = (*tensordict.batch_size, *shape)
        u = torch.rand(shape, generator=self._generator)
        tensordict.set("action", self.low + (self.high - self.low) * u)
        return tensordict


def make_collection_policy(
    policy: str | Callable[[str, EnvBase], Any],
    simulator: str,
    task: str,
    env: EnvBase,
    seed: int = 0,
):
    """``"expert"`` -> ``sureflow_rl.collectors.experts.make_expert(simulator, task)``; ``"random"``
    -> uniform actions from ``env.action_spec``; a callable ``(task, env) -> policy`` is called."""
    if callable(policy):
        return policy(task, env)
    if policy == "expert":
        from sureflow_rl.collectors.experts import make_expert

        return make_expert(simulator, task)
    if policy == "random":
        return _RandomPolicy(env.full_action_spec["action"], seed=seed)
    raise ValueError(f"policy must be 'expert', 'random' or a callable, got {policy!r}.")


def _default_env_factory(
    simulator: str, task: str, *, seed: int, stop_after_success: int | None, **kwargs
) -> EnvBase:
    from sureflow_rl.envs import make_env

    env = make_env(simulator, task, seed=seed, **kwargs)
    return _add_stop(env, stop_after_success)


def _add_stop(env: EnvBase, stop_after_success: int | None) -> EnvBase:
    if stop_after_success is None:
        return env
    if isinstance(env, TransformedEnv):
        env.append_transform(StopAfterSuccess(stop_after_success))
        return env
    return TransformedEnv(env, StopAfterSuccess(stop_after_success))


def _custom_env_factory(factory, task: str, *, seed: int, stop_after_success: int | None) -> EnvBase:
    return _add_stop(factory(task, seed), stop_after_success)


def _first_instruction(td: TensorDictBase) -> str | None:
    if "language_instruction" not in td.keys():
        return None
    value = td[0].get_non_tensor("language_instruction")
    return None if value is None else str(value)


def _cameras(td: TensorDictBase) -> list[str]:
    obs = td.get("observation", None)
    if obs is None:
        return []
    return sorted(k for k in ("image", "wrist_image") if k in obs.keys())


def _check_existing(path: Path, request: dict[str, Any], overwrite: bool) -> CollectionSummary | None:
    """Return a summary when ``path`` already holds this request; raise on partial / mismatching data."""
    status = dataset_status(path)
    if status in ("missing", "empty") or overwrite:
        return None
    if status == "partial":
        raise DemonstrationDatasetError(
            f"collect_demonstrations: {path} holds a partial dataset (no completion marker: an "
            "earlier collection was interrupted). Pass overwrite=True to redo it."
        )
    try:
        ds = DemonstrationDataset.load(path)
    except DemonstrationDatasetError as err:
        raise DemonstrationDatasetError(
            f"collect_demonstrations: {path} is corrupt ({err}). Pass overwrite=True to redo it."
        ) from err
    stored = ds.metadata.get("request", {})
    diff = {
        k: (stored.get(k), request.get(k))
        for k in _REQUEST_FIELDS
        if json.loads(json.dumps(stored.get(k))) != json.loads(json.dumps(request.get(k)))
    }
    if diff:
        raise FileExistsError(
            f"collect_demonstrations: {path} holds a dataset collected with a different request "
            f"(field: (on disk, requested)) {diff}. Use another out_dir or overwrite=True."
        )
    logger.info("Reusing the demonstration dataset already at %s (same request).", path)
    collection = ds.metadata.get("collection", {})
    summary = CollectionSummary(str(path), reused=True)
    for task in ds.tasks:
        pt = ds.metadata["per_task"][task]
        c = collection.get(task, {})
        summary.per_task[task] = TaskCollectionStats(
            successes=pt["episodes"],
            attempts=pt["attempts"],
            steps=pt["steps"],
            env_steps=c.get("env_steps", 0),
            time_s=c.get("time_s", 0.0),
        )
    return summary


def collect_demonstrations(
    simulator: str,
    tasks: Sequence[str],
    demos_per_task: int,
    out_dir: str | os.PathLike,
    pixels: bool = True,
    image_size: int = 64,
    seed: int = 0,
    num_envs: int = 1,
    max_attempts_factor: float = 3,
    progress: bool = True,
    *,
    stop_after_success: int | None = 10,
    require_success: bool = True,
    policy: str | Callable[[str, EnvBase], Any] = "expert",
    parallel: bool = True,
    max_episode_steps: int | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    env_factory: Callable[[str, int], EnvBase] | None = None,
    overwrite: bool = False,
    frames_per_poll: int = 16,
    mp_start_method: str | None = None,
    step_timeout: float = 300.0,
) -> CollectionSummary:
    """Collect ``demos_per_task`` successful episodes per task with a scripted policy.

    Args:
        simulator: ``"metaworld"``, ``"robosuite"`` or ``"dm_control"`` (passed to
            :func:`sureflow_rl.envs.make_env`; any string when ``env_factory`` is given).
        tasks: task names.
        demos_per_task: episodes kept per task.
        out_dir: dataset directory (see :mod:`sureflow_rl.data.storage`).
        pixels / image_size: env rendering options.
        seed: base seed; copy ``k`` of task ``j`` is seeded with :func:`task_seed` ``(seed, j, k)``.
        num_envs: env copies stepped together (``ParallelEnv`` when ``parallel`` else
            ``SerialEnv``; 1: a plain env).
        max_attempts_factor: stop a task after ``max_attempts_factor * demos_per_task`` attempts
            (it then has fewer demos: logged as a warning and visible in the summary/metadata).
        progress: show a tqdm bar.

    Keyword Args:
        stop_after_success: truncate episodes this many steps after the first success
            (``None``: run to the env's own end, e.g. 500 steps in Meta-World).
        require_success: keep only episodes that succeed at some step (``False`` keeps every
            episode, e.g. for ``policy="random"`` on dm_control, which has no success notion).
        policy: ``"expert"`` (``sureflow_rl.collectors.experts.make_expert``), ``"random"``, or a
            callable ``(task, env) -> policy``.
        max_episode_steps: episode length passed to ``make_env`` (``None``: the env's default).
        env_kwargs: extra ``make_env`` options (cameras...), recorded in the metadata.
        env_factory: ``(task, seed) -> EnvBase`` replacing ``make_env`` (tests, custom envs).
            Must be picklable for ``ParallelEnv``.
        overwrite: redo a partial / corrupt / different dataset at ``out_dir``.
        frames_per_poll: env steps per env copy between the collector's trajectory checks.
        mp_start_method: ``ParallelEnv`` start method (``None``: TorchRL's default ``"spawn"``;
            ``"fork"`` starts workers ~50x faster on CPU-only machines, but deadlocked with
            MuJoCo rendering (``pixels=True``) in our measurements: keep the default for images).
        step_timeout: seconds a ``ParallelEnv`` waits for a worker before failing.

    Returns:
        a :class:`CollectionSummary` (``reused=True`` when the dataset on disk was reused).

    Examples:
        >>> summary = collect_demonstrations("metaworld", ["reach-v3"], 2, "/tmp/demos",
        ...                                  pixels=False)  # doctest: +SKIP
        >>> print(summary.table())  # doctest: +SKIP
    """
    if demos_per_task < 1:
        raise ValueError(f"demos_per_task must be >= 1, got {demos_per_task}.")
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
    if not tasks:
        raise ValueError("tasks is empty.")
    tasks = [str(t) for t in tasks]
    env_kwargs = dict(env_kwargs or {})
    path = Path(out_dir)
    request = {
        "simulator": str(simulator),
        "tasks": tasks,
        "demos_per_task": int(demos_per_task),
        "pixels": bool(pixels),
        "image_size": int(image_size),
        "seed": int(seed),
        "stop_after_success": stop_after_success,
        "require_success": bool(require_success),
        "policy": policy if isinstance(policy, str) else getattr(policy, "__name__", repr(policy)),
        "max_episode_steps": max_episode_steps,
        "env_kwargs": env_kwargs,
        "max_attempts_factor": max_attempts_factor,
        "num_envs": int(num_envs),
    }
    existing = _check_existing(path, request, overwrite)
    if existing is not None:
        return existing

    make_kwargs = dict(env_kwargs)
    if env_factory is None:
        make_kwargs.update(pixels=bool(pixels), image_size=int(image_size))
        if max_episode_steps is not None:
            make_kwargs["max_episode_steps"] = int(max_episode_steps)

    metadata = {
        "simulator": str(simulator),
        "tasks": tasks,
        "instructions": {},
        "pixels": bool(pixels),
        "image_size": [int(image_size), int(image_size)] if pixels else None,
        "seed": int(seed),
        "request": request,
    }
    writer = DemonstrationWriter(path, metadata, overwrite=overwrite)
    max_attempts = max(demos_per_task, int(round(max_attempts_factor * demos_per_task)))
    summary = CollectionSummary(str(path))
    collection_meta: dict[str, Any] = {}
    cameras: list[str] = []

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(tasks) * demos_per_task, desc=f"collect {simulator}", unit="demo")
    try:
        for j, task in enumerate(tasks):
            stats = TaskCollectionStats()
            summary.per_task[task] = stats
            seeds = [task_seed(seed, j, k) for k in range(num_envs)]
            if env_factory is None:
                fns = [
                    functools.partial(
                        _default_env_factory, simulator, task, seed=s,
                        stop_after_success=stop_after_success, **make_kwargs,
                    )
                    for s in seeds
                ]
            else:
                fns = [
                    functools.partial(
                        _custom_env_factory, env_factory, task, seed=s,
                        stop_after_success=stop_after_success,
                    )
                    for s in seeds
                ]
            if num_envs == 1:
                env = fns[0]()
            elif parallel:
                env = ParallelEnv(num_envs, fns, mp_start_method=mp_start_method)
                env.start()
                # a hung worker fails the collection instead of blocking it forever
                env.BATCHED_PIPE_TIMEOUT = float(step_timeout)
            else:
                env = SerialEnv(num_envs, fns)
            t0 = time.perf_counter()
            collector = None
            try:
                task_policy = make_collection_policy(policy, simulator, task, env, seeds[0])
                collector = Collector(
                    env,
                    task_policy,
                    frames_per_batch=num_envs * int(frames_per_poll),
                    total_frames=-1,
                    trajs_per_batch=1,
                    traj_format="cat",
                    exploration_type=ExplorationType.DETERMINISTIC,
                    auto_register_policy_transforms=False,
                )
                for traj in collector:
                    stats.attempts += 1
                    stats.env_steps += traj.shape[0]
                    success = traj.get(("next", "success"), None)
                    if require_success and success is None:
                        raise KeyError(
                            f"collect_demonstrations: task {task!r} emits no ('next', 'success') "
                            "entry; pass require_success=False to keep every episode."
                        )
                    ok = (not require_success) or bool(success.any())
                    if ok:
                        instruction = _first_instruction(traj)
                        writer.add_episode(traj, task, instruction=instruction)
                        stats.successes += 1
                        stats.steps += traj.shape[0]
                        if not cameras:
                            cameras = _cameras(traj)
                        if bar is not None:
                            bar.update(1)
                    else:
                        writer.record_failures(task)
                    if bar is not None:
                        bar.set_postfix(task=task, attempts=stats.attempts, ok=stats.successes)
                    if stats.successes >= demos_per_task or stats.attempts >= max_attempts:
                        break
            finally:
                if collector is not None:
                    collector.shutdown()
                if not env.is_closed:
                    env.close()
            stats.time_s = time.perf_counter() - t0
            collection_meta[task] = {
                "env_steps": stats.env_steps,
                "time_s": stats.time_s,
                "seeds": seeds,
            }
            if stats.successes < demos_per_task:
                logger.warning(
                    "Task %s: only %d/%d successful demos after %d attempts.",
                    task, stats.successes, demos_per_task, stats.attempts,
                )
            logger.info(
                "Task %s: %d demos, %d attempts, %d env steps in %.1fs (%.1f steps/s)",
                task, stats.successes, stats.attempts, stats.env_steps, stats.time_s,
                stats.steps_per_s,
            )
    finally:
        if bar is not None:
            bar.close()
    if writer.num_episodes == 0:
        shutil.rmtree(path, ignore_errors=True)
        raise RuntimeError(
            f"collect_demonstrations: no successful episode for any task, nothing written to "
            f"{path}:\n{summary.table()}"
        )
    writer.metadata["collection"] = collection_meta
    writer.metadata["cameras"] = cameras
    writer.metadata["num_envs"] = int(num_envs)
    writer.close()
    return summary

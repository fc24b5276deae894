"""Scripted-expert demonstration collection into a per-task cache of
:mod:`sureflow_rl.data.storage` datasets.

:func:`collect_demonstrations` runs, task by task, a TorchRL :class:`~torchrl.collectors.Collector`
with the scripted expert as its policy over one env or a ``ParallelEnv`` / ``SerialEnv`` of
``num_envs`` env copies. The collector yields *complete* trajectories (``trajs_per_batch=1,
traj_format="cat"``); an episode is kept when it succeeds at any step (failed attempts are
counted, not stored). With ``stop_after_success=k`` the episode is truncated ``k`` steps after its
first success (:class:`StopAfterSuccess`), so a Meta-World demo is "reach success + k steps"
instead of 500 steps.

**Seeding, independent of the task list and of** ``num_envs``: attempt (episode) ``i`` of a task
runs on an env re-seeded at its reset with :func:`task_seed` ``(seed, task, i)``, a hash of the
task *name* (:func:`sureflow_rl.envs.seeding.name_seed`). Env copy ``k`` of ``n`` runs the
attempts ``k, k + n, k + 2n, ...`` (the :class:`_AttemptSeeder` transform inside every copy
counts its finished episodes); finished trajectories are buffered by attempt index and consumed
in attempt order, and collection stops once the completed prefix of attempts holds
``demos_per_task`` kept episodes or ``max_attempts`` attempts. The kept episodes are therefore the
same for any ``num_envs`` and any position of the task in the list (trajectories that the other
copies finished past that point are dropped). This keeps TorchRL's ``Collector`` (auto-resets,
partial resets of batched envs, trajectory assembly): the seeding happens inside each env copy at
its own resets, so the order in which the collector steps, resets and yields does not matter.

The request is a :class:`CollectionRequest` (what to collect: simulator, rendering, seed,
stopping rule, policy, env options) and the run a :class:`CollectionOptions` (how: env copies,
backend, timeouts); :func:`collect_request` takes both, :func:`collect_demonstrations` their
fields as arguments.

**Cache**: ``out_dir`` is a cache root (default
:func:`~sureflow_rl.collectors.cache.default_cache_dir`, ``~/.cache/sureflow_rl/demos``, shared
by every checkout and working directory) holding one dataset per task, keyed by everything that
changes its content
(:meth:`CollectionRequest.task_request`, the fields of :data:`_TASK_REQUEST_FIELDS`, among them
the scripted expert's version, :data:`~sureflow_rl.collectors.policies.EXPERT_VERSIONS`; not the
task list, not the :class:`CollectionOptions`)::

    <out_dir>/<simulator>/<task>/<px64|state>_<demos>demos_seed<seed>_<digest>/

Collecting any task list reuses the tasks on disk and collects only the missing ones; the
returned :class:`CollectionSummary` assembles the multi-task dataset
(:meth:`CollectionSummary.dataset`). A task is written into a temporary directory next to its
final place and moved there with one ``os.rename`` (atomic), so concurrent runs sharing the cache
never see a half-written entry; the loser of a race verifies and reuses the winner's entry. A
partial / corrupt entry raises an error naming it (``overwrite=True`` redoes it).

Collection leaves torch's process state as it found it (thread count, global RNG): TorchRL's
``ParallelEnv`` changes the parent's thread count when it starts and closes its workers.
"""
from __future__ import annotations

import contextlib
import functools
import logging
import os
import shutil
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import Unbounded
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import ExplorationType

from sureflow_rl.collectors.cache import (
    CACHE_VERSION,
    combined_on_disk,
    default_cache_dir,
    entry_path,
    legacy_request,
    load_entry,
    makedirs,
    place_entry,
    remove_if_empty,
    tmp_sibling,
    write_cache_marker,
)
from sureflow_rl.collectors.policies import (
    ATTEMPT_KEY,
    ATTEMPT_STEP_KEY,
    expert_version,
    make_collection_policy,
)
from sureflow_rl.data.storage import (
    DemonstrationDataset,
    DemonstrationWriter,
    dataset_status,
)
from sureflow_rl.envs._common import keep_thread_count
from sureflow_rl.envs.seeding import name_seed
from sureflow_rl.envs.transforms import StopAfterSuccess

logger = logging.getLogger(__name__)

__all__ = [
    "CollectionOptions",
    "CollectionRequest",
    "CollectionSummary",
    "TaskCollectionStats",
    "collect_demonstrations",
    "collect_request",
    "task_seed",
]

# Fields of the per-task request: everything that changes a task's demonstrations. The cache entry
# is keyed by their digest; the task list and num_envs are deliberately absent.
_TASK_REQUEST_FIELDS = (
    "cache_version",
    "simulator",
    "task",
    "pixels",
    "image_size",
    "demos_per_task",
    "seed",
    "stop_after_success",
    "require_success",
    "policy",
    "expert_version",
    "max_episode_steps",
    "env_kwargs",
    "max_attempts_factor",
)


def task_seed(seed: int, task: str, attempt: int = 0) -> int:
    """Seed of attempt (episode) ``attempt`` of ``task`` in a collection seeded ``seed``.

    Depends on the task *name*, not its position in a task list, nor on which env copy runs it.

    Examples:
        >>> task_seed(0, "reach-v3", 1) == task_seed(0, "reach-v3", 1) != task_seed(0, "push-v3", 1)
        True
    """
    return name_seed(seed, str(task), "collect", attempt)


class _AttemptSeeder(Transform):
    """Numbers the episodes of env copy ``worker`` of ``num_workers`` and seeds each one.

    The copy runs attempts ``worker, worker + num_workers, ...``: the attempt index advances when
    an episode finishes (a step returns ``done``), and every reset first re-seeds the base env
    with :func:`task_seed` ``(seed, task, attempt)`` (``_reset_env_preprocess`` runs before the
    base env's reset). A reset before the current attempt finished (e.g. the collector's initial
    reset) re-seeds with the same seed, so it restarts the same attempt. Writes ``"attempt"`` and
    ``"attempt_step"`` (int64) into every reset / step output: the trajectories carry their
    attempt index, and the random policy seeds its draws with it. Must be the LAST transform of an
    unbatched env (it reads the final ``done``).
    """

    def __init__(self, seed: int, task: str, worker: int = 0, num_workers: int = 1) -> None:
        super().__init__(in_keys=[], out_keys=[ATTEMPT_KEY, ATTEMPT_STEP_KEY])
        if not 0 <= worker < num_workers:
            raise ValueError(f"_AttemptSeeder: worker={worker} not in [0, {num_workers}).")
        self.seed = int(seed)
        self.task = str(task)
        self.worker = int(worker)
        self.num_workers = int(num_workers)
        self._finished = 0
        self._step_count = 0

    @property
    def attempt(self) -> int:
        return self.worker + self.num_workers * self._finished

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        parent = self.parent
        if parent is None:
            raise RuntimeError("_AttemptSeeder must be appended to an env (TransformedEnv).")
        parent.base_env.set_seed(task_seed(self.seed, self.task, self.attempt), static_seed=True)
        return tensordict

    def _write(self, td: TensorDictBase) -> None:
        td.set(ATTEMPT_KEY, torch.tensor(self.attempt, dtype=torch.int64, device=td.device))
        step = torch.tensor(self._step_count, dtype=torch.int64, device=td.device)
        td.set(ATTEMPT_STEP_KEY, step)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        self._step_count = 0
        self._write(tensordict_reset)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._step_count += 1
        self._write(next_tensordict)
        if bool(next_tensordict.get("done").any()):
            self._finished += 1
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        for key in (ATTEMPT_KEY, ATTEMPT_STEP_KEY):
            observation_spec[key] = Unbounded(
                shape=observation_spec.shape, dtype=torch.int64, device=observation_spec.device
            )
        return observation_spec


@dataclass
class TaskCollectionStats:
    """Per-task collection outcome (``reused``: read from the cache entry at ``path``)."""

    successes: int = 0
    attempts: int = 0  # attempts of the completed prefix that decided the task (see module doc)
    steps: int = 0  # stored steps (kept episodes)
    env_steps: int = 0  # all executed env steps (kept + failed + dropped episodes)
    time_s: float = 0.0
    path: str | None = None  # the task's cache entry (None: no episode kept, nothing cached)
    reused: bool = False
    # one record per kept episode, in storage order (see :func:`_episode_record`); empty for
    # entries cached before the records existed
    episodes: list[dict[str, Any]] = field(default_factory=list)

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
    """What :func:`collect_demonstrations` did, per task in the requested order.

    ``path`` is the cache root; ``reused`` is True when every task came from the cache. Build the
    training dataset with :meth:`dataset`.
    """

    path: str
    per_task: dict[str, TaskCollectionStats] = field(default_factory=dict)
    reused: bool = False

    @property
    def tasks(self) -> list[str]:
        return list(self.per_task)

    def table(self) -> str:
        header = (
            f"{'task':<28} {'demos':>6} {'attempts':>8} {'kept%':>8} {'steps':>8} "
            f"{'steps/s':>8} {'time[s]':>8} {'from':>6}"
        )
        lines = [header, "-" * len(header)]
        for task, s in self.per_task.items():
            lines.append(
                f"{task:<28} {s.successes:>6d} {s.attempts:>8d} {100 * s.success_rate:>8.1f} "
                f"{s.steps:>8d} {s.steps_per_s:>8.1f} {s.time_s:>8.1f} "
                f"{'cache' if s.reused else 'run':>6}"
            )
        tag = " (every task reused from the cache)" if self.reused else ""
        lines.append(f"cache: {self.path}{tag}")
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

    def dataset(self, in_memory: bool = True) -> DemonstrationDataset:
        """The multi-task dataset over :attr:`tasks`, in the requested order.

        ``task_id`` is the index of the task in the requested list, ``episode`` runs over all
        tasks (the tasks' episodes in list order), instructions come per task. A task that kept no
        episode is listed (``per_task`` counts its attempts) without data.

        One task: its cache entry itself, memory-mapped, no copy. Several:
        :meth:`DemonstrationDataset.concatenate` of the entries, in RAM
        with ``in_memory=True`` (the replay buffer copies its keys to RAM anyway), or, with
        ``in_memory=False``, written once as a memory-mapped dataset under
        ``<cache>/_combined/<digest>/`` (digest of the task order and of the entries' checksums,
        reused by later runs, moved into place atomically like the entries) so that a dataset
        larger than RAM stays file-backed. ``_combined`` is derived data: deleting it is safe.

        Raises:
            RuntimeError: no task kept any episode.

        Examples:
            >>> summary = collect_demonstrations("metaworld", ["reach-v3", "push-v3"], 2,
            ...                                  "demos", pixels=False)  # doctest: +SKIP
            >>> ds = summary.dataset()  # doctest: +SKIP
            >>> ds.tasks  # doctest: +SKIP
            ['reach-v3', 'push-v3']
        """
        tasks = self.tasks
        parts, extra = self._parts()
        if len(parts) == 1 and parts[0].tasks == tasks:
            return parts[0]
        if in_memory:
            return DemonstrationDataset.concatenate(parts, tasks, path=self.path, metadata=extra)
        return combined_on_disk(Path(self.path), parts, tasks, extra)

    def export(self, path: str | os.PathLike, *, overwrite: bool = False) -> DemonstrationDataset:
        """Write the multi-task dataset of :meth:`dataset` as a standalone dataset directory.

        ``path`` gets the format of :mod:`sureflow_rl.data.storage` (what
        :meth:`DemonstrationDataset.load`, ``dataset.source=dir`` of the training recipe and
        ``calibration.dataset_dir`` of the evaluation recipe read); written next to ``path`` and
        renamed into place.

        Raises:
            FileExistsError: ``path`` exists and is not empty (``overwrite=True`` replaces it).
        """
        path = Path(path)
        status = dataset_status(path)
        if status not in ("missing", "empty") and not overwrite:
            raise FileExistsError(
                f"CollectionSummary.export: {path} already exists ({status}). Pass "
                "overwrite=True to replace it."
            )
        parts, extra = self._parts()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = tmp_sibling(path)
        try:
            DemonstrationDataset.concatenate(parts, self.tasks, prefix=tmp, metadata=extra)
            if not place_entry(tmp, path, overwrite):
                raise FileExistsError(
                    f"CollectionSummary.export: another process wrote {path} meanwhile."
                )
        finally:
            if tmp.exists():
                shutil.rmtree(tmp)
        return DemonstrationDataset.load(path)

    def _parts(self) -> tuple[list[DemonstrationDataset], dict[str, Any]]:
        """The cache entries of the tasks that kept episodes, and the counts of the others."""
        parts = [DemonstrationDataset.load(s.path) for s in self.per_task.values() if s.path]
        if not parts:
            raise RuntimeError(
                f"CollectionSummary: no task of {self.tasks} kept an episode:\n{self.table()}"
            )
        extra = {
            "per_task": {
                t: {"episodes": 0, "steps": 0, "attempts": s.attempts, "failures": s.failures}
                for t, s in self.per_task.items()
                if s.path is None
            },
            "collection": {
                t: {"env_steps": s.env_steps, "time_s": s.time_s}
                for t, s in self.per_task.items()
                if s.path is None
            },
        }
        return parts, extra


def _make_default_env(simulator: str, task: str, seed: int, **kwargs) -> EnvBase:
    from sureflow_rl.envs import make_env

    return make_env(simulator, task, seed=seed, **kwargs)


def _add_stop(env: EnvBase, stop_after_success: int | None) -> EnvBase:
    if stop_after_success is None:
        return env
    return _append_transform(env, StopAfterSuccess(stop_after_success))


def _append_transform(env: EnvBase, transform: Transform) -> EnvBase:
    if isinstance(env, TransformedEnv):
        env.append_transform(transform)
        return env
    return TransformedEnv(env, transform)


def _worker_env(
    make: Callable[[int], EnvBase],
    task: str,
    *,
    seed: int,
    worker: int,
    num_workers: int,
    stop_after_success: int | None,
) -> EnvBase:
    """Env copy ``worker``: ``make(seed)`` + :class:`StopAfterSuccess` + :class:`_AttemptSeeder`."""
    env = _add_stop(make(task_seed(seed, task, worker)), stop_after_success)
    return _append_transform(env, _AttemptSeeder(seed, task, worker, num_workers))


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


def _policy_name(policy: str | Callable) -> str:
    if isinstance(policy, str):
        return policy
    # module + qualified name: stable across processes (a repr with an address would never match)
    qualname = getattr(policy, "__qualname__", None)
    if qualname is None:
        return repr(policy)
    return f"{getattr(policy, '__module__', '')}.{qualname}"


def _stats_from_entry(ds: DemonstrationDataset, task: str) -> TaskCollectionStats:
    pt = ds.metadata["per_task"][task]
    c = ds.metadata.get("collection", {}).get(task, {})
    return TaskCollectionStats(
        successes=pt["episodes"],
        attempts=pt["attempts"],
        steps=pt["steps"],
        env_steps=c.get("env_steps", 0),
        time_s=c.get("time_s", 0.0),
        path=str(ds.path),
        reused=True,
        episodes=list(c.get("episodes", [])),
    )


@contextlib.contextmanager
def _torch_process_state() -> Iterator[None]:
    """Restore torch's intra-op thread count and global (CPU) RNG state on exit.

    ``ParallelEnv`` sets the parent's thread count to ``max(1, n - workers)`` when it starts its
    workers and to ``min(n at torchrl import, n + workers)`` when it closes them: a training run
    that asked for 1 thread then trained with 2 after collecting, and its floating-point
    reductions (hence its weights) differed from the same run reading the cache. The RNG is
    restored for the same reason: whatever an env or policy draws from torch's global generator
    must not shift the draws of the training that follows.
    """
    rng = torch.get_rng_state()
    try:
        with keep_thread_count():
            yield
    finally:
        torch.set_rng_state(rng)


@dataclass(frozen=True)
class CollectionRequest:
    """What :func:`collect_request` collects for every task: the options that decide its data.

    Every field but ``env_factory`` goes into the per-task cache key (:meth:`task_request`,
    module docstring), so two requests with equal fields share their cache entries. Values are
    normalized on construction (``int`` / ``bool`` / ``float``, ``env_kwargs`` copied to a dict).

    Args:
        simulator: ``"metaworld"``, ``"robosuite"``, ``"dm_control"`` or ``"libero"`` (passed to
            :func:`sureflow_rl.envs.make_env`; with ``env_factory``, any string naming the env
            family: it is part of the cache key).
        demos_per_task: episodes kept per task (>= 1).
        pixels / image_size: env rendering options.
        seed: base seed; attempt ``i`` of ``task`` is seeded with :func:`task_seed`
            ``(seed, task, i)``.
        stop_after_success: truncate episodes this many steps after the first success
            (``None``: run to the env's own end, e.g. 500 steps in Meta-World).
        require_success: keep only episodes that succeed at some step (``False`` keeps every
            episode, e.g. for ``policy="random"`` on dm_control, which has no success notion).
        policy: ``"expert"`` (``sureflow_rl.collectors.experts.make_expert``), ``"random"``, or a
            callable ``(task, env) -> policy`` (its module + qualified name is part of the key).
        max_episode_steps: episode length passed to ``make_env`` (``None``: the env's default).
        env_kwargs: extra ``make_env`` options (cameras...), part of the cache key.
        max_attempts_factor: stop a task after ``max_attempts_factor * demos_per_task`` attempts.
        env_factory: ``(task, seed) -> EnvBase`` replacing ``make_env`` (tests, custom envs; not
            part of the key). Must be picklable for ``ParallelEnv``; ``env.set_seed`` must fix
            the next episode.

    Examples:
        >>> request = CollectionRequest("metaworld", 10, pixels=False)
        >>> key = request.task_request("reach-v3")
        >>> key["task"], key["demos_per_task"], key["policy"], request.max_attempts
        ('reach-v3', 10, 'expert', 30)
    """

    simulator: str
    demos_per_task: int
    pixels: bool = True
    image_size: int = 64
    seed: int = 0
    stop_after_success: int | None = 10
    require_success: bool = True
    policy: str | Callable[[str, EnvBase], Any] = "expert"
    max_episode_steps: int | None = None
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    max_attempts_factor: float = 3
    env_factory: Callable[[str, int], EnvBase] | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if int(self.demos_per_task) < 1:
            raise ValueError(f"demos_per_task must be >= 1, got {self.demos_per_task}.")
        normalized = {
            "simulator": str(self.simulator),
            "demos_per_task": int(self.demos_per_task),
            "pixels": bool(self.pixels),
            "image_size": int(self.image_size),
            "seed": int(self.seed),
            "stop_after_success": _optional_int(self.stop_after_success),
            "require_success": bool(self.require_success),
            "max_episode_steps": _optional_int(self.max_episode_steps),
            "env_kwargs": dict(self.env_kwargs or {}),
            "max_attempts_factor": float(self.max_attempts_factor),
        }
        for name, value in normalized.items():
            object.__setattr__(self, name, value)  # frozen: normalize once, here

    @property
    def max_attempts(self) -> int:
        """Attempts after which a task stops, whatever it kept (at least ``demos_per_task``)."""
        return max(self.demos_per_task, int(round(self.max_attempts_factor * self.demos_per_task)))

    def task_request(self, task: str) -> dict[str, Any]:
        """The cache key of ``task``: the fields of :data:`_TASK_REQUEST_FIELDS`, in that order
        (``expert_version`` only for the scripted expert).

        Its JSON digest names the task's cache entry, and it is stored in the entry's metadata
        (``"request"``).
        """
        values = {
            "cache_version": CACHE_VERSION,
            "simulator": self.simulator,
            "task": str(task),
            "pixels": self.pixels,
            "image_size": self.image_size,
            "demos_per_task": self.demos_per_task,
            "seed": self.seed,
            "stop_after_success": self.stop_after_success,
            "require_success": self.require_success,
            "policy": _policy_name(self.policy),
            "expert_version": expert_version(self.policy, self.simulator),
            "max_episode_steps": self.max_episode_steps,
            "env_kwargs": dict(self.env_kwargs),
            "max_attempts_factor": self.max_attempts_factor,
        }
        # no expert, no version: the keys of "random" and callables are what they were before
        # the field existed, so their cache entries keep their names
        return {k: values[k] for k in _TASK_REQUEST_FIELDS
                if not (k == "expert_version" and values[k] is None)}

    def env_maker(self, task: str) -> Callable[[int], EnvBase]:
        """``seed -> EnvBase``: one env copy of ``task`` (``make_env`` or ``env_factory``)."""
        if self.env_factory is not None:
            return functools.partial(self.env_factory, task)
        # the rendering options override env_kwargs entries of the same name
        kwargs = {**self.env_kwargs, "pixels": self.pixels, "image_size": self.image_size}
        if self.max_episode_steps is not None:
            kwargs["max_episode_steps"] = self.max_episode_steps
        return functools.partial(_make_default_env, self.simulator, task, **kwargs)


@dataclass(frozen=True)
class CollectionOptions:
    """How :func:`collect_request` runs: none of it changes the demonstrations or the cache key.

    Args:
        num_envs: env copies stepped together (``ParallelEnv`` when ``parallel`` else
            ``SerialEnv``; 1: a plain env).
        parallel: ``ParallelEnv`` (one process per copy) rather than ``SerialEnv``.
        mp_start_method: ``ParallelEnv`` start method (``None``: TorchRL's default ``"spawn"``;
            ``"fork"`` starts workers ~50x faster on CPU-only machines, but deadlocked with
            MuJoCo rendering (``pixels=True``) in our measurements: keep the default for images).
        step_timeout: seconds a ``ParallelEnv`` waits for a worker before failing.
        frames_per_poll: env steps per env copy between the collector's trajectory checks.
        overwrite: redo the requested tasks' cache entries even when they are complete.
        progress: show a tqdm bar.
        task_workers: tasks collected at once, each in a spawned single-threaded process
            (:func:`~sureflow_rl.collectors.workers.map_in_processes`): for experts that act in
            one unbatched env (LIBERO's), the way to use several cores. A task's
            demonstrations depend on its seeds only, not on this. Needs a picklable request
            (a named policy, no local ``env_factory``).

    Examples:
        >>> CollectionOptions(num_envs=4, parallel=False).num_envs
        4
    """

    num_envs: int = 1
    parallel: bool = True
    mp_start_method: str | None = None
    step_timeout: float = 300.0
    frames_per_poll: int = 16
    overwrite: bool = False
    progress: bool = True
    task_workers: int = 1

    def __post_init__(self) -> None:
        for name in ("num_envs", "task_workers"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}.")
            object.__setattr__(self, name, int(getattr(self, name)))


def _optional_int(value: int | None) -> int | None:
    return None if value is None else int(value)


def collect_demonstrations(
    simulator: str,
    tasks: Sequence[str],
    demos_per_task: int,
    out_dir: str | os.PathLike | None = None,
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
    task_workers: int = 1,
) -> CollectionSummary:
    """Collect (or reuse from the cache) ``demos_per_task`` successful episodes per task.

    The flat form of :func:`collect_request`: the arguments are the fields of a
    :class:`CollectionRequest` (what is collected: ``simulator``, ``demos_per_task``,
    ``pixels``, ``image_size``, ``seed``, ``max_attempts_factor``, ``stop_after_success``,
    ``require_success``, ``policy``, ``max_episode_steps``, ``env_kwargs``, ``env_factory``)
    and of a :class:`CollectionOptions` (how: ``num_envs``, ``parallel``, ``mp_start_method``,
    ``step_timeout``, ``frames_per_poll``, ``overwrite``, ``progress``, ``task_workers``),
    documented there.

    Args:
        simulator: see :class:`CollectionRequest`.
        tasks: task names (the order of the assembled dataset, see
            :meth:`CollectionSummary.dataset`).
        demos_per_task: episodes kept per task.
        out_dir: the cache root: one dataset per task under
            ``<out_dir>/<simulator>/<task>/<request>/`` (module docstring); None: the user
            cache, :func:`~sureflow_rl.collectors.cache.default_cache_dir`.
        pixels / image_size / seed / max_attempts_factor: see :class:`CollectionRequest`.
        num_envs / progress: see :class:`CollectionOptions` (``num_envs`` does not change the
            demonstrations).

    Keyword Args:
        stop_after_success / require_success / policy / max_episode_steps / env_kwargs /
            env_factory: see :class:`CollectionRequest`.
        parallel / overwrite / frames_per_poll / mp_start_method / step_timeout /
            task_workers: see :class:`CollectionOptions`.

    Returns:
        a :class:`CollectionSummary` (per task: counts, cache entry, whether it was reused);
        :meth:`CollectionSummary.dataset` gives the multi-task dataset.

    Raises:
        DemonstrationDatasetError: a requested task's cache entry is partial or corrupt (the
            message names it; ``overwrite=True`` redoes it).
        RuntimeError: no task kept any episode (nothing is written).

    Examples:
        >>> summary = collect_demonstrations("metaworld", ["reach-v3"], 2, "/tmp/demos",
        ...                                  pixels=False)  # doctest: +SKIP
        >>> print(summary.table())  # doctest: +SKIP
        >>> ds = summary.dataset()  # doctest: +SKIP
    """
    request = CollectionRequest(
        simulator, demos_per_task, pixels=pixels, image_size=image_size, seed=seed,
        stop_after_success=stop_after_success, require_success=require_success, policy=policy,
        max_episode_steps=max_episode_steps, env_kwargs=env_kwargs or {},
        max_attempts_factor=max_attempts_factor, env_factory=env_factory,
    )
    options = CollectionOptions(
        num_envs=num_envs, parallel=parallel, mp_start_method=mp_start_method,
        step_timeout=step_timeout, frames_per_poll=frames_per_poll, overwrite=overwrite,
        progress=progress, task_workers=task_workers,
    )
    return collect_request(request, tasks, out_dir, options)


def collect_request(
    request: CollectionRequest,
    tasks: Sequence[str],
    out_dir: str | os.PathLike | None = None,
    options: CollectionOptions | None = None,
) -> CollectionSummary:
    """Collect (or reuse from the cache under ``out_dir``) ``request`` for every task.

    ``out_dir=None`` is the user cache (:func:`~sureflow_rl.collectors.cache.default_cache_dir`).

    Same as :func:`collect_demonstrations`, with the request and the run options as
    :class:`CollectionRequest` / :class:`CollectionOptions` (default options: one env, a
    progress bar).

    Examples:
        >>> request = CollectionRequest("metaworld", 2, pixels=False)
        >>> summary = collect_request(request, ["reach-v3"], "/tmp/demos",
        ...                           CollectionOptions(progress=False))  # doctest: +SKIP
        >>> summary.per_task["reach-v3"].successes  # doctest: +SKIP
        2
    """
    options = CollectionOptions() if options is None else options
    tasks = _task_list(tasks)
    root = default_cache_dir() if out_dir is None else Path(out_dir)
    summary = CollectionSummary(str(root))
    bar = _progress_bar(options, len(tasks) * request.demos_per_task, request.simulator)
    try:
        with _torch_process_state():
            todo = []
            for task in tasks:
                stats = _cached_stats(request, task, root, options)
                if stats is None:
                    todo.append(task)
                    continue
                summary.per_task[task] = stats
                if bar is not None:
                    bar.update(stats.successes)
            for task, stats in _collect_tasks(request, todo, root, options, bar):
                summary.per_task[task] = stats
    finally:
        if bar is not None:
            bar.close()
    summary.per_task = {t: summary.per_task[t] for t in tasks}  # the tasks' order
    summary.reused = all(s.reused for s in summary.per_task.values())
    if not any(s.path for s in summary.per_task.values()):
        raise RuntimeError(
            f"collect_demonstrations: no successful episode for any task, nothing written to "
            f"{root}:\n{summary.table()}"
        )
    return summary


def _task_list(tasks: Sequence[str]) -> list[str]:
    if not tasks:
        raise ValueError("tasks is empty.")
    tasks = [str(t) for t in tasks]
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks has duplicates: {tasks}.")
    return tasks


def _progress_bar(options: CollectionOptions, total: int, simulator: str):
    if not options.progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=f"collect {simulator}", unit="demo")


def _cached_stats(
    request: CollectionRequest, task: str, root: Path, options: CollectionOptions
) -> TaskCollectionStats | None:
    """The stats of ``task``'s complete cache entry; None: it is to be collected."""
    if options.overwrite:
        return None
    key = request.task_request(task)
    for cached_key in (key, legacy_request(key)):
        if cached_key is None:
            continue
        cached = entry_path(root, cached_key)
        if dataset_status(cached) not in ("missing", "empty"):
            stats = _stats_from_entry(load_entry(cached, cached_key), task)
            logger.info("Task %s: reusing the cached demonstrations at %s.", task, cached)
            return stats
    return None


def _collect_tasks(
    request: CollectionRequest, tasks: Sequence[str], root: Path, options: CollectionOptions,
    bar,
) -> Iterator[tuple[str, TaskCollectionStats]]:
    """``(task, stats)`` of each task collected: in this process, or (``task_workers > 1``)
    in worker processes, as they finish."""
    if options.task_workers <= 1 or len(tasks) <= 1:
        for task in tasks:
            yield task, _collect_task(request, task, entry_path(root, request.task_request(task)),
                                      options, bar)
        return
    from sureflow_rl.collectors.workers import map_in_processes

    # a worker's own bar would interleave with this one: it advances per finished task
    quiet = replace(options, progress=False, task_workers=1)
    calls = [((request, task, root, quiet), {}) for task in tasks]
    for task, stats in map_in_processes(_collect_in_worker, calls, options.task_workers,
                                        items=list(tasks)):
        if bar is not None:
            bar.update(stats.successes)
        yield task, stats


def _collect_in_worker(
    request: CollectionRequest, task: str, root: Path, options: CollectionOptions
) -> TaskCollectionStats:
    with _torch_process_state():
        return _collect_task(request, task, entry_path(root, request.task_request(task)),
                             options, None)


def _make_batched_env(fns, *, parallel: bool, mp_start_method, step_timeout: float) -> EnvBase:
    if len(fns) == 1:
        return fns[0]()
    if parallel:
        env = ParallelEnv(len(fns), fns, mp_start_method=mp_start_method)
        env.start()
        # a hung worker fails the collection instead of blocking it forever
        env.BATCHED_PIPE_TIMEOUT = float(step_timeout)
        return env
    return SerialEnv(len(fns), fns)


def _trajectory_attempt(traj: TensorDictBase, task: str) -> int:
    attempt = traj.get(ATTEMPT_KEY).reshape(-1)
    if not bool((attempt == attempt[0]).all()):
        raise RuntimeError(
            f"collect_demonstrations: a trajectory of task {task!r} spans attempts "
            f"{sorted(set(attempt.tolist()))} (the collector split episodes unexpectedly)."
        )
    return int(attempt[0])


def _attempts_in_order(
    collector: Collector,
    task: str,
    num_envs: int,
    max_attempts: int,
    require_success: bool,
    stats: TaskCollectionStats,
) -> Iterator[TensorDictBase | None]:
    """Yields the collector's episodes in attempt order: the trajectory of attempt ``0, 1, ...``
    when it is kept, ``None`` when it failed (adds every trajectory's steps to
    ``stats.env_steps``).

    Trajectories finish out of attempt order across env copies (copy ``k`` runs attempts
    ``k, k + num_envs, ...``): they are buffered by attempt and the completed prefix is yielded,
    so which episodes are kept does not depend on ``num_envs``. Only kept trajectories are held.
    """
    pending: dict[int, TensorDictBase | None] = {}
    last: dict[int, int] = {}
    next_attempt = 0
    for traj in collector:
        stats.env_steps += traj.shape[0]
        attempt = _trajectory_attempt(traj, task)
        worker = attempt % num_envs
        expected = last.get(worker, worker - num_envs) + num_envs
        if attempt != expected:
            raise RuntimeError(
                f"collect_demonstrations: env copy {worker} of task {task!r} finished "
                f"attempt {attempt}, expected {expected} (an episode was lost)."
            )
        last[worker] = attempt
        if attempt >= max_attempts:
            continue
        success = traj.get(("next", "success"), None)
        if require_success and success is None:
            raise KeyError(
                f"collect_demonstrations: task {task!r} emits no ('next', 'success') "
                "entry; pass require_success=False to keep every episode."
            )
        ok = (not require_success) or bool(success.any())
        pending[attempt] = traj.clone() if ok else None
        while next_attempt in pending:
            yield pending.pop(next_attempt)
            next_attempt += 1


def _collect_task(
    request: CollectionRequest,
    task: str,
    entry: Path,
    options: CollectionOptions,
    bar,
) -> TaskCollectionStats:
    """Collect one task into a temporary sibling of ``entry``, then move it into place."""
    key = request.task_request(task)
    created = makedirs(entry.parent)
    tmp = tmp_sibling(entry)
    published = False
    try:
        writer = DemonstrationWriter(tmp, _entry_metadata(key, task))
        stats, cameras = _run_task(request, task, options, writer, bar)
        _log_task(task, stats, request.demos_per_task)
        if writer.num_episodes == 0:
            # nothing to cache: the task is re-attempted (with the same seeds) by the next call
            return stats
        writer.metadata["collection"] = {
            task: {
                "env_steps": stats.env_steps,
                "time_s": stats.time_s,
                "seeds": [task_seed(request.seed, task, i) for i in range(stats.attempts)],
                "episodes": stats.episodes,
            }
        }
        writer.metadata["cameras"] = cameras
        writer.metadata["num_envs"] = options.num_envs
        writer.close()
        stats = _publish_entry(tmp, entry, key, task, stats, options.overwrite)
        published = True
        return stats
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
        if not published:
            remove_if_empty(created)


def _entry_metadata(key: Mapping[str, Any], task: str) -> dict[str, Any]:
    return {
        "simulator": key["simulator"],
        "tasks": [task],
        "instructions": {},
        "pixels": key["pixels"],
        "image_size": [key["image_size"]] * 2 if key["pixels"] else None,
        "seed": int(key["seed"]),
        "request": dict(key),
    }


def _run_task(
    request: CollectionRequest,
    task: str,
    options: CollectionOptions,
    writer: DemonstrationWriter,
    bar,
) -> tuple[TaskCollectionStats, list[str]]:
    """Run the collector on ``task``'s env copies until the stopping rule; write kept episodes.

    Returns the stats (with ``time_s``) and the cameras of the kept episodes.
    """
    num_envs = options.num_envs
    make = request.env_maker(task)
    fns = [
        functools.partial(
            _worker_env, make, task, seed=request.seed, worker=k, num_workers=num_envs,
            stop_after_success=request.stop_after_success,
        )
        for k in range(num_envs)
    ]
    stats = TaskCollectionStats()
    t0 = time.perf_counter()
    env = _make_batched_env(
        fns, parallel=options.parallel, mp_start_method=options.mp_start_method,
        step_timeout=options.step_timeout,
    )
    collector = None
    try:
        policy = make_collection_policy(
            request.policy, request.simulator, task, env, request.seed
        )
        collector = Collector(
            env,
            policy,
            frames_per_batch=num_envs * int(options.frames_per_poll),
            total_frames=-1,
            trajs_per_batch=1,
            traj_format="cat",
            exploration_type=ExplorationType.DETERMINISTIC,
            auto_register_policy_transforms=False,
        )
        episodes = _attempts_in_order(
            collector, task, num_envs, request.max_attempts, request.require_success, stats
        )
        cameras = _write_attempts(episodes, request, task, writer, stats, bar)
    finally:
        if collector is not None:
            collector.shutdown()
        if not env.is_closed:
            env.close()
    stats.time_s = time.perf_counter() - t0
    return stats, cameras


def _write_attempts(
    episodes: Iterator[TensorDictBase | None],
    request: CollectionRequest,
    task: str,
    writer: DemonstrationWriter,
    stats: TaskCollectionStats,
    bar,
) -> list[str]:
    """Write the kept episodes, count the failed ones, until the stopping rule; the cameras."""
    cameras: list[str] = []
    for kept in episodes:
        stats.attempts += 1
        if kept is not None:
            stats.episodes.append(_episode_record(kept, request, task))
            writer.add_episode(kept, task, instruction=_first_instruction(kept))
            stats.successes += 1
            stats.steps += kept.shape[0]
            cameras = cameras or _cameras(kept)
            if bar is not None:
                bar.update(1)
        else:
            writer.record_failures(task)
        if bar is not None:
            bar.set_postfix(task=task, attempts=stats.attempts, ok=stats.successes)
        if stats.successes >= request.demos_per_task or stats.attempts >= request.max_attempts:
            break
    return cameras


#: Entries an env may write at its reset that say where an episode started: LIBERO's
#: ``init_state_index`` (the suite init state it restored, -1 for a sampled placement) and
#: ``placement`` (the flattened MuJoCo state it started from). Copied into the episode's record
#: when present.
_START_KEYS = ("init_state_index", "placement")


def _episode_record(episode: TensorDictBase, request: CollectionRequest, task: str) -> dict:
    """What makes one kept episode checkable from the data: its attempt index and seed
    (:func:`task_seed`), its stored length, and the start entries of :data:`_START_KEYS`."""
    attempt = int(episode.get(ATTEMPT_KEY).reshape(-1)[0])
    record: dict[str, Any] = {
        "attempt": attempt,
        "seed": task_seed(request.seed, task, attempt),
        "length": int(episode.shape[0]),
    }
    for key in _START_KEYS:
        value = episode.get(key, None)
        if value is not None:
            record[key] = value[0].tolist()  # the episode's first step
    return record


def _log_task(task: str, stats: TaskCollectionStats, demos: int) -> None:
    if stats.successes < demos:
        logger.warning(
            "Task %s: only %d/%d successful demos after %d attempts.",
            task, stats.successes, demos, stats.attempts,
        )
    logger.info(
        "Task %s: %d demos, %d attempts, %d env steps in %.1fs (%.1f steps/s)",
        task, stats.successes, stats.attempts, stats.env_steps, stats.time_s, stats.steps_per_s,
    )


def _publish_entry(
    tmp: Path,
    entry: Path,
    key: Mapping[str, Any],
    task: str,
    stats: TaskCollectionStats,
    overwrite: bool,
) -> TaskCollectionStats:
    """Move the written ``tmp`` to ``entry`` (atomically); a lost race reuses the winner's."""
    if not place_entry(tmp, entry, overwrite):
        logger.info("Task %s: another process cached %s first: reusing it.", task, entry)
        reused = _stats_from_entry(load_entry(entry, key), task)
        reused.reused = False  # collected here too (identical demonstrations), kept theirs
        reused.env_steps, reused.time_s = stats.env_steps, stats.time_s
        stats = reused
    write_cache_marker(entry.parents[2])
    stats.path = str(entry)
    return stats

"""Policy evaluation on simulator tasks: per-task success rates with seeded, reproducible episodes.

:func:`evaluate` runs ``episodes_per_task`` episodes of each task with any TorchRL policy (a
``TensorDictModule``, an actor wrapped in :class:`~torchrl.modules.MultiStepActorWrapper`, the
scripted expert...) on a ``ParallelEnv`` (``parallel=True``) / ``SerialEnv`` of ``num_envs``
copies. Episodes run in *waves* of ``num_envs``: before each wave every worker re-seeds its env
with the seed of the episode it is about to run, ``episode_seed(seed, task, episode)`` (derived
from the task's *name*), so the result does not depend on ``num_envs``, on the backend or on the
other tasks of the list, and two evaluations of the same policy give identical results. An
episode succeeds when ``success`` is True at any step before it ends.

Initial noise (``noise=``): ``"random"`` (the default, the paper's inference setting) runs the
policy under ``ExplorationType.RANDOM`` -- a SUREFlow actor draws ``z ~ N(0, I)`` -- and seeds
the noise per episode: before each wave the harness calls ``seed_noise(seeds)`` on every module
of the policy that has it (:meth:`~sureflow_rl.modules.SUREFlowActor.seed_noise`), with one seed
per env row, ``name_seed(seed, task, "noise", episode)``, and writes the row index at the
module's ``noise_row_key`` into the tensordict, so that each row draws from its own episode's
generator however the rows are batched or filtered (a ``MultiStepActorWrapper`` calls the actor
on the re-planning rows only). A policy without such a module is run unchanged (the scripted
expert samples nothing); for a policy passed in (or made by a factory), a ``UserWarning`` says
that its noise, if any, is not seeded per episode. ``"deterministic"`` runs under
``ExplorationType.DETERMINISTIC`` (a SUREFlow actor integrates from ``z = 0``).

Why not :class:`torchrl.collectors.Evaluator`: it aggregates reward / length metrics of a batch of
trajectories on one env factory, without per-episode seeds, per-task success rates or a
per-worker crash report; the loop here is a plain ``env.rollout`` per wave (TorchRL's partial
steps keep finished workers idle until the whole wave is done).

Failures: an exception raised by the policy propagates unchanged (same object, its traceback
intact): the policy runs inside a thin recorder that tells its exceptions apart from the env's.
A worker that dies or hangs (``ParallelEnv`` raises ``RuntimeError`` "worker ... dead" / "time
limit"; a closed pipe raises ``EOFError`` / ``BrokenPipeError`` / ``ConnectionError``; a Python
exception inside a worker is re-raised by ``ParallelEnv``) is reported as :class:`EvaluationError`
(a ``RuntimeError``) naming the task and the seeds of the wave. ``step_timeout`` bounds the wait
for a worker (TorchRL's ``BATCHED_PIPE_TIMEOUT``), so an evaluation never hangs.
"""
from __future__ import annotations

import functools
import json
import logging
import math
import os
import re
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.transforms import Compose, InitTracker
from torchrl.envs.utils import ExplorationType, set_exploration_type

from sureflow_rl.collectors.seeding import name_seed

logger = logging.getLogger(__name__)

__all__ = [
    "EvaluationError",
    "EvaluationResult",
    "TaskEvaluation",
    "episode_seed",
    "evaluate",
    "noise_seed",
]

# Exceptions torchrl's batched envs raise when a worker dies, hangs or its pipe breaks.
_WORKER_ERRORS = (RuntimeError, EOFError, BrokenPipeError, ConnectionError, TimeoutError)

# evaluate(noise=...) -> the exploration type the policy runs under
NOISE_MODES = {"random": ExplorationType.RANDOM, "deterministic": ExplorationType.DETERMINISTIC}


class EvaluationError(RuntimeError):
    """An evaluation episode failed to run (crashed / hung worker); names task and seeds."""

    def __init__(self, message: str, task: str, seeds: Sequence[int]) -> None:
        super().__init__(message)
        self.task = task
        self.seeds = list(seeds)


def episode_seed(seed: int, task: str, episode: int) -> int:
    """Env seed of evaluation episode ``episode`` of task ``task`` in a run seeded ``seed``.

    Derived from the task's name (``name_seed(seed, task, "evaluate", episode)``): a task gets
    the same episodes whatever the other tasks of the list. The ``"evaluate"`` stream keeps them
    apart from the demonstration seeds (``"collect"``) and from the policy's noise (``"noise"``).

    Examples:
        >>> episode_seed(0, "reach-v3", 1) == name_seed(0, "reach-v3", "evaluate", 1)
        True
    """
    if not isinstance(task, str):
        raise TypeError(
            f"episode_seed takes the task's name, got {type(task).__name__} {task!r}."
        )
    return name_seed(seed, task, "evaluate", episode)


def noise_seed(seed: int, task: str, episode: int) -> int:
    """Seed of the policy's noise in episode ``episode`` of ``task`` (``noise="random"``).

    Examples:
        >>> noise_seed(0, "reach-v3", 1) == name_seed(0, "reach-v3", "noise", 1)
        True
    """
    return name_seed(seed, task, "noise", episode)


@dataclass
class TaskEvaluation:
    """Per-episode outcomes of one task."""

    task: str
    seeds: list[int] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    time_s: float = 0.0

    @property
    def success_rate(self) -> float:
        return sum(self.successes) / len(self.successes) if self.successes else float("nan")

    @property
    def mean_length(self) -> float:
        return sum(self.lengths) / len(self.lengths) if self.lengths else float("nan")

    @property
    def steps_per_s(self) -> float:
        return sum(self.lengths) / self.time_s if self.time_s > 0 else float("nan")


@dataclass
class EvaluationResult:
    """Outcome of :func:`evaluate`: per task, per difficulty group and overall."""

    simulator: str
    per_task: dict[str, TaskEvaluation] = field(default_factory=dict)
    groups: dict[str, list[str]] = field(default_factory=dict)
    seed: int = 0
    num_envs: int = 1
    noise: str | None = None  # evaluate's noise= ("random" / "deterministic"); None: not recorded

    @property
    def success_rate(self) -> float:
        """Mean of the per-task success rates."""
        rates = [t.success_rate for t in self.per_task.values()]
        return sum(rates) / len(rates) if rates else float("nan")

    @property
    def success_rates(self) -> dict[str, float]:
        return {t: r.success_rate for t, r in self.per_task.items()}

    def group_success_rates(self) -> dict[str, float]:
        """Mean per-task success rate of each group with evaluated tasks."""
        out = {}
        for group, members in self.groups.items():
            rates = [self.per_task[t].success_rate for t in members if t in self.per_task]
            if rates:
                out[group] = sum(rates) / len(rates)
        return out

    def table(self) -> str:
        header = f"{'task':<28} {'success%':>8} {'episodes':>8} {'mean len':>8} {'steps/s':>8}"
        lines = [header, "-" * len(header)]
        for task, r in self.per_task.items():
            lines.append(
                f"{task:<28} {100 * r.success_rate:>8.1f} {len(r.successes):>8d} "
                f"{r.mean_length:>8.1f} {r.steps_per_s:>8.1f}"
            )
        groups = self.group_success_rates()
        if groups:
            lines.append("-" * len(header))
            for group, rate in groups.items():
                lines.append(f"{'[' + group + ']':<28} {100 * rate:>8.1f}")
        lines.append("-" * len(header))
        lines.append(f"{'mean':<28} {100 * self.success_rate:>8.1f}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        def clean(x: float) -> float | None:
            return None if isinstance(x, float) and math.isnan(x) else x

        return {
            "simulator": self.simulator,
            "seed": self.seed,
            "num_envs": self.num_envs,
            "noise": self.noise,
            "success_rate": clean(self.success_rate),
            "groups": {g: clean(r) for g, r in self.group_success_rates().items()},
            "per_task": {
                t: {
                    "success_rate": clean(r.success_rate),
                    "mean_length": clean(r.mean_length),
                    "time_s": r.time_s,
                    "seeds": r.seeds,
                    "successes": r.successes,
                    "lengths": r.lengths,
                }
                for t, r in self.per_task.items()
            },
        }

    def to_json(self, path: str | os.PathLike) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2))


# -- worker-side helpers (module level: picklable for ParallelEnv) -------------------------------
def _seed_for_wave(env: EnvBase, seeds: Sequence[int], worker_index: int) -> int:
    """Called in every worker with the wave's seed list: each seeds itself with its own entry."""
    s = int(seeds[worker_index])
    env.set_seed(s)
    return s


def _make_worker_env(
    factory: Callable[..., EnvBase],
    task: str,
    worker_index: int,
    kwargs: Mapping[str, Any],
    stop_on_success: bool = True,
) -> EnvBase:
    env = factory(task, **kwargs)
    if stop_on_success:
        from sureflow_rl.collectors.demonstrations import _add_stop

        env = _add_stop(env, 0)
    # Attribute calls on a ParallelEnv / SerialEnv are dispatched to every worker's env: this is
    # how each worker gets its episode seed without rebuilding the workers for every wave.
    # Set on the innermost env: TransformedEnv(TransformedEnv(x)) flattens to x and forwards unknown
    # attributes to its base env.
    target = env.base_env if isinstance(env, TransformedEnv) else env
    while isinstance(target, TransformedEnv):
        target = target.base_env
    seeder = functools.partial(_seed_for_wave, env, worker_index=worker_index)
    object.__setattr__(target, "sureflow_seed_wave", seeder)
    return env


def _default_factory(task: str, *, simulator: str, **kwargs) -> EnvBase:
    from sureflow_rl.envs import make_env

    return make_env(simulator, task, **kwargs)


def _custom_factory(task: str, *, env_factory: Callable[[str, int], EnvBase]) -> EnvBase:
    return env_factory(task, 0)


def _resolve_policy(policy_or_factory, simulator: str, task: str, env: EnvBase):
    if isinstance(policy_or_factory, str):
        from sureflow_rl.collectors.demonstrations import make_collection_policy

        return make_collection_policy(policy_or_factory, simulator, task, env)
    if isinstance(policy_or_factory, nn.Module):
        return policy_or_factory
    if callable(policy_or_factory):
        return policy_or_factory(task, env)
    raise TypeError(
        "evaluate expects a policy (nn.Module / TensorDictModule), a factory "
        "(task, env) -> policy, "
        f"or 'expert' / 'random'; got {type(policy_or_factory).__name__}."
    )


class _PolicyCall(TensorDictModuleBase):
    """Runs the policy and keeps the exception it raised, if any.

    ``env.rollout`` calls the policy and the env's step in one loop: whatever the loop raises,
    ``error`` says whether it came out of the policy (then it is re-raised as is) or not (a
    worker failure).
    """

    def __init__(self, policy: Callable[[TensorDictBase], TensorDictBase]) -> None:
        super().__init__()
        self.policy = policy
        self.error: Exception | None = None

    @property
    def in_keys(self) -> list:
        return list(getattr(self.policy, "in_keys", []))

    @property
    def out_keys(self) -> list:
        return list(getattr(self.policy, "out_keys", []))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        try:
            return self.policy(tensordict)
        except Exception as err:  # recorded, then re-raised unchanged
            self.error = err
            raise


def _noise_modules(policy: Any) -> list[nn.Module]:
    """The modules of ``policy`` with per-row noise seeding (``seed_noise`` + ``noise_row_key``)."""
    if not isinstance(policy, nn.Module):
        return []
    found = [m for m in policy.modules() if callable(getattr(m, "seed_noise", None))]
    for m in found:
        if not hasattr(m, "noise_row_key"):
            raise TypeError(
                f"evaluate: {type(m).__name__} has seed_noise() but no noise_row_key: the "
                "per-episode noise protocol needs both (see SUREFlowActor.seed_noise)."
            )
    return found


def _episode_outcome(rollout: TensorDictBase) -> tuple[list[bool], list[int]]:
    """Success-at-any-step and length of each row of a [B, T] rollout (steps after done ignored)."""
    done = rollout.get(("next", "done")).reshape(*rollout.shape[:2], -1).any(-1)
    T = done.shape[1]
    t = torch.arange(T).expand_as(done)
    first_done = torch.where(done, t, torch.full_like(t, T - 1)).min(-1).values
    valid = t <= first_done.unsqueeze(-1)
    success = rollout.get(("next", "success"), None)
    if success is None:
        raise KeyError("evaluate: the env emits no ('next', 'success') entry.")
    success = success.reshape(*rollout.shape[:2], -1).any(-1)
    ok = (success & valid).any(-1)
    return ok.tolist(), (first_done + 1).tolist()


def evaluate(
    policy_or_factory: nn.Module | Callable[[str, EnvBase], Any] | str,
    simulator: str,
    tasks: Sequence[str],
    episodes_per_task: int,
    seed: int = 0,
    num_envs: int = 1,
    parallel: bool = True,
    max_steps: int | None = None,
    video_dir: str | os.PathLike | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    *,
    env_factory: Callable[[str, int], EnvBase] | None = None,
    groups: Mapping[str, Sequence[str]] | None = None,
    step_timeout: float = 300.0,
    stop_on_success: bool = True,
    mp_start_method: str | None = None,
    progress: bool = False,
    noise: str = "random",
) -> EvaluationResult:
    """Evaluate a policy on ``tasks``: success rate (success at any step), mean episode length.

    Args:
        policy_or_factory: a policy (any ``nn.Module`` called on the env's tensordict and
            writing ``"action"``, e.g. a ``MultiStepActorWrapper``; used for every task), a
            factory ``(task, env) -> policy`` (a non-Module callable), or ``"expert"`` /
            ``"random"``.
        simulator: passed to :func:`sureflow_rl.envs.make_env`.
        tasks: task names.
        episodes_per_task: episodes per task; episode ``i`` of task ``t`` is seeded with
            :func:`episode_seed` ``(seed, t, i)``.
        seed: base seed.
        num_envs: env copies run together (1: a single env).
        parallel: ``ParallelEnv`` (one process per copy) when ``num_envs > 1``, else ``SerialEnv``.
        max_steps: episode step cap (passed to ``make_env`` as ``max_episode_steps`` and used as
            the rollout length; ``None``: the env's own limit, with a 10 000-step safety cap).
        video_dir: record the first wave of every task with TorchRL's ``VideoRecorder`` into a
            ``CSVLogger`` there (``mp4`` when torchvision is installed, else ``pt`` tensors).
        env_kwargs: extra ``make_env`` options (``pixels``, ``image_size``...).

    Keyword Args:
        env_factory: ``(task, seed) -> EnvBase`` replacing ``make_env`` (tests / custom envs);
            must be picklable for ``ParallelEnv``. Per-episode seeds go through ``env.set_seed``.
        groups: ``{group: [tasks]}`` for the per-group rates; defaults to
            ``sureflow_rl.envs.METAWORLD_GROUPS`` for Meta-World.
        step_timeout: seconds a ``ParallelEnv`` waits for a worker before failing.
        stop_on_success: end an episode at its first success (the outcome is decided; the
            reported mean length is then the time to success). ``False`` runs every episode to
            the env's limit.
        mp_start_method: ``ParallelEnv`` start method (``None``: TorchRL's default, ``"spawn"``).
            ``"fork"`` starts workers in ~0.3 s instead of ~15 s on a 2-core machine (no re-import),
            but is unsafe once CUDA is initialized in the parent process and deadlocked with MuJoCo
            rendering (``pixels=True``) in our measurements: use it for state-only envs.
        progress: tqdm bar over episodes.
        noise: the policy's initial noise. ``"random"`` (default; the paper's inference
            setting): ``ExplorationType.RANDOM``, every module of the policy with
            ``seed_noise`` (a SUREFlow actor) gets, per env row, a generator seeded
            :func:`noise_seed` ``(seed, task, episode)`` before each wave, and the row index at
            its ``noise_row_key``: each episode's noise depends on its seed only, not on
            ``num_envs``. ``"deterministic"``: ``ExplorationType.DETERMINISTIC`` (``z = 0``).
            Recorded in the result (``noise``).

    Raises:
        EvaluationError: a worker crashed, hung or raised; the message names task and seeds.
        ValueError: an unknown ``noise``, ``episodes_per_task`` or ``num_envs`` < 1.

    Warns:
        UserWarning: ``noise="random"`` with a policy (or a factory's policy; not ``"expert"``
            / ``"random"``) that has no module offering ``seed_noise``: whatever noise it
            samples is not seeded per episode.

    An exception raised by the policy itself propagates unchanged (not as
    :class:`EvaluationError`).

    Examples:
        >>> result = evaluate("expert", "metaworld", ["reach-v3"], 3,
        ...                   env_kwargs={"pixels": False})  # doctest: +SKIP
        >>> print(result.table())  # doctest: +SKIP
    """
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}.")
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
    if noise not in NOISE_MODES:
        raise ValueError(f"noise must be one of {sorted(NOISE_MODES)}, got {noise!r}.")
    tasks = [str(t) for t in tasks]
    env_kwargs = dict(env_kwargs or {})
    if env_factory is None:
        if max_steps is not None:
            env_kwargs.setdefault("max_episode_steps", int(max_steps))
        factory = functools.partial(_default_factory, simulator=simulator)
        worker_kwargs: dict[str, Any] = env_kwargs
    else:
        factory = _custom_factory
        worker_kwargs = {"env_factory": env_factory}
    if groups is None and str(simulator).lower().replace("-", "").replace("_", "") == "metaworld":
        from sureflow_rl.envs import METAWORLD_GROUPS

        groups = METAWORLD_GROUPS
    result = EvaluationResult(
        str(simulator), groups={g: list(m) for g, m in (groups or {}).items()}, seed=int(seed),
        num_envs=int(num_envs), noise=noise,
    )
    rollout_steps = int(max_steps) if max_steps is not None else 10_000
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(tasks) * episodes_per_task, desc="evaluate", unit="ep")
    try:
        for task in tasks:
            result.per_task[task] = _evaluate_task(
                policy_or_factory, simulator, task, episodes_per_task, seed, num_envs,
                parallel, factory, worker_kwargs, rollout_steps, video_dir, step_timeout, bar,
                stop_on_success, mp_start_method, noise,
            )
            r = result.per_task[task]
            logger.info(
                "eval %s: success %.1f%% over %d episodes (mean length %.1f, %.1fs)",
                task, 100 * r.success_rate, len(r.successes), r.mean_length, r.time_s,
            )
    finally:
        if bar is not None:
            bar.close()
    return result


def _build_env(
    factory, task, worker_kwargs, num_envs, parallel, step_timeout, stop_on_success,
    mp_start_method=None,
) -> EnvBase:
    fns = [
        functools.partial(_make_worker_env, factory, task, k, worker_kwargs, stop_on_success)
        for k in range(num_envs)
    ]
    # A single copy still runs inside a (in-process) SerialEnv: batched execution is what
    # chunk-executing policies such as MultiStepActorWrapper need.
    if parallel and num_envs > 1:
        env = ParallelEnv(
            num_envs, fns, mp_start_method=mp_start_method,
            shutdown_timeout=min(10.0, float(step_timeout)),
        )
        env.start()
        env.BATCHED_PIPE_TIMEOUT = float(step_timeout)
        return env
    env = SerialEnv(num_envs, fns)
    env.start()  # attribute dispatch (the per-worker seeding) needs started workers
    return env


def _evaluate_task(
    policy_or_factory, simulator, task, episodes, seed, num_envs, parallel, factory,
    worker_kwargs, rollout_steps, video_dir, step_timeout, bar, stop_on_success,
    mp_start_method=None, noise="random",
) -> TaskEvaluation:
    out = TaskEvaluation(task)
    t0 = time.perf_counter()
    env: EnvBase | None = None
    seeds: list[int] = []
    seeded: list[nn.Module] = []
    try:
        try:
            env = _build_env(
                factory, task, worker_kwargs, num_envs, parallel, step_timeout, stop_on_success,
                mp_start_method,
            )
            # a TransformedEnv at the top (for the VideoRecorder); MultiStepActorWrapper & co. need
            # a batched env with InitTracker (they reset their action queue on is_init)
            if not isinstance(env, TransformedEnv):
                env = TransformedEnv(env)
            if "is_init" not in env.observation_spec.keys():
                env.append_transform(InitTracker())
        except _WORKER_ERRORS as err:
            raise EvaluationError(
                f"evaluate: building the env(s) of task {task!r} failed: {err}", task, []
            ) from err
        recorder = None
        if video_dir is not None:
            recorder = _add_video_recorder(env, video_dir, task)
        policy = _resolve_policy(policy_or_factory, simulator, task, env)
        if noise == "random":
            seeded = _noise_modules(policy)
            if not seeded and not isinstance(policy_or_factory, str):
                warnings.warn(
                    "evaluate(noise='random'): no module of the policy offers per-episode noise "
                    "seeding (seed_noise() and noise_row_key, as SUREFlowActor): noise it samples "
                    "under ExplorationType.RANDOM is not seeded per episode, so its outcomes may "
                    "depend on num_envs and on the episode order. Pass noise='deterministic' for "
                    "a policy that samples nothing.",
                    UserWarning,
                    stacklevel=3,
                )
        row_keys = list(dict.fromkeys(m.noise_row_key for m in seeded))
        policy_call = _PolicyCall(policy)
        n_waves = -(-episodes // num_envs)
        for w in range(n_waves):
            # every row runs an episode, also the rows past ``episodes`` in the last wave (their
            # outcome is dropped): each row keeps its own seeds, whatever the others do
            episode_ids = [w * num_envs + k for k in range(num_envs)]
            seeds = [episode_seed(seed, task, i) for i in episode_ids]
            if seeded:
                noise_seeds = [noise_seed(seed, task, i) for i in episode_ids]
                for m in seeded:
                    m.seed_noise(noise_seeds)
            policy_call.error = None
            try:
                env.sureflow_seed_wave(seeds)
                with set_exploration_type(NOISE_MODES[noise]), torch.no_grad():
                    td = env.reset()
                    for key in row_keys:  # kept at the root by step_mdp: every step carries it
                        td.set(key, torch.arange(num_envs).reshape(td.batch_size))
                    rollout = env.rollout(
                        rollout_steps,
                        policy_call,
                        tensordict=td,
                        auto_reset=False,
                        break_when_any_done=False,
                        break_when_all_done=True,
                    )
            except _WORKER_ERRORS as err:
                if policy_call.error is not None:
                    raise  # the policy's own exception, unchanged
                # TorchRL's dead-worker RuntimeError names the worker in its text only ("Cannot
                # proceed, worker 1 dead."): its processes are shut down before it is raised
                culprit = ""
                match = re.search(r"worker (\d+)", str(err))
                if match is not None and int(match.group(1)) < len(seeds):
                    k = int(match.group(1))
                    culprit = f" (worker {k}: episode {episode_ids[k]}, seed {seeds[k]})"
                raise EvaluationError(
                    f"evaluate: task {task!r}, episodes {episode_ids} with seeds {seeds} failed"
                    f"{culprit}: {type(err).__name__}: {err}",
                    task,
                    seeds,
                ) from err
            if rollout.batch_dims == 1:
                rollout = rollout.unsqueeze(0)
            ok, lengths = _episode_outcome(rollout)
            for k, i in enumerate(episode_ids):
                if i >= episodes:
                    continue
                out.seeds.append(seeds[k])
                out.successes.append(bool(ok[k]))
                out.lengths.append(int(lengths[k]))
                if bar is not None:
                    bar.update(1)
            if recorder is not None:
                recorder.dump()  # the first wave only: then drop the recorder
                transforms = env.transform
                if isinstance(transforms, Compose):
                    transforms.pop([i for i, t in enumerate(transforms) if t is recorder][0])
                else:
                    recorder.skip = 10**12
                recorder = None
    finally:
        for m in seeded:  # leave the policy as it came
            m.seed_noise(None)
        if env is not None and not env.is_closed:
            try:
                env.close()
            except _WORKER_ERRORS as err:  # a dead worker also fails the shutdown: already reported
                logger.warning("evaluate: closing the env(s) of task %r failed: %s", task, err)
    out.time_s = time.perf_counter() - t0
    return out


def _add_video_recorder(env: TransformedEnv, video_dir, task: str):
    from torchrl.record import CSVLogger, VideoRecorder

    try:
        import torchvision  # noqa: F401

        fmt = "mp4"
    except ImportError:
        fmt = "pt"
    csv_logger = CSVLogger(exp_name="eval", log_dir=str(video_dir), video_format=fmt)
    recorder = VideoRecorder(
        csv_logger, tag=task, in_keys=[("observation", "image")], make_grid=False
    )
    env.append_transform(recorder)
    return recorder

"""Policy evaluation on simulator tasks: per-task success rates with seeded, reproducible episodes.

:func:`evaluate` runs ``episodes_per_task`` episodes of each task with any TorchRL policy (a
``TensorDictModule``, an actor wrapped in :class:`~torchrl.modules.MultiStepActorWrapper`, the
scripted expert...) on a ``ParallelEnv`` (``parallel=True``) / ``SerialEnv`` of ``num_envs``
copies. Episodes run in *waves* of ``num_envs``: before each wave every worker re-seeds its env
with the seed of the episode it is about to run, ``episode_seed(seed, task, episode)`` (derived
from the task's *name*), so the result does not depend on ``num_envs``, on the backend or on the
other tasks of the list, and two evaluations of the same policy give identical results. An
episode succeeds when ``success`` is True at any step before it ends. An env that reports the
init state an episode started from (an ``"init_state_index"`` entry, LIBERO) has it recorded per
episode (:attr:`TaskEvaluation.init_state_indices`).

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

Rendering (``render_interval=``): a policy executing action chunks reads the camera images only
on the steps it plans at, so by default (``"auto"``) the Meta-World / robosuite envs of a
``MultiStepActorWrapper`` or saved-policy evaluation render every ``replan_interval`` (else
``n_steps`` / ``chunk``) steps from the reset and repeat the last frames in between
(:func:`~sureflow_rl.evaluation.episodes.observation_interval`,
:class:`~sureflow_rl.envs.base.SimulatorEnv`): the actions and outcomes are those of rendering
every step, the steps are cheaper. Recorded in the result (``render_interval``).

Why not :class:`torchrl.collectors.Evaluator`: it aggregates reward / length metrics of a batch of
trajectories on one env factory, without per-episode seeds, per-task success rates or a
per-worker crash report; the loop here is a plain ``env.rollout`` per wave (TorchRL's partial
steps keep finished workers idle until the whole wave is done). The env copies, the policy
resolution, the wave and the outcome are :mod:`sureflow_rl.evaluation.episodes`' (shared with
the Ray harness); :func:`evaluate` groups its arguments in an :class:`EvaluationRun` and runs
:func:`evaluate_task` per task. ``video_dir`` saves episodes as mp4 files
(:mod:`sureflow_rl.evaluation.video`).

Failures: an exception raised by the policy propagates unchanged (same object, its traceback
intact): the policy runs inside a thin recorder that tells its exceptions apart from the env's.
A worker that dies or hangs (``ParallelEnv`` raises ``RuntimeError`` "worker ... dead" / "time
limit"; a closed pipe raises ``EOFError`` / ``BrokenPipeError`` / ``ConnectionError``; a Python
exception inside a worker is re-raised by ``ParallelEnv``) is reported as :class:`EvaluationError`
(a ``RuntimeError``) naming the task and the seeds of the wave. ``step_timeout`` bounds the wait
for a worker (TorchRL's ``BATCHED_PIPE_TIMEOUT``), so an evaluation never hangs.
"""
from __future__ import annotations

import dataclasses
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

import torch.nn as nn
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase

from sureflow_rl.collectors.policies import COLLECTION_POLICIES
from sureflow_rl.evaluation.episodes import (
    NOISE_MODES,
    EnvSpec,
    PolicySource,
    SavedPolicy,
    check_noise_mode,
    episode_init_states,
    episode_outcome,
    noise_modules,
    observation_interval,
    resolve_policy,
    run_wave,
    task_env,
)
from sureflow_rl.envs._common import keep_thread_count
from sureflow_rl.envs.seeding import name_seed
from sureflow_rl.evaluation.video import EpisodeVideos
from sureflow_rl.envs.base import check_render_interval

logger = logging.getLogger(__name__)

__all__ = [
    "NOISE_MODES",
    "EvaluationError",
    "EvaluationResult",
    "EvaluationRun",
    "TaskEvaluation",
    "episode_seed",
    "evaluate",
    "evaluate_task",
    "evaluation_groups",
    "noise_seed",
]

# Exceptions torchrl's batched envs raise when a worker dies, hangs or its pipe breaks.
_WORKER_ERRORS = (RuntimeError, EOFError, BrokenPipeError, ConnectionError, TimeoutError)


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
    """Per-episode outcomes of one task.

    Attributes:
        task: the task.
        seeds / successes / lengths: per episode, in episode order.
        time_s: wall time of the task's episodes.
        init_state_indices: per episode, the init state its env reported at the reset (the
            ``"init_state_index"`` entry: LIBERO's evaluation init states, ``-1`` for a sampled
            placement); empty when the env emits no such entry.
    """

    task: str
    seeds: list[int] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    time_s: float = 0.0
    init_state_indices: list[int] = field(default_factory=list)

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
    render_interval: int = 1  # the envs rendered the cameras every this many steps from a reset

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
            "render_interval": self.render_interval,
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
                    "init_state_indices": r.init_state_indices,
                }
                for t, r in self.per_task.items()
            },
        }

    def to_json(self, path: str | os.PathLike) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2))


# -- one task's evaluation ---------------------------------------------------------------------
@dataclass(frozen=True)
class EvaluationRun:
    """What :func:`evaluate` runs for every task: the policy, the envs, the episodes, the noise.

    Built by :func:`evaluate` from its arguments (documented there); :func:`evaluate_task` runs
    it on one task. ``render_interval`` is ``env.render_interval``
    (:class:`~sureflow_rl.evaluation.episodes.EnvSpec`): set either, the other follows.

    Raises:
        ValueError: ``episodes`` or ``num_envs`` < 1, an unknown ``noise``, two different
            render intervals > 1, or a render interval > 1 with ``videos``.

    Examples:
        >>> from torchrl.envs.custom import ToyVLAEnv
        >>> make = lambda task, seed: ToyVLAEnv(action_dim=2, state_dim=4, success_steps=1)
        >>> spec = EnvSpec("toy", env_factory=make, max_steps=5)
        >>> run = EvaluationRun("random", spec, episodes=2, noise="deterministic")
        >>> evaluate_task(run, "a").seeds == [episode_seed(0, "a", i) for i in range(2)]
        True
    """

    policy: PolicySource
    env: EnvSpec
    episodes: int
    seed: int = 0
    num_envs: int = 1
    parallel: bool = True
    step_timeout: float = 300.0
    mp_start_method: str | None = None
    noise: str = "random"
    videos: EpisodeVideos | None = None
    render_interval: int = 1

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes_per_task must be >= 1, got {self.episodes}.")
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs}.")
        check_noise_mode(self.noise)
        # one interval for the run and its envs: whichever of the two is set (> 1)
        ours, spec = check_render_interval(self.render_interval), self.env.render_interval
        if 1 not in (ours, spec) and ours != spec:
            raise ValueError(
                f"render_interval={ours} but env.render_interval={spec}: set one of them."
            )
        interval = max(ours, spec)
        object.__setattr__(self, "render_interval", interval)
        if spec != interval:
            object.__setattr__(self, "env", dataclasses.replace(self.env, render_interval=interval))
        if interval > 1 and self.videos is not None:
            raise ValueError(
                f"render_interval={interval} with videos: a video needs every frame (use 1)."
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


def evaluate(
    policy_or_factory: PolicySource,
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
    video_episodes: int = 1,
    video_key: NestedKey | None = None,
    render_interval: int | str = "auto",
) -> EvaluationResult:
    """Evaluate a policy on ``tasks``: success rate (success at any step), mean episode length.

    Args:
        policy_or_factory: a policy (any ``nn.Module`` called on the env's tensordict and
            writing ``"action"``, e.g. a ``MultiStepActorWrapper``; used for every task), a
            factory ``(task, env) -> policy`` (a non-Module callable), ``"expert"`` /
            ``"random"``, or a saved-policy directory (any other string or path, or a
            :class:`~sureflow_rl.evaluation.episodes.SavedPolicy`: the actor of
            :func:`sureflow_rl.training.load_policy`, executing whole chunks).
        simulator: passed to :func:`sureflow_rl.envs.make_env`.
        tasks: task names.
        episodes_per_task: episodes per task; episode ``i`` of task ``t`` is seeded with
            :func:`episode_seed` ``(seed, t, i)``.
        seed: base seed.
        num_envs: env copies run together (1: a single env).
        parallel: ``ParallelEnv`` (one process per copy) when ``num_envs > 1``, else ``SerialEnv``.
        max_steps: episode step cap (passed to ``make_env`` as ``max_episode_steps`` and used as
            the rollout length; ``None``: the env's own limit, with a 10 000-step safety cap).
        video_dir: save the first ``video_episodes`` episodes of every task as mp4 files in
            ``<video_dir>/eval/videos/<task>_seed<episode seed>_<episode>.mp4`` (TorchRL's
            ``VideoRecorder`` into :class:`~sureflow_rl.evaluation.video.Mp4Logger`; needs
            ``imageio-ffmpeg``), frames from the policy's camera (see ``video_key``).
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
        video_episodes: episodes per task saved with ``video_dir`` (episodes ``0 ..
            video_episodes - 1``: the same files for any ``num_envs``).
        video_key: the image entry recorded (``None``: the first image entry the policy reads,
            else ``("observation", "image")``).
        render_interval: the envs render the cameras every this many steps from a reset and
            repeat the last frames in between (:class:`~sureflow_rl.envs.base.SimulatorEnv`:
            Meta-World and robosuite). ``"auto"`` (default): the steps the policy reads the
            images at -- a ``MultiStepActorWrapper``'s ``replan_interval`` (else ``n_steps``), a
            saved policy's ``replan_interval`` (else its ``chunk``) -- and 1 (every step) for
            any other policy, with ``video_dir``, an ``env_factory`` or another simulator
            (:func:`~sureflow_rl.evaluation.episodes.observation_interval`). An int > 1 is for a
            policy reading the images exactly every that many steps from the reset only: other
            policies would read stale frames. Recorded in the result (``render_interval``).

    Raises:
        EvaluationError: a worker crashed, hung or raised; the message names task and seeds.
        ValueError: an unknown ``noise``, ``episodes_per_task`` or ``num_envs`` < 1, or a
            ``render_interval`` that is not ``"auto"`` / an int >= 1, or an int > 1 with
            ``video_dir``, an ``env_factory`` or a simulator other than Meta-World / robosuite.
        KeyError: ``video_dir`` is set and the rollout holds no camera image at the key.
        ImportError: ``video_dir`` is set and ``imageio-ffmpeg`` is not installed.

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
    if isinstance(policy_or_factory, (str, os.PathLike)) and (
        policy_or_factory not in COLLECTION_POLICIES
    ):  # a saved-policy path: loaded once, for the render interval and for every task
        policy_or_factory = SavedPolicy(policy_or_factory)
    run = EvaluationRun(
        policy_or_factory,
        EnvSpec(str(simulator), env_kwargs or {}, max_steps=max_steps, env_factory=env_factory,
                stop_on_success=bool(stop_on_success)),
        episodes=int(episodes_per_task), seed=int(seed), num_envs=int(num_envs),
        parallel=bool(parallel), step_timeout=float(step_timeout), mp_start_method=mp_start_method,
        noise=noise,
    )
    interval = observation_interval(  # once the cheap checks passed: it may load a saved policy
        policy_or_factory, simulator, render_interval, videos=video_dir is not None,
        env_factory=env_factory,
    )
    run = dataclasses.replace(run, render_interval=interval)
    if video_dir is not None:  # once the arguments are checked: the logger creates directories
        run = dataclasses.replace(run, videos=EpisodeVideos(video_dir, video_episodes, video_key))
    tasks = [str(t) for t in tasks]
    result = EvaluationResult(
        str(simulator), groups=evaluation_groups(simulator, groups), seed=int(seed),
        num_envs=int(num_envs), noise=noise, render_interval=run.render_interval,
    )
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(tasks) * run.episodes, desc="evaluate", unit="ep")
    try:
        for task in tasks:
            r = result.per_task[task] = evaluate_task(run, task, bar)
            logger.info(
                "eval %s: success %.1f%% over %d episodes (mean length %.1f, %.1fs)",
                task, 100 * r.success_rate, len(r.successes), r.mean_length, r.time_s,
            )
    finally:
        if bar is not None:
            bar.close()
    return result


def evaluation_groups(
    simulator: str, groups: Mapping[str, Sequence[str]] | None = None
) -> dict[str, list[str]]:
    """``groups`` as lists; Meta-World's difficulty groups when ``None`` (``simulator`` is
    Meta-World), else none.

    Examples:
        >>> evaluation_groups("toy", {"all": ("a", "b")})
        {'all': ['a', 'b']}
    """
    if groups is None and str(simulator).lower().replace("-", "").replace("_", "") == "metaworld":
        from sureflow_rl.envs import METAWORLD_GROUPS

        groups = METAWORLD_GROUPS
    return {g: list(m) for g, m in (groups or {}).items()}


def evaluate_task(run: EvaluationRun, task: str, bar=None) -> TaskEvaluation:
    """The episodes of ``run`` on ``task``, in waves of ``run.num_envs`` (module docstring).

    Raises:
        EvaluationError: a worker crashed, hung or raised (names the task and seeds).
    """
    # closing the batched env changes torch's thread count: the next task (or whatever the
    # caller runs next) keeps the caller's
    with keep_thread_count():
        return _evaluate_task(run, task, bar)


def _evaluate_task(run: EvaluationRun, task: str, bar) -> TaskEvaluation:
    out = TaskEvaluation(task)
    t0 = time.perf_counter()
    env: EnvBase | None = None
    seeded: list[nn.Module] = []
    try:
        env = _open_env(run, task)
        policy = resolve_policy(run.policy, run.env.simulator, task, env)
        seeded = _seeded_modules(run, policy)
        policy_call = _PolicyCall(policy)
        for w in range(-(-run.episodes // run.num_envs)):
            # every row runs an episode, also the rows past ``episodes`` in the last wave (their
            # outcome is dropped): each row keeps its own seeds, whatever the others do
            episode_ids = [w * run.num_envs + k for k in range(run.num_envs)]
            rollout, seeds = _run_wave(run, task, env, policy_call, episode_ids, seeded)
            ok, lengths = episode_outcome(rollout)
            init_states = episode_init_states(rollout)
            for k, i in enumerate(episode_ids):
                if i >= run.episodes:
                    continue
                out.seeds.append(seeds[k])
                out.successes.append(bool(ok[k]))
                out.lengths.append(int(lengths[k]))
                if init_states:
                    out.init_state_indices.append(init_states[k])
                if bar is not None:
                    bar.update(1)
            if run.videos is not None:
                ids = [i if i < run.episodes else None for i in episode_ids]
                run.videos.record(task, rollout, ids, seeds, lengths, policy)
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


def _open_env(run: EvaluationRun, task: str) -> EnvBase:
    try:
        return task_env(
            run.env, task, run.num_envs, parallel=run.parallel, step_timeout=run.step_timeout,
            mp_start_method=run.mp_start_method,
        )
    except _WORKER_ERRORS as err:
        raise EvaluationError(
            f"evaluate: building the env(s) of task {task!r} failed: {err}", task, []
        ) from err


def _seeded_modules(run: EvaluationRun, policy: Any) -> list[nn.Module]:
    """The policy's modules whose noise is seeded per episode (``noise="random"`` only)."""
    if run.noise != "random":
        return []
    seeded = noise_modules(policy)
    if not seeded and not (isinstance(run.policy, str) and run.policy in COLLECTION_POLICIES):
        warnings.warn(
            "evaluate(noise='random'): no module of the policy offers per-episode noise "
            "seeding (seed_noise() and noise_row_key, as SUREFlowActor): noise it samples "
            "under ExplorationType.RANDOM is not seeded per episode, so its outcomes may "
            "depend on num_envs and on the episode order. Pass noise='deterministic' for "
            "a policy that samples nothing.",
            UserWarning,
            stacklevel=4,
        )
    return seeded


def _run_wave(
    run: EvaluationRun,
    task: str,
    env: EnvBase,
    policy_call: _PolicyCall,
    episode_ids: Sequence[int],
    seeded: Sequence[nn.Module],
) -> tuple[TensorDictBase, list[int]]:
    """:func:`run_wave` on ``episode_ids``; a worker failure becomes an :class:`EvaluationError`."""
    seeds = [episode_seed(run.seed, task, i) for i in episode_ids]
    noise_seeds = [noise_seed(run.seed, task, i) for i in episode_ids]
    policy_call.error = None
    try:
        rollout = run_wave(
            env, policy_call, seeds, noise_seeds, seeded=seeded, noise=run.noise,
            steps=run.env.rollout_steps, episodes=episode_ids,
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
            f"evaluate: task {task!r}, episodes {list(episode_ids)} with seeds {seeds} failed"
            f"{culprit}: {type(err).__name__}: {err}",
            task,
            seeds,
        ) from err
    return rollout, seeds

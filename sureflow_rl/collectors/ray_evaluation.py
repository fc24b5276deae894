"""Policy evaluation spread over a Ray cluster: per-task success rates, seeded episodes.

:func:`evaluate_on_ray` runs the same episodes as :func:`sureflow_rl.collectors.evaluation.evaluate`
-- episode ``i`` of task ``t`` is seeded with ``episode_seed(seed, t, i)``, an episode
succeeds when ``success`` is True at any step and ends at its first success -- but hands them to
``num_workers`` Ray actors (one CPU each by default, anywhere on the cluster). Every actor builds
one env and one policy per task it is given and keeps them for its next episodes of that task;
episodes are dispatched one at a time (``ray.util.ActorPool``), so slow episodes do not hold up a
whole wave, and the result is returned in (task, episode) order as an
:class:`~sureflow_rl.collectors.evaluation.EvaluationResult`.

Why not TorchRL's Ray tooling directly: :class:`torchrl.collectors.Evaluator` (``backend="ray"``)
runs *one* ``RayEvalWorker`` actor that rolls out one env factory and reports reward / length
metrics -- no per-episode seeds, no per-task success, no fan-out over workers; and
:class:`torchrl.collectors.distributed.RayCollector` yields fixed-size batches of frames for
training (no episode boundaries per seed). The per-episode loop here is a plain ``env.rollout``
like ``evaluate``'s.

Determinism: each episode re-seeds its env and torch's global RNG with its episode seed before
the reset, so the outcomes do not depend on ``num_workers`` or on which actor ran the episode.
``noise=`` is ``evaluate``'s: with ``"random"`` (default) every module of the policy with
``seed_noise`` (a SUREFlow actor) draws the episode's noise from a generator seeded
``noise_seed(seed, task, episode)``, as in ``evaluate``. For the scripted expert and for a
SUREFlow actor the outcomes therefore equal :func:`~sureflow_rl.collectors.evaluation.evaluate`'s;
a policy keeping its own random state across episodes (e.g. ``"random"``, which draws from its
own generator) gives different -- still seeded -- samples than ``evaluate``'s wave order does.

Install Ray with ``pip install ray`` (not a dependency of ``sureflow_rl``).

Examples:
    >>> import ray  # doctest: +SKIP
    >>> ray.init(num_cpus=2)  # doctest: +SKIP
    >>> result = evaluate_on_ray("expert", "metaworld", ["reach-v3", "push-v3"], 2, seed=0,
    ...                          num_workers=2, env_kwargs={"pixels": False})  # doctest: +SKIP
    >>> print(result.table())  # doctest: +SKIP
"""
from __future__ import annotations

import functools
import importlib.util
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
import torch.nn as nn
from torchrl.envs import EnvBase, SerialEnv, TransformedEnv
from torchrl.envs.transforms import InitTracker
from torchrl.envs.utils import set_exploration_type

from sureflow_rl.collectors.evaluation import (
    NOISE_MODES,
    EvaluationResult,
    TaskEvaluation,
    _noise_modules,
    episode_seed,
    noise_seed,
)

logger = logging.getLogger(__name__)

__all__ = ["evaluate_on_ray"]

_has_ray = importlib.util.find_spec("ray") is not None

PolicySource = nn.Module | Callable[[str, EnvBase], Any] | str


def _require_ray():
    if not _has_ray:
        raise ImportError(
            "evaluate_on_ray needs Ray, which is not installed: `pip install ray`."
        )
    import ray

    return ray


class _EpisodeRunner:
    """Body of the Ray actor: caches an env and a policy per task, runs seeded episodes."""

    def __init__(
        self,
        policy: PolicySource,
        simulator: str,
        env_kwargs: Mapping[str, Any],
        env_factory: Callable[[str, int], EnvBase] | None,
        max_steps: int | None,
        stop_on_success: bool,
        num_threads: int,
        noise: str = "random",
    ) -> None:
        import os

        os.environ.setdefault("MUJOCO_GL", "egl")
        if num_threads > 0:
            torch.set_num_threads(num_threads)
        self.policy = policy
        self.simulator = simulator
        self.env_kwargs = dict(env_kwargs)
        self.env_factory = env_factory
        self.max_steps = max_steps
        self.stop_on_success = stop_on_success
        self.noise = noise
        self._cache: dict[str, tuple[EnvBase, Any]] = {}

    def _make_env(self, task: str) -> EnvBase:
        if self.env_factory is not None:
            env = self.env_factory(task, 0)
        else:
            from sureflow_rl.envs import make_env

            kwargs = dict(self.env_kwargs)
            if self.max_steps is not None:
                kwargs.setdefault("max_episode_steps", int(self.max_steps))
            env = make_env(self.simulator, task, **kwargs)
        if self.stop_on_success:
            # the transform evaluate() uses (StopAfterSuccess(0)): same episode ends, same lengths
            from sureflow_rl.collectors.demonstrations import _add_stop

            env = _add_stop(env, 0)
        return env

    def _env_and_policy(self, task: str) -> tuple[EnvBase, Any]:
        if task in self._cache:
            return self._cache[task]
        # one in-process copy in a SerialEnv, as evaluate() runs it: chunk-executing policies
        # (MultiStepActorWrapper) need the batch dimension
        env = TransformedEnv(SerialEnv(1, [functools.partial(self._make_env, task)]))
        if "is_init" not in env.observation_spec.keys():  # MultiStepActorWrapper resets on is_init
            env.append_transform(InitTracker())
        if isinstance(self.policy, str):
            from sureflow_rl.collectors.demonstrations import make_collection_policy

            policy = make_collection_policy(self.policy, self.simulator, task, env)
        elif isinstance(self.policy, nn.Module):
            policy = self.policy
        else:
            policy = self.policy(task, env)
        self._cache[task] = (env, policy)
        return env, policy

    def run(self, task: str, episode_seed_: int, noise_seed_: int) -> tuple[bool, int, float]:
        """One episode: ``(success at any step, length, seconds)``."""
        from sureflow_rl.collectors.evaluation import _episode_outcome

        t0 = time.perf_counter()
        env, policy = self._env_and_policy(task)
        seeded = _noise_modules(policy) if self.noise == "random" else []
        for m in seeded:  # one env, one row: the episode's noise generator is row 0's
            m.seed_noise([int(noise_seed_)])
        env.set_seed(int(episode_seed_))
        torch.manual_seed(int(episode_seed_))
        steps = int(self.max_steps) if self.max_steps is not None else 10_000
        try:
            with set_exploration_type(NOISE_MODES[self.noise]), torch.no_grad():
                td = env.reset()
                for key in dict.fromkeys(m.noise_row_key for m in seeded):
                    td.set(key, torch.zeros(td.batch_size, dtype=torch.long))
                rollout = env.rollout(steps, policy, tensordict=td, auto_reset=False,
                                      break_when_any_done=True)
        finally:
            for m in seeded:
                m.seed_noise(None)
        ok, lengths = _episode_outcome(rollout.unsqueeze(0) if rollout.batch_dims == 1 else rollout)
        return bool(ok[0]), int(lengths[0]), time.perf_counter() - t0

    def close(self) -> None:
        for env, _ in self._cache.values():
            if not env.is_closed:
                env.close()
        self._cache.clear()


def evaluate_on_ray(
    policy_factory: PolicySource,
    simulator: str,
    tasks: Sequence[str],
    episodes_per_task: int,
    seed: int = 0,
    num_workers: int = 2,
    max_steps: int | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    *,
    env_factory: Callable[[str, int], EnvBase] | None = None,
    groups: Mapping[str, Sequence[str]] | None = None,
    num_cpus_per_worker: float = 1.0,
    num_gpus_per_worker: float = 0.0,
    worker_threads: int = 1,
    stop_on_success: bool = True,
    ray_address: str | None = None,
    progress: bool = False,
    noise: str = "random",
) -> EvaluationResult:
    """Evaluates a policy on ``tasks`` with ``num_workers`` Ray actors (see the module docstring).

    Args:
        policy_factory: a factory ``(task, env) -> policy`` called inside each worker (picklable:
            a module-level function or ``functools.partial``; e.g. one that loads a checkpoint with
            ``recipes/utils.load_policy``), a policy ``nn.Module`` (pickled to every worker), or
            ``"expert"`` / ``"random"``.
        simulator: passed to :func:`sureflow_rl.envs.make_env`.
        tasks: task names; episode ``i`` of task ``t`` gets ``episode_seed(seed, t, i)``.
        episodes_per_task: episodes per task (>= 1).
        seed: base seed.
        num_workers: Ray actors (>= 1).
        max_steps: episode step cap (``make_env``'s ``max_episode_steps`` and the rollout length).
        env_kwargs: extra ``make_env`` options (``pixels``, ``image_size``...).

    Keyword Args:
        env_factory: ``(task, seed) -> EnvBase`` replacing ``make_env`` (custom envs; picklable).
        groups: ``{group: [tasks]}`` for per-group rates (Meta-World groups by default).
        num_cpus_per_worker / num_gpus_per_worker: Ray resources of each actor.
        worker_threads: ``torch.set_num_threads`` in each actor (0: torch's default).
        stop_on_success: end an episode at its first success (as ``evaluate``).
        ray_address: ``ray.init(address=...)`` if Ray is not initialized yet (``"auto"``: join the
            running cluster; ``None``: a local one).
        progress: tqdm bar over episodes.
        noise: ``"random"`` (default: ``z ~ N(0, I)``, seeded per episode with
            ``noise_seed(seed, task, episode)`` through ``seed_noise``) or ``"deterministic"``
            (``z = 0``), as :func:`~sureflow_rl.collectors.evaluation.evaluate`.

    Returns:
        an :class:`~sureflow_rl.collectors.evaluation.EvaluationResult` (``num_envs`` =
        ``num_workers``; ``time_s`` of a task = the sum of its episodes' times in the workers).

    Raises:
        ImportError: Ray is not installed.
        ValueError: ``episodes_per_task`` or ``num_workers`` < 1, or an unknown ``noise``.

    Examples:
        >>> result = evaluate_on_ray("expert", "metaworld", ["reach-v3"], 4, num_workers=2,
        ...                          env_kwargs={"pixels": False})  # doctest: +SKIP
        >>> result.success_rates  # doctest: +SKIP
        {'reach-v3': 1.0}
    """
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}.")
    if num_workers < 1:
        raise ValueError(f"num_workers must be >= 1, got {num_workers}.")
    if noise not in NOISE_MODES:
        raise ValueError(f"noise must be one of {sorted(NOISE_MODES)}, got {noise!r}.")
    if not (isinstance(policy_factory, (str, nn.Module)) or callable(policy_factory)):
        raise TypeError(
            "evaluate_on_ray expects a policy nn.Module, a factory (task, env) -> policy, or "
            f"'expert' / 'random'; got {type(policy_factory).__name__}."
        )
    ray = _require_ray()
    from ray.util import ActorPool

    if not ray.is_initialized():
        ray.init(address=ray_address)
    tasks = [str(t) for t in tasks]
    if groups is None and str(simulator).lower().replace("-", "").replace("_", "") == "metaworld":
        from sureflow_rl.envs import METAWORLD_GROUPS

        groups = METAWORLD_GROUPS
    result = EvaluationResult(
        str(simulator), groups={g: list(m) for g, m in (groups or {}).items()}, seed=int(seed),
        num_envs=int(num_workers), noise=noise,
    )
    jobs = [(j, task, i) for j, task in enumerate(tasks) for i in range(episodes_per_task)]
    n_actors = min(int(num_workers), len(jobs))
    Runner = ray.remote(num_cpus=num_cpus_per_worker, num_gpus=num_gpus_per_worker)(_EpisodeRunner)
    actors = [
        Runner.remote(policy_factory, str(simulator), dict(env_kwargs or {}), env_factory,
                      max_steps, bool(stop_on_success), int(worker_threads), noise)
        for _ in range(n_actors)
    ]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc="evaluate (ray)", unit="ep")
    outcomes: dict[tuple[int, int], tuple[bool, int, float]] = {}
    try:
        pool = ActorPool(actors)
        # map (ordered) keeps the results in job order; the pool still runs n_actors at a time
        for (j, task, i), out in zip(
            jobs,
            pool.map(
                lambda a, job: a.run.remote(
                    job[1], episode_seed(seed, job[1], job[2]), noise_seed(seed, job[1], job[2])
                ),
                jobs,
            ),
        ):
            outcomes[(j, i)] = out
            if bar is not None:
                bar.update(1)
        ray.get([a.close.remote() for a in actors])
    finally:
        if bar is not None:
            bar.close()
        for a in actors:
            ray.kill(a)
    for j, task in enumerate(tasks):
        r = TaskEvaluation(task)
        for i in range(episodes_per_task):
            ok, length, dt = outcomes[(j, i)]
            r.seeds.append(episode_seed(seed, task, i))
            r.successes.append(ok)
            r.lengths.append(length)
            r.time_s += dt
        result.per_task[task] = r
        logger.info("eval (ray) %s: success %.1f%% over %d episodes (mean length %.1f)",
                    task, 100 * r.success_rate, len(r.successes), r.mean_length)
    return result

"""Policy evaluation spread over a Ray cluster: per-task success rates, seeded episodes.

:func:`evaluate_on_ray` runs the same episodes as :func:`sureflow_rl.evaluation.runner.evaluate`
-- episode ``i`` of task ``t`` is seeded with ``episode_seed(seed, t, i)``, an episode
succeeds when ``success`` is True at any step and ends at its first success -- but hands them to
``num_workers`` Ray actors (one CPU each by default, anywhere on the cluster). Every actor builds
one env and one policy per task it is given and keeps them for its next episodes of that task;
episodes are dispatched one at a time (``ray.util.ActorPool``), so slow episodes do not hold up a
whole wave, and the result is returned in (task, episode) order as an
:class:`~sureflow_rl.evaluation.runner.EvaluationResult`.

Why not TorchRL's Ray tooling directly: :class:`torchrl.collectors.Evaluator` (``backend="ray"``)
runs *one* ``RayEvalWorker`` actor that rolls out one env factory and reports reward / length
metrics -- no per-episode seeds, no per-task success, no fan-out over workers; and
:class:`torchrl.collectors.distributed.RayCollector` yields fixed-size batches of frames for
training (no episode boundaries per seed). The episode is ``evaluate``'s own
(:mod:`sureflow_rl.evaluation.episodes`: the same env copy, policy resolution, noise seeding and
outcome), run as a wave of one row.

The policy can be a saved-policy directory (a path): it travels as a path and every actor loads
it once with :func:`sureflow_rl.training.load_policy` (the directory must be readable on every
node); a module is pickled to every actor; a factory is called inside each actor.

Determinism: each episode re-seeds its env and torch's global RNG with its episode seed before
the reset, so the outcomes do not depend on ``num_workers`` or on which actor ran the episode.
``noise=`` is ``evaluate``'s: with ``"random"`` (default) every module of the policy with
``seed_noise`` (a SUREFlow actor) draws the episode's noise from a generator seeded
``noise_seed(seed, task, episode)``, as in ``evaluate``. For the scripted expert and for a
SUREFlow actor the outcomes therefore equal :func:`~sureflow_rl.evaluation.runner.evaluate`'s;
a policy keeping its own random state across episodes (e.g. ``"random"``, which draws from its
own generator) gives different -- still seeded -- samples than ``evaluate``'s wave order does.
``render_interval=`` is ``evaluate``'s too (by default the envs of a chunk-executing policy
render only the frames it reads).

Install Ray with ``pip install "sureflow_rl[ray]"`` (or ``pip install ray``; not a core dependency).

Examples:
    >>> import ray  # doctest: +SKIP
    >>> ray.init(num_cpus=2)  # doctest: +SKIP
    >>> result = evaluate_on_ray("expert", "metaworld", ["reach-v3", "push-v3"], 2, seed=0,
    ...                          num_workers=2, env_kwargs={"pixels": False})  # doctest: +SKIP
    >>> print(result.table())  # doctest: +SKIP
"""
from __future__ import annotations

import importlib.util
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torchrl.envs import EnvBase

from sureflow_rl.evaluation.episodes import (
    EnvSpec,
    PolicySource,
    check_noise_mode,
    episode_init_states,
    episode_outcome,
    is_policy_source,
    noise_modules,
    observation_interval,
    resolve_policy,
    run_wave,
    task_env,
)
from sureflow_rl.evaluation.runner import (
    EvaluationResult,
    TaskEvaluation,
    episode_seed,
    evaluation_groups,
    noise_seed,
)

logger = logging.getLogger(__name__)

__all__ = ["evaluate_on_ray"]

_has_ray = importlib.util.find_spec("ray") is not None


def _require_ray():
    if not _has_ray:
        raise ImportError(
            "evaluate_on_ray needs Ray, which is not installed: `pip install ray`."
        )
    import ray

    return ray


class _EpisodeRunner:
    """Body of the Ray actor: caches an env and a policy per task, runs seeded episodes.

    The env, the policy and the episode are :mod:`sureflow_rl.evaluation.episodes`' (as in
    ``evaluate``), with one env copy: each episode is a wave of one row.
    """

    def __init__(
        self,
        policy: PolicySource,
        env: EnvSpec,
        noise: str = "random",
        num_threads: int = 1,
    ) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        if num_threads > 0:
            torch.set_num_threads(num_threads)
        self.policy = policy
        self.env = env
        self.noise = noise
        self._cache: dict[str, tuple[EnvBase, Any]] = {}

    def _env_and_policy(self, task: str) -> tuple[EnvBase, Any]:
        if task not in self._cache:
            env = task_env(self.env, task)
            self._cache[task] = (env, resolve_policy(self.policy, self.env.simulator, task, env))
        return self._cache[task]

    def run(
        self, task: str, episode_seed_: int, noise_seed_: int, episode: int | None = None
    ) -> tuple[bool, int, float, int | None]:
        """One episode: ``(success at any step, length, seconds, init state)``; ``episode`` is its
        index (envs with ``set_episode_index``, e.g. LIBERO's evaluation init states, start from
        it); the init state is the env's ``"init_state_index"`` at the reset (``None``: the env
        emits none)."""
        t0 = time.perf_counter()
        env, policy = self._env_and_policy(task)
        seeded = noise_modules(policy) if self.noise == "random" else []
        # a policy drawing from torch's global RNG gets the same draws on any actor
        torch.manual_seed(int(episode_seed_))
        try:
            rollout = run_wave(
                env, policy, [episode_seed_], [noise_seed_], seeded=seeded, noise=self.noise,
                steps=self.env.rollout_steps, episodes=None if episode is None else [episode],
            )
        finally:
            for m in seeded:
                m.seed_noise(None)
        ok, lengths = episode_outcome(rollout)
        init_states = episode_init_states(rollout)
        return (bool(ok[0]), int(lengths[0]), time.perf_counter() - t0,
                init_states[0] if init_states else None)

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
    render_interval: int | str = "auto",
) -> EvaluationResult:
    """Evaluates a policy on ``tasks`` with ``num_workers`` Ray actors (see the module docstring).

    Args:
        policy_factory: a saved-policy directory (a path, or any string but ``"expert"`` /
            ``"random"``; or a :class:`~sureflow_rl.evaluation.episodes.SavedPolicy` to set
            ``replan_interval`` / ``device``): each worker loads it with
            :func:`sureflow_rl.training.load_policy` once and runs it in a
            ``MultiStepActorWrapper`` (the path must exist on every worker's machine); a factory
            ``(task, env) -> policy`` called inside each worker (picklable: a module-level
            function or ``functools.partial``); a policy ``nn.Module`` (pickled to every
            worker); or ``"expert"`` / ``"random"``.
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
            (``z = 0``), as :func:`~sureflow_rl.evaluation.runner.evaluate`.
        render_interval: the envs render the cameras every this many steps from a reset
            (``"auto"``: the policy's planning interval, as
            :func:`~sureflow_rl.evaluation.runner.evaluate`; recorded in the result). With
            ``"auto"`` and a saved policy the driver loads it too, to read its chunk: pass an
            int where the directory is readable on the workers only.

    Returns:
        an :class:`~sureflow_rl.evaluation.runner.EvaluationResult` (``num_envs`` =
        ``num_workers``; ``time_s`` of a task = the sum of its episodes' times in the workers).

    Raises:
        ImportError: Ray is not installed.
        ValueError: ``episodes_per_task`` or ``num_workers`` < 1, an unknown ``noise``, or an
            invalid ``render_interval`` (see ``evaluate``).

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
    check_noise_mode(noise)
    if not is_policy_source(policy_factory):
        raise TypeError(
            "evaluate_on_ray expects a policy nn.Module, a factory (task, env) -> policy, a "
            f"saved-policy directory, or 'expert' / 'random'; got {type(policy_factory).__name__}."
        )
    interval = observation_interval(policy_factory, simulator, render_interval,
                                    env_factory=env_factory)
    ray = _require_ray()
    from ray.util import ActorPool

    if not ray.is_initialized():
        ray.init(address=ray_address)
    tasks = [str(t) for t in tasks]
    result = EvaluationResult(
        str(simulator), groups=evaluation_groups(simulator, groups), seed=int(seed),
        num_envs=int(num_workers), noise=noise, render_interval=interval,
    )
    jobs = [(j, task, i) for j, task in enumerate(tasks) for i in range(episodes_per_task)]
    n_actors = min(int(num_workers), len(jobs))
    Runner = ray.remote(num_cpus=num_cpus_per_worker, num_gpus=num_gpus_per_worker)(_EpisodeRunner)
    env = EnvSpec(str(simulator), env_kwargs or {}, max_steps=max_steps, env_factory=env_factory,
                  stop_on_success=bool(stop_on_success), render_interval=interval)
    actors = [
        Runner.remote(policy_factory, env, noise, int(worker_threads)) for _ in range(n_actors)
    ]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc="evaluate (ray)", unit="ep")
    outcomes: dict[tuple[int, int], tuple[bool, int, float, int | None]] = {}
    try:
        pool = ActorPool(actors)
        # map (ordered) keeps the results in job order; the pool still runs n_actors at a time
        for (j, task, i), out in zip(
            jobs,
            pool.map(
                lambda a, job: a.run.remote(
                    job[1], episode_seed(seed, job[1], job[2]), noise_seed(seed, job[1], job[2]),
                    job[2],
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
            ok, length, dt, init_state = outcomes[(j, i)]
            r.seeds.append(episode_seed(seed, task, i))
            r.successes.append(ok)
            r.lengths.append(length)
            r.time_s += dt
            if init_state is not None:
                r.init_state_indices.append(init_state)
        result.per_task[task] = r
        logger.info("eval (ray) %s: success %.1f%% over %d episodes (mean length %.1f)",
                    task, 100 * r.success_rate, len(r.successes), r.mean_length)
    return result

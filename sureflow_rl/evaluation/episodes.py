"""The seeded evaluation episode, shared by :func:`~sureflow_rl.evaluation.runner.evaluate`
and :func:`~sureflow_rl.evaluation.ray.evaluate_on_ray`.

Both harnesses build a task's env copies with :func:`task_env` from one :class:`EnvSpec`, get the
task's policy with :func:`resolve_policy`, run a *wave* of episodes (one per env row, each row
re-seeded with its episode's seed, the policy's noise seeded per row) with :func:`run_wave` and
read each row's outcome with :func:`episode_outcome` (and, from envs that report it, the init
state each row started from with :func:`episode_init_states`); the episode therefore ends,
succeeds and draws its noise the same way on a local ``SerialEnv`` / ``ParallelEnv`` and on a Ray
actor.
:class:`SavedPolicy` names a saved-policy directory as the policy, loaded where it runs.
:func:`observation_interval` picks the envs' ``render_interval`` (render only the frames a
chunk-executing policy reads).
"""
from __future__ import annotations

import functools
import os
import platform
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.transforms import InitTracker
from torchrl.envs.utils import ExplorationType, set_exploration_type

from sureflow_rl.collectors.policies import COLLECTION_POLICIES
from sureflow_rl.envs._common import INIT_STATE_INDEX_KEY
from sureflow_rl.envs.base import check_render_interval

__all__ = [
    "NOISE_MODES",
    "EnvSpec",
    "check_noise_mode",
    "PolicySource",
    "SavedPolicy",
    "episode_init_states",
    "episode_outcome",
    "noise_modules",
    "observation_interval",
    "resolve_policy",
    "run_wave",
    "task_env",
]

#: ``noise=`` of the harnesses -> the exploration type the policy runs under.
NOISE_MODES = {"random": ExplorationType.RANDOM, "deterministic": ExplorationType.DETERMINISTIC}


def check_noise_mode(noise: str) -> None:
    """Raises a ``ValueError`` naming the valid modes when ``noise`` is not a key of
    :data:`NOISE_MODES`."""
    if noise not in NOISE_MODES:
        raise ValueError(f"noise must be one of {sorted(NOISE_MODES)}, got {noise!r}.")

# Rollout length when no max_steps is given: the env's own limit ends the episode before it.
DEFAULT_ROLLOUT_STEPS = 10_000

#: What the harnesses accept as the policy: a module, a factory ``(task, env) -> policy``,
#: ``"expert"`` / ``"random"``, or a saved-policy directory (a path, or :class:`SavedPolicy`).
PolicySource = nn.Module | Callable[[str, EnvBase], Any] | str | os.PathLike



@dataclass(frozen=True)
class EnvSpec:
    """How an evaluation builds one env copy of a task (picklable for ``ParallelEnv`` / Ray).

    Args:
        simulator: passed to :func:`sureflow_rl.envs.make_env`.
        env_kwargs: extra ``make_env`` options (``pixels``, ``image_size``...).
        max_steps: episode step cap: ``make_env``'s ``max_episode_steps`` (unless ``env_kwargs``
            sets it) and the rollout length (``None``: the env's own limit).
        env_factory: ``(task, seed) -> EnvBase`` replacing ``make_env``; called with seed 0 (the
            episodes are seeded through ``env.set_seed``).
        stop_on_success: end an episode at its first success
            (:class:`~sureflow_rl.envs.transforms.StopAfterSuccess` ``(0)``).
        render_interval: ``make_env``'s ``render_interval`` (render the cameras every this many
            steps from the reset, see :class:`~sureflow_rl.envs.base.SimulatorEnv`; passed only
            when > 1); usually from :func:`observation_interval`.

    Raises:
        ValueError: ``render_interval`` is not an int >= 1, is > 1 with an ``env_factory``
            (``make_env`` is not called: pass it to the factory), or ``env_kwargs`` sets it.

    Examples:
        >>> from torchrl.envs.custom import ToyVLAEnv
        >>> spec = EnvSpec("toy", env_factory=lambda task, seed: ToyVLAEnv(action_dim=2))
        >>> env = spec.make("a")
        >>> type(env.transform).__name__, spec.rollout_steps
        ('StopAfterSuccess', 10000)
    """

    simulator: str
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    max_steps: int | None = None
    env_factory: Callable[[str, int], EnvBase] | None = None
    stop_on_success: bool = True
    render_interval: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "env_kwargs", dict(self.env_kwargs or {}))
        object.__setattr__(self, "render_interval", check_render_interval(self.render_interval))
        if "render_interval" in self.env_kwargs:
            # one place for it: the harnesses check it against the policy and record it
            raise ValueError(
                "EnvSpec: pass render_interval as EnvSpec(render_interval=...) (evaluate's "
                "render_interval=), not in env_kwargs."
            )
        if self.render_interval > 1 and self.env_factory is not None:
            raise ValueError(
                f"EnvSpec: render_interval={self.render_interval} is a make_env option; with an "
                "env_factory, build the env with it in the factory instead."
            )

    @property
    def rollout_steps(self) -> int:
        return int(self.max_steps) if self.max_steps is not None else DEFAULT_ROLLOUT_STEPS

    def make(self, task: str) -> EnvBase:
        """One env copy of ``task``, ended at its first success when ``stop_on_success``."""
        if self.env_factory is not None:
            env = self.env_factory(task, 0)
        else:
            from sureflow_rl.envs import make_env

            kwargs = dict(self.env_kwargs)
            if self.max_steps is not None:
                kwargs.setdefault("max_episode_steps", int(self.max_steps))
            if self.render_interval > 1:  # Meta-World, robosuite and LIBERO envs take it
                kwargs["render_interval"] = self.render_interval
            env = make_env(self.simulator, task, **kwargs)
        if self.stop_on_success:
            from sureflow_rl.envs.transforms import StopAfterSuccess

            if isinstance(env, TransformedEnv):
                env.append_transform(StopAfterSuccess(0))
            else:
                env = TransformedEnv(env, StopAfterSuccess(0))
        return env


def _seed_for_wave(
    env: EnvBase,
    seeds: Sequence[int],
    episodes: Sequence[int] | None = None,
    *,
    base: EnvBase,
    worker_index: int,
) -> int:
    """Called in every worker with the wave's seed list: each seeds itself with its own entry.

    An env with a ``set_episode_index`` method (LIBERO's ``init_state_mode="episode"``: episode
    ``i`` starts from the suite's init state ``i``) is also told its row's episode index.
    """
    s = int(seeds[worker_index])
    env.set_seed(s)
    if episodes is not None and hasattr(base, "set_episode_index"):
        base.set_episode_index(int(episodes[worker_index]))
    return s


def _worker_env(spec: EnvSpec, task: str, worker_index: int) -> EnvBase:
    env = spec.make(task)
    # Attribute calls on a ParallelEnv / SerialEnv are dispatched to every worker's env: this is
    # how each worker gets its episode seed without rebuilding the workers for every wave.
    # Set on the innermost env: TransformedEnv(TransformedEnv(x)) flattens to x and forwards
    # unknown attributes to its base env.
    target = env
    while isinstance(target, TransformedEnv):
        target = target.base_env
    seeder = functools.partial(_seed_for_wave, env, base=target, worker_index=worker_index)
    object.__setattr__(target, "sureflow_seed_wave", seeder)
    return env


def task_env(
    spec: EnvSpec,
    task: str,
    num_envs: int = 1,
    *,
    parallel: bool = False,
    step_timeout: float = 300.0,
    mp_start_method: str | None = None,
) -> TransformedEnv:
    """``num_envs`` copies of ``task`` as one batched env, ready for :func:`run_wave`.

    A ``ParallelEnv`` (``parallel`` and ``num_envs > 1``) or an in-process ``SerialEnv`` -- also
    for one copy: chunk-executing policies such as ``MultiStepActorWrapper`` need the batch
    dimension -- under a ``TransformedEnv`` with ``InitTracker`` (those policies reset their
    action queue on ``is_init``). ``step_timeout`` bounds the wait for a ``ParallelEnv`` worker.

    Examples:
        >>> from torchrl.envs.custom import ToyVLAEnv
        >>> spec = EnvSpec("toy", env_factory=lambda task, seed: ToyVLAEnv(action_dim=2))
        >>> env = task_env(spec, "a", num_envs=2)
        >>> env.batch_size, "is_init" in env.observation_spec.keys()
        (torch.Size([2]), True)
        >>> env.close()
    """
    fns = [functools.partial(_worker_env, spec, task, k) for k in range(num_envs)]
    if parallel and num_envs > 1:
        batched = ParallelEnv(
            num_envs, fns, mp_start_method=mp_start_method,
            shutdown_timeout=min(10.0, float(step_timeout)),
        )
        batched.start()
        batched.BATCHED_PIPE_TIMEOUT = float(step_timeout)
    else:
        batched = SerialEnv(num_envs, fns)
        batched.start()  # attribute dispatch (the per-worker seeding) needs started workers
    env = TransformedEnv(batched)
    if "is_init" not in env.observation_spec.keys():
        env.append_transform(InitTracker())
    return env


@dataclass
class SavedPolicy:
    """A saved-policy directory as the policy of an evaluation, loaded where it runs.

    Called as a policy factory ``(task, env) -> policy``: the first call loads the actor with
    :func:`sureflow_rl.training.load_policy` (on ``device``) and keeps it; every call returns it
    inside a ``MultiStepActorWrapper`` executing ``actor.config.chunk`` actions per chunk
    (re-planning every ``replan_interval`` actions when set), or a
    :class:`~sureflow_rl.modules.GatedChunkWrapper` when its sampler has a ``gate``
    (:func:`~sureflow_rl.modules.chunk_executor`). Pickling keeps the path only, so a
    Ray actor or a worker process loads the files itself (the path must exist there).

    Examples:
        >>> policy = SavedPolicy("outputs/main/policy", replan_interval=5)
        >>> policy.path
        PosixPath('outputs/main/policy')
    """

    path: str | os.PathLike
    replan_interval: int | None = None
    device: str = "cpu"
    _actor: Any = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.path = Path(self.path)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_actor": None}

    def actor(self):
        """The loaded :class:`~sureflow_rl.modules.SUREFlowActor` (loaded on the first call)."""
        if self._actor is None:
            if not self.path.exists():
                raise FileNotFoundError(
                    f"SavedPolicy: no saved policy at {self.path} on host {platform.node()}."
                )
            from sureflow_rl.training import load_policy

            self._actor = load_policy(self.path, device=self.device)
        return self._actor

    def __call__(self, task: str, env: EnvBase):
        from sureflow_rl.modules.gated_execution import chunk_executor

        return chunk_executor(self.actor(), self.replan_interval)


# Simulators whose envs take render_interval: Meta-World and robosuite (SimulatorEnv) and LIBERO
# (make_libero_env); dm_control goes through TorchRL's DMControlWrapper and renders every step
_RENDER_INTERVAL_SIMULATORS = ("metaworld", "robosuite", "libero")


def observation_interval(
    policy: PolicySource,
    simulator: str,
    render_interval: int | str = "auto",
    *,
    videos: bool = False,
    env_factory: Callable[[str, int], EnvBase] | None = None,
) -> int:
    """The ``render_interval`` an evaluation of ``policy`` builds its envs with.

    ``"auto"`` is the policy's planning interval -- the steps it reads the images at, counted
    from the reset: a ``MultiStepActorWrapper`` module's ``replan_interval``, else its
    ``n_steps``; a :class:`SavedPolicy` (or a saved-policy path) its ``replan_interval``, else
    the loaded actor's ``config.chunk`` -- and 1 (every step) for a gated policy
    (:class:`~sureflow_rl.modules.GatedChunkWrapper`, a saved policy with a ``gate``: it
    re-plans where its uncertainty says), for any other policy (a factory,
    ``"expert"`` / ``"random"``, another module), when ``videos`` are recorded (they need every
    frame), with an ``env_factory`` or for a simulator whose envs do not take the option (only
    Meta-World, robosuite and LIBERO do). An int is checked and returned.

    Args:
        policy: what the harness is given as the policy.
        simulator: the simulator name.
        render_interval: ``"auto"`` or an int >= 1.

    Keyword Args:
        videos: episodes are recorded as videos.
        env_factory: the harness' ``env_factory`` (then ``make_env`` is not called).

    Raises:
        ValueError: ``render_interval`` is neither ``"auto"`` nor an int >= 1, or an int > 1 with
            ``videos``, an ``env_factory`` or another simulator.

    Examples:
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import MultiStepActorWrapper
        >>> actor = TensorDictModule(nn.Identity(), in_keys=["x"], out_keys=["action"])
        >>> observation_interval(MultiStepActorWrapper(actor, n_steps=10), "metaworld")
        10
        >>> chunked = MultiStepActorWrapper(actor, n_steps=10, replan_interval=5)
        >>> observation_interval(chunked, "metaworld"), observation_interval(chunked, "dm_control")
        (5, 1)
    """
    name = str(simulator).lower().replace("-", "").replace("_", "")
    if videos:
        unsupported = "video_dir is set (a video needs every frame)"
    elif env_factory is not None:
        unsupported = "an env_factory builds the envs (make_env is not called)"
    elif name not in _RENDER_INTERVAL_SIMULATORS:
        unsupported = (f"{simulator!r} envs render every step (only Meta-World, robosuite and "
                       "LIBERO)")
    else:
        unsupported = None
    if render_interval == "auto":
        return 1 if unsupported else _planning_interval(policy)
    if isinstance(render_interval, str):
        raise ValueError(f"render_interval must be 'auto' or an int >= 1, got {render_interval!r}.")
    interval = check_render_interval(render_interval)
    if interval > 1 and unsupported:
        raise ValueError(f"render_interval={interval} is not possible: {unsupported}.")
    return interval


def _planning_interval(policy: PolicySource) -> int:
    """Every how many steps from the reset ``policy`` reads its observation (1: unknown)."""
    from torchrl.modules import MultiStepActorWrapper

    from sureflow_rl.modules.gated_execution import GatedChunkWrapper

    if isinstance(policy, (str, os.PathLike)) and policy not in COLLECTION_POLICIES:
        policy = SavedPolicy(policy)
    if isinstance(policy, SavedPolicy):
        if policy._actor is not None and getattr(policy._actor, "gate", "none") != "none":
            return 1  # its loaded actor was given a gate: it re-plans at steps it chooses
        return policy.replan_interval or policy.actor().config.chunk
    if isinstance(policy, GatedChunkWrapper):
        return 1
    if isinstance(policy, MultiStepActorWrapper):
        # n_steps=None and no replan_interval: the wrapper replays its chunk, never re-plans
        return policy.replan_interval or policy.n_steps or 1
    return 1


def is_policy_source(source: Any) -> bool:
    """Whether :func:`resolve_policy` accepts ``source``."""
    return isinstance(source, (str, os.PathLike, nn.Module)) or callable(source)


def resolve_policy(source: PolicySource, simulator: str, task: str, env: EnvBase):
    """The policy of ``task`` on ``env`` from what the caller passed.

    ``"expert"`` / ``"random"``: :func:`~sureflow_rl.collectors.policies.make_collection_policy`;
    another string or a path: a saved-policy directory (:class:`SavedPolicy`); an ``nn.Module``:
    itself (the same object for every task); any other callable: ``source(task, env)``.

    Raises:
        TypeError: none of these.
    """
    if isinstance(source, str) and source in COLLECTION_POLICIES:
        from sureflow_rl.collectors.policies import make_collection_policy

        return make_collection_policy(source, simulator, task, env)
    if isinstance(source, (str, os.PathLike)):
        return SavedPolicy(source)(task, env)
    if isinstance(source, nn.Module):
        return source
    if callable(source):
        return source(task, env)
    raise TypeError(
        "expected a policy (nn.Module / TensorDictModule), a factory (task, env) -> policy, "
        f"a saved-policy directory, or 'expert' / 'random'; got {type(source).__name__}."
    )


def noise_modules(policy: Any) -> list[nn.Module]:
    """The modules of ``policy`` with per-row noise seeding (``seed_noise`` + ``noise_row_key``).

    Raises:
        TypeError: a module has ``seed_noise`` but no ``noise_row_key``.
    """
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


def run_wave(
    env: EnvBase,
    policy: Callable[[TensorDictBase], TensorDictBase],
    seeds: Sequence[int],
    noise_seeds: Sequence[int],
    *,
    seeded: Sequence[nn.Module],
    noise: str,
    steps: int,
    episodes: Sequence[int] | None = None,
) -> TensorDictBase:
    """One episode per env row: row ``k`` seeded ``seeds[k]``, its noise ``noise_seeds[k]``.

    ``episodes[k]`` (optional) is row ``k``'s episode index, passed to envs that start each
    episode from a fixed list (``set_episode_index``: LIBERO's evaluation init states).

    ``env`` comes from :func:`task_env`; ``seeded`` are the policy's :func:`noise_modules` (empty
    for ``noise="deterministic"`` or a policy without any): each gets one generator per row and
    the row index at its ``noise_row_key``. Stops when every row is done or after ``steps``.

    Returns:
        the ``[B, T]`` rollout (rows that finished early repeat their last step).
    """
    if seeded:
        for m in seeded:
            m.seed_noise([int(s) for s in noise_seeds])
    env.sureflow_seed_wave(
        [int(s) for s in seeds], None if episodes is None else [int(i) for i in episodes]
    )
    with set_exploration_type(NOISE_MODES[noise]), torch.no_grad():
        td = env.reset()
        for key in dict.fromkeys(m.noise_row_key for m in seeded):
            # kept at the root by step_mdp: every step carries it
            td.set(key, torch.arange(len(seeds)).reshape(td.batch_size))
        rollout = env.rollout(
            steps,
            policy,
            tensordict=td,
            auto_reset=False,
            break_when_any_done=False,
            break_when_all_done=True,
        )
    return rollout.unsqueeze(0) if rollout.batch_dims == 1 else rollout


def episode_outcome(rollout: TensorDictBase) -> tuple[list[bool], list[int]]:
    """Success-at-any-step and length of each row of a [B, T] rollout (steps after done ignored).

    Raises:
        KeyError: the rollout has no ``("next", "success")`` entry.
    """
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


def episode_init_states(rollout: TensorDictBase) -> list[int]:
    """The init state each row of a [B, T] rollout started from, as its env reported it.

    Read from the ``"init_state_index"`` entry
    (:data:`~sureflow_rl.envs._common.INIT_STATE_INDEX_KEY`) of the first step of each row, the
    reset of its episode (LIBERO: the suite's init state, ``-1`` for a sampled placement).

    Returns:
        one int per row; ``[]`` when the env emits no such entry.
    """
    index = rollout.get(INIT_STATE_INDEX_KEY, None)
    if index is None:
        return []
    return [int(i) for i in index.reshape(*rollout.shape[:2], -1)[:, 0, 0].tolist()]

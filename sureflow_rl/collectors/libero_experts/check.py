"""The scripted expert of one LIBERO task run from the suite's init states
(:func:`check_libero_expert`, :class:`ExpertCheck`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from sureflow_rl.collectors.libero_experts.sequential import make_libero_expert


@dataclass
class ExpertCheck:
    """The scripted expert of one LIBERO task on a list of the suite's init states.

    Attributes:
        suite / task: the task.
        init_states: the init-state indices, in order.
        successes / lengths: per init state (``lengths``: steps to success, or the limit).
        time_s: wall time.
    """

    suite: str
    task: str
    init_states: list[int]
    successes: list[bool]
    lengths: list[int]
    time_s: float

    @property
    def success_rate(self) -> float:
        return sum(self.successes) / max(1, len(self.successes))


def check_libero_expert(
    task: int | str,
    suite: str = "libero_spatial",
    init_states: Sequence[int] | None = None,
    *,
    max_episode_steps: int | None = None,
    seed: int = 0,
) -> ExpertCheck:
    """Runs the scripted expert of ``task`` from each of the suite's init states, rendering nothing.

    Args:
        task: the task's name or index in ``suite``.
        suite: the LIBERO suite.
        init_states: init-state indices (default: all of the task's, 50 in the LIBERO suites).
        max_episode_steps: the episode limit (default: the suite's).
        seed: seeds the simulator.

    Examples:
        >>> check = check_libero_expert(0, "libero_object", [0, 1])  # doctest: +SKIP
        >>> check.success_rate  # doctest: +SKIP
        1.0
    """
    import time

    from sureflow_rl.envs.libero import make_libero_env

    env = make_libero_env(
        task, suite, image_size=8, wrist_camera=None, render_images=False, seed=seed,
        init_state_mode="episode", max_episode_steps=max_episode_steps,
    )
    t0 = time.perf_counter()
    try:
        expert = make_libero_expert(env.task_files.name, env=env)
        ids = list(range(len(env.init_states))) if init_states is None else list(init_states)
        successes, lengths = [], []
        for i in ids:
            env.set_episode_index(int(i))
            td = env.rollout(env.max_episode_steps, expert, break_when_any_done=True)
            done = td["next", "success"].reshape(-1)
            successes.append(bool(done.any()))
            lengths.append(int(done.nonzero()[0, 0]) + 1 if done.any() else len(td))
    finally:
        env.close()
    return ExpertCheck(env.task_files.suite, env.task_files.name, ids, successes, lengths,
                       time.perf_counter() - t0)

"""The scripted expert of one LIBERO task run from the suite's init states or from sampled
placements (:func:`check_libero_expert`, :class:`ExpertCheck`), and the per-suite record of such
checks across expert versions (:func:`expert_check_file`, :func:`summarize_expert_checks`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from sureflow_rl.collectors.libero_experts.sequential import make_libero_expert


@dataclass
class ExpertCheck:
    """The scripted expert of one LIBERO task on a list of the suite's init states, or on
    placements the suite's own sampler drew.

    Attributes:
        suite / task: the task.
        init_states: the init-state indices, in order (empty for sampled placements).
        successes / lengths: per episode (``lengths``: steps to success, or the limit).
        time_s: wall time.
        placement_seed: the seed of the sampled placements (``None``: init states).
    """

    suite: str
    task: str
    init_states: list[int]
    successes: list[bool]
    lengths: list[int]
    time_s: float
    placement_seed: int | None = None

    @property
    def success_rate(self) -> float:
        return sum(self.successes) / max(1, len(self.successes))


def check_libero_expert(
    task: int | str,
    suite: str = "libero_spatial",
    init_states: Sequence[int] | None = None,
    *,
    placements: int | None = None,
    max_episode_steps: int | None = None,
    seed: int = 0,
) -> ExpertCheck:
    """Runs the scripted expert of ``task`` from each of the suite's init states, or from
    ``placements`` placements its own sampler draws (the distribution demonstrations come from),
    rendering nothing.

    Args:
        task: the task's name or index in ``suite``.
        suite: the LIBERO suite.
        init_states: init-state indices (default: all of the task's, 50 in the LIBERO suites).
        placements: instead of init states, this many sampled placements (seeded by ``seed``).
        max_episode_steps: the episode limit (default: the suite's).
        seed: the run's seed: episode ``i`` is seeded ``episode_seed(seed, task, i)``, as the
            evaluation seeds its episode ``i`` (the placements: ``i`` counts them).

    Raises:
        ValueError: both ``init_states`` and ``placements`` given.

    Examples:
        >>> check = check_libero_expert(0, "libero_object", [0, 1])  # doctest: +SKIP
        >>> check.success_rate  # doctest: +SKIP
        1.0
    """
    import time

    from sureflow_rl.envs.libero import make_libero_env
    from sureflow_rl.evaluation.runner import episode_seed

    if placements is not None and init_states is not None:
        raise ValueError(
            f"check_libero_expert({task!r}): init_states={list(init_states)} and "
            f"placements={placements}: give one of them.")
    env = make_libero_env(
        task, suite, image_size=8, wrist_camera=None, render_images=False, seed=seed,
        init_state_mode="episode" if placements is None else "sampled",
        max_episode_steps=max_episode_steps,
    )
    t0 = time.perf_counter()
    try:
        expert = make_libero_expert(env.task_files.name, env=env)
        if placements is None:
            ids = list(range(len(env.init_states))) if init_states is None else list(init_states)
        else:
            ids = [None] * int(placements)
        successes, lengths = [], []
        for j, i in enumerate(ids):
            # seeded per episode as the evaluation seeds its episode ``i`` (LIBERO places the
            # fixtures anew at every reset from np.random; an init state restores the objects
            # only): the expert sees the scene the policy's episode ``i`` starts from
            env.set_seed(episode_seed(seed, env.task_files.name, j if i is None else int(i)))
            if i is not None:
                env.set_episode_index(int(i))
            td = env.rollout(env.max_episode_steps, expert, break_when_any_done=True)
            done = td["next", "success"].reshape(-1)
            successes.append(bool(done.any()))
            lengths.append(int(done.nonzero()[0, 0]) + 1 if done.any() else len(td))
    finally:
        env.close()
    return ExpertCheck(env.task_files.suite, env.task_files.name,
                       [] if placements is not None else ids, successes, lengths,
                       time.perf_counter() - t0, None if placements is None else int(seed))


def expert_check_file(data: dict | None, suite: str, version: int) -> dict:
    """The record of a suite's expert checks for expert ``version``, from what a results file
    holds (``None``: nothing yet).

    A record is ``{"suite", "expert_version", "tasks": {task: init-state check},
    "placements": {task: placement check}, "earlier": {version: {...}}}`` (checks as
    :func:`dataclasses.asdict` of :class:`ExpertCheck`). A record of another version (one that
    states none is version 1) is kept under ``"earlier"`` and a fresh one started: a new expert
    is measured again, and the old figures stay beside it.

    Examples:
        >>> old = {"suite": "libero_spatial", "tasks": {"t": {"successes": [True]}}}
        >>> new = expert_check_file(old, "libero_spatial", 2)
        >>> new["expert_version"], new["tasks"], list(new["earlier"])
        (2, {}, ['1'])
    """
    if data is None:
        return {"suite": suite, "expert_version": int(version), "tasks": {}, "placements": {},
                "earlier": {}}
    found = int(data.get("expert_version", 1))
    data = {"placements": {}, "earlier": {}, **data, "expert_version": found}
    if found == int(version):
        return data
    earlier = dict(data.pop("earlier"))
    earlier[str(found)] = {k: v for k, v in data.items() if k not in ("suite", "expert_version")}
    return {"suite": suite, "expert_version": int(version), "tasks": {}, "placements": {},
            "earlier": earlier}


def summarize_expert_checks(data: dict) -> dict:
    """Per task the expert's success on the init states and on the sampled placements (rate,
    Wilson 95% interval, episodes, lengths, time), their means and lowest task, and per earlier
    version the same rates with whether the current init-state rate falls below the earlier
    one's interval (``"below_earlier_ci"``)."""
    from sureflow_rl.evaluation.statistics import wilson_interval

    def rate(check: dict) -> dict:
        k, n = sum(check["successes"]), len(check["successes"])
        return {"success_rate": k / n if n else None, "ci": list(wilson_interval(k, n)),
                "episodes": n, "successes": check["successes"], "lengths": check["lengths"],
                "time_s": check["time_s"], "init_states": check.get("init_states", []),
                "placement_seed": check.get("placement_seed")}

    def block(checks: dict) -> dict:
        tasks = {t: rate(c) for t, c in checks.items()}
        rates = [t["success_rate"] for t in tasks.values() if t["success_rate"] is not None]
        return {"tasks": tasks, "mean": sum(rates) / len(rates) if rates else None,
                "min": min(rates) if rates else None}

    init, placed = block(data.get("tasks", {})), block(data.get("placements", {}))
    earlier = {}
    for version, old in data.get("earlier", {}).items():
        before = block(old.get("tasks", {}))
        for task, now in init["tasks"].items():
            if task in before["tasks"] and now["success_rate"] is not None:
                lo = before["tasks"][task]["ci"][0]
                before["tasks"][task]["below_earlier_ci"] = now["success_rate"] < lo
        earlier[version] = before
    return {"expert_version": int(data.get("expert_version", 1)), **init,
            "placements": placed, "earlier": earlier}

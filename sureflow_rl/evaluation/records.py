"""Per-episode evaluation records: :class:`EvaluationRecord`, its key, success within a horizon.

A run that evaluates policies many times (``recipes/metaworld_table1.py``,
``recipes/libero_suite.py``) stores every evaluation as one :class:`EvaluationRecord`: which
model, trained how and on which seed, at which training step, evaluated in which setting, with
which code (the git commit and whether tracked files differed from it), and the outcome of every
episode (its seed, success and length, and the init state it started from where the env reports
one). The record's :attr:`~EvaluationRecord.key` is what a resumed run looks up before it
evaluates again. :func:`horizon_success` and :func:`pooled_success_within` turn the per-episode
lengths into success-within-horizon curves.
The tables built from records are :mod:`sureflow_rl.evaluation.tables`'.

Examples:
    >>> rec = EvaluationRecord(model="sureflow", kind="multi_task", group="hard", task="push-v3",
    ...                        seed=0, setting="refine", train_step=10, final=True,
    ...                        episode_seeds=[1, 2], successes=[True, False], lengths=[40, 200])
    >>> rec.key, rec.success_rate
    (('sureflow', 'multi_task', 'push-v3', 0, 'refine', 10), 0.5)
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["EvaluationRecord", "horizon_success", "pooled_success_within", "record_key"]


def record_key(model: str, kind: str, task: str, seed: int, setting: str, train_step: int,
               condition: str = "") -> tuple:
    """The key of the :class:`EvaluationRecord` with these fields (what a resumed run looks up
    before it evaluates); ``condition`` is appended only when non-empty.

    Examples:
        >>> record_key("sureflow", "multi_task", "reach-v3", 0, "refine", 5000)
        ('sureflow', 'multi_task', 'reach-v3', 0, 'refine', 5000)
    """
    key = (model, kind, task, int(seed), setting, int(train_step))
    return key + (condition,) if condition else key


@dataclass
class EvaluationRecord:
    """One evaluation of one policy on one task in one setting, with per-episode outcomes.

    Attributes:
        model: the model variant (``"sureflow"``, ``"no_urflow"``, ``"no_mgad"``...).
        kind: ``"multi_task"`` (one policy per difficulty group) or ``"single_task"``.
        group: the task's difficulty group.
        task: the evaluated task.
        seed: the training seed.
        setting: how it was sampled (``"refine"``, ``"no_refine"``, ``"renoise"``,
            ``"tau<value>"``; ``"no_urflow"`` models have no refinement: ``"no_refine"``).
        train_step: the training step of the evaluated weights.
        final: whether ``train_step`` is the final checkpoint.
        episode_seeds / successes / lengths: per episode (``lengths``: steps to the first
            success, or the episode limit).
        refinement: the actor's mean refinement statistics over the evaluation.
        refinement_trace: per episode, the refined fraction of every planning call (its
            chunk ``j`` covers steps ``[j * chunk, (j + 1) * chunk)``); empty if not recorded.
        time_s: wall time of the evaluation.
        max_steps: the episode limit.
        render_interval: the cameras were rendered every this many steps (the policy's
            planning interval: the outcomes equal rendering every step).
        condition: the evaluation condition when it is not the benchmark's own (a LIBERO-PRO
            perturbation: ``"object"``, ``"position"``...); ``""`` otherwise.
        commit: the git ``HEAD`` hash of the code the evaluation ran with
            (:func:`sureflow_rl._provenance.git_state`); ``""`` when unknown (outside a git
            checkout, or a record written before the field existed).
        dirty: tracked files differed from ``commit`` when the evaluating process started.
        init_state_indices: per episode, the init state the env reported it started from (its
            ``"init_state_index"`` entry at the reset: LIBERO's evaluation init states, ``-1`` for
            a sampled placement); empty when the env reports none.
        calls: per episode, the actor's statistics of every planning call made while it ran
            (:meth:`~sureflow_rl.evaluation.RefinementTrace.calls`: ``logvar_mean``,
            ``above_tau``, ``spread``, ``horizon``..., and ``steps``, the steps executed after
            each call; 6 significant digits, NaN written as ``None``); empty if not recorded.
        policy_time_s / policy_calls: the wall time of the actor's calls during the evaluation
            and how many there were (``0`` if not recorded).
    """

    model: str
    kind: str
    group: str
    task: str
    seed: int
    setting: str
    train_step: int
    final: bool
    episode_seeds: list[int]
    successes: list[bool]
    lengths: list[int]
    refinement: dict[str, float] = field(default_factory=dict)
    refinement_trace: list[list[float]] = field(default_factory=list)
    time_s: float = 0.0
    max_steps: int = 0
    render_interval: int = 1
    condition: str = ""
    commit: str = ""
    dirty: bool = False
    init_state_indices: list[int] = field(default_factory=list)
    calls: list[dict[str, list[float | None]]] = field(default_factory=list)
    policy_time_s: float = 0.0
    policy_calls: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("multi_task", "single_task"):
            raise ValueError(
                f"EvaluationRecord: kind={self.kind!r}; valid: multi_task, single_task."
            )
        n = len(self.episode_seeds)
        if not n or len(self.successes) != n or len(self.lengths) != n:
            raise ValueError(
                f"EvaluationRecord {self.key}: episode_seeds, successes and lengths must be "
                f"equally long and non-empty, got {n}, {len(self.successes)}, {len(self.lengths)}."
            )
        if self.calls and len(self.calls) != n:
            raise ValueError(
                f"EvaluationRecord {self.key}: calls must be empty or have one entry per episode "
                f"({n}), got {len(self.calls)}."
            )
        self.calls = [{name: [_call_value(v) for v in values] for name, values in episode.items()}
                      for episode in self.calls]
        if self.init_state_indices and len(self.init_state_indices) != n:
            raise ValueError(
                f"EvaluationRecord {self.key}: init_state_indices must be empty or have one entry "
                f"per episode ({n}), got {len(self.init_state_indices)}."
            )

    @property
    def key(self) -> tuple:
        """What identifies the record in a run (resuming skips a record whose key exists); the
        ``condition`` is appended when there is one."""
        return record_key(self.model, self.kind, self.task, self.seed, self.setting,
                          self.train_step, self.condition)

    @property
    def success_rate(self) -> float:
        return sum(map(bool, self.successes)) / len(self.successes)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "") -> EvaluationRecord:
        """Builds a record, raising a ``ValueError`` that names ``source`` and the missing keys."""
        names = set(cls.__dataclass_fields__)
        missing = {"model", "kind", "group", "task", "seed", "setting", "train_step", "final",
                   "episode_seeds", "successes", "lengths"} - set(data)
        if missing:
            raise ValueError(f"evaluation record {source}: missing keys {sorted(missing)}.")
        return cls(**{k: v for k, v in data.items() if k in names})


def _call_value(v: float | None) -> float | None:
    """A per-call statistic as stored: 6 significant digits (the actor computes them in float32,
    which carries 7; a gated record holds thousands), NaN as ``None`` (JSON has no NaN: a
    statistic a setting does not compute, e.g. the spread of one draw)."""
    if v is None or v != v:
        return None
    return v if isinstance(v, int) else float(f"{v:.6g}")


def horizon_success(
    successes: Sequence[bool], lengths: Sequence[int], horizons: Sequence[int]
) -> list[float]:
    """Success rate within each horizon ``H``: success with its first success at step ``<= H``.

    Exact from one run at the longest horizon when episodes stop at their first success (the
    policy does not see the limit, so an episode's first ``H`` steps do not depend on it).

    Examples:
        >>> horizon_success([True, True, False], [30, 120, 200], [50, 150])
        [0.3333333333333333, 0.6666666666666666]
    """
    n = len(successes)
    return [sum(1 for s, ln in zip(successes, lengths) if s and ln <= h) / n for h in horizons]


def pooled_success_within(
    records: Sequence[EvaluationRecord], horizons: Sequence[int]
) -> dict[str, Any]:
    """:func:`horizon_success` over every episode of ``records`` pooled (the success vs horizon
    curve of a policy setting over a group of tasks), with how many records and episodes."""
    successes = [s for r in records for s in r.successes]
    lengths = [n for r in records for n in r.lengths]
    return {"n_tasks": len(records), "episodes": len(successes),
            "success_within": horizon_success(successes, lengths, horizons)}



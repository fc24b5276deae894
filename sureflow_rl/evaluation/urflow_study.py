"""The study of what the predicted uncertainty is good for: act on it, or warn with it.

A :class:`StudySetting` names one way of sampling and executing a trained policy -- refinement
(Alg. 1, with the paper's head or the authors' untrained one), uncertainty-gated execution, a
fixed execution horizon, best of ``N`` candidates -- and :func:`applied` puts it on an actor for
one evaluation. The analysis works on :class:`~sureflow_rl.evaluation.records.EvaluationRecord`
s recorded with their planning calls (``calls``):

- :func:`paired_against` / :func:`summarize_settings`: every setting against ``"off"`` on the
  same episodes (exact McNemar, Holm-corrected over the settings), with the success rate's 95%
  interval, the planning calls per episode and the cost per planning call;
- :func:`threshold_grid` (fixed quantiles of held-out per-call scores) and
  :func:`matched_interval` (the fixed horizon with the gate's number of planning calls);
- :func:`warning_analysis`: failure-warning AUROCs of per-call scores
  (:mod:`~sureflow_rl.evaluation.failure_warning`);
- :func:`planning_cost`: milliseconds per planning call of every setting, timed side by side.

Examples:
    >>> gate = StudySetting.from_dict("gate_logvar", {"gate": "logvar", "threshold": 0.5})
    >>> gate.candidates, gate.refine, gate.needs_tuning
    (1, False, False)
    >>> matched_interval([200, 200, 40], target_calls=30.0, chunk=10)
    5
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from sureflow_rl.evaluation.failure_warning import (
    EpisodeCalls,
    auroc_summary,
    roc_curve,
    score_at_call,
    score_first_calls,
    warning_report,
)
from sureflow_rl.evaluation.records import EvaluationRecord
from sureflow_rl.evaluation.statistics import holm_correction, paired_comparison, wilson_interval

__all__ = [
    "StudySetting",
    "applied",
    "episode_calls",
    "observation_batch",
    "matched_interval",
    "paired_against",
    "planning_calls",
    "planning_cost",
    "setting_actor",
    "summarize_settings",
    "against_controls",
    "threshold_grid",
    "warning_analysis",
]


@dataclass(frozen=True)
class StudySetting:
    """One way of sampling and executing a policy in the study.

    Attributes:
        name: the setting's name (the records' ``setting``).
        refine: run Alg. 1's refinement (``refine_steps`` of the policy, ``tau`` 0.9).
        logvar_head: ``"features"`` (the trained head) or ``"authors"`` (the authors'
            untrained head, put on the trained policy: :meth:`SUREFlowActor.with_logvar_head
            <sureflow_rl.modules.SUREFlowActor.with_logvar_head>`).
        head_seed: the seed of the authors' head's random initialization.
        candidates: chunks drawn per planning call in one batched call.
        selection: which candidate is executed (``first``, ``lowest_logvar``,
            ``closest_to_mean``).
        gate: ``none``, ``logvar`` or ``spread`` (gated execution).
        threshold: the gate's threshold; ``None``: chosen on held-out episodes (tuning).
        replan_interval: a fixed execution horizon; ``None``: the whole chunk, or the one
            matching ``matched_to``'s planning calls.
        matched_to: the gate setting whose mean planning calls this fixed horizon matches.
    """

    name: str
    refine: bool = False
    logvar_head: str = "features"
    head_seed: int = 0
    candidates: int = 1
    selection: str = "first"
    gate: str = "none"
    threshold: float | None = None
    replan_interval: int | None = None
    matched_to: str | None = None

    @classmethod
    def from_dict(cls, name: str, fields: Mapping[str, Any]) -> StudySetting:
        """The setting ``name`` from a mapping of its fields (a config entry).

        Raises:
            ValueError: an unknown field (named), or a gate or a match that cannot be.
        """
        known = {f.name for f in dataclasses.fields(cls)} - {"name"}
        unknown = sorted(set(fields) - known)
        if unknown:
            raise ValueError(f"setting {name!r}: unknown fields {unknown}; valid: {sorted(known)}.")
        setting = cls(name=name, **dict(fields))
        if setting.gate == "spread" and setting.candidates < 2:
            raise ValueError(f"setting {name!r}: gate 'spread' needs candidates >= 2.")
        if setting.matched_to is not None and setting.replan_interval is not None:
            raise ValueError(f"setting {name!r}: give replan_interval or matched_to, not both.")
        return setting

    @property
    def needs_tuning(self) -> bool:
        """A gate without a threshold: it is chosen on held-out episodes."""
        return self.gate != "none" and self.threshold is None


@contextmanager
def applied(actor, setting: StudySetting, *, threshold: float | None = None,
            refine_tau: float | None = None, ablation=None) -> Iterator[Any]:
    """``actor`` (or its copy with the authors' head) sampling as ``setting`` says; the
    sampler is restored on exit.

    Args:
        actor: a :class:`~sureflow_rl.modules.SUREFlowActor`.
        setting: the setting.
        threshold: the gate's threshold when ``setting.threshold`` is ``None`` (tuned).
        refine_tau: ``tau`` for the refinement and the ``above_tau`` statistic (``None``: the
            actor's).
        ablation: for a setting with the authors' head, that copy already made
            (:func:`setting_actor`); else it is made here.

    Yields:
        The actor to evaluate; refinement runs with its ``refine_steps`` when
        ``setting.refine``, else with ``refine_steps = 0``.

    Raises:
        ValueError: a gate without a threshold.
    """
    thr = setting.threshold if setting.threshold is not None else threshold
    if setting.gate != "none" and thr is None:
        raise ValueError(f"setting {setting.name!r}: the gate needs a threshold (tune it).")
    target = ablation if ablation is not None else setting_actor(actor, setting)
    saved = {name: getattr(target, name) for name in (
        "refine_steps", "refine_tau", "candidates", "candidate_selection", "gate",
        "gate_threshold")}
    try:
        target.set_sampling(
            refine_tau=refine_tau, candidates=setting.candidates,
            candidate_selection=setting.selection, gate=setting.gate,
            gate_threshold=math.inf if thr is None else float(thr),
        )
        if not setting.refine:
            target.refine_steps = 0
        yield target
    finally:
        for name, value in saved.items():
            setattr(target, name, value)


def setting_actor(actor, setting: StudySetting):
    """The actor ``setting`` samples from: ``actor``, or its copy with the authors' head."""
    if setting.logvar_head == "authors":
        return actor.with_logvar_head("authors", seed=setting.head_seed)
    return actor


def planning_calls(record: EvaluationRecord) -> list[int]:
    """Per episode, how many planning calls it made (from ``record.calls``).

    Raises:
        ValueError: the record has no planning calls recorded.
    """
    if not record.calls:
        raise ValueError(f"record {record.key}: no planning calls recorded (calls=True).")
    return [len(ep["steps"]) for ep in record.calls]


def matched_interval(lengths: Sequence[int], target_calls: float, chunk: int) -> int:
    """The fixed execution horizon ``r`` in ``[1, chunk]`` whose planning calls per episode,
    ``mean(ceil(length / r))`` over these episode lengths, are closest to ``target_calls``
    (ties: the longer horizon, the cheaper one).

    The lengths are those of the gated run: with a fixed horizon an episode's length changes
    too, so the control's own calls are reported beside the gate's.
    """
    if not lengths:
        raise ValueError("matched_interval: no episode lengths.")
    best, gap = chunk, math.inf
    for r in range(chunk, 0, -1):
        calls = float(np.mean([math.ceil(int(n) / r) for n in lengths]))
        if abs(calls - target_calls) < gap - 1e-12:
            best, gap = r, abs(calls - target_calls)
    return best


def threshold_grid(call_scores: Sequence[float], quantiles: Sequence[float]) -> list[float]:
    """Thresholds at ``quantiles`` of per-call scores of held-out episodes (fixed before the
    evaluation runs: the grid is a rule, its values come from episodes that are not evaluated).

    Raises:
        ValueError: no finite score, or a quantile outside ``(0, 1)``.

    Examples:
        >>> threshold_grid([0.0, 1.0, 2.0, 3.0, 4.0], [0.5, 0.75])
        [2.0, 3.0]
    """
    values = np.asarray([v for v in call_scores if v is not None and math.isfinite(v)], float)
    if not values.size:
        raise ValueError("threshold_grid: no finite per-call score.")
    bad = [q for q in quantiles if not 0.0 < q < 1.0]
    if bad:
        raise ValueError(f"threshold_grid: quantiles {bad} are not in (0, 1).")
    return [float(np.quantile(values, q)) for q in quantiles]


def _outcomes(records: Sequence[EvaluationRecord]) -> dict[tuple[str, int], bool]:
    """Every episode's success, by (task, episode seed)."""
    return {(r.task, int(seed)): bool(ok)
            for r in records for seed, ok in zip(r.episode_seeds, r.successes)}


def paired_against(records: Sequence[EvaluationRecord],
                   off: Sequence[EvaluationRecord]) -> dict[str, Any]:
    """:func:`~sureflow_rl.evaluation.statistics.paired_comparison` of a setting's episodes
    against ``off``'s, paired by (task, episode seed).

    Raises:
        ValueError: the two sets of episodes differ (not the same tasks and seeds).
    """
    a, b = _outcomes(records), _outcomes(off)
    if set(a) != set(b):
        missing = sorted(set(a) ^ set(b))[:3]
        raise ValueError(f"paired_against: the episodes differ (e.g. {missing}): not paired.")
    keys = sorted(a)
    return paired_comparison([a[k] for k in keys], [b[k] for k in keys])


def summarize_settings(
    records: Sequence[EvaluationRecord], settings: Sequence[str], *, off: str = "off",
    cost_ms: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """Per setting: success (pooled episodes, Wilson 95% interval), the paired difference
    against ``off`` with raw and Holm-corrected McNemar p (Holm over the settings other than
    ``off``), mean planning calls per episode, the refinement rate (the mean refined fraction of
    a planning call) and the cost per planning call.

    Args:
        records: the evaluation records of every setting (``record.setting``), all recorded
            with their planning calls.
        settings: the settings, in report order (``off`` among them).
        off: the reference setting.
        cost_ms: per setting, the measured milliseconds per planning call (a side-by-side
            timing); else the records' ``policy_time_s / policy_calls``.

    Raises:
        ValueError: a setting without records.
    """
    by = {s: [r for r in records if r.setting == s] for s in settings}
    empty = [s for s, recs in by.items() if not recs]
    if empty:
        raise ValueError(f"summarize_settings: no records for settings {empty}.")
    out: dict[str, Any] = {}
    for name, recs in by.items():
        ok = [bool(x) for r in recs for x in r.successes]
        calls = [c for r in recs for c in planning_calls(r)]
        measured = sum(r.policy_time_s for r in recs) / max(1, sum(r.policy_calls for r in recs))
        refined = [v for r in recs for ep in r.calls for v in ep.get("fraction", [])
                   if v is not None]
        out[name] = {
            "episodes": len(ok), "tasks": len(recs), "success": float(np.mean(ok)),
            "success_ci": list(wilson_interval(sum(ok), len(ok))),
            "planning_calls_mean": float(np.mean(calls)),
            # the fraction of chunk entries refined, per planning call (0 without refinement)
            "refinement_rate": float(np.mean(refined)) if refined else 0.0,
            "ms_per_call": (float(cost_ms[name]) if cost_ms and name in cost_ms
                            else 1000.0 * measured),
            "ms_per_call_in_run": 1000.0 * measured,
        }
    others = [s for s in settings if s != off]
    for name in others:
        out[name]["vs_off"] = paired_against(by[name], by[off])
    adjusted = holm_correction([out[s]["vs_off"]["mcnemar_p"] for s in others]) if others else []
    for name, p in zip(others, adjusted):
        out[name]["vs_off"]["mcnemar_p_holm"] = p
    base = out[off]["ms_per_call"]
    for name in settings:
        out[name]["cost_vs_off"] = out[name]["ms_per_call"] / base if base > 0 else math.nan
    return out


def against_controls(records: Sequence[EvaluationRecord],
                     controls: Mapping[str, str]) -> dict[str, Any]:
    """Each setting against its control (``{setting: control}``: a gate against the fixed
    horizon with its planning calls, best of N against the candidate closest to the mean),
    paired by episode, with raw and Holm-corrected McNemar p (Holm over these comparisons);
    pairs with a side not evaluated are left out.

    Examples:
        >>> from sureflow_rl.evaluation.records import EvaluationRecord
        >>> def rec(setting, ok):
        ...     return EvaluationRecord(model="m", kind="multi_task", group="g", task="t", seed=0,
        ...                             setting=setting, train_step=1, final=True,
        ...                             episode_seeds=list(range(len(ok))), successes=ok,
        ...                             lengths=[10] * len(ok))
        >>> out = against_controls([rec("gate", [1, 1, 1, 0]), rec("fixed", [0, 0, 1, 0])],
        ...                        {"gate": "fixed", "best": "mean"})
        >>> list(out), out["gate"]["control"], out["gate"]["discordant"]
        (['gate'], 'fixed', [2, 0])
    """
    settings = {r.setting for r in records}
    pairs = {s: c for s, c in controls.items() if s in settings and c in settings}
    out = {s: {"control": c, **paired_against([r for r in records if r.setting == s],
                                              [r for r in records if r.setting == c])}
           for s, c in pairs.items()}
    for name, p in zip(out, holm_correction([e["mcnemar_p"] for e in out.values()])):
        out[name]["mcnemar_p_holm"] = p
    return out


def episode_calls(records: Sequence[EvaluationRecord]) -> list[EpisodeCalls]:
    """Every episode of ``records`` as :class:`~sureflow_rl.evaluation.failure_warning.
    EpisodeCalls` (its planning calls' statistics; ``None`` values as NaN)."""
    out = []
    for r in records:
        planning_calls(r)  # raises for a record without its planning calls
        for ok, ep in zip(r.successes, r.calls):
            scores = {k: [math.nan if v is None else float(v) for v in vals]
                      for k, vals in ep.items() if k != "steps"}
            out.append(EpisodeCalls(r.task, bool(ok), scores, [int(s) for s in ep["steps"]]))
    return out


def warning_analysis(
    records: Sequence[EvaluationRecord], scores: Sequence[str], *, ks: Sequence[int] = (1, 3),
    calls_at: Sequence[int] = (0, 2, 5), false_alarm: float = 0.1, n_boot: int = 2000,
) -> dict[str, Any]:
    """Failure warning of per-call scores over ``records``' episodes.

    For every score and ``k`` in ``ks``: the mean over the first ``k`` planning calls, over the
    episodes still running at call ``k``; for every ``j`` in ``calls_at``: the score at call
    ``j`` over the episodes still running then. Each with the pooled and within-task AUROC and
    their stratified bootstrap intervals, the task-identity AUROC, and the warning at
    ``false_alarm`` (:func:`~sureflow_rl.evaluation.failure_warning.warning_report`); and the
    ROC curve points (pooled).
    """
    eps = episode_calls(records)
    out: dict[str, Any] = {}
    for name in scores:
        entry: dict[str, Any] = {}
        for k in ks:
            entry[f"first{k}"] = _warning_entry(eps, name, k, None, false_alarm, n_boot)
        for j in calls_at:
            entry[f"call{j}"] = _warning_entry(eps, name, None, j, false_alarm, n_boot)
        out[name] = entry
    return out


def _warning_entry(eps, name, k, j, false_alarm, n_boot) -> dict[str, Any]:
    if k is not None:
        s, f, t, idx = score_first_calls(eps, name, k)
    else:
        s, f, t, idx = score_at_call(eps, name, j)
    keep = np.isfinite(np.asarray(s, float))
    s, f = np.asarray(s, float)[keep], np.asarray(f, bool)[keep]
    t = [task for task, kept in zip(t, keep) if kept]
    entry: dict[str, Any] = {"episodes": int(len(s)), "failures": int(f.sum())}
    if not len(s) or f.all() or not f.any():
        return entry
    if k is not None:
        report = warning_report([eps[i] for i, kept in zip(idx, keep) if kept], name, k,
                                false_alarm=false_alarm)
        entry.update(report)
    entry.update(auroc_summary(s, f, t, n_boot=n_boot))
    fpr, tpr, _ = roc_curve(s, f)
    entry["roc"] = {"false_alarm": [float(x) for x in fpr], "detection": [float(x) for x in tpr]}
    return entry


def observation_batch(actor, batch: int, task: str):
    """A ``[batch]`` observation tensordict with every key ``actor`` reads (zero images and
    state; as the instruction ``task``, or the first instruction of a task encoder with a fixed
    list of instructions that lacks it: a LIBERO task's name is not its instruction): the input
    of :func:`planning_cost` (the cost of a planning call does not depend on the values)."""
    import torch
    from tensordict import TensorDict

    cfg = actor.config
    td = TensorDict({}, batch_size=[batch])
    for cam in cfg.cameras:
        td.set(getattr(actor.tensor_keys, cam),
               torch.zeros(batch, 3, cfg.image_size, cfg.image_size, dtype=torch.uint8))
    if cfg.use_proprio:
        td.set(actor.tensor_keys.state, torch.zeros(batch, cfg.state_dim))
    if cfg.use_language:
        from sureflow_rl.modules.language import fixed_instructions

        known = fixed_instructions(actor.task_encoder)
        instruction = known[0] if known and task not in known else task
        td.set_non_tensor(actor.tensor_keys.instruction, [instruction] * batch)
    return td


def planning_cost(actor, settings: Sequence[StudySetting], *, task: str, batch: int = 4,
                  repeats: int = 20, thresholds: Mapping[str, float | None] | None = None,
                  ) -> dict[str, float]:
    """Median milliseconds of one planning call (``actor`` on ``batch`` rows) per setting.

    The settings are timed side by side: ``repeats`` rounds, each calling every setting once,
    the round's order rotated by one each time (no setting always follows the same one), after
    one untimed warm-up call per setting. A gate without a threshold in ``thresholds`` is timed
    at ``inf`` (the gate's score is computed either way).
    """
    import torch

    thresholds = dict(thresholds or {})
    td = observation_batch(actor, batch, task)
    times: dict[str, list[float]] = {s.name: [] for s in settings}
    order = list(settings)
    targets = {s.name: setting_actor(actor, s) for s in settings}
    with torch.no_grad():
        for r in range(-1, repeats):
            for setting in order[r % len(order):] + order[: r % len(order)]:
                thr = thresholds.get(setting.name)
                with applied(actor, setting, threshold=math.inf if thr is None else thr,
                             ablation=targets[setting.name]) as a:
                    t0 = time.perf_counter()
                    a(td.clone())
                    if r >= 0:
                        times[setting.name].append(1000.0 * (time.perf_counter() - t0))
    return {name: float(np.median(v)) for name, v in times.items()}

"""The paper's Table I (Meta-World under the DP3 protocol) from per-episode evaluation records.

A run of ``recipes/metaworld_table1.py`` stores every evaluation it makes as one
:class:`EvaluationRecord`: which model (``model``: ``"sureflow"``, or an ablation such as
``"no_urflow"``), trained how (``kind``: one ``"multi_task"`` policy per difficulty group, or one
``"single_task"`` policy per task, as the published baselines), on which training ``seed``, at which
training step (``train_step``; ``final`` marks the final checkpoint), evaluated how (``setting``:
``"refine"`` = URFlow refinement on, ``"no_refine"``, ``"renoise"``, ``"tau0.6"``...), and the
per-episode outcomes (episode seed, success, length) with the refinement activation of every
planning call. :func:`summarize_table1` turns the records into the table:

* ``final``: the final-checkpoint success rate (the stricter figure) per group: the mean over the
  group's tasks, with a percentile bootstrap over tasks (and training seeds) --
  :func:`~sureflow_rl.evaluation.statistics.bootstrap_group_mean`;
* ``top5``: DP3's figure (per task the mean of the 5 best periodic evaluations, then the mean over
  tasks) with the bootstrap of a selected maximum
  (:func:`~sureflow_rl.evaluation.statistics.bootstrap_top_k`), where periodic evaluations exist;
* ``mean_of_groups`` (the paper's "average": the mean of the four group means, a stratified
  bootstrap) and ``all_tasks`` (the mean over all tasks) -- computed only over the groups
  present, and flagged ``complete`` when every task of every group is;
* paired tests (:func:`~sureflow_rl.evaluation.statistics.paired_comparison`: exact McNemar)
  between settings, or models, evaluated on the same episode seeds.

:data:`PUBLISHED_TABLE1` holds the paper's row and the published baselines (per group, in
percent) with their sources; :func:`format_table1` prints both side by side, and
:func:`like_with_like` / :func:`format_like_with_like` set this run's single-task policies beside
the single-task baselines only, figure for figure.

Examples:
    >>> rec = EvaluationRecord(model="sureflow", kind="multi_task", group="hard", task="push-v3",
    ...                        seed=0, setting="refine", train_step=10, final=True,
    ...                        episode_seeds=[1, 2], successes=[True, False], lengths=[40, 200])
    >>> summary = summarize_table1([rec], {"hard": ["push-v3"]}, n_boot=100)
    >>> summary["table"]["multi_task"]["sureflow"]["hard"]["final"]["refine"]["success_rate"]
    0.5
"""
from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from sureflow_rl.evaluation.published import GROUP_LABELS, PUBLISHED_TABLE1
from sureflow_rl.evaluation.records import EvaluationRecord
from sureflow_rl.evaluation.statistics import (
    bootstrap_group_mean,
    bootstrap_mean_of_groups,
    bootstrap_top_k,
    paired_comparison,
    wilson_interval,
)

__all__ = [
    "SETTING_PAIRS",
    "format_like_with_like",
    "format_paired",
    "format_table1",
    "like_with_like",
    "percent_ci",
    "points_ci",
    "summarize_table1",
]

#: Setting pairs compared with the paired test whenever both were evaluated (first minus second).
SETTING_PAIRS: tuple[tuple[str, str], ...] = (
    ("refine", "no_refine"),
    ("renoise", "refine"),
    ("renoise", "no_refine"),
    ("tau0.6", "refine"),
    ("tau0.8", "refine"),
    ("tau0.6", "no_refine"),
    ("tau0.8", "no_refine"),
)


# ---------------------------------------------------------------------------------- summary
def _index(records: Iterable[EvaluationRecord]) -> dict:
    """``{(kind, model, setting): {task: {seed: [records by train_step]}}}``."""
    out: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    for r in records:
        out[(r.kind, r.model, r.setting)][r.task][r.seed].append(r)
    for by_task in out.values():
        for by_seed in by_task.values():
            for recs in by_seed.values():
                recs.sort(key=lambda r: r.train_step)
    return out


def _final(recs: Sequence[EvaluationRecord]) -> EvaluationRecord | None:
    finals = [r for r in recs if r.final]
    return finals[-1] if finals else None


def _figure(stat: Mapping[str, Any], tasks: Sequence[str], complete: bool) -> dict[str, Any]:
    return {"success_rate": stat["mean"], "ci": stat["ci"], "n_tasks": len(tasks),
            "complete": complete, "method": stat["method"]}


def _final_figures(by_task, groups, n_boot) -> dict[str, Any]:
    """Final-checkpoint figures per group, mean of group means and over all tasks."""
    out: dict[str, Any] = {}
    present: dict[str, list] = {}
    complete_all = True
    for g, tasks in groups.items():
        rates = {t: [f.success_rate for f in (_final(rs) for rs in by_task[t].values()) if f]
                 for t in tasks if t in by_task}
        rates = {t: r for t, r in rates.items() if r}
        if not rates:
            complete_all = False
            continue
        complete = len(rates) == len(tasks)
        complete_all &= complete
        present[g] = list(rates.values())
        out[g] = _figure(bootstrap_group_mean(present[g], n_boot=n_boot), list(rates), complete)
    if present:
        names = [t for g in present for t in groups[g] if t in by_task]
        out["mean_of_groups"] = _figure(
            bootstrap_mean_of_groups(present, n_boot=n_boot), names, complete_all
        ) | {"groups": list(present)}
        pooled = [r for g in present for r in present[g]]
        out["all_tasks"] = _figure(
            bootstrap_group_mean(pooled, n_boot=n_boot), names, complete_all
        ) | {"groups": list(present)}
    return out


def _periodic(recs: Sequence[EvaluationRecord]) -> list[list[bool]]:
    return [list(map(bool, r.successes)) for r in recs]


def _top_k_figures(by_task, groups, k, n_boot) -> dict[str, Any]:
    """Top-``k`` figures for tasks with two or more periodic evaluations (first seed) whose
    training has finished (a final record): the best of a policy still in training is not its
    top-``k``."""
    out: dict[str, Any] = {}
    present: dict[str, list] = {}
    for g, tasks in groups.items():
        evals = {}
        for t in tasks:
            seeds = by_task.get(t, {})
            if seeds:
                recs = seeds[min(seeds)]
                if len(recs) >= 2 and _final(recs) is not None:
                    evals[t] = _periodic(recs)
        if not evals:
            continue
        present[g] = list(evals.values())
        stat = bootstrap_top_k(present[g], k, n_boot=n_boot)
        out[g] = _figure(stat, list(evals), len(evals) == len(tasks)) | {
            "n_evaluations": stat["n_evaluations"], "k": k,
            "per_task": {t: _top_k_value(e, k) for t, e in evals.items()},
        }
    if len(present) > 1:
        names = [t for g in present for t in out[g]["per_task"]]
        out["mean_of_groups"] = _figure(
            bootstrap_mean_of_groups(present, k=k, n_boot=n_boot), names,
            all(out[g]["complete"] for g in present),
        ) | {"groups": list(present)}
    return out


def _top_k_value(evals: Sequence[Sequence[bool]], k: int) -> float:
    rates = sorted(sum(e) / len(e) for e in evals)
    best = rates[-min(k, len(rates)):]
    return sum(best) / len(best)


def _paired_outcomes(a_by_task, b_by_task, tasks) -> tuple[list[bool], list[bool], int]:
    """Pooled final-checkpoint outcomes of two settings on the episodes both ran (by seed)."""
    pooled_a, pooled_b, n_tasks = [], [], 0
    for t in tasks:
        for seed, recs in a_by_task.get(t, {}).items():
            ra, rb = _final(recs), _final(b_by_task.get(t, {}).get(seed, []))
            if ra is None or rb is None:
                continue
            if ra.episode_seeds != rb.episode_seeds:
                raise ValueError(
                    f"summarize_table1: task {t!r}, seed {seed}: settings {ra.setting!r} and "
                    f"{rb.setting!r} ran different episode seeds: the outcomes are not paired."
                )
            pooled_a += list(map(bool, ra.successes))
            pooled_b += list(map(bool, rb.successes))
            n_tasks += 1
    return pooled_a, pooled_b, n_tasks


def _paired(a_by_task, b_by_task, groups) -> dict[str, Any]:
    out = {}
    scopes = {**groups, "all_tasks": [t for ts in groups.values() for t in ts]}
    for scope, tasks in scopes.items():
        a, b, n_tasks = _paired_outcomes(a_by_task, b_by_task, tasks)
        if a:
            out[scope] = paired_comparison(a, b) | {"n_tasks": n_tasks}
    return out


def summarize_table1(
    records: Iterable[EvaluationRecord],
    groups: Mapping[str, Sequence[str]],
    *,
    k: int = 5,
    model_pairs: Sequence[tuple[tuple[str, str], tuple[str, str]]] = (),
    n_boot: int = 10_000,
) -> dict[str, Any]:
    """Table I from evaluation records: figures with 95% intervals, and paired tests.

    Args:
        records: the run's :class:`EvaluationRecord` s (any subset: figures are computed for
            what is there, and flagged ``complete`` when all tasks of their groups are).
        groups: ``{group: [tasks]}`` (Meta-World: ``sureflow_rl.envs.METAWORLD_GROUPS``).

    Keyword Args:
        k: the top-``k`` of the periodic evaluations.
        model_pairs: ``((model_a, setting_a), (model_b, setting_b))`` pairs compared on the same
            episode seeds, for every ``kind`` both were evaluated with (e.g. the full model with
            refinement vs the model trained without the uncertainty loss).
        n_boot: bootstrap draws.

    Returns:
        ``{"table": {kind: {model: {group | "mean_of_groups" | "all_tasks": {"final":
        {setting: figure}, "top5": {setting: figure}}}}}, "paired": {kind: {model: {"<a>_vs_<b>":
        {scope: test}}}}, "model_comparisons": [...], "per_task": {kind: {model: {setting:
        {task: {seed: {"final_success_rate", "ci", "periodic": [(step, rate)]}}}}}}}``.
        A figure is ``{"success_rate", "ci", "n_tasks", "complete", "method"}``.

    Raises:
        ValueError: two settings compared on different episode seeds.
    """
    records = list(records)
    index = _index(records)
    table: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(dict)))
    per_task: dict = defaultdict(lambda: defaultdict(dict))
    for (kind, model, setting), by_task in sorted(index.items()):
        for scope, fig in _final_figures(by_task, groups, n_boot).items():
            table[kind][model][scope].setdefault("final", {})[setting] = fig
        for scope, fig in _top_k_figures(by_task, groups, k, n_boot).items():
            table[kind][model][scope].setdefault(f"top{k}", {})[setting] = fig
        per_task[kind][model][setting] = _per_task_view(by_task)
    paired: dict = defaultdict(dict)
    for kind, model, _ in index:
        for a, b in SETTING_PAIRS:
            if (kind, model, a) in index and (kind, model, b) in index:
                tests = _paired(index[(kind, model, a)], index[(kind, model, b)], groups)
                if tests:
                    paired[kind].setdefault(model, {})[f"{a}_vs_{b}"] = tests
    comparisons = []
    kinds = sorted({kind for kind, _, _ in index})
    for (ma, sa), (mb, sb) in model_pairs:
        for kind in kinds:
            if (kind, ma, sa) in index and (kind, mb, sb) in index:
                tests = _paired(index[(kind, ma, sa)], index[(kind, mb, sb)], groups)
                if tests:
                    comparisons.append({"kind": kind, "a": [ma, sa], "b": [mb, sb],
                                        "tests": tests})
    return {
        "table": _plain(table),
        "paired": _plain(paired),
        "model_comparisons": comparisons,
        "per_task": _plain(per_task),
        "k": k,
        "n_records": len(records),
    }


def _per_task_view(by_task) -> dict[str, Any]:
    out = {}
    for task, by_seed in by_task.items():
        out[task] = {}
        for seed, recs in by_seed.items():
            f = _final(recs)
            entry: dict[str, Any] = {"periodic": [[r.train_step, r.success_rate] for r in recs]}
            if f is not None:
                s = sum(map(bool, f.successes))
                entry |= {"final_success_rate": f.success_rate,
                          "ci": list(wilson_interval(s, len(f.successes))),
                          "episodes": len(f.successes)}
            out[task][str(seed)] = entry
    return out


def _plain(d: Any) -> Any:
    if isinstance(d, Mapping):
        return {k: _plain(v) for k, v in d.items()}
    return d


# ---------------------------------------------------------------------------------- table
def percent_ci(rate: float, ci: Sequence[float]) -> str:
    """A success rate (0-1) and its interval in percent, as the tables print them.

    Examples:
        >>> percent_ci(0.95, (0.888, 0.978))
        '95.0 [88.8, 97.8]'
    """
    return f"{100 * rate:.1f} [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def points_ci(difference: float, ci: Sequence[float]) -> str:
    """A difference of two rates (0-1) and its interval in signed percentage points.

    Examples:
        >>> points_ci(-0.027, (-0.045, -0.009))
        '-2.7 [-4.5, -0.9]'
    """
    return f"{100 * difference:+.1f} [{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}]"


def _cell(fig: Mapping[str, Any] | None) -> str:
    if fig is None:
        return "–"
    mark = "" if fig.get("complete", True) else "*"
    return percent_ci(fig["success_rate"], fig["ci"]) + mark


def _row(label: str, scopes: Mapping[str, Any], figure: str, setting: str) -> str | None:
    cells = [(scopes.get(g) or {}).get(figure, {}).get(setting) for g in GROUP_LABELS]
    avg = (scopes.get("mean_of_groups") or {}).get(figure, {}).get(setting)
    all_tasks = (scopes.get("all_tasks") or {}).get(figure, {}).get(setting)
    if not any(cells) and avg is None:
        return None
    return "| " + " | ".join([label, *map(_cell, cells), _cell(avg), _cell(all_tasks)]) + " |"


def format_table1(summary: Mapping[str, Any], *, header: str = "") -> str:
    """Markdown: this run's figures (percent, 95% interval) beside :data:`PUBLISHED_TABLE1`.

    Rows say how the policy was trained (``multi_task``: one policy per group; ``single_task``:
    one per task, like the baselines), which figure (``final`` checkpoint or ``top5``) and the
    sampler setting. ``*`` marks a figure over part of its group's tasks.
    """
    k = summary.get("k", 5)
    lines = [header] if header else []
    lines += [
        "| method | " + " | ".join(GROUP_LABELS.values())
        + " | Average (groups) | Average (tasks) |",
        "|---|" + "---|" * (len(GROUP_LABELS) + 2),
    ]
    kinds = {"multi_task": "multi-task (1 policy / group)",
             "single_task": "single-task (1 policy / task)"}
    for kind, models in summary["table"].items():
        for model, scopes in models.items():
            figures = [f for f in ("final", f"top{k}") if any(f in s for s in scopes.values())]
            settings = sorted({st for s in scopes.values() for f in figures
                               for st in s.get(f, {})}, key=_setting_order)
            for figure in figures:
                for setting in settings:
                    label = f"this repo: {model}, {kinds[kind]}, {figure}, {setting}"
                    row = _row(label, scopes, figure, setting)
                    if row:
                        lines.append(row)
    for name, pub in PUBLISHED_TABLE1.items():
        cells = [f"{pub[g]:.1f}" for g in GROUP_LABELS]
        avg = pub.get("average", sum(pub[g] for g in GROUP_LABELS) / len(GROUP_LABELS))
        lines.append(f"| {name} ({pub['source']}; top-5, 3 seeds, {pub['kind']}) | "
                     + " | ".join(cells) + f" | {avg:.1f} | – |")
    return "\n".join(lines) + "\n"


def like_with_like(
    summary: Mapping[str, Any], *, model: str = "sureflow",
    figures: Sequence[str] = ("top5", "final"),
) -> list[dict[str, Any]]:
    """This run's single-task figures beside the published single-task baselines.

    The baselines of :data:`PUBLISHED_TABLE1` train one policy per task and report top-5 of
    periodic evaluations, so only this run's ``single_task`` policies are compared with them, on
    the groups those policies cover. The final-checkpoint figure is listed too: it is the
    stricter one (no selection over evaluations).

    Args:
        summary: :func:`summarize_table1`'s output.

    Keyword Args:
        model: the model whose single-task policies are compared.
        figures: which figures to compare (``"top<k>"``, ``"final"``).

    Returns:
        One entry per (figure, setting): ``{"figure", "setting", "groups": {group |
        "mean_of_groups": {"ours": figure, "baselines": {name: {"published", "difference",
        "verdict"}}}}}``, with
        ``difference`` = ours - published in points and ``verdict`` ``"above"`` when our 95%
        interval lies above the published value, ``"below"`` when below it, else ``"within"``.

    Examples:
        >>> recs = [EvaluationRecord(model="sureflow", kind="single_task", group="hard",
        ...                          task="push-v3", seed=0, setting="refine", train_step=s,
        ...                          final=s == 2, episode_seeds=[1, 2], successes=[True, True],
        ...                          lengths=[40, 50]) for s in (1, 2)]
        >>> s = summarize_table1(recs, {"hard": ["push-v3"]}, k=2, n_boot=100)
        >>> entry = like_with_like(s, figures=["top2"])[0]
        >>> entry["groups"]["hard"]["baselines"]["DP3"]["verdict"]
        'above'
    """
    scopes = summary["table"].get("single_task", {}).get(model, {})
    baselines = _single_task_baselines()
    out = []
    for figure in figures:
        settings = sorted({st for sc in scopes.values() for st in sc.get(figure, {})},
                          key=_setting_order)
        for setting in settings:
            groups = [g for g in GROUP_LABELS if setting in scopes.get(g, {}).get(figure, {})]
            entry: dict[str, Any] = {"figure": figure, "setting": setting, "groups": {}}
            for scope in [*groups, "mean_of_groups"] if len(groups) > 1 else groups:
                ours = scopes.get(scope, {}).get(figure, {}).get(setting)
                if ours is None:
                    continue
                covered = ours.get("groups", [scope]) if scope == "mean_of_groups" else [scope]
                entry["groups"][scope] = {"ours": ours, "baselines": {
                    n: _versus(ours, sum(p[g] for g in covered) / len(covered))
                    for n, p in baselines.items()}}
            out.append(entry)
    return out


def _single_task_baselines() -> dict[str, dict[str, Any]]:
    return {n: p for n, p in PUBLISHED_TABLE1.items() if p["kind"] == "single_task"}


def _versus(ours: Mapping[str, Any], published: float) -> dict[str, Any]:
    lo, hi = (100 * c for c in ours["ci"])
    verdict = "above" if lo > published else "below" if hi < published else "within"
    return {"published": published, "difference": 100 * ours["success_rate"] - published,
            "verdict": verdict}


def format_like_with_like(entries: Sequence[Mapping[str, Any]]) -> str:
    """Markdown: :func:`like_with_like`, a table per (figure, setting): our figure with its
    interval, then each baseline as ``published (ours - published, verdict)``."""
    label = {**GROUP_LABELS, "mean_of_groups": "Mean of these groups"}
    blocks = []
    for e in entries:
        scopes = list(e["groups"])
        lines = [f"**single-task, {e['figure']}, {e['setting']}**", "",
                 "| | " + " | ".join(label[s] for s in scopes) + " |",
                 "|---|" + "---|" * len(scopes),
                 "| this repo | " + " | ".join(_cell(e["groups"][s]["ours"]) for s in scopes)
                 + " |"]
        for name in _single_task_baselines():
            cells = [e["groups"][s]["baselines"][name] for s in scopes]
            lines.append(f"| {name} | " + " | ".join(
                f"{c['published']:.1f} ({c['difference']:+.1f}, {c['verdict']})" for c in cells)
                + " |")
        blocks.append("\n".join(lines) + "\n")
    return "\n".join(blocks)


def format_paired(summary: Mapping[str, Any]) -> str:
    """Markdown: every paired test of the summary (difference in points, 95% CI, McNemar p)."""
    lines = ["| policies | comparison | scope | tasks | episodes | a | b | a - b [95% CI] | "
             "discordant (a only / b only) | McNemar p |",
             "|---|---|---|---|---|---|---|---|---|---|"]

    def add(policies: str, label: str, tests: Mapping[str, Any]) -> None:
        for scope, t in tests.items():
            lines.append(
                f"| {policies} | {label} | {scope} | {t['n_tasks']} | {t['n']} | "
                f"{100 * t['rate_a']:.1f} | {100 * t['rate_b']:.1f} | "
                f"{points_ci(t['difference'], t['difference_ci'])} | "
                f"{t['discordant'][0]} / {t['discordant'][1]} | {_p(t['mcnemar_p'])} |"
            )

    for kind, models in summary["paired"].items():
        for model, pairs in models.items():
            for name, tests in pairs.items():
                add(f"{model}, {kind}", name.replace("_vs_", " vs "), tests)
    for c in summary["model_comparisons"]:
        add(c["kind"], f"{c['a'][0]} ({c['a'][1]}) vs {c['b'][0]} ({c['b'][1]})", c["tests"])
    return "\n".join(lines) + "\n"


def _p(p: float) -> str:
    return f"{p:.3g}" if not math.isnan(p) else "–"


def _setting_order(s: str) -> tuple:
    order = {"refine": 0, "no_refine": 1, "renoise": 2}
    return (order.get(s, 3), s)

"""The report of the URFlow study: ``summary.json``, ``table.md`` and PNGs from its records.

:func:`write_report` reads every benchmark directory under the study's results directory
(``<results_dir>/<benchmark>/seed*/<group>.json``, written by ``recipes/urflow_study.py``) and
recomputes everything from the per-episode records (nothing is stored twice):

- per benchmark and setting (pooled over the groups, and per group): success with its Wilson
  95% interval, the paired difference against ``off`` (Bonett-Price interval, exact McNemar p,
  Holm-corrected over the benchmark's settings), the mean planning calls per episode and the
  cost per planning call (``cost.json``: timed side by side);
- the failure warning on the reference setting's episodes
  (:func:`~sureflow_rl.evaluation.urflow_study.warning_analysis`);
- ``recommended``: the settings that beat ``off`` on every benchmark of the study after the
  correction (empty when none does).
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sureflow_rl.evaluation.records import EvaluationRecord
from sureflow_rl.evaluation.urflow_study import (
    against_controls,
    summarize_settings,
    warning_analysis,
)
from sureflow_rl.training.run_records import read_json

__all__ = ["recommended_settings", "refinement_rate_warning", "write_report"]


def _records(bench_dir: Path) -> tuple[dict[str, Any], list[EvaluationRecord]]:
    """The records under ``bench_dir/seed*/`` and the run header they were written with (the
    same in every file: read from the first)."""
    from sureflow_rl.training.run_records import LOG_FILES, RecordStore

    store = RecordStore(bench_dir, {})
    files = [p for p in sorted(bench_dir.glob("seed*/*.json")) if p.name not in LOG_FILES]
    data = read_json(files[0], {}) if files else {}
    header = {k: v for k, v in data.items() if k not in ("records", "group", "seed")}
    return header, list(store.records.values())


def benchmark_summary(bench_dir: Path, warning: Mapping[str, Any],
                      controls: Mapping[str, str] | None = None) -> dict[str, Any] | None:
    """The summary of one benchmark directory (``None`` without records); ``controls``:
    ``{setting: its control}`` (:func:`~sureflow_rl.evaluation.urflow_study.against_controls`)."""
    header, records = _records(bench_dir)
    if not records:
        return None
    order = [s for s in header.get("settings", {}) if any(r.setting == s for r in records)]
    complete = _complete_settings(records, order)
    cost = read_json(bench_dir / "cost.json", {})
    groups = sorted({r.group for r in records})
    out: dict[str, Any] = {
        "header": header, "choices": read_json(bench_dir / "choices.json", {}),
        "cost": cost, "stage_times_s": read_json(bench_dir / "stages.json", {}),
        "training": read_json(bench_dir / "training.json", {}),
        "settings_complete": complete,
        "settings_partial": [s for s in order if s not in complete],
    }
    if "off" in complete:
        ms = cost.get("ms_per_call")
        out["pooled"] = summarize_settings(records, complete, cost_ms=ms)
        out["per_group"] = {
            g: summarize_settings([r for r in records if r.group == g], complete, cost_ms=ms)
            for g in groups
        }
        done = [r for r in records if r.setting in complete]
        out["vs_control"] = against_controls(done, dict(controls or {}))
    ref = str(warning.get("reference", "first_of_n"))
    ref_recs = [r for r in records if r.setting == ref and r.calls]
    if ref in complete and ref_recs:
        out["warning"] = {
            "reference": ref,
            **warning_analysis(ref_recs, list(warning["scores"]), ks=list(warning["ks"]),
                               calls_at=list(warning["calls_at"]),
                               false_alarm=float(warning["false_alarm"]),
                               n_boot=int(warning["n_boot"])),
        }
    out["episodes"] = [
        {k: v for k, v in r.to_dict().items() if k not in ("refinement_trace", "calls")}
        | {"planning_calls": [len(ep["steps"]) for ep in r.calls]}
        for r in records
    ]
    return out


def _complete_settings(records: Sequence[EvaluationRecord], order: Sequence[str]) -> list[str]:
    """The settings evaluated on every (group, task) that ``off`` was."""
    base = {(r.group, r.task) for r in records if r.setting == "off"}
    return [s for s in order
            if base and {(r.group, r.task) for r in records if r.setting == s} >= base]


def refinement_rate_warning(results_dir: Path, *, k: int = 3, n_boot: int = 2000,
                            ) -> dict[str, Any]:
    """The failure warning of the refinement rate on records written before the study: per
    group of ``results_dir`` (a Table I or LIBERO run), over its multi-task policy's final
    evaluations with Alg. 1 (``model="sureflow"``, ``setting="refine"``, no perturbation), the
    mean refined fraction
    of the first ``k`` planning calls (``refinement_trace``) of the episodes still running then:
    pooled, within-task and task-identity AUROC with intervals."""
    from sureflow_rl.evaluation.failure_warning import (
        EpisodeCalls,
        auroc_summary,
        score_first_calls,
    )
    from sureflow_rl.training.run_records import RecordStore

    out: dict[str, Any] = {}
    records = [r for r in RecordStore(Path(results_dir), {}).records.values()
               if r.model == "sureflow" and r.kind == "multi_task" and r.setting == "refine"
               and r.final and not r.condition and r.refinement_trace]
    for group in sorted({r.group for r in records}):
        eps = [EpisodeCalls(r.task, bool(ok), {"fraction": list(tr)}, [1] * len(tr))
               for r in records if r.group == group
               for ok, tr in zip(r.successes, r.refinement_trace)]
        s, f, t, _ = score_first_calls(eps, "fraction", k)
        out[group] = {"episodes": len(s), "failures": int(sum(f)),
                      **auroc_summary(s, f, t, n_boot=n_boot)}
    return out


def recommended_settings(benchmarks: Mapping[str, Mapping[str, Any]],
                         alpha: float = 0.05) -> list[str]:
    """The settings better than ``off`` on every benchmark (a positive difference with a
    Holm-corrected McNemar p below ``alpha``); only settings evaluated on all of them."""
    pooled = [b.get("pooled") for b in benchmarks.values()]
    if not pooled or any(p is None for p in pooled):
        return []
    names = set.intersection(*(set(p) for p in pooled)) - {"off"}
    return sorted(n for n in names if all(
        p[n]["vs_off"]["difference"] > 0 and p[n]["vs_off"]["mcnemar_p_holm"] < alpha
        for p in pooled))


def _pct(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def _fmt_p(p: float) -> str:
    return f"{p:.2g}" if p < 0.01 else f"{p:.3f}"


def format_settings(summary: Mapping[str, Any]) -> str:
    """The settings table of one benchmark summary (Markdown)."""
    lines = ["| setting | success % [95% CI] | vs off, points [95% CI] | only it / only off "
             "| McNemar p | Holm p | planning calls / episode | entries refined | ms / call "
             "| cost vs off |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, e in summary["pooled"].items():
        lo, hi = e["success_ci"]
        cmp = e.get("vs_off")
        diff = (f"{100 * cmp['difference']:+.1f} [{100 * cmp['difference_ci'][0]:+.1f}, "
                f"{100 * cmp['difference_ci'][1]:+.1f}]") if cmp else "-"
        disc = f"{cmp['discordant'][0]} / {cmp['discordant'][1]}" if cmp else "-"
        p = _fmt_p(cmp["mcnemar_p"]) if cmp else "-"
        holm = _fmt_p(cmp["mcnemar_p_holm"]) if cmp else "-"
        lines.append(f"| {name} | {_pct(e['success'])} [{_pct(lo)}, {_pct(hi)}] | {diff} | "
                     f"{disc} | {p} | {holm} | {e['planning_calls_mean']:.1f} | "
                     f"{100 * e['refinement_rate']:.1f}% | "
                     f"{e['ms_per_call']:.0f} | x{e['cost_vs_off']:.2f} |")
    return "\n".join(lines) + "\n"


def format_controls(vs_control: Mapping[str, Any]) -> str:
    """The table of each setting against its control (Markdown)."""
    lines = ["| setting | its control | difference, points [95% CI] | only it / only the control "
             "| McNemar p | Holm p |", "|---|---|---|---|---|---|"]
    for name, e in vs_control.items():
        lo, hi = e["difference_ci"]
        lines.append(f"| {name} | {e['control']} | {100 * e['difference']:+.1f} "
                     f"[{100 * lo:+.1f}, {100 * hi:+.1f}] | {e['discordant'][0]} / "
                     f"{e['discordant'][1]} | {_fmt_p(e['mcnemar_p'])} | "
                     f"{_fmt_p(e['mcnemar_p_holm'])} |")
    return "\n".join(lines) + "\n"


def format_warning(warning: Mapping[str, Any]) -> str:
    """The failure-warning table (Markdown); a score the reference's episodes do not record
    (the spread of one drawn chunk) is named below it instead of a row of dashes per entry."""
    lines = ["| score | from | episodes (failures) | pooled AUROC [95% CI] | within-task AUROC "
             "[95% CI] (tasks) | task identity alone | failures flagged at 10% false alarms "
             "| warning step (median) |", "|---|---|---|---|---|---|---|---|"]
    absent = []
    for score, entries in warning.items():
        if score == "reference":
            continue
        if entries and all(e["episodes"] == 0 for e in entries.values()):
            absent.append(score)
            continue
        for which, e in entries.items():
            if "pooled_auroc" not in e:
                lines.append(f"| {score} | {which} | {e['episodes']} ({e['failures']}) | "
                             "- | - | - | - | - |")
                continue
            pc, wc = e["pooled_auroc_ci"], e["within_task_auroc_ci"]
            flagged = (f"{e['flagged_failures']} / {e['failures']}"
                       if "flagged_failures" in e else "-")
            step = (f"{e['warning_step_median']:.0f}" if e.get("warning_step_median") is not None
                    and not math.isnan(e.get("warning_step_median", math.nan)) else "-")
            lines.append(
                f"| {score} | {which} | {e['episodes']} ({e['failures']}) | "
                f"{e['pooled_auroc']:.3f} [{pc[0]:.3f}, {pc[1]:.3f}] | "
                f"{e['within_task_auroc']:.3f} [{wc[0]:.3f}, {wc[1]:.3f}] ({e['n_tasks']}) | "
                f"{e['task_identity_auroc']:.3f} | {flagged} | {step} |")
    if absent:
        lines += ["", f"Not recorded on the `{warning.get('reference', 'reference')}` episodes: "
                  + ", ".join(f"`{s}`" for s in absent) + "."]
    return "\n".join(lines) + "\n"


def format_earlier(earlier: Mapping[str, Mapping[str, Any]]) -> str:
    """The table of :func:`refinement_rate_warning` per records directory and group."""
    lines = ["| records | group | episodes (failures) | pooled AUROC [95% CI] | within-task AUROC "
             "[95% CI] (tasks) | task identity alone |", "|---|---|---|---|---|---|"]
    for source, groups in earlier.items():
        for group, e in groups.items():
            pc, wc = e["pooled_auroc_ci"], e["within_task_auroc_ci"]
            lines.append(f"| {source} | {group} | {e['episodes']} ({e['failures']}) | "
                         f"{e['pooled_auroc']:.3f} [{pc[0]:.3f}, {pc[1]:.3f}] | "
                         f"{e['within_task_auroc']:.3f} [{wc[0]:.3f}, {wc[1]:.3f}] "
                         f"({e['n_tasks']}) | {e['task_identity_auroc']:.3f} |")
    return "\n".join(lines) + "\n"


def plot_success(path: Path, summary: Mapping[str, Any], title: str) -> None:
    """Success per setting (pooled) with 95% intervals, ``off`` as a line."""
    from matplotlib.figure import Figure

    pooled = summary["pooled"]
    names = list(pooled)
    fig = Figure(figsize=(max(5.0, 0.55 * len(names) + 2), 3.6))
    ax = fig.subplots()
    vals = [pooled[n]["success"] for n in names]
    err = [[v - pooled[n]["success_ci"][0] for n, v in zip(names, vals)],
           [pooled[n]["success_ci"][1] - v for n, v in zip(names, vals)]]
    ax.bar(range(len(names)), vals, yerr=err, capsize=3, color="tab:blue", alpha=0.8)
    ax.axhline(pooled["off"]["success"], color="0.3", linestyle="--", linewidth=1, label="off")
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("success (Wilson 95%)")
    ax.set_ylim(0, 1)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_warning(path: Path, warning: Mapping[str, Any], which: str, title: str) -> None:
    """ROC curves of every score at ``which`` (e.g. ``"first3"``)."""
    from sureflow_rl.evaluation.failure_warning import plot_roc

    curves = {score: (e[which]["roc"]["false_alarm"], e[which]["roc"]["detection"])
              for score, e in warning.items() if score != "reference" and "roc" in e.get(which, {})}
    if curves:
        plot_roc(curves, path, title=title)


def write_report(results_dir: Path, cfg: Mapping[str, Any]) -> dict[str, Any]:
    """Writes ``summary.json``, ``table.md`` and the PNGs of every benchmark under
    ``results_dir``; returns the summary."""
    from sureflow_rl.training.run_records import write_json

    benchmarks = {}
    for bench_dir in sorted(p for p in Path(results_dir).iterdir() if p.is_dir()):
        # a benchmark may score the warning on another setting's episodes (warning_reference)
        bench = (cfg.get("benchmarks") or {}).get(bench_dir.name) or {}
        warning = {**cfg["warning"], "reference": bench.get("warning_reference")
                   or cfg["warning"]["reference"]}
        summary = benchmark_summary(bench_dir, warning, cfg.get("controls"))
        if summary is not None:
            benchmarks[bench_dir.name] = summary
    out = {"study": "urflow", "benchmarks": benchmarks,
           "recommended": recommended_settings(benchmarks)}
    earlier = {str(d): refinement_rate_warning(Path(d))
               for d in cfg.get("earlier_records", []) if Path(d).is_dir()}
    if earlier:
        out["refinement_rate_warning_earlier_records"] = earlier
    write_json(Path(results_dir) / "summary.json", out)
    text = ["# The URFlow study: what the predicted uncertainty is good for\n"]
    for name, b in benchmarks.items():
        h = b["header"]
        text.append(f"\n## {name}\n\npreset {h.get('preset')}, {h.get('image_size')} px, "
                    f"{h.get('episodes_per_task')} episodes per task and setting, training seed "
                    f"{h.get('training_seed')}; every setting on the episodes of `off` (paired).\n")
        if "pooled" in b:
            text.append("\n" + format_settings(b))
            plot_success(Path(results_dir) / f"{name}_success.png", b,
                         f"{name}: success per setting (all groups pooled)")
        if b.get("vs_control"):
            text.append("\n### Against its control (the same planning calls, or the same "
                        "candidates chosen without the uncertainty)\n\n"
                        + format_controls(b["vs_control"]))
        if b["settings_partial"]:
            text.append(f"\nNot yet evaluated on every task: {', '.join(b['settings_partial'])}.\n")
        if "warning" in b:
            text.append(f"\n### Failure warning ({b['warning']['reference']} episodes)\n\n"
                        + format_warning(b["warning"]))
            for which in [k for k in next(iter(v for k, v in b["warning"].items()
                                              if k != "reference")).keys()]:
                if which.startswith("first"):
                    plot_warning(Path(results_dir) / f"{name}_roc_{which}.png", b["warning"],
                                 which, f"{name}: failure warning, {which}")
    if earlier:
        text.append("\n## The refinement rate of the first 3 planning calls, on the records of "
                    "the Table I and LIBERO runs\n\n" + format_earlier(earlier))
    if any("pooled" in b for b in benchmarks.values()):
        text.append("\nRecommended (beats off on every benchmark after the Holm correction): "
                    + (", ".join(out["recommended"]) or "none") + "\n")
    else:
        text.append("\nNo setting has been evaluated on every task yet: no recommendation.\n")
    (Path(results_dir) / "table.md").write_text("".join(text))
    return out

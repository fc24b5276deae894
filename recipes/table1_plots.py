"""PNG plots of recipes/metaworld_table1.py, drawn from its summary (nothing is recomputed).

- ``table1.png``: Table I per group: this run's figures (95% intervals) beside the published ones;
- ``success_vs_horizon.png``: success within ``H`` steps, refinement on vs off (Fig. 4a's
  Meta-World analogue);
- ``activation_vs_tau.png``: the refined fraction per planning call, per tau (Fig. 4b analogue);
- ``heatmap_tau_horizon.png``: success by tau and horizon (Fig. 4c analogue);
- ``logvar_mgad.png``: s_min / s_max during training with and without MGAD (Fig. 4d);
- ``single_task_periodic.png``: the periodic evaluations of the single-task policies.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from sureflow_rl.collectors.table1 import GROUP_LABELS, PUBLISHED_TABLE1  # noqa: E402


#: what every figure is labelled with (preset, image size, training steps): set by make_plots
_LABEL = {"text": ""}


def _save(fig, path: Path) -> str:
    if _LABEL["text"]:
        fig.text(0.5, 0.005, _LABEL["text"], ha="center", va="bottom", fontsize=6, alpha=0.8)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def plot_table1(out: Path, summary: Mapping[str, Any]) -> str | None:
    table = summary["table"]
    k = summary.get("k", 5)
    series = []  # (label, {group: (value, lo, hi)})
    for kind, figure, setting, label in (
        ("multi_task", "final", "refine", "ours, multi-task, final, refine"),
        ("multi_task", "final", "no_refine", "ours, multi-task, final, no refine"),
        ("single_task", f"top{k}", "refine", f"ours, single-task, top-{k}, refine"),
        ("single_task", "final", "refine", "ours, single-task, final, refine"),
    ):
        scopes = table.get(kind, {}).get("sureflow", {})
        vals = {g: scopes[g][figure][setting] for g in GROUP_LABELS
                if setting in scopes.get(g, {}).get(figure, {})}
        if vals:
            series.append((label, {g: (100 * v["success_rate"], 100 * v["ci"][0],
                                       100 * v["ci"][1]) for g, v in vals.items()}))
    if not series:
        return None
    for name, pub in PUBLISHED_TABLE1.items():
        series.append((name, {g: (pub[g], None, None) for g in GROUP_LABELS}))
    fig, ax = plt.subplots(figsize=(11, 4))
    width = 0.8 / len(series)
    for i, (label, vals) in enumerate(series):
        xs = [j + i * width for j, g in enumerate(GROUP_LABELS) if g in vals]
        ys = [vals[g][0] for g in GROUP_LABELS if g in vals]
        err = None
        if all(vals[g][1] is not None for g in vals):
            err = [[vals[g][0] - vals[g][1] for g in GROUP_LABELS if g in vals],
                   [vals[g][2] - vals[g][0] for g in GROUP_LABELS if g in vals]]
        ax.bar(xs, ys, width, yerr=err, label=label, capsize=2,
               hatch=None if err is not None else "//", alpha=0.9 if err is not None else 0.5)
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(GROUP_LABELS))],
                  list(GROUP_LABELS.values()))
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7, ncol=5, loc="upper center", bbox_to_anchor=(0.5, -0.1))
    ax.set_title("Meta-World Table I (hatched: published, top-5 of 3 seeds)")
    return _save(fig, out / "table1.png")


def plot_horizon(out: Path, analyses: Mapping[str, Any]) -> str | None:
    groups = [g for g in GROUP_LABELS
              if f"sureflow/multi_task/refine/{g}" in analyses]
    if not groups:
        return None
    fig, axes = plt.subplots(1, len(groups), figsize=(max(6.4, 3.2 * len(groups)), 3),
                             squeeze=False)
    for ax, g in zip(axes[0], groups):
        for setting, style in (("refine", "-o"), ("no_refine", "--s"), ("renoise", ":^")):
            a = analyses.get(f"sureflow/multi_task/{setting}/{g}")
            if a:
                ax.plot(a["horizons"], [100 * v for v in a["success_within"]], style,
                        label=setting, markersize=3)
        ax.set_title(f"{GROUP_LABELS[g]} (multi-task)")
        ax.set_xlabel("horizon (steps)")
        ax.set_ylim(0, 102)
    axes[0][0].set_ylabel("success within horizon (%)")
    axes[0][0].legend(fontsize=7)
    return _save(fig, out / "success_vs_horizon.png")


def _tau_settings(analyses: Mapping[str, Any], group: str) -> list[tuple[float, str]]:
    found = []
    for name in analyses:
        model, kind, setting, g = name.split("/")
        if (model, kind, g) == ("sureflow", "multi_task", group):
            if setting == "refine":
                found.append((0.9, name))
            elif setting.startswith("tau"):
                found.append((float(setting[3:]), name))
    return sorted(found)


def plot_activation(out: Path, analyses: Mapping[str, Any], groups) -> str | None:
    groups = [g for g in groups if len(_tau_settings(analyses, g)) > 1]
    if not groups:
        return None
    fig, axes = plt.subplots(1, len(groups), figsize=(4 * len(groups), 3), squeeze=False)
    for ax, g in zip(axes[0], groups):
        for tau, name in _tau_settings(analyses, g):
            act = analyses[name].get("activation_per_call")
            if act:
                ax.plot(range(len(act)), [100 * a for a in act], "-o", markersize=3,
                        label=f"tau {tau:g}")
        ax.set_title(f"{GROUP_LABELS[g]} (multi-task)")
        ax.set_xlabel("planning call (one per action chunk)")
    axes[0][0].set_ylabel("entries refined (%)")
    axes[0][0].legend(fontsize=7)
    return _save(fig, out / "activation_vs_tau.png")


def plot_heatmap(out: Path, analyses: Mapping[str, Any], groups) -> str | None:
    # the groups evaluated at several tau, each with its no-refinement row as the reference
    rows, horizons = [], None
    for g in [g for g in groups if len(_tau_settings(analyses, g)) > 1]:
        named = [(f"tau {tau:g}", name) for tau, name in _tau_settings(analyses, g)]
        named.append(("no refinement", f"sureflow/multi_task/no_refine/{g}"))
        for label, name in named:
            if name in analyses:
                horizons = analyses[name]["horizons"]
                rows.append((f"{GROUP_LABELS[g]}, {label}", analyses[name]["success_within"]))
    if not rows:
        return None
    fig, ax = plt.subplots(figsize=(1 + 0.7 * len(horizons), 0.8 + 0.4 * len(rows)))
    im = ax.imshow([[100 * v for v in r] for _, r in rows], vmin=0, vmax=100, cmap="viridis",
                   aspect="auto")
    ax.set_xticks(range(len(horizons)), horizons)
    ax.set_yticks(range(len(rows)), [r[0] for r in rows])
    for i, (_, r) in enumerate(rows):
        for j, v in enumerate(r):
            # viridis is light above ~60%: dark text there
            ax.text(j, i, f"{100 * v:.0f}", ha="center", va="center", fontsize=7,
                    color="k" if v > 0.6 else "w")
    ax.set_xlabel("horizon (steps)")
    fig.colorbar(im, ax=ax, label="success (%)")
    return _save(fig, out / "heatmap_tau_horizon.png")


def plot_logvar(out: Path, trainings: Mapping[str, Mapping[str, Any]]) -> str | None:
    fig, ax = plt.subplots(figsize=(6, 3.2))
    drawn = False
    for seed, runs in trainings.items():
        for name, entry in runs.items():
            model, kind, group = name.split("/")
            other = f"no_mgad/{kind}/{group}"
            if model not in ("sureflow", "no_mgad") or kind != "multi_task" or (
                    model == "sureflow" and other not in runs):
                continue
            hist = entry.get("history") or []
            steps = [h["step"] for h in hist]
            label = f"{'with' if model == 'sureflow' else 'without'} MGAD, {group}, {seed}"
            ax.plot(steps, [h["logvar_max"] for h in hist], label=f"s_max, {label}")
            ax.plot(steps, [h["logvar_min"] for h in hist], "--", label=f"s_min, {label}")
            drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("training step")
    ax.set_ylabel("predicted log-variance (batch)")
    ax.legend(fontsize=6)
    return _save(fig, out / "logvar_mgad.png")


def plot_periodic(out: Path, summary: Mapping[str, Any]) -> str | None:
    per_task = summary.get("per_task", {}).get("single_task", {}).get("sureflow", {})
    if not per_task:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2), sharey=True)
    for ax, setting in zip(axes, ("refine", "no_refine")):
        for task, seeds in per_task.get(setting, {}).items():
            for entry in seeds.values():
                pts = entry["periodic"]
                ax.plot([p[0] for p in pts], [100 * p[1] for p in pts], "-o", markersize=2,
                        label=task)
        ax.set_title(f"single-task policies, {setting}")
        ax.set_xlabel("training step")
    axes[0].set_ylabel("success rate (%)")
    axes[0].legend(fontsize=6, ncol=2)
    return _save(fig, out / "single_task_periodic.png")


def make_plots(out: Path, summary: Mapping[str, Any],
               trainings: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Every plot the summary has data for; returns the file names written. Each is labelled
    with the summary's preset, image size, training steps and seeds."""
    steps = summary.get("train_steps", {})
    _LABEL["text"] = (f"preset {summary.get('preset')}, {summary.get('image_size')} px, training "
                      f"steps {steps.get('multi_task')} (multi-task), {steps.get('single_task')} "
                      f"(single-task), seeds {summary.get('seeds')}")
    analyses = summary.get("analyses", {})
    groups = list(GROUP_LABELS)
    made = [plot_table1(out, summary), plot_horizon(out, analyses),
            plot_activation(out, analyses, groups), plot_heatmap(out, analyses, groups),
            plot_logvar(out, trainings), plot_periodic(out, summary)]
    return [m for m in made if m]

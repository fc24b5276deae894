"""PNG plots of the training and benchmark commands, drawn from their results (nothing is
recomputed).

The main job (``recipes/train.py``, :func:`plot_success` and :func:`plot_training`):

- ``success.png``: success rate per task, refinement on vs off, with 95% Wilson intervals;
- ``training.png``: the flow-matching loss and the predicted log-variance during training.

The Meta-World Table I run (``recipes/metaworld_table1.py``, :func:`make_plots` of its
summary):

- ``table1.png``: Table I per group: this run's figures (95% intervals) beside the published ones;
- ``success_vs_horizon.png``: success within ``H`` steps, refinement on vs off (Fig. 4a's
  Meta-World analogue);
- ``activation_vs_tau.png``: the refined fraction per planning call, per tau (Fig. 4b analogue);
- ``heatmap_tau_horizon.png``: success by tau and horizon (Fig. 4c analogue);
- ``logvar_mgad.png``: s_min / s_max during training with and without MGAD (Fig. 4d);
- ``single_task_periodic.png``: the periodic evaluations of the single-task policies.

The figures are drawn with Matplotlib's object-oriented API (``matplotlib.figure.Figure``), not
``pyplot``: no backend is selected and no global figure state is touched in the caller's process.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from sureflow_rl.evaluation.statistics import wilson_interval
from sureflow_rl.evaluation.published import GROUP_LABELS, PUBLISHED_TABLE1

__all__ = ["make_plots", "plot_success", "plot_training"]


def _subplots(*args, figsize=None, **kwargs):
    """``pyplot.subplots`` without pyplot: a ``Figure`` (rendered by the Agg canvas when
    saved) and its axes."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kwargs)


#: what every figure is labelled with (preset, image size, training steps): set by make_plots
_LABEL = {"text": ""}


def _save(fig, path: Path) -> str:
    if _LABEL["text"]:
        fig.text(0.5, 0.005, _LABEL["text"], ha="center", va="bottom", fontsize=6, alpha=0.8)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=110)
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
    fig, ax = _subplots(figsize=(11, 4))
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
    fig, axes = _subplots(1, len(groups), figsize=(max(6.4, 3.2 * len(groups)), 3),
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
    fig, axes = _subplots(1, len(groups), figsize=(4 * len(groups), 3), squeeze=False)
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
    fig, ax = _subplots(figsize=(1 + 0.7 * len(horizons), 0.8 + 0.4 * len(rows)))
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
    fig, ax = _subplots(figsize=(6, 3.2))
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
        return None
    ax.set_xlabel("training step")
    ax.set_ylabel("predicted log-variance (batch)")
    ax.legend(fontsize=6)
    return _save(fig, out / "logvar_mgad.png")


def plot_periodic(out: Path, summary: Mapping[str, Any]) -> str | None:
    per_task = summary.get("per_task", {}).get("single_task", {}).get("sureflow", {})
    if not per_task:
        return None
    fig, axes = _subplots(1, 2, figsize=(10, 3.2), sharey=True)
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


def _successes(results: Mapping[str, Any], setting: str, task: str) -> tuple[int, int]:
    """(successes, episodes) of ``task`` under ``setting`` (``"refine"`` / ``"no_refine"``):
    counted from the per-episode outcomes when the results hold them, else from the rate."""
    episodes = results.get("episodes", {}).get(setting, {}).get(task)
    if episodes is not None:
        outcomes = [bool(s) for s in episodes["successes"]]
        return sum(outcomes), len(outcomes)
    entry = results["tasks"][task]
    rate = entry["success_rate" if setting == "refine" else "success_rate_no_refine"]
    n = int(entry["episodes"])
    return round(float(rate) * n), n


def plot_success(path: str | Path, results: Mapping[str, Any]) -> Path:
    """``success.png`` of a training run: each task's success rate with refinement on (and
    off, when the results have it), each bar with its 95% Wilson interval.

    Args:
        path: the PNG to write.
        results: the run's results (``Trainer.evaluate``): ``tasks`` maps each task to its
            ``success_rate``, ``episodes`` and (refinement off) ``success_rate_no_refine``;
            ``episodes`` (optional) holds the per-episode ``successes`` of each setting.

    Returns:
        ``path``.

    Examples:
        >>> import tempfile
        >>> results = {"tasks": {
        ...     "reach-v3": {"success_rate": 0.9, "success_rate_no_refine": 0.85, "episodes": 20},
        ...     "push-v3": {"success_rate": 0.4, "success_rate_no_refine": 0.45, "episodes": 20}},
        ...     "mean_success_rate_no_refine": 0.65}
        >>> plot_success(Path(tempfile.mkdtemp()) / "success.png", results).stat().st_size > 0
        True
    """
    path = Path(path)
    names = list(results["tasks"])
    settings = [("refine", "refinement on (URFlow)")]
    if "mean_success_rate_no_refine" in results:
        settings.append(("no_refine", "refinement off"))
    width = 0.8 / len(settings)
    fig, ax = _subplots(figsize=(max(6.0, 1.2 * len(names) + 1.5), 3.8))
    for j, (setting, label) in enumerate(settings):
        xs = [i + (j - (len(settings) - 1) / 2) * width for i in range(len(names))]
        rates, lower, upper = [], [], []
        for name in names:
            k, n = _successes(results, setting, name)
            rate = k / n if n else math.nan
            lo, hi = wilson_interval(k, n) if n else (math.nan, math.nan)
            rates.append(rate)
            lower.append(rate - lo)
            upper.append(hi - rate)
        ax.bar(xs, rates, width, yerr=[lower, upper], capsize=3, label=label,
               error_kw={"elinewidth": 1, "ecolor": "0.2"})
    ax.set_xticks(list(range(len(names))), names, rotation=30, ha="right")
    ax.set_ylim(0, 1.05)  # headroom: an interval's cap at 1.0 stays inside the frame
    ax.set_yticks([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    ax.set_ylabel("success rate")
    ax.grid(axis="y", alpha=0.3)
    # the legend sits above the axes: inside them it would hide the bars and intervals near 1
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.01), ncol=len(settings) + 1,
              frameon=False, fontsize=8, title="error bars: 95% Wilson interval",
              title_fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    return path


def plot_training(path: str | Path, history: Sequence[Mapping[str, Any]]) -> Path | None:
    """``training.png`` of a training run: the flow-matching loss and the predicted
    log-variance (``s_min`` / ``s_max`` of the batch) per logged step; ``None`` (nothing
    written) for an empty history.

    Examples:
        >>> import tempfile
        >>> history = [{"step": s, "loss_flow_matching": 1.0 / s, "logvar_min": -1.0,
        ...             "logvar_max": 1.0} for s in (1, 2, 3)]
        >>> plot_training(Path(tempfile.mkdtemp()) / "training.png", history).name
        'training.png'
    """
    if not history:
        return None
    path = Path(path)
    fig, axes = _subplots(1, 2, figsize=(9, 3.2))
    steps = [h["step"] for h in history]
    axes[0].semilogy(steps, [h["loss_flow_matching"] for h in history])
    axes[0].set_title("flow-matching loss")
    axes[1].plot(steps, [h["logvar_min"] for h in history], label="s_min")
    axes[1].plot(steps, [h["logvar_max"] for h in history], label="s_max")
    axes[1].set_title("predicted log-variance")
    axes[1].legend()
    for a in axes:
        a.set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path

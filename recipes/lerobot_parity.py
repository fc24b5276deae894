"""Does training on a LeRobot export change the policy? The main job, twice, in one command.

    python recipes/lerobot_parity.py     # the main job's config: 5 tasks, 1500 steps, 2 threads

Two arms, the same training config, seed and fixed thread count:

- ``original``: the main job on its scripted demonstrations (the per-task cache).
- ``lerobot``: the same demonstrations written as a LeRobot v3.0 dataset (``export_lerobot``:
  AV1 videos, LeRobot's encoder settings) and read back (``dataset.source=lerobot``), so the
  frames carry the video codec's error; states, actions and episode boundaries are exact.

Both arms are evaluated on the same episode seeds, with refinement off and on. Each setting's
success rates are compared paired over those episodes (``lerobot - original``, 95% interval,
exact McNemar test); parity holds when the difference is within ``tolerance`` and its interval
contains 0.

Writes ``<results_dir>/summary.json`` (provenance, both arms' per-episode outcomes and training
curves, the comparisons), ``table.md`` and ``success.png`` / ``training.png``. The export, the
import and both run directories live under ``work_dir`` (the user cache): a finished arm is
reused, an unfinished one resumes from its newest checkpoint.
"""
from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import hydra
import utils  # recipes/utils.py: the script's directory is on sys.path
from omegaconf import DictConfig, OmegaConf

from sureflow_rl._cache_root import cache_root
from sureflow_rl.evaluation.statistics import compare_task_outcomes
from sureflow_rl.evaluation.tables import percent_ci, points_ci
from sureflow_rl.training.run_records import command_line, git_commit, machine, write_json

log = logging.getLogger("sureflow_rl.lerobot_parity")

ARMS = ("original", "lerobot")
SETTINGS = ("no_refine", "refine")


def arm_config(cfg: DictConfig, arm: str, work: Path) -> DictConfig:
    """The training config of ``arm``: ``train_config_name`` + ``train_overrides``, fixed
    threads, resumable, its data source, its own run directory."""
    from hydra import compose

    overrides = [*cfg.train_overrides, f"train.num_threads={int(cfg.num_threads)}",
                 "resume=true", "eval.compare_refinement=true", f"out_dir={work / arm}"]
    if arm == "lerobot":
        overrides += ["dataset.source=lerobot", f"dataset.dir={work / 'export'}",
                      f"dataset.import_dir={work / 'import'}"]
    return compose(config_name=cfg.train_config_name, overrides=overrides)


def export(original: DictConfig, work: Path) -> dict[str, Any]:
    """Writes the original arm's demonstrations as a LeRobot dataset (``work/export``), once."""
    from sureflow_rl.data.lerobot import export_lerobot

    marker = work / "export.json"
    if marker.is_file():
        return json.loads(marker.read_text())
    t0 = time.perf_counter()
    dataset = utils.make_dataset(original, utils.resolve_tasks(original))
    path = export_lerobot(dataset, work / "export", overwrite=True)
    entry = {"path": str(path), "episodes": dataset.num_episodes, "steps": len(dataset),
             "tasks": list(dataset.tasks), "wall_time_s": time.perf_counter() - t0}
    write_json(marker, entry)
    return entry


def train_arm(arm: str, tcfg: DictConfig) -> dict[str, Any]:
    """Trains and evaluates one arm with the main job's Trainer, or reuses a finished one (its
    ``parity_run.json`` holds the same config)."""
    run_dir = Path(tcfg.out_dir)
    marker = run_dir / "parity_run.json"
    config = OmegaConf.to_container(tcfg, resolve=True)
    previous = utils.finished_run(marker, config)
    if previous is not None:
        log.info("arm %s: reusing %s", arm, run_dir)
        return previous
    t0 = time.perf_counter()
    trainer, results, _ = utils.train_and_evaluate(tcfg)
    entry = {"arm": arm, "commit": git_commit(), "config": config, "results": results,
             "history": trainer.history, "wall_time_s": time.perf_counter() - t0}
    write_json(marker, entry)
    return entry


def outcomes(results: Mapping[str, Any], setting: str) -> dict[str, tuple[list, list]]:
    """``{task: (seeds, successes)}`` of one evaluation setting of a run's results."""
    return {t: (r["seeds"], r["successes"]) for t, r in results["episodes"][setting].items()}


def compare(original: Mapping[str, Any], lerobot: Mapping[str, Any], setting: str,
            tolerance: float) -> dict[str, Any]:
    """``lerobot - original`` paired over every episode of ``setting``, pooled and per task
    (``compare_task_outcomes``), with the parity verdict on the pooled difference.

    Raises:
        ValueError: the arms were evaluated on different tasks or episode seeds.
    """
    c = compare_task_outcomes(outcomes(lerobot, setting), outcomes(original, setting))
    overall = c["overall"]
    lo, hi = overall["difference_ci"]
    overall["parity"] = bool(abs(overall["difference"]) < tolerance and lo <= 0.0 <= hi)
    return c


def format_table(summary: Mapping[str, Any]) -> str:
    """``table.md``: each setting's success per arm and their paired difference."""
    lines = [f"# LeRobot round trip: the main job on the original and on the exported "
             f"demonstrations\n\n{summary['description']}\n",
             "| setting | original % [95% CI] | lerobot % [95% CI] | lerobot - original [95% CI] "
             "| discordant (lerobot only, original only) | McNemar p | parity |",
             "|---|---|---|---|---|---|---|"]
    for setting, c in summary["comparisons"].items():
        o = c["overall"]
        lines.append(f"| {setting} | {percent_ci(o['rate_b'], o['ci_b'])} | "
                     f"{percent_ci(o['rate_a'], o['ci_a'])} | "
                     f"{points_ci(o['difference'], o['difference_ci'])} | "
                     f"{o['discordant'][0]}, {o['discordant'][1]} | {o['mcnemar_p']:.3g} | "
                     f"{'yes' if o['parity'] else 'no'} |")
    losses = ", ".join(f"{arm} {summary['arms'][arm]['history'][-1]['loss_flow_matching']:.4f}"
                       for arm in ARMS if summary["arms"][arm]["history"])
    lines += ["", f"Flow-matching loss at the last logged step: {losses}."]
    lines += ["", "| task | " + " | ".join(f"{arm} {s}" for s in SETTINGS for arm in ARMS) + " |",
              "|---|" + "---|" * (2 * len(SETTINGS))]
    for task in summary["tasks"]:
        cells = [f"{summary['arms'][arm]['results']['episodes'][s][task]['success_rate']:.2f}"
                 for s in SETTINGS for arm in ARMS]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(out: Path, summary: Mapping[str, Any]) -> None:
    """``success.png`` (per task and setting, both arms, 95% intervals) and ``training.png``
    (both arms' flow-matching loss)."""
    import numpy as np
    from matplotlib.figure import Figure  # no pyplot: rendered by the Agg canvas when saved

    from sureflow_rl.evaluation.statistics import wilson_interval

    tasks = summary["tasks"]
    fig = Figure(figsize=(5 * len(SETTINGS), 3.6))
    axes = fig.subplots(1, len(SETTINGS), squeeze=False)
    x = np.arange(len(tasks))
    for ax, setting in zip(axes[0], SETTINGS):
        for k, arm in enumerate(ARMS):
            eps = summary["arms"][arm]["results"]["episodes"][setting]
            succ = [sum(eps[t]["successes"]) for t in tasks]
            n = [len(eps[t]["successes"]) for t in tasks]
            rate = np.array([s / m for s, m in zip(succ, n)])
            ci = np.array([wilson_interval(s, m) for s, m in zip(succ, n)])
            ax.bar(x + (k - 0.5) * 0.4, rate, 0.4, label=arm,
                   yerr=[rate - ci[:, 0], ci[:, 1] - rate], capsize=2)
        ax.set_xticks(x, [t.removesuffix("-v3") for t in tasks], rotation=30, fontsize=7)
        ax.set_ylim(0, 1.05)
        ax.set_title(f"success ({setting})")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "success.png", dpi=110)
    fig = Figure(figsize=(5, 3.2))
    ax = fig.subplots()
    for arm in ARMS:
        h = summary["arms"][arm]["history"]
        ax.semilogy([r["step"] for r in h], [r["loss_flow_matching"] for r in h], label=arm)
    ax.set_xlabel("step")
    ax.set_title("flow-matching loss")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "training.png", dpi=110)


def versions() -> dict[str, str]:
    """The versions of the libraries the two arms differ through (TorchRL's column mapping, the
    parquet and video libraries)."""
    from importlib.metadata import version

    return {name: version(name) for name in ("torchrl", "tensordict", "pyarrow", "av")}


def run_parity(cfg: DictConfig) -> dict[str, Any]:
    t0 = time.perf_counter()
    work = Path(cfg.work_dir or cache_root() / "runs" / "lerobot_parity")
    configs = {arm: arm_config(cfg, arm, work) for arm in ARMS}
    exported = export(configs["original"], work)
    arms = {arm: train_arm(arm, configs[arm]) for arm in ARMS}
    tolerance = float(cfg.tolerance)
    comparisons = {s: compare(arms["original"]["results"], arms["lerobot"]["results"], s,
                              tolerance) for s in SETTINGS}
    base = configs["original"]
    tasks = list(arms["original"]["results"]["tasks"])
    summary = {
        "benchmark": "lerobot_parity", "command": command_line(), "commit": git_commit(),
        "machine": machine(), "versions": versions(), "preset": str(base.model.preset),
        "train_config_name": cfg.train_config_name,
        "train_overrides": list(cfg.train_overrides), "num_threads": int(cfg.num_threads),
        "tolerance": tolerance, "tasks": tasks, "export": exported,
        "description": (f"{len(tasks)} Meta-World tasks, {base.dataset.demos_per_task} scripted "
                        f"demonstrations each, preset {base.model.preset}, "
                        f"{base.train.steps} training steps, seed {base.seed}, "
                        f"{cfg.num_threads} threads; {base.eval.episodes_per_task} episodes per "
                        "task and setting on the same seeds in both arms. Parity: |difference| < "
                        f"{tolerance} and its 95% interval (Bonett-Price) contains 0."),
        "comparisons": comparisons,
        "trained_at": {arm: arms[arm].get("commit") for arm in ARMS},
        "wall_time_s": {"this_invocation": time.perf_counter() - t0,
                        **{arm: arms[arm]["wall_time_s"] for arm in ARMS}},
        "arms": arms,
    }
    out = Path(cfg.results_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "summary.json", summary)
    (out / "table.md").write_text(format_table(summary))
    plot(out, summary)
    return summary


@hydra.main(config_path=".", config_name="lerobot_parity", version_base="1.3")
def main(cfg: DictConfig) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    run_parity(cfg)
    print((Path(cfg.results_dir) / "table.md").read_text())


if __name__ == "__main__":
    main()

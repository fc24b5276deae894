"""LIBERO end to end without downloads, in one resumable command (run it in ``.venv-libero``).

    .venv-libero/bin/python recipes/libero_suite.py                       # LIBERO-Spatial, cpu
    .venv-libero/bin/python recipes/libero_suite.py 'suites=[libero_object]'
    .venv-libero/bin/python recipes/libero_suite.py 'suites=[libero_goal]'
    .venv-libero/bin/python recipes/libero_suite.py 'suites=[libero_10]'   # Fig. 4a's suite
    .venv-libero/bin/python recipes/libero_suite.py preset=tiny limit_tasks=1   # a smoke run

Stages (``stages``, in order; each skips what is already done):

- ``expert``: the scripted expert
  (:func:`~sureflow_rl.collectors.libero_experts.check_libero_expert`) from each of the suite's
  evaluation init states and from ``expert.placements`` placements its sampler draws (seeded
  apart from the demonstrations'), nothing rendered: ``<results_dir>/expert/<suite>.json``, per
  task and expert version (``EXPERT_VERSIONS["libero"]``; an earlier version's figures are kept
  beside the new ones); ``expert.workers`` checks run at once, a process and core each.
- ``collect``: ``demos_per_task`` expert demonstrations per task from freshly sampled, seeded
  placements (``init_state_mode="sampled"``: never an evaluation init state), both cameras and
  the proprio, into the per-task demonstration cache.
- ``core``: one multi-task policy per suite (``presets.<preset>``, the offline MiniLM language
  encoder), evaluated from init states ``0 .. eval.episodes - 1`` (``init_state_mode="episode"``)
  with URFlow refinement on and off, on the same init states and seeds.
- ``libero_pro``: the same checkpoint under the LIBERO-PRO perturbations (``libero_pro``), and
  the perturbations of ``libero_pro.original_instructions`` (``task``) again with each task's
  unperturbed instruction (condition ``"task/original_instruction"``): the perturbed scene and
  goal, the instruction the policy was trained on; paired with the perturbation's own column, it
  tells whether the policy follows the new instruction or does what it was trained to do there.

Records are :class:`~sureflow_rl.evaluation.records.EvaluationRecord` s in
``<results_dir>/seed<seed>/<suite>.json`` (LIBERO-PRO: ``condition`` = the perturbation); after
each stage: ``summary.json`` (expert rates, per-episode outcomes with their init state, success
per task and suite with 95% intervals, paired tests, the LIBERO-PRO table, success vs horizon:
the paper's Fig. 4a), ``table.md``, PNGs, over every suite with results in ``results_dir`` (a
run of ``suites=[libero_object]`` after LIBERO-Spatial keeps both). ``tasks.<suite>`` picks a
suite's tasks by index (default: all of them). Checkpoints live in ``work_dir`` (default: the
user cache, ``<cache>/runs/libero_suite``), demonstrations in the per-task cache: a new checkout
resumes them.
"""
from __future__ import annotations

import functools
import logging
import os
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import hydra
import utils  # recipes/utils.py: the script's directory is on sys.path
from omegaconf import DictConfig, OmegaConf

from sureflow_rl._cache_root import cache_root
from sureflow_rl.evaluation.published import (
    PUBLISHED_LIBERO_PRO,
    PUBLISHED_LIBERO_PRO_AVERAGE,
    PUBLISHED_LIBERO_TABLE1,
)
from sureflow_rl.evaluation.records import EvaluationRecord, pooled_success_within, record_key
from sureflow_rl.evaluation.tables import (
    format_paired,
    percent_ci,
    points_ci,
    summarize_table1,
)
from sureflow_rl.training.run_records import (
    Invocations,
    RecordStore,
    SeedLogs,
    check_setting,
    command_line,
    evaluation_setting,
    git_commit,
    machine,
    read_json,
    write_json,
)

log = logging.getLogger("sureflow_rl.libero_suite")

STAGES = ("expert", "collect", "core", "libero_pro")
MODEL, KIND = "sureflow", "multi_task"
#: The condition suffix of a LIBERO-PRO perturbation evaluated under the unperturbed instruction.
ORIGINAL_INSTRUCTION = "/original_instruction"


def condition_perturbation(condition: str) -> tuple[str, bool]:
    """``(perturbation, under the original instruction)`` of a record's condition.

    Examples:
        >>> condition_perturbation("task/original_instruction")
        ('task', True)
        >>> condition_perturbation("object")
        ('object', False)
    """
    if condition.endswith(ORIGINAL_INSTRUCTION):
        return condition[: -len(ORIGINAL_INSTRUCTION)], True
    return condition, False


def suite_tasks(cfg: DictConfig, suite: str, perturbation: str | None = None) -> list[str]:
    """The suite's tasks in its order: those of ``tasks.<suite>`` (indices into the suite) if
    given, else all; the first ``limit_tasks`` of them for smoke runs."""
    from sureflow_rl.envs.libero import list_libero_tasks

    names = list_libero_tasks(suite, perturbation)
    chosen = (cfg.get("tasks") or {}).get(suite)
    if chosen is not None:
        bad = [i for i in chosen if not 0 <= int(i) < len(names)]
        if bad:
            raise utils.ConfigError(
                f"tasks.{suite}: {bad} are not task indices of {suite} (0..{len(names) - 1}).")
        names = [names[int(i)] for i in chosen]
    n = cfg.get("limit_tasks")
    return names[: None if n is None else int(n)]


def suite_horizons(cfg: DictConfig, suite: str) -> list[int]:
    """``analysis.horizon_points`` horizons evenly spaced up to the evaluation's episode limit
    (success vs horizon: the paper's Fig. 4a)."""
    from sureflow_rl.envs.libero import LIBERO_MAX_EPISODE_STEPS

    limit = int(cfg.eval.max_steps or LIBERO_MAX_EPISODE_STEPS[suite])
    k = int(cfg.analysis.horizon_points)
    return sorted({max(1, round(limit * (i + 1) / k)) for i in range(k)})


def horizon_analysis(records: Sequence[EvaluationRecord], cfg: DictConfig) -> dict[str, Any]:
    """Per suite and setting: success within each horizon over the unperturbed evaluations,
    every task's episodes pooled (Fig. 4a; exact from one run, ``pooled_success_within``)."""
    out: dict[str, Any] = {}
    for suite in cfg.suites:
        horizons = suite_horizons(cfg, suite)
        entry: dict[str, Any] = {"horizons": horizons, "settings": {}}
        for setting in cfg.eval.settings:
            recs = [r for r in records
                    if r.group == suite and r.setting == setting and not r.condition]
            if recs:
                entry["settings"][setting] = pooled_success_within(recs, horizons)
        out[suite] = entry
    return out


@functools.lru_cache(maxsize=None)
def init_state_count(suite: str, task: str, perturbation: str = "") -> int:
    """How many init states the (perturbed) task ships: episode ``i`` of an evaluation started
    from init state ``i % count`` (``init_state_mode="episode"``)."""
    from sureflow_rl.envs.libero import load_libero_init_states, resolve_libero_task

    return len(load_libero_init_states(resolve_libero_task(task, suite, perturbation or None)))


def episode_init_states(record: EvaluationRecord) -> dict[str, Any]:
    """The init state each episode of ``record`` started from: as the env reported it, or, for
    a record written before envs reported it, ``i % count`` (how ``init_state_mode="episode"``
    chooses), marked ``init_states_reported: false``."""
    if record.init_state_indices:
        return {"init_states": list(record.init_state_indices), "init_states_reported": True}
    count = init_state_count(record.group, record.task,
                             condition_perturbation(record.condition)[0])
    return {"init_states": [i % count for i in range(len(record.successes))],
            "init_states_reported": False}


class LiberoRun:
    """Runs the stages for one training seed (module docstring)."""

    def __init__(self, cfg: DictConfig, seed: int, store: RecordStore) -> None:
        self.cfg = cfg
        self.seed = int(seed)
        self.preset = cfg.presets[cfg.preset]
        self.store = store
        self.logs = SeedLogs(Path(cfg.results_dir) / f"seed{self.seed}")

    def train_config(self, suite: str) -> DictConfig:
        """The training config of the suite's policy: the base config, the preset, LIBERO."""
        return utils.libero_train_config(self.cfg, self.seed, suite, suite_tasks(self.cfg, suite))

    # ------------------------------------------------------------------ stages
    def expert(self, suite: str) -> None:
        from sureflow_rl.collectors import map_in_processes
        from sureflow_rl.collectors.libero_experts import check_libero_expert, expert_check_file
        from sureflow_rl.collectors.policies import EXPERT_VERSIONS

        path = Path(self.cfg.results_dir) / "expert" / f"{suite}.json"
        done = expert_check_file(read_json(path, None), suite, EXPERT_VERSIONS["libero"])
        n_init, n_placed = int(self.cfg.expert.init_states), int(self.cfg.expert.placements)
        runs = []  # (record key, what, check_libero_expert's arguments)
        if n_init:
            runs.append(("tasks", "init states", {"init_states": range(n_init), "seed": self.seed}))
        if n_placed:  # of another seed than the demonstrations' placements
            runs.append(("placements", "sampled placements", {
                "placements": n_placed, "seed": int(self.cfg.expert.placement_seed) + self.seed}))
        tasks = suite_tasks(self.cfg, suite)
        todo = [(task, kind, what, kwargs) for task in tasks for kind, what, kwargs in runs
                if task not in done[kind]]
        for (task, kind, what, _), check in map_in_processes(
                functools.partial(check_libero_expert, suite=suite),
                [((task,), kwargs) for task, _, _, kwargs in todo],
                int(self.cfg.expert.get("workers", 1)), items=todo):
            done[kind][task] = asdict(check)
            # checks finish in any order with several workers: the record keeps the suite's
            done[kind] = {t: done[kind][t] for t in tasks if t in done[kind]} | done[kind]
            write_json(path, done)
            self.logs.flush()  # the stage's wall time so far: a killed run keeps it
            log.info("expert v%d %s/%s: %.0f%% of %d %s (%.0f s)", done["expert_version"],
                     suite, task, 100 * check.success_rate, len(check.successes), what,
                     check.time_s)

    def collect(self, suite: str) -> None:
        from sureflow_rl.collectors.policies import EXPERT_VERSIONS

        summary = utils.collect_scripted(self.train_config(suite), suite_tasks(self.cfg, suite))
        path = Path(self.cfg.results_dir) / "collection" / f"{suite}.json"
        if summary.reused and path.is_file():
            return  # keep the record of the run that collected them (its times)
        write_json(path, {"suite": suite, "demos_per_task": int(self.cfg.demos_per_task),
                          "expert_version": EXPERT_VERSIONS["libero"],
                          "source": "scripted expert, sampled placements (init_state_mode="
                                    "'sampled')", **summary.to_dict()})

    def core(self, suite: str) -> None:
        self._evaluate_all(suite, "", list(self.cfg.eval.settings), int(self.cfg.eval.episodes))

    def libero_pro(self, suite: str) -> None:
        conditions = [str(p) for p in self.cfg.libero_pro.perturbations] + [
            f"{p}{ORIGINAL_INSTRUCTION}" for p in self.cfg.libero_pro.get("original_instructions")
            or []]
        for condition in conditions:
            self._evaluate_all(suite, condition, list(self.cfg.libero_pro.settings),
                               int(self.cfg.libero_pro.episodes))

    # ------------------------------------------------------------------ policies
    def _evaluate_all(self, suite: str, condition: str, settings: Sequence[str],
                      episodes: int) -> None:
        perturbation, original_instruction = condition_perturbation(condition)
        tasks = suite_tasks(self.cfg, suite, perturbation or None)
        steps = int(self.preset.train_steps)
        todo = [(t, s) for t in tasks for s in settings
                if not self.store.has(self._key(t, s, steps, condition))]
        if not todo:
            return
        tcfg = self.train_config(suite)
        # LIBERO-PRO rewords instructions (semantic, task): the saved embedding table of the
        # trained instructions cannot embed them, the frozen text encoder itself can
        actor = self._trained_actor(suite, tcfg, steps, "original" if condition else "saved")
        if perturbation:  # evaluated in the perturbed scenes; trained on the suite's own
            tcfg = tcfg.copy()
            OmegaConf.update(tcfg, "env.kwargs.perturbation", perturbation, force_add=True)
        for task, setting in todo:
            task_cfg = tcfg
            if original_instruction:  # the perturbed scene and goal, the trained instruction
                from sureflow_rl.envs.libero import resolve_libero_task

                task_cfg = tcfg.copy()
                OmegaConf.update(task_cfg, "env.kwargs.instruction",
                                 resolve_libero_task(task, suite).instruction, force_add=True)
            self._evaluate(actor, task_cfg, suite, task, setting, steps, condition, episodes)

    def _key(self, task: str, setting: str, step: int, condition: str) -> tuple:
        return record_key(MODEL, KIND, task, self.seed, setting, step, condition)

    def _trained_actor(self, suite: str, tcfg: DictConfig, steps: int, task_encoder: str):
        return utils.trained_actor(self.logs, suite, tcfg, steps, task_encoder)

    def _evaluate(self, actor, tcfg, suite, task, setting, step, condition, episodes) -> None:
        with evaluation_setting(actor, setting) as refine:
            rec = utils.evaluate_record(
                actor, tcfg, task, refine=refine, episodes=episodes, model=MODEL, kind=KIND,
                group=suite, seed=self.seed, setting=setting, train_step=int(step), final=True,
                condition=condition,
            )
        self.store.add(rec)
        self.logs.flush()
        log.info("%s %s%s [%s]: %.2f (%.0f s)", suite, task, f" ({condition})" * bool(condition),
                 setting, rec.success_rate, rec.time_s)

    def run(self, stage: str, suite: str) -> None:
        log.info("== stage %s, %s (seed %d)", stage, suite, self.seed)
        with self.logs.stage(f"{stage}/{suite}"):
            getattr(self, stage)(suite)


# ---------------------------------------------------------------------- summary
def expert_summary(cfg: DictConfig) -> dict[str, Any]:
    """Per suite :func:`~sureflow_rl.collectors.libero_experts.summarize_expert_checks` of its
    expert record (the current expert's rates, and those of the versions before it)."""
    from sureflow_rl.collectors.libero_experts import summarize_expert_checks

    return {suite: summarize_expert_checks(
        read_json(Path(cfg.results_dir) / "expert" / f"{suite}.json", {"tasks": {}}))
        for suite in cfg.suites}


def complete_cells(records: Sequence[EvaluationRecord], cfg: DictConfig,
                   settings: Sequence[str]) -> list[EvaluationRecord]:
    """The records of the cells (a suite's core evaluation, or one of its LIBERO-PRO columns)
    evaluated on every task of the cell in every one of ``settings``: a run stopped mid-stage
    leaves a cell partial, and an average over it would weigh its tasks done so far only."""
    cells: dict[tuple[str, str], list[EvaluationRecord]] = {}
    for r in records:
        cells.setdefault((r.group, r.condition), []).append(r)
    out = []
    for (suite, condition), recs in cells.items():
        tasks = set(suite_tasks(cfg, suite, condition_perturbation(condition)[0] or None))
        if all({r.task for r in recs if r.setting == s} == tasks for s in settings):
            out += recs
    return out


def suite_average(records: Sequence[EvaluationRecord], cells: Sequence[str]) -> dict[str, Any]:
    """The average over the suites' cells (Table I: a suite's tasks; Table II: a suite's
    perturbation columns): every record a task of one pooled group, so the rate is the mean over
    all tasks (with equally many tasks per suite, the mean of the suites'), its interval a
    bootstrap over them, and the settings paired on the same init states and seeds. ``cells``:
    the groups (``"<suite>"`` or ``"<suite> <perturbation>"``) the records cover."""
    import dataclasses

    if not records:
        return {}
    pooled = [dataclasses.replace(r, group="average",
                                  task=f"{r.group}/{r.condition}/{r.task}") for r in records]
    table = summarize_table1(pooled, {"average": sorted({r.task for r in pooled})},
                             n_boot=2000)
    final = table["table"][KIND][MODEL]["average"]["final"]
    paired = {name: t["average"] for name, t in table["paired"].get(KIND, {}).get(MODEL, {})
              .items() if "average" in t}
    return {"cells": list(cells), "n_tasks": len({r.task for r in pooled}),
            "settings": {s: {"success_rate": f["success_rate"], "ci": f["ci"]}
                         for s, f in final.items()}, "paired": paired}


def libero_pro_table(records: Sequence[EvaluationRecord], cfg: DictConfig) -> dict[str, Any]:
    """Table II layout: per suite, the success rate (0-1) under each perturbation and setting
    (``libero_pro.settings``) with a bootstrap interval over tasks, and per setting the average
    over the columns evaluated with it."""
    out: dict[str, Any] = {}
    for suite in cfg.suites:
        row: dict[str, Any] = {}
        paired: dict[str, Any] = {}  # {perturbation: {"<a>_vs_<b>": test}}: same init states
        for p in cfg.libero_pro.perturbations:
            recs = [r for r in records if r.group == suite and r.condition == p]
            if not recs:
                continue
            table = summarize_table1(recs, {p: sorted({r.task for r in recs})}, n_boot=2000)
            total = len(suite_tasks(cfg, suite, p))  # the column's tasks, evaluated or not
            row[p] = {s: {"success_rate": f["success_rate"], "ci": f["ci"],
                          "n_tasks": f["n_tasks"], "tasks_total": total}
                      for s, f in table["table"][KIND][MODEL][p]["final"].items()}
            tests = table["paired"].get(KIND, {}).get(MODEL, {})
            paired[p] = {name: t[p] for name, t in tests.items() if p in t}
        # a suite's average: once every column is evaluated on all of its tasks
        over = {s: list(row) for s in cfg.libero_pro.settings
                if all(_evaluated_on_all_tasks(row.get(p, {}).get(s))
                       for p in cfg.libero_pro.perturbations)}
        out[suite] = {"perturbations": row,
                      "average": {s: sum(row[p][s]["success_rate"] for p in ps) / len(ps)
                                  for s, ps in over.items() if ps},
                      "average_over": {s: ps for s, ps in over.items() if ps},
                      "paired": paired, "paper": PUBLISHED_LIBERO_PRO.get(suite),
                      "original_instruction": original_instruction_table(records, cfg, suite)}
    return out


def _evaluated_on_all_tasks(cell: dict[str, Any] | None) -> bool:
    """Whether one setting's entry of a LIBERO-PRO column (:func:`libero_pro_table`) covers
    all of the column's tasks (``None``: not evaluated)."""
    return cell is not None and cell["n_tasks"] == cell["tasks_total"]


def original_instruction_table(records: Sequence[EvaluationRecord], cfg: DictConfig,
                               suite: str) -> dict[str, Any]:
    """Per perturbation of ``libero_pro.original_instructions`` and setting: its column under the
    original instruction minus its own column (the new instruction), paired over the same init
    states and seeds (:func:`~sureflow_rl.evaluation.statistics.compare_task_outcomes`), pooled
    over the tasks evaluated in both.

    Raises:
        ValueError: a task's two evaluations ran on different episode seeds.
    """
    from sureflow_rl.evaluation.statistics import compare_task_outcomes

    def outcomes(condition: str, setting: str) -> dict[str, tuple[list[int], list[bool]]]:
        return {r.task: (list(r.episode_seeds), list(r.successes)) for r in records
                if r.group == suite and r.condition == condition and r.setting == setting}

    out: dict[str, Any] = {}
    for p in cfg.libero_pro.get("original_instructions") or []:
        for setting in cfg.libero_pro.settings:
            new = outcomes(str(p), setting)
            original = outcomes(f"{p}{ORIGINAL_INSTRUCTION}", setting)
            both = sorted(set(new) & set(original))
            if both:
                c = compare_task_outcomes({t: original[t] for t in both},
                                          {t: new[t] for t in both})
                out.setdefault(str(p), {})[str(setting)] = {"tasks": both, **c}
    return out


def _partial(done: int, total: int) -> str:
    """The mark of a cell evaluated on ``done`` of its ``total`` tasks (left out of averages)."""
    return "" if done >= total else f" ({done} of {total} tasks)"


def _pct(fig: dict | None) -> str:
    return percent_ci(fig["success_rate"], fig["ci"]) if fig else "-"


def format_tables(summary: dict[str, Any], cfg: DictConfig) -> str:
    from sureflow_rl.envs.libero import list_libero_tasks

    h = summary
    lines = [f"# LIBERO: preset {h['preset']}, image {h['image_size']} px, "
             f"{h['train_steps']} training steps, {h['demos_per_task']} scripted demos per task "
             f"(sampled placements), {cfg.eval.episodes} episodes per task and setting from init "
             "states 0.." f"{int(cfg.eval.episodes) - 1}; percent [95% CI]", ""]
    settings = list(cfg.eval.settings)
    lines += ["## Success rate (Table I, LIBERO columns)", "",
              "| suite | expert (50 init states) | demos from | " + " | ".join(settings)
              + " | paper |", "|---" * (len(settings) + 4) + "|"]
    for suite in cfg.suites:
        core = h["core"]["table"].get(KIND, {}).get(MODEL, {}).get(suite, {}).get("final", {})
        ex = h["expert"][suite]
        n, total = len(suite_tasks(cfg, suite)), len(list_libero_tasks(suite))
        label = suite if n == total else f"{suite} ({n} of {total} tasks)"
        rate = "-" if ex["mean"] is None else f"{100 * ex['mean']:.1f} (v{ex['expert_version']})"
        lines.append(f"| {label} | {rate} | {_demos_from(h['collection'].get(suite))} | "
                     + "".join(f"{_pct(core.get(st))}"
                               f"{_partial(core[st]['n_tasks'], n) if st in core else ''} | "
                               for st in settings)
                     + f"{PUBLISHED_LIBERO_TABLE1.get(suite, '-')} |")
    average = h["average"]["core"]
    if average and len(average["cells"]) > 1:  # one suite: its own row says it
        n = len(average["cells"])
        lines.append(f"| average of {n} suite{'s' * (n > 1)} ({average['n_tasks']} tasks) | | | "
                     + "".join(f"{_pct(average['settings'].get(st))} | " for st in settings)
                     + f"{PUBLISHED_LIBERO_TABLE1['average'] if n == 4 else '-'} |")
    lines += _expert_lines(h["expert"])
    for suite in cfg.suites:
        rows = _per_task_rows(h, cfg, suite)
        if not rows:
            continue
        lines += ["", f"### {suite} per task", "",
                  "| task | expert | " + " | ".join(settings) + " |",
                  "|---" * (len(settings) + 2) + "|"]
        for task, ex, entries in rows:
            cells = []
            for setting in settings:
                e = entries.get(setting)
                cells.append("-" if e is None else _pct(
                    {"success_rate": e["final_success_rate"], "ci": e["ci"]}))
            lines.append(f"| {task} | {'-' if ex is None else f'{100 * ex:.0f}'} | "
                         + " | ".join(cells) + " |")
    lines += _horizon_lines(h["success_vs_horizon"])
    lines += ["", f"## LIBERO-PRO (Table II layout, {cfg.libero_pro.episodes} episodes per "
              "task and perturbation, success 0-1)", ""]
    perts = list(cfg.libero_pro.perturbations)
    lines += ["| suite | setting | " + " | ".join(perts)
              + " | average (ours: these columns) | paper |", "|---" * (len(perts) + 4) + "|"]
    for suite, row in h["libero_pro"].items():
        paper = row["paper"] or {}
        ref = " / ".join(f"{paper[p]:.2f}" for p in perts if p in paper)
        for setting in cfg.libero_pro.settings:
            cells = []
            for p in perts:
                f = row["perturbations"].get(p, {}).get(setting)
                cells.append("-" if f is None else
                             f"{f['success_rate']:.2f} [{f['ci'][0]:.2f}, {f['ci'][1]:.2f}]"
                             + _partial(f["n_tasks"], f["tasks_total"]))
            avg = row["average"].get(setting)
            lines.append(f"| {suite} | {setting} | " + " | ".join(cells)
                         + f" | {'-' if avg is None else f'{avg:.2f}'} | {ref} |")
    pro_average = h["average"]["libero_pro"]
    several = pro_average and len({c.split()[0] for c in pro_average["cells"]}) > 1
    for setting in cfg.libero_pro.settings if several else []:
        f = pro_average["settings"].get(setting)
        cell = "-" if f is None else f"{f['success_rate']:.2f} [{f['ci'][0]:.2f}, {f['ci'][1]:.2f}]"
        lines.append(f"| average of {len(pro_average['cells'])} columns | {setting} | "
                     + " | ".join("" for _ in perts) + f" | {cell} | "
                     f"{PUBLISHED_LIBERO_PRO_AVERAGE:.2f} |")
    lines += ["", "The paper's LIBERO-PRO average (0.49) is over 20 cells, `environment` "
              "included; ours is over the columns above evaluated on all of their tasks (the "
              "average row: over every task of those columns, a bootstrap over them).", "",
              "## Paired tests (same init states and seeds)", "", format_paired(h["core"])]
    merged: dict[str, dict] = {}  # {"<a>_vs_<b>": {"Table I average": test, ...}}
    for part, label in (("core", "Table I average"), ("libero_pro", "Table II average")):
        for name, t in h["average"][part].get("paired", {}).items():
            merged.setdefault(name, {})[label] = t
    if merged and len(h["average"]["core"].get("cells", [])) > 1:
        lines += ["### Averages over the suites", "", format_paired(
            {"paired": {KIND: {MODEL: merged}}, "model_comparisons": []})]
    pro_tests: dict[str, dict] = {}  # {"<a>_vs_<b>": {"<suite> <perturbation>": test}}
    for suite, row in h["libero_pro"].items():
        for p, tests in row["paired"].items():
            for name, t in tests.items():
                pro_tests.setdefault(name, {})[f"{suite} {p}"] = t
    if pro_tests:
        lines += ["### LIBERO-PRO, per suite and perturbation", "", format_paired(
            {"paired": {KIND: {MODEL: pro_tests}}, "model_comparisons": []})]
    lines += _original_instruction_lines(h["libero_pro"])
    return "\n".join(lines) + "\n"


def _demos_from(collection: dict | None) -> str:
    """Which expert version the suite's demonstrations (and so its policy) came from: a policy
    keeps the expert it was trained on when the expert changes later."""
    if not collection:
        return "-"
    version = collection.get("expert_version")
    return "expert (version not recorded)" if version is None else f"expert v{version}"


def _original_instruction_lines(pro: dict[str, Any]) -> list[str]:
    rows = [(suite, p, setting, c) for suite, row in pro.items()
            for p, by_setting in row.get("original_instruction", {}).items()
            for setting, c in by_setting.items()]
    if not rows:
        return []
    lines = ["", "### A perturbed task under its original instruction", "",
             "The perturbed scene and goal (success is the perturbed task's), the policy told "
             "the new instruction or the one it was trained on, on the same init states and "
             "seeds. A difference near 0: the instruction does not change what the policy "
             "does there, so its success under the new one is not instruction following.", "",
             "| suite | perturbation | setting | new instruction % [95% CI] | original "
             "instruction % [95% CI] | original - new, points [95% CI] | only original / only "
             "new | McNemar p |", "|---" * 8 + "|"]
    for suite, p, setting, c in rows:
        o = c["overall"]
        lines.append(f"| {suite} | {p} | {setting} | {percent_ci(o['rate_b'], o['ci_b'])} | "
                     f"{percent_ci(o['rate_a'], o['ci_a'])} | "
                     f"{points_ci(o['difference'], o['difference_ci'])} | "
                     f"{o['discordant'][0]} / {o['discordant'][1]} | {o['mcnemar_p']:.3g} |")
    return lines


def _expert_lines(expert: dict[str, Any]) -> list[str]:
    """Per suite and task: the scripted expert's success from the evaluation init states and
    from sampled placements (nothing rendered), with Wilson 95% intervals, the episodes and the
    time it took, beside the init-state rate of each earlier expert version."""
    lines = []
    for suite, entry in expert.items():
        placed, earlier = entry.get("placements", {"tasks": {}}), entry.get("earlier", {})
        tasks = list(dict.fromkeys([*entry["tasks"], *placed["tasks"]]))
        if not tasks:
            continue
        old = [f"expert v{v}: init states" for v in earlier]
        lines += ["", f"### {suite}: scripted expert v{entry.get('expert_version', 1)} per task "
                  "(nothing rendered)", "",
                  "| task | init states | sampled placements | " + "".join(f"{o} | " for o in old)
                  + "time (s) |", "|---" * (4 + len(old)) + "|"]

        def cell(t: dict | None) -> str:
            return "-" if t is None else f"{_pct(t)} ({t['episodes']})"

        for task in tasks:
            now, pl = entry["tasks"].get(task), placed["tasks"].get(task)
            before = [cell(e["tasks"].get(task)) + (
                " (now below)" if e["tasks"].get(task, {}).get("below_earlier_ci") else "")
                for e in earlier.values()]
            time_s = sum(t["time_s"] for t in (now, pl) if t is not None)
            lines.append(f"| {task} | {cell(now)} | {cell(pl)} | "
                         + "".join(f"{b} | " for b in before) + f"{time_s:.0f} |")

        def mean(block: dict) -> str:
            if block.get("mean") is None:
                return "-"
            return f"{100 * block['mean']:.1f} (lowest {100 * block['min']:.0f})"

        total = sum(t["time_s"] for b in (entry, placed) for t in b["tasks"].values())
        lines.append(f"| mean of the tasks | {mean(entry)} | {mean(placed)} | "
                     + "".join(f"{mean(e)} | " for e in earlier.values()) + f"{total:.0f} |")
    return lines


def _horizon_lines(analysis: dict[str, Any]) -> list[str]:
    lines = []
    for suite, entry in analysis.items():
        if not entry["settings"]:
            continue
        hs = entry["horizons"]
        lines += ["", f"### {suite}: success within H steps (Fig. 4a), all tasks pooled", "",
                  "| setting | " + " | ".join(f"H={h}" for h in hs) + " |",
                  "|---" * (len(hs) + 1) + "|"]
        for setting, e in entry["settings"].items():
            lines.append(f"| {setting} | "
                         + " | ".join(f"{100 * v:.1f}" for v in e["success_within"]) + " |")
    return lines


def summary_suites(cfg: DictConfig, store: RecordStore) -> list[str]:
    """The suites the summary covers: this run's and every suite with results in
    ``results_dir`` already, in the benchmark's order, so that running LIBERO-Object after
    LIBERO-Spatial keeps the Spatial tables beside it."""
    from sureflow_rl.envs.libero import LIBERO_MAX_EPISODE_STEPS

    order = list(LIBERO_MAX_EPISODE_STEPS)  # the suites, in the benchmark's order
    out = Path(cfg.results_dir)
    found = ({str(s) for s in cfg.suites} | {r.group for r in store.records.values()}
             | {p.stem for d in ("expert", "collection") for p in (out / d).glob("*.json")})
    return sorted(found, key=lambda s: (order.index(s) if s in order else len(order), s))


def write_summary(cfg: DictConfig, store: RecordStore, runs: Sequence[LiberoRun],
                  invocations: Invocations) -> dict[str, Any]:
    out = Path(cfg.results_dir)
    cfg = OmegaConf.merge(cfg, {"suites": summary_suites(cfg, store)})
    records = list(store.records.values())
    core = [r for r in records if not r.condition]
    pro = [r for r in records if r.condition in cfg.libero_pro.perturbations]
    core_done = complete_cells(core, cfg, list(cfg.eval.settings))
    pro_done = complete_cells(pro, cfg, list(cfg.libero_pro.settings))
    groups = {s: sorted({r.task for r in core if r.group == s}) for s in cfg.suites}
    summary = {
        **store.header, "suites": list(cfg.suites),
        "command": invocations.first_command, "invocations": list(invocations.entries),
        "wall_time_s": {"this_invocation": invocations.wall_s,
                        **{f"seed{r.seed}": r.logs.stage_times for r in runs}},
        "training": {f"seed{r.seed}": {k: {kk: v for kk, v in e.items() if kk != "history"}
                                       for k, e in r.logs.training.items()} for r in runs},
        "expert": expert_summary(cfg),
        "collection": {s: read_json(out / "collection" / f"{s}.json", None) for s in cfg.suites},
        "core": (summarize_table1(core, groups, n_boot=2000) if core
                 else {"table": {}, "paired": {}, "per_task": {}, "model_comparisons": []}),
        "libero_pro": libero_pro_table(records, cfg),
        # Table I's and Table II's averages over the suites evaluated
        # (over the complete cells only: a partial one is marked in its own row)
        "average": {"core": suite_average(core_done, sorted({r.group for r in core_done})),
                    "libero_pro": suite_average(pro_done, sorted({f"{r.group} {r.condition}"
                                                                  for r in pro_done}))},
        "success_vs_horizon": horizon_analysis(records, cfg),
        "episodes": [{**{k: v for k, v in r.to_dict().items()
                         if k not in ("refinement_trace", "init_state_indices")},
                      **episode_init_states(r)}
                     for r in records],
    }
    write_json(out / "summary.json", summary)
    (out / "table.md").write_text(format_tables(summary, cfg))
    make_plots(out, summary, cfg)
    return summary


def _per_task_rows(summary: dict[str, Any], cfg: DictConfig, suite: str) -> list[tuple]:
    """``(task, expert rate, {setting: per-task entry})`` of the suite's evaluated tasks."""
    per_task = summary["core"].get("per_task", {}).get(KIND, {}).get(MODEL, {})
    seed = str(int(cfg.seeds[0]))
    expert = summary["expert"][suite]["tasks"]
    rows = []
    for task in suite_tasks(cfg, suite):
        entries = {s: per_task[s][task][seed] for s in per_task
                   if task in per_task[s] and seed in per_task[s][task]}
        if entries:
            rows.append((task, expert.get(task, {}).get("success_rate"), entries))
    return rows


def plot_libero_pro(path: Path, libero_pro: dict[str, Any], settings: Sequence[str],
                    title: str) -> list[tuple[str, str]]:
    """Table II as bars: per suite and perturbation, the success (0-1) of each setting with its
    bootstrap 95% interval over tasks, the paper's figure as a black tick. Only columns evaluated
    on all of their tasks are drawn (a partial one would read as a result).

    Args:
        path: the PNG written (nothing is written when no column is complete).
        libero_pro: ``summary["libero_pro"]`` (:func:`libero_pro_table`).
        settings: the settings drawn, one bar each.
        title: the figure's title.

    Returns:
        the ``(suite, perturbation)`` columns drawn, in order.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = [(suite, p) for suite, entry in libero_pro.items()
             for p, col in entry["perturbations"].items()
             if all(_evaluated_on_all_tasks(col.get(s)) for s in settings)]
    if not cells:
        return []
    fig, ax = plt.subplots(figsize=(max(5.0, 0.7 * len(cells) + 2), 4.0))
    width = 0.8 / len(settings)
    centres = [i + 0.4 - width / 2 for i in range(len(cells))]
    for j, setting in enumerate(settings):
        col = [libero_pro[suite]["perturbations"][p][setting] for suite, p in cells]
        ys = [c["success_rate"] for c in col]
        err = [[y - c["ci"][0] for y, c in zip(ys, col)], [c["ci"][1] - y for y, c in zip(ys, col)]]
        ax.bar([i + width * j for i in range(len(cells))], ys, width=width, yerr=err, capsize=2,
               label=setting)
    paper = [(x, v) for x, (suite, p) in zip(centres, cells)
             if (v := (libero_pro[suite].get("paper") or {}).get(p)) is not None]
    if paper:
        ax.plot(*zip(*paper), "k_", markersize=14, mew=2, linestyle="none", label="paper")
    ax.set_xticks(centres)
    ax.set_xticklabels([f"{suite.removeprefix('libero_')}\n{p}" for suite, p in cells],
                       fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success (bootstrap 95% over tasks)")
    ax.set_title(title, fontsize=8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return cells


def make_plots(out: Path, summary: dict[str, Any], cfg: DictConfig) -> None:
    """Per suite: success per task, refinement on vs off with Wilson 95% intervals
    (``<suite>_per_task.png``), and success vs horizon (``<suite>_success_vs_horizon.png``);
    LIBERO-PRO's complete columns beside the paper's figures (``libero_pro.png``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plot_libero_pro(out / "libero_pro.png", summary["libero_pro"], list(cfg.libero_pro.settings),
                    f"LIBERO-PRO: preset {cfg.preset}, {summary['image_size']} px, "
                    f"{cfg.libero_pro.episodes} episodes per task")

    for suite, entry in summary["success_vs_horizon"].items():
        if not entry["settings"]:
            continue
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for setting, e in entry["settings"].items():
            ax.plot(entry["horizons"], [100 * v for v in e["success_within"]], "-o",
                    markersize=3, label=f"{setting} ({e['n_tasks']} tasks, {e['episodes']} eps)")
        ax.set_xlabel("horizon H (steps)")
        ax.set_ylabel("success within H (%)")
        ax.set_ylim(0, 100)
        ax.set_title(f"{suite}: preset {cfg.preset}, {summary['image_size']} px, "
                     f"{summary['train_steps']} steps", fontsize=8)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / f"{suite}_success_vs_horizon.png", dpi=120)
        plt.close(fig)
    for suite in cfg.suites:
        rows = _per_task_rows(summary, cfg, suite)
        if not rows:
            continue
        fig, ax = plt.subplots(figsize=(10, 4.5))
        settings = list(cfg.eval.settings)
        width = 0.8 / len(settings)
        for j, setting in enumerate(settings):
            xs, ys, err = [], [], [[], []]
            for i, (_, _, entries) in enumerate(rows):
                e = entries.get(setting)
                if e is None:
                    continue
                xs.append(i + width * j)
                ys.append(e["final_success_rate"])
                err[0].append(e["final_success_rate"] - e["ci"][0])
                err[1].append(e["ci"][1] - e["final_success_rate"])
            ax.bar(xs, ys, width=width, yerr=err, capsize=2, label=setting)
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(rows))])
        ax.set_xticklabels([r[0][:40] for r in rows], rotation=60, ha="right", fontsize=6)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("success rate (Wilson 95%)")
        ax.set_title(f"{suite}: preset {cfg.preset}, {summary['image_size']} px, "
                     f"{summary['train_steps']} steps, {cfg.eval.episodes} episodes per task")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / f"{suite}_per_task.png", dpi=120)
        plt.close(fig)


@hydra.main(config_path=".", config_name="libero_suite", version_base="1.3")
def main(cfg: DictConfig) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    utils.check_stages(cfg, STAGES)
    if cfg.work_dir is None:  # the user cache: a later checkout resumes the same runs
        cfg.work_dir = str(cache_root() / "runs" / "libero_suite")
    for field in ("eval.settings", "libero_pro.settings"):
        for setting in OmegaConf.select(cfg, field):
            check_setting(str(setting), field)
    preset = cfg.presets[cfg.preset]
    header = {
        "benchmark": "libero", "command": command_line(), "commit": git_commit(),
        "preset": str(cfg.preset), "image_size": int(preset.train["env.image_size"]),
        "train_steps": int(preset.train_steps), "demos_per_task": int(cfg.demos_per_task),
        "demo_source": "scripted expert from sampled placements",
        "episodes_per_task": int(cfg.eval.episodes),
        "libero_pro_episodes": int(cfg.libero_pro.episodes),
        "suites": list(cfg.suites), "seeds": list(cfg.seeds), "machine": machine(),
    }
    store = RecordStore(Path(cfg.results_dir), header)
    runs = [LiberoRun(cfg, s, store) for s in cfg.seeds]
    invocations = Invocations(Path(cfg.results_dir), header)
    summary = None
    for suite in cfg.suites:
        for stage in cfg.stages:
            for run in runs:
                run.run(stage, str(suite))
            invocations.stage_done(f"{stage}/{suite}")
            summary = write_summary(cfg, store, runs, invocations)
    if summary is None:
        summary = write_summary(cfg, store, runs, invocations)
    print((Path(cfg.results_dir) / "table.md").read_text())


if __name__ == "__main__":
    main()

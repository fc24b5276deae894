"""What the predicted uncertainty is good for: act on it, or warn with it (one resumable command).

    python recipes/urflow_study.py                                    # Meta-World hard + very hard
    .venv-libero/bin/python recipes/urflow_study.py benchmark=libero   # LIBERO-Spatial

The policies are the benchmark's own (``benchmarks.<name>.protocol``: one multi-task policy per
Meta-World group as in ``recipes/metaworld_table1.py``, the LIBERO-Spatial policy of
``recipes/libero_suite.py``), trained once into ``work_dir`` (by default in the user cache, shared
with those recipes). Every setting of ``settings``
(:class:`~sureflow_rl.evaluation.urflow_study.StudySetting`) is evaluated on the same episodes
as ``off``, with every planning call's statistics recorded.

Stages (``stages``, in order; each skips what is done):

- ``train``: the policies (resuming from their newest checkpoint).
- ``tune``: per group, the reference setting (``tune.reference``) on held-out episodes (Meta-World:
  episode seeds of the base ``tune.eval_seed``; LIBERO: sampled placements, never an evaluation
  init state); the threshold grid of every gate = ``tune.quantiles`` (or the benchmark's
  ``quantiles``) of its per-call score there (``logvar_mean`` for the head's gate, ``spread``
  for the spread's); each threshold evaluated on the held-out episodes; the best kept (ties: the
  higher threshold, fewer planning calls) in ``<benchmark>/choices.json``.
- ``evaluate``: every setting on the evaluation episodes. A fixed horizon ``matched_to`` a gate
  gets the ``replan_interval`` whose planning calls match the gate's
  (:func:`~sureflow_rl.evaluation.urflow_study.matched_interval`), also kept in ``choices.json``.
- ``cost``: milliseconds per planning call of every setting, timed side by side on one policy.

Outputs under ``<results_dir>/<benchmark>/``: ``seed<seed>/<group>.json`` (the records, with
per-episode outcomes and planning calls), ``tuning/``, ``choices.json``, ``cost.json``; then
``<results_dir>/summary.json`` (every benchmark with results: success with 95% intervals, paired
differences against ``off`` with raw and Holm-corrected McNemar p, planning calls, cost, and the
failure-warning AUROCs), ``table.md`` and PNGs.
"""
from __future__ import annotations

import functools
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import hydra
import utils  # recipes/utils.py: the script's directory is on sys.path
from omegaconf import DictConfig, OmegaConf

from sureflow_rl._cache_root import cache_root
from sureflow_rl.evaluation.records import EvaluationRecord, record_key
from sureflow_rl.evaluation.urflow_study import (
    StudySetting,
    applied,
    matched_interval,
    planning_calls,
    planning_cost,
    threshold_grid,
)
from sureflow_rl.training.run_records import (
    Invocations,
    RecordStore,
    SeedLogs,
    command_line,
    git_commit,
    machine,
    read_json,
    write_json,
)

log = logging.getLogger("sureflow_rl.urflow_study")

STAGES = ("train", "tune", "evaluate", "cost")
MODEL, KIND = "sureflow", "multi_task"
#: the per-call statistic each gate thresholds, as its threshold grid reads it
GATE_SCORES = {"logvar": "logvar_mean", "spread": "spread"}


class Study:
    """One benchmark of the study (module docstring)."""

    def __init__(self, cfg: DictConfig) -> None:
        self.cfg = cfg
        self.benchmark = str(cfg.benchmark)
        if self.benchmark not in cfg.benchmarks:
            raise utils.ConfigError(
                f"benchmark={self.benchmark!r}; valid: {list(cfg.benchmarks)}.")
        self.bench = cfg.benchmarks[self.benchmark]
        self.seed = int(cfg.seed)
        work_dir = cfg.work_dir or str(cache_root() / "runs" / str(self.bench.protocol))
        from hydra import compose

        overrides = [f"work_dir={work_dir}", f"results_dir={Path(work_dir) / 'results'}"]
        if cfg.limit_tasks is not None:
            overrides.append(f"limit_tasks={int(cfg.limit_tasks)}")
        overrides += [str(o) for o in cfg.protocol_overrides]
        self.protocol = compose(config_name=str(self.bench.protocol), overrides=overrides)
        self.settings = self._settings()
        self.out = Path(cfg.results_dir) / self.benchmark
        self.header = self._header()
        self.store = RecordStore(self.out, self.header)
        self.tuning = RecordStore(self.out / "tuning", self.header)
        # the training logs of the protocol's own recipe: a policy it trained is loaded, not
        # trained again
        self.logs = SeedLogs(Path(work_dir) / "results" / f"seed{self.seed}")
        self.choices_path = self.out / "choices.json"
        self.choices: dict[str, Any] = read_json(self.choices_path, {})
        self._policies: dict[str, tuple[Any, DictConfig]] = {}
        # the study's own stage times (<benchmark>/stages.json), flushed after every record
        self.stage_log = SeedLogs(self.out)

    # ------------------------------------------------------------------ set-up
    def _settings(self) -> dict[str, StudySetting]:
        table = OmegaConf.to_container(self.cfg.settings, resolve=True)
        names = self.bench.settings or list(table)
        unknown = [n for n in names if n not in table]
        if unknown:
            raise utils.ConfigError(
                f"benchmarks.{self.benchmark}.settings: unknown {unknown}; valid: {list(table)}.")
        try:
            out = {n: StudySetting.from_dict(n, table[n] or {}) for n in names}
        except (TypeError, ValueError) as err:
            raise utils.ConfigError(f"settings: {err}") from err
        if "off" not in out:
            raise utils.ConfigError(f"benchmarks.{self.benchmark}.settings must include 'off'.")
        for s in out.values():
            if s.matched_to is not None and s.matched_to not in out:
                raise utils.ConfigError(
                    f"settings.{s.name}.matched_to={s.matched_to!r} is not a setting here.")
        return out

    def _header(self) -> dict[str, Any]:
        p = self.protocol
        preset = p.presets[p.preset]
        return {
            "study": "urflow", "benchmark": self.benchmark, "command": command_line(),
            "commit": git_commit(), "preset": str(p.preset),
            "image_size": int(preset.train["env.image_size"]), "training_seed": self.seed,
            "episodes_per_task": int(self.cfg.episodes), "machine": machine(),
            "settings": {n: vars(s) for n, s in self.settings.items()},
        }

    @functools.cached_property
    def groups(self) -> dict[str, list[str]]:
        """The groups (Meta-World difficulty groups / LIBERO suites) and their tasks."""
        if self.benchmark == "metaworld":
            from sureflow_rl.envs import METAWORLD_GROUPS

            n = self.cfg.limit_tasks
            return {g: list(METAWORLD_GROUPS[g])[: None if n is None else int(n)]
                    for g in self.bench.groups}
        from sureflow_rl.envs.libero import list_libero_tasks

        n = self.cfg.limit_tasks
        return {s: list_libero_tasks(s)[: None if n is None else int(n)] for s in self.bench.groups}

    def train_steps(self, group: str) -> int:
        preset = self.protocol.presets[self.protocol.preset]
        return int(preset.group_steps[group] if self.benchmark == "metaworld"
                   else preset.train_steps)

    def train_config(self, group: str) -> DictConfig:
        tasks = self.groups[group]
        if self.benchmark == "metaworld":
            return utils.table1_train_config(self.protocol, self.seed, self.policy_name(group),
                                             tasks, self.train_steps(group), {})
        return utils.libero_train_config(self.protocol, self.seed, group, tasks)

    def policy_name(self, group: str) -> str:
        """The group's policy as the protocol's recipe names it (its training log entry)."""
        return f"{MODEL}/{KIND}/{group}" if self.benchmark == "metaworld" else group

    def policy(self, group: str):
        """The group's trained policy and its config (trained here if it is not yet)."""
        if group not in self._policies:
            tcfg = self.train_config(group)
            actor = utils.trained_actor(self.logs, self.policy_name(group), tcfg,
                                        self.train_steps(group))
            self.logs.flush()
            self._policies[group] = (actor.eval(), tcfg)
        return self._policies[group]

    # ------------------------------------------------------------------ evaluation
    def key(self, task: str, label: str, group: str) -> tuple:
        return record_key(MODEL, KIND, task, self.seed, label, self.train_steps(group))

    def evaluate(self, store: RecordStore, group: str, task: str, setting: StudySetting, *,
                 label: str | None = None, threshold: float | None = None,
                 replan_interval: int | None = None, held_out: bool = False) -> EvaluationRecord:
        """One evaluation of ``setting`` on ``task`` (stored; skipped if it is there)."""
        label = label or setting.name
        key = self.key(task, label, group)
        if store.has(key):
            return store.records[key]
        actor, tcfg = self.policy(group)
        episodes = int(self.cfg.tune.episodes if held_out else self.cfg.episodes)
        eval_seed = int(self.cfg.tune.eval_seed) if held_out else None
        if held_out and self.benchmark == "libero":
            # held-out LIBERO episodes: sampled placements, never an evaluation init state
            tcfg = tcfg.copy()
            OmegaConf.update(tcfg, "env.kwargs.init_state_mode", "sampled", force_add=True)
        interval = replan_interval if replan_interval is not None else setting.replan_interval
        with applied(actor, setting, threshold=threshold) as target:
            rec = utils.evaluate_record(
                target, tcfg, task, refine=setting.refine, episodes=episodes,
                eval_seed=eval_seed, replan_interval=interval, calls=True, model=MODEL,
                kind=KIND, group=group, seed=self.seed, setting=label,
                train_step=self.train_steps(group), final=True,
            )
        store.add(rec)
        self.stage_log.flush()
        log.info("%s %s [%s]: %.2f, %.1f calls per episode (%.0f s)", group, task, label,
                 rec.success_rate, sum(planning_calls(rec)) / len(rec.successes), rec.time_s)
        return rec

    def _save_choices(self) -> None:
        write_json(self.choices_path, self.choices)

    # ------------------------------------------------------------------ stages
    def train(self) -> None:
        """Trains (or loads) every group's policy; copies their training record (steps, wall
        time, machine of the run that trained them) into ``<benchmark>/training.json``."""
        for group in self.groups:
            self.policy(group)
        write_json(self.out / "training.json", {
            group: {k: v for k, v in self.logs.training.get(self.policy_name(group), {}).items()
                    if k != "history"}
            for group in self.groups})

    def tune(self) -> None:
        name = str(self.bench.get("tune_reference") or self.cfg.tune.reference)
        reference = self.settings.get(name) or StudySetting.from_dict(
            name, OmegaConf.to_container(self.cfg.settings, resolve=True)[name])
        quantiles = list(self.bench.get("quantiles") or self.cfg.tune.quantiles)
        for group, tasks in self.groups.items():
            chosen = self.choices.setdefault(group, {})
            gates = [s for s in self.settings.values() if s.needs_tuning and s.name not in chosen]
            if not gates:
                continue
            ref = [self.evaluate(self.tuning, group, t, reference, held_out=True) for t in tasks]
            for gate in gates:
                score = GATE_SCORES[gate.gate]
                values = [v for r in ref for ep in r.calls for v in ep[score]]
                grid = threshold_grid(values, quantiles)
                results = []
                for q, thr in zip(quantiles, grid):
                    recs = [self.evaluate(self.tuning, group, t, gate, label=f"{gate.name}@q{q:g}",
                                          threshold=thr, held_out=True) for t in tasks]
                    ok = [s for r in recs for s in r.successes]
                    calls = [c for r in recs for c in planning_calls(r)]
                    results.append({"quantile": float(q), "threshold": thr,
                                    "success": sum(ok) / len(ok),
                                    "planning_calls_mean": sum(calls) / len(calls)})
                # the best held-out success; ties: the higher threshold (fewer calls)
                best = max(results, key=lambda r: (r["success"], r["threshold"]))
                chosen[gate.name] = {"threshold": best["threshold"],
                                     "quantile": best["quantile"], "grid": results,
                                     "score": score}
                self._save_choices()
                log.info("%s %s: threshold %.3f (quantile %g, held-out success %.3f)", group,
                         gate.name, best["threshold"], best["quantile"], best["success"])

    def evaluate_all(self) -> None:
        # setting by setting over the groups: an interrupted run leaves whole settings
        for setting in self.settings.values():
            for group, tasks in self.groups.items():
                chosen = self.choices.setdefault(group, {})
                threshold = None
                if setting.needs_tuning:
                    if setting.name not in chosen:
                        raise utils.ConfigError(
                            f"{setting.name}: no tuned threshold for {group} in "
                            f"{self.choices_path}: run the tune stage first.")
                    threshold = chosen[setting.name]["threshold"]
                interval = None
                if setting.matched_to is not None:
                    interval = self._matched(group, tasks, setting)
                for task in tasks:
                    self.evaluate(self.store, group, task, setting, threshold=threshold,
                                  replan_interval=interval)

    def _matched(self, group: str, tasks: Sequence[str], setting: StudySetting) -> int:
        """The fixed horizon of ``setting`` (chosen once from its gate's evaluation)."""
        chosen = self.choices[group]
        if setting.name in chosen:
            return int(chosen[setting.name]["replan_interval"])
        recs = [self.store.records.get(self.key(t, setting.matched_to, group)) for t in tasks]
        if any(r is None for r in recs):
            raise utils.ConfigError(
                f"{setting.name}: matched_to={setting.matched_to!r} has not been evaluated on "
                f"{group} (list it before {setting.name} in the settings).")
        calls = [c for r in recs for c in planning_calls(r)]
        lengths = [n for r in recs for n in r.lengths]
        target = sum(calls) / len(calls)
        chunk = int(self.policy(group)[0].config.chunk)
        r = matched_interval(lengths, target, chunk)
        chosen[setting.name] = {"replan_interval": r, "matched_to": setting.matched_to,
                                "target_planning_calls": target}
        self._save_choices()
        return r

    def cost(self) -> None:
        path = self.out / "cost.json"
        done = read_json(path, {})
        group = next(iter(self.groups))
        if done.get("group") == group and set(done.get("ms_per_call", {})) >= set(self.settings):
            return
        actor, tcfg = self.policy(group)
        thresholds = {n: c.get("threshold") for n, c in self.choices.get(group, {}).items()}
        task = self.groups[group][0]
        ms = planning_cost(actor, list(self.settings.values()), task=task,
                           batch=int(self.cfg.cost.batch), repeats=int(self.cfg.cost.repeats),
                           thresholds=thresholds)
        write_json(path, {"group": group, "task": task, "batch": int(self.cfg.cost.batch),
                          "repeats": int(self.cfg.cost.repeats), "machine": machine(),
                          "commit": git_commit(), "ms_per_call": ms})

    def run(self, stage: str) -> None:
        log.info("== stage %s (%s, seed %d)", stage, self.benchmark, self.seed)
        with self.stage_log.stage(stage):
            {"train": self.train, "tune": self.tune, "evaluate": self.evaluate_all,
             "cost": self.cost}[stage]()


@hydra.main(config_path=".", config_name="urflow_study", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from sureflow_rl.evaluation.urflow_study_report import write_report

    os.environ.setdefault("MUJOCO_GL", "egl")
    utils.check_stages(cfg, STAGES)
    study = Study(cfg)
    invocations = Invocations(study.out, study.header)
    for stage in cfg.stages:
        study.run(stage)
        invocations.stage_done(stage)
        write_report(Path(cfg.results_dir), OmegaConf.to_container(cfg, resolve=True))
    if not cfg.stages:
        write_report(Path(cfg.results_dir), OmegaConf.to_container(cfg, resolve=True))
    print((Path(cfg.results_dir) / "table.md").read_text())


if __name__ == "__main__":
    main()

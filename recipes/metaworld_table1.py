"""The paper's Table I on Meta-World (DP3 protocol) and the URFlow study, in one resumable command.

    python recipes/metaworld_table1.py                  # cpu preset (2 cores: results/README.md)
    python recipes/metaworld_table1.py preset=paper     # the paper's sizes, on a GPU
    python recipes/metaworld_table1.py 'stages=[collect,core]' 'seeds=[0,1,2]'

Stages (``stages``, in order; each skips what is already done):

- ``collect``: 10 scripted demonstrations for each of the 50 tasks (the per-task cache).
- ``core``: one multi-task policy per difficulty group (``presets.<preset>.group_steps``), every
  task evaluated at the final checkpoint on 20 seeded episodes with URFlow refinement on
  (``refine``: Alg. 1 as written) and off (``no_refine``), on the same episode seeds.
- ``renoise``: the same policies with ``refine_method=renoise`` (docs/evaluation.md).
- ``tau``: the same policies with tau 0.6 / 0.8 (the default is 0.9), per-call activation
  recorded (Fig. 4b/4c analogues; success vs horizon, 4a, comes from every evaluation).
- ``no_urflow``: multi-task policies trained without the uncertainty loss (``use_urflow=false``).
- ``no_mgad``: multi-task policies without MGAD: s_min / s_max during training (Fig. 4d).
- ``single_task``: one policy per task (like the published baselines), evaluated every
  ``eval_every`` steps with refinement on and off (the top-5 figure) and at the end.

Every evaluation is one :class:`~sureflow_rl.evaluation.records.EvaluationRecord` in
``<results_dir>/seed<seed>/<group>.json`` (written atomically as soon as it is done: an interrupted
run resumes at the next one); training resumes from the newest checkpoint under ``work_dir``.
After each stage: ``<results_dir>/summary.json`` (figures with 95% intervals, paired tests, every
per-episode outcome), ``table.md`` (Table I layout beside the published numbers) and PNG plots.
"""
from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import hydra
import utils  # recipes/utils.py: the script's directory is on sys.path
from omegaconf import DictConfig, OmegaConf

from sureflow_rl.evaluation.records import EvaluationRecord, pooled_success_within, record_key
from sureflow_rl.evaluation.tables import (
    format_like_with_like,
    format_paired,
    format_table1,
    like_with_like,
    summarize_table1,
)
from sureflow_rl.envs import METAWORLD_GROUPS
from sureflow_rl.plots import make_plots
from sureflow_rl.training.run_records import (
    Invocations,
    RecordStore,
    SeedLogs,
    command_line,
    evaluation_setting,
    git_commit,
    machine,
    write_json,
)

log = logging.getLogger("sureflow_rl.table1")

STAGES = ("collect", "core", "renoise", "tau", "no_urflow", "no_mgad", "single_task")
#: model variant -> SUREFlowConfig overrides
MODELS = {"sureflow": {}, "no_urflow": {"use_urflow": False}, "no_mgad": {"use_mgad": False}}


class Table1Run:
    """Runs the stages of the protocol for one training seed (module docstring)."""

    def __init__(self, cfg: DictConfig, seed: int, store: RecordStore) -> None:
        self.cfg = cfg
        self.seed = int(seed)
        self.preset = cfg.presets[cfg.preset]
        self.store = store
        self.groups = groups_of(cfg)
        self.logs = SeedLogs(Path(cfg.results_dir) / f"seed{self.seed}")

    @property
    def training(self) -> dict[str, Any]:
        return self.logs.training

    @property
    def stage_times(self) -> dict[str, float]:
        return self.logs.stage_times

    # ------------------------------------------------------------------ configs
    def train_config(self, name: str, tasks: Sequence[str], steps: int, model: str) -> DictConfig:
        """The training config of one policy: the base config, the preset, the protocol."""
        return utils.table1_train_config(self.cfg, self.seed, name, tasks, steps, MODELS[model])

    # ------------------------------------------------------------------ evaluation
    def record_key(self, model, kind, task, setting, step) -> tuple:
        return record_key(model, kind, task, self.seed, setting, step)

    def evaluate(self, actor, tcfg, *, model, kind, group, task, setting, step, final) -> None:
        """One evaluation (task x setting) of ``actor``, stored as a record (skipped if there)."""
        key = self.record_key(model, kind, task, setting, step)
        if self.store.has(key):
            return
        with evaluation_setting(actor, setting) as refine:
            rec = utils.evaluate_record(
                actor, tcfg, task, refine=refine, model=model, kind=kind, group=group,
                seed=self.seed, setting=setting, train_step=int(step), final=bool(final),
            )
        self.store.add(rec)
        self.logs.flush()
        log.info("%s %s %s [%s] step %d: %.2f (%.0f s)", model, kind, task, setting, step,
                 rec.success_rate, rec.time_s)

    def missing(self, model, kind, tasks, settings, step) -> list[tuple[str, str]]:
        return [(t, s) for t in tasks for s in settings
                if not self.store.has(self.record_key(model, kind, t, s, step))]

    # ------------------------------------------------------------------ policies
    def multi_task_policy(self, group: str, model: str, settings: Sequence[str],
                          tasks: Sequence[str] | None = None) -> None:
        """Trains (or resumes, or loads) the group's policy and runs its missing evaluations."""
        tasks = list(self.groups[group] if tasks is None else tasks)
        steps = int(self.preset.group_steps[group])
        todo = self.missing(model, "multi_task", tasks, settings, steps)
        if not todo:
            return
        name = f"{model}/multi_task/{group}"
        tcfg = self.train_config(name, self.groups[group], steps, model)
        actor = self._trained_actor(name, tcfg, steps)
        for task, setting in todo:
            self.evaluate(actor, tcfg, model=model, kind="multi_task", group=group, task=task,
                          setting=setting, step=steps, final=True)

    def _trained_actor(self, name: str, tcfg: DictConfig, steps: int):
        return utils.trained_actor(self.logs, name, tcfg, steps)

    def _trainer(self, tcfg: DictConfig):
        # flushing the stage time at each checkpoint: a killed run keeps it
        return utils.make_trainer(tcfg, on_checkpoint=lambda _: self.logs.flush())

    def _log_training(self, name: str, trainer, **fields) -> None:
        self.logs.log_training(name, trainer, **fields)

    def single_task_policy(self, group: str, task: str) -> None:
        """One policy for ``task``: evaluations every ``eval_every`` steps and at the end."""
        steps, every = int(self.preset.task_steps), int(self.preset.eval_every)
        points = list(range(every, steps, every)) + [steps]
        settings = ("refine", "no_refine")
        if not any(self.missing("sureflow", "single_task", [task], settings, s) for s in points):
            return
        name = f"sureflow/single_task/{task}"
        tcfg = self.train_config(name, [task], steps, "sureflow")
        data = utils.demonstrations_id(tcfg, tcfg.env.tasks)
        utils.claim_out_dir(Path(tcfg.out_dir), data)  # its checkpoints are this run's
        trainer = self._trainer(tcfg)
        for point in points:
            if not self.missing("sureflow", "single_task", [task], settings, point):
                continue
            if trainer.step > point:
                raise RuntimeError(
                    f"{name}: the evaluation at step {point} is missing but the newest "
                    f"checkpoint in {tcfg.out_dir}/checkpoints is at step {trainer.step}; "
                    "delete that run directory to retrain it."
                )
            trainer.train(until=point)
            self._log_training(name, trainer, demonstrations=data)
            for setting in settings:
                self.evaluate(trainer.ema.module, tcfg, model="sureflow", kind="single_task",
                              group=group, task=task, setting=setting, step=point,
                              final=point == steps)

    # ------------------------------------------------------------------ stages
    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        log.info("== stage %s (seed %d)", name, self.seed)
        with self.logs.stage(name):
            yield

    def _analysis_groups(self, name: str) -> list[str]:
        return [g for g in self.cfg.analysis[name] if g in self.groups]

    def collect(self, tasks: Sequence[str]) -> None:
        """Collects (or reuses) the demonstrations; writes ``collection/seed<seed>.json``: per
        task and kept episode its attempt, seed and length (the evaluation episodes' seeds come
        from another stream, :func:`sureflow_rl.evaluation.episode_seed`)."""
        summary = utils.collect_scripted(self.train_config("collect", tasks, 1, "sureflow"), tasks)
        path = Path(self.cfg.results_dir) / "collection" / f"seed{self.seed}.json"
        if summary.reused and path.is_file():
            return  # keep the record of the run that collected them (its times)
        write_json(path, {"demos_per_task": int(self.cfg.demos_per_task),
                          "source": "scripted expert", **summary.to_dict()})

    def run(self, stage: str) -> None:
        a = self.cfg.analysis
        with self.stage(stage):
            if stage == "collect":
                tasks = [t for g in self.groups.values() for t in g]
                self.collect(tasks)
            elif stage == "core":
                for g in self.groups:
                    self.multi_task_policy(g, "sureflow", ("refine", "no_refine"))
            elif stage == "renoise":
                for g in self._analysis_groups("renoise_groups"):
                    self.multi_task_policy(g, "sureflow", ("renoise",))
            elif stage == "tau":
                for g in self._analysis_groups("tau_groups"):
                    self.multi_task_policy(g, "sureflow", [f"tau{t:g}" for t in a.taus])
            elif stage == "no_urflow":
                for g in self._analysis_groups("no_urflow_groups"):
                    self.multi_task_policy(g, "no_urflow", ("no_refine",))
            elif stage == "no_mgad":
                for g in self._analysis_groups("no_mgad_groups"):
                    self.multi_task_policy(g, "no_mgad", ("refine", "no_refine"))
            elif stage == "single_task":
                for g in self._analysis_groups("single_task_groups"):
                    for task in self.groups[g]:
                        self.single_task_policy(g, task)
            else:
                raise utils.ConfigError(f"stages: unknown stage {stage!r}; valid: {STAGES}.")


# ---------------------------------------------------------------------- summary
def groups_of(cfg: DictConfig) -> dict[str, list[str]]:
    """The difficulty groups of ``groups`` (Meta-World's), or their first ``limit_tasks`` tasks
    (smoke runs)."""
    names = list(cfg.get("groups") or METAWORLD_GROUPS)
    unknown = [g for g in names if g not in METAWORLD_GROUPS]
    if unknown:
        raise utils.ConfigError(f"groups: unknown {unknown}; valid: {list(METAWORLD_GROUPS)}.")
    n = cfg.get("limit_tasks")
    return {g: list(METAWORLD_GROUPS[g])[: None if n is None else int(n)] for g in names}


def analyses(records: Sequence[EvaluationRecord], horizons: Sequence[int]) -> dict[str, Any]:
    """Success vs horizon (4a/4c) and activation per planning call (4b), per policy setting and
    group, over the final-checkpoint evaluations."""
    by: dict[str, list[EvaluationRecord]] = {}
    for r in records:
        if r.final:
            by.setdefault(f"{r.model}/{r.kind}/{r.setting}/{r.group}", []).append(r)
    out: dict[str, Any] = {}
    for name, recs in sorted(by.items()):
        entry = {"horizons": list(horizons), **pooled_success_within(recs, horizons)}
        traces = [t for r in recs for t in r.refinement_trace]
        if traces:
            calls = max(len(t) for t in traces)
            entry["activation_per_call"] = [
                sum(t[j] for t in traces if len(t) > j) / max(1, sum(len(t) > j for t in traces))
                for j in range(calls)
            ]
            entry["activation_mean"] = sum(map(sum, traces)) / max(1, sum(map(len, traces)))
        out[name] = entry
    return out


LIKE_WITH_LIKE = (
    "\n## Like with like: the single-task policies vs the single-task baselines\n\n"
    "Published: top-5 of periodic evaluations, 3 seeds. This repo: one seed. Each baseline cell "
    "is `published (this repo - published, verdict)`: `above` when this repo's 95% interval "
    "lies above the published value, `below` when below it, `within` when it contains it. The "
    "final-checkpoint figure is the stricter one (no selection over evaluations).\n\n"
)


def write_summary(cfg: DictConfig, store: RecordStore, runs: Sequence[Table1Run],
                  invocations: Invocations) -> dict[str, Any]:
    out = Path(cfg.results_dir)
    records = list(store.records.values())
    summary = summarize_table1(
        records, groups_of(cfg), k=int(cfg.analysis.top_k),
        model_pairs=[(("sureflow", "refine"), ("no_urflow", "no_refine")),
                     (("sureflow", "no_refine"), ("no_urflow", "no_refine")),
                     (("sureflow", "refine"), ("no_mgad", "refine")),
                     (("sureflow", "no_refine"), ("no_mgad", "no_refine"))],
    )
    summary = {
        **store.header,
        # the command that started the run; every invocation (resumes) is listed after it
        "command": invocations.first_command,
        "invocations": list(invocations.entries),
        "wall_time_s": {"this_invocation": invocations.wall_s,
                        **{f"seed{r.seed}": r.stage_times for r in runs}},
        "training": {f"seed{r.seed}": {k: {kk: v for kk, v in e.items() if kk != "history"}
                                       for k, e in r.training.items()} for r in runs},
        **summary,
        "like_with_like": like_with_like(summary, figures=(f"top{cfg.analysis.top_k}", "final")),
        "analyses": analyses(records, list(cfg.analysis.horizons)),
        "episodes": [{k: v for k, v in r.to_dict().items() if k != "refinement_trace"}
                     for r in records],
    }
    write_json(out / "summary.json", summary)
    header = (f"Meta-World Table I: preset {store.header['preset']}, image "
              f"{store.header['image_size']} px, training steps {store.header['train_steps']}, "
              f"seeds {store.header['seeds']}, {cfg.eval.episodes} episodes per task and "
              f"setting, episode limit {cfg.eval.max_steps}; percent [95% CI] (bootstrap over "
              "tasks; top-5: bootstrap of a selected maximum); * = part of the group's tasks.\n")
    text = (format_table1(summary, header=header) + "\n## Paired tests (same episode seeds)\n\n"
            + format_paired(summary) + LIKE_WITH_LIKE
            + format_like_with_like(summary["like_with_like"]))
    (out / "table.md").write_text(text)
    make_plots(out, summary, {f"seed{r.seed}": r.training for r in runs})
    return summary


@hydra.main(config_path=".", config_name="metaworld_table1", version_base="1.3")
def main(cfg: DictConfig) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    utils.check_stages(cfg, STAGES)
    preset = cfg.presets[cfg.preset]
    header = {
        "benchmark": "metaworld", "protocol": "DP3 (10 demos, 20 episodes, success at any step)",
        "command": command_line(), "commit": git_commit(),
        "preset": str(cfg.preset), "image_size": int(preset.train["env.image_size"]),
        "train_steps": {"multi_task": OmegaConf.to_container(preset.group_steps),
                        "single_task": int(preset.task_steps),
                        "eval_every": int(preset.eval_every)},
        "seeds": list(cfg.seeds), "machine": machine(),
    }
    store = RecordStore(Path(cfg.results_dir), header)
    runs = [Table1Run(cfg, s, store) for s in cfg.seeds]
    invocations = Invocations(Path(cfg.results_dir), header)
    summary = None
    for stage in cfg.stages:
        for run in runs:
            run.run(stage)
        invocations.stage_done(stage)
        summary = write_summary(cfg, store, runs, invocations)
    if summary is None:  # no stage ran: the summary of the stored records only
        summary = write_summary(cfg, store, runs, invocations)
    print((Path(cfg.results_dir) / "table.md").read_text())
    print(f"{summary['n_records']} evaluations; results in {cfg.results_dir}")


if __name__ == "__main__":
    main()

"""Run records of the resumable benchmark commands (``recipes/metaworld_table1.py``,
``recipes/libero_suite.py``): the evaluation-record store, the per-seed training / stage-time logs,
the invocation log, the commit and machine stamps every result carries, and the evaluation
settings a record names.

A benchmark run is resumed across invocations: every record is written atomically as soon as it
exists, so a run killed at any point loses at most the record in progress.
"""
from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sureflow_rl._provenance import git_state
from sureflow_rl.evaluation.records import EvaluationRecord
from sureflow_rl.training.checkpoint import write_atomic

__all__ = [
    "LOG_FILES",
    "SETTINGS_HELP",
    "ConfigError",
    "Invocations",
    "RecordStore",
    "SeedLogs",
    "check_setting",
    "command_line",
    "evaluation_setting",
    "git_commit",
    "machine",
    "read_json",
    "write_json",
]

#: Files under ``<results_dir>/seed<s>/`` that are not evaluation records.
LOG_FILES = ("training.json", "stages.json")


class ConfigError(ValueError):
    """A bad value in a run's configuration (the message names the config field)."""


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as indented JSON, written atomically (an interrupted write leaves the old file).

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "seed0" / "stages.json"
        >>> write_json(path, {"core": 1.5})
        >>> read_json(path, {}), read_json(path.with_name("missing.json"), {})
        ({'core': 1.5}, {})
    """
    write_atomic(path, lambda tmp: tmp.write_text(_dumps(obj)))


def _dumps(obj: Any, depth: int = 0) -> str:
    """Indented JSON with every list of scalars on one line: the per-episode and per-call
    lists of a record (hundreds of numbers each) would take a line per number otherwise."""
    pad, inner = " " * depth, " " * (depth + 1)
    if isinstance(obj, dict) and obj:
        items = [f"{inner}{json.dumps(str(k))}: {_dumps(v, depth + 1)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(obj, (list, tuple)) and any(isinstance(v, (dict, list, tuple)) for v in obj):
        return "[\n" + ",\n".join(inner + _dumps(v, depth + 1) for v in obj) + "\n" + pad + "]"
    return json.dumps(obj, default=float)


def read_json(path: Path, default: Any) -> Any:
    """The JSON content of ``path``, or ``default`` when there is no such file."""
    return json.loads(path.read_text()) if path.is_file() else default


class RecordStore:
    """The run's evaluation records: ``<results_dir>/seed<seed>/<group>.json``, one per
    (group, seed), rewritten atomically after every new record."""

    def __init__(self, results_dir: Path, header: dict[str, Any]) -> None:
        self.dir = results_dir
        self.header = header
        self.records: dict[tuple, EvaluationRecord] = {}
        for path in sorted(results_dir.glob("seed*/*.json")):
            if path.name in LOG_FILES:
                continue
            for i, d in enumerate(json.loads(path.read_text())["records"]):
                rec = EvaluationRecord.from_dict(d, source=f"{path} record {i}")
                self.records[rec.key] = rec

    def has(self, key: tuple) -> bool:
        return key in self.records

    def add(self, rec: EvaluationRecord) -> None:
        self.records[rec.key] = rec
        group = [r.to_dict() for r in self.records.values()
                 if r.group == rec.group and r.seed == rec.seed]
        write_json(self.dir / f"seed{rec.seed}" / f"{rec.group}.json",
                   {**self.header, "group": rec.group, "seed": rec.seed, "records": group})


class SeedLogs:
    """``training.json`` (per policy: steps, time, loss / log-variance history) and
    ``stages.json`` (wall time per stage) of one training seed.

    Examples:
        >>> import tempfile
        >>> seed_dir = Path(tempfile.mkdtemp())
        >>> logs = SeedLogs(seed_dir)
        >>> with logs.stage("core"):
        ...     pass
        >>> list(SeedLogs(seed_dir).stage_times)  # a later invocation reads the times back
        ['core']
    """

    def __init__(self, seed_dir: Path) -> None:
        self.training_path = seed_dir / "training.json"
        self.stages_path = seed_dir / "stages.json"
        self.training: dict[str, Any] = read_json(self.training_path, {})
        self.stage_times: dict[str, float] = read_json(self.stages_path, {})
        # (stage, its time before the open block, the block's start): see flush()
        self._open: tuple[str, float, float] | None = None

    def log_training(self, name: str, trainer, **fields: Any) -> None:
        """Writes ``trainer``'s run as entry ``name`` (steps, tasks, training time over every
        run it resumed from, size, history) with ``fields`` (e.g. the demonstrations it was
        trained on)."""
        entry = self.training.get(name, {})
        entry.update(**fields)
        entry.update(
            steps=int(trainer.step), tasks=list(trainer.tasks),
            train_time_s=float(trainer.train_time_s),
            params=int(sum(p.numel() for p in trainer.actor.parameters())),
            use_mgad=bool(trainer.actor.config.use_mgad),
            use_urflow=bool(trainer.actor.config.use_urflow),
            history=[{k: h[k] for k in ("step", "loss_flow_matching", "logvar_min",
                                        "logvar_max", "samples_per_s") if k in h}
                     for h in trainer.history],
        )
        if trainer.untimed_steps:  # resumed from a checkpoint that did not carry the time
            entry["untimed_steps"] = int(trainer.untimed_steps)
        else:
            entry.pop("untimed_steps", None)
        self.training[name] = entry
        write_json(self.training_path, self.training)
        self.flush()

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Adds the wall time of the block to stage ``name``: at every :meth:`flush` inside it
        and when it ends (also when it raises)."""
        if self._open is not None:
            raise RuntimeError(f"stage {name!r} opened inside stage {self._open[0]!r}")
        self._open = (name, self.stage_times.get(name, 0.0), time.perf_counter())
        try:
            yield
        finally:
            self.flush()
            self._open = None

    def flush(self) -> None:
        """Writes the open stage's wall time so far to ``stages.json``. A run killed without
        unwinding (SIGKILL, a machine going away: long runs here end that way) loses only the
        time since the last flush; the recipes flush after every evaluation record and every
        training segment."""
        if self._open is None:
            return
        name, before, t0 = self._open
        self.stage_times[name] = before + time.perf_counter() - t0
        write_json(self.stages_path, self.stage_times)


class Invocations:
    """``<results_dir>/invocations.json``: every run of the command (it resumes), with its
    command line, commit, machine, the stages it finished and its wall time."""

    def __init__(self, results_dir: Path, header: dict[str, Any]) -> None:
        self.path = results_dir / "invocations.json"
        self.t0 = time.perf_counter()
        self.entries: list[dict[str, Any]] = read_json(self.path, [])
        self.entries.append({"command": header["command"], "commit": header["commit"],
                             "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                             "machine": header["machine"], "stages_done": [], "wall_s": 0.0})

    @property
    def wall_s(self) -> float:
        return time.perf_counter() - self.t0

    def stage_done(self, stage: str) -> None:
        self.entries[-1]["stages_done"].append(stage)
        self.entries[-1]["wall_s"] = self.wall_s
        write_json(self.path, self.entries)

    @property
    def first_command(self) -> str:
        return self.entries[0]["command"]


def command_line() -> str:
    """This process's command line as ``python <argv...>`` (the header of a run's records)."""
    return " ".join(["python", *sys.argv])


def git_commit() -> str:
    """``HEAD``'s hash of the package source, with ``+dirty`` when tracked files differ from it
    (:func:`sureflow_rl._provenance.git_state`: computed once per process); ``"unknown"``
    outside a git checkout or without the ``git`` command."""
    state = git_state()
    if not state.commit:
        return "unknown"
    return state.commit + ("+dirty" if state.dirty else "")


def machine() -> dict[str, Any]:
    """CPU (model name, family / model numbers, vector extensions), cores, torch / CUDA device,
    Python and host of this machine."""
    import torch

    from sureflow_rl._provenance import cpu_description

    cpu = cpu_description()
    return {"cpu": cpu, "cores": os.cpu_count(), "torch": torch.__version__,
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "python": platform.python_version(), "host": platform.node()}


#: The evaluation settings a record can name: refinement as written (Alg. 1), none, the
#: flow-consistent ``renoise`` method, or Alg. 1 at another threshold (``"tau<value>"``).
SETTINGS_HELP = "refine, no_refine, renoise or tau<value>"


def check_setting(setting: str, field: str = "eval.settings") -> str:
    """Returns ``setting`` if it is one of :data:`SETTINGS_HELP`; else raises
    :class:`ConfigError` naming ``field`` and the setting.

    Examples:
        >>> check_setting("tau0.6")
        'tau0.6'
        >>> try:
        ...     check_setting("tau", "x")
        ... except ConfigError as err:
        ...     print(err)
        x: unknown evaluation setting 'tau' (refine, no_refine, renoise or tau<value>, tau > 0).
    """
    ok = setting in ("refine", "no_refine", "renoise")
    if setting.startswith("tau"):
        try:
            ok = 0.0 < float(setting[3:])
        except ValueError:
            ok = False
    if not ok:
        raise ConfigError(f"{field}: unknown evaluation setting {setting!r} "
                          f"({SETTINGS_HELP}, tau > 0).")
    return setting


@contextmanager
def evaluation_setting(actor, setting: str) -> Iterator[bool]:
    """Sets ``actor``'s sampler for ``setting`` (checked by :func:`check_setting`) and yields
    whether it refines; the sampler is restored on exit, also when evaluation raises.

    Examples:
        >>> from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig
        >>> actor = SUREFlowActor(SUREFlowConfig.preset("tiny", use_language=False))
        >>> with evaluation_setting(actor, "tau0.6") as refine:
        ...     refine, actor.refine_tau
        (True, 0.6)
        >>> actor.refine_tau
        0.9
    """
    check_setting(setting)
    saved = (actor.refine_method, actor.refine_tau)
    if setting == "renoise":
        actor.set_sampling(refine_method="renoise")
    elif setting.startswith("tau"):
        actor.set_sampling(refine_tau=float(setting[3:]))
    try:
        yield setting != "no_refine"
    finally:
        actor.set_sampling(refine_method=saved[0], refine_tau=saved[1])

"""Evaluate a trained SUREFlow policy: sampler sweeps, horizon / tau analyses, calibration.

    # reproduces train.py's final eval
    python recipes/eval.py checkpoint=outputs/main
    python recipes/eval.py checkpoint=outputs/main/policy          # a saved-policy directory
    python recipes/eval.py checkpoint=outputs/main/checkpoints/ckpt_000001500.pt
    python recipes/eval.py checkpoint=outputs/main 'tasks=[reach-v3]' episodes=50
    # paper analyses (a), (b), (c)
    python recipes/eval.py checkpoint=outputs/main 'sweep.refine_tau=[0.6,0.8,0.9]' \
        'sweep.horizon=[100,200,300]'
    python recipes/eval.py checkpoint=outputs/main 'sweep.refine_steps=[2,3,5]' \
        'sweep.flow_steps=[10,70]'
    # Alg. 1 as written vs the refinement along the flow, on the same seeds
    python recipes/eval.py checkpoint=outputs/main 'sweep.refine_method=[paper,renoise]'
    # LIBERO-PRO
    python recipes/eval.py --config-name configs/libero_pro_eval checkpoint=outputs/libero

``checkpoint`` is a saved-policy directory (``sureflow_rl.load_policy``; its metadata holds the
training config), a run directory or a training checkpoint (``sureflow_rl.policy_from_checkpoint``:
the EMA weights unless ``use_ema=false``). The policy and its normalization come from there (the
normalizer buffers fitted at training time; nothing is recomputed from data).
Every run goes through ``utils.evaluate_actor`` -- the function ``train.py`` uses for its final
evaluation -- with the checkpoint's training config as the base: with the defaults (same seed,
episodes, horizon, sampler) the success rate is the train-time one, and ``results.json`` records
the comparison with the run's ``results.json`` when there is one (``train_time_comparison``).

The initial noise is the checkpoint's ``eval.noise`` (``random``: ``z ~ N(0, I)`` seeded per
episode; ``deterministic``: ``z = 0``) unless ``noise=`` overrides it.

Writes into ``out_dir`` (default ``<run dir>/eval``): ``results.json`` (every run, per task, per
group, refinement activation rate and log-variance statistics, calibration), ``results.csv`` (one
line per run and task), ``table.md`` (Table I / II-shaped summaries) and PNG plots:
``success_per_task.png``, ``success_vs_horizon.png`` (a), ``activation_vs_tau.png`` (b),
``heatmap_tau_horizon.png`` (c), ``success_vs_<K|flow_steps|replan_interval>.png`` and
``reliability.png`` (log-variance calibration, ``sureflow_rl.evaluation.calibration``). See
docs/evaluation.md and docs/policy.md.
"""
from __future__ import annotations

import csv
import itertools
import json
import logging
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import hydra
import torch
import utils  # recipes/utils.py: the script's directory is on sys.path
from omegaconf import DictConfig, OmegaConf

from sureflow_rl.modules.sampling import REFINE_METHODS
from sureflow_rl.evaluation import calibration
from sureflow_rl.training import PolicySpec, load_trained_policy

log = logging.getLogger("sureflow_rl.eval")

SWEEP_DIMS = ("perturbation", "horizon", "replan_interval", "flow_steps", "refine_steps",
              "refine_tau")


# ---------------------------------------------------------------------------- configuration
def _list(value: Any, default: Any) -> list:
    """A sweep entry: ``None`` -> ``[default]``, a scalar -> ``[scalar]``, a list as is."""
    if value is None:
        return [default]
    if OmegaConf.is_list(value):
        value = OmegaConf.to_container(value, resolve=True)
    if isinstance(value, (list, tuple)):
        if not value:
            raise utils.ConfigError("an empty sweep list (give null for the checkpoint's value).")
        return list(value)
    return [value]


def run_dir_of(checkpoint: str | Path) -> Path:
    """The training run directory of a checkpoint file / checkpoints dir / run dir, or of the
    saved policy train.py writes to ``<run dir>/policy`` (another saved policy: itself)."""
    path = Path(checkpoint)
    if path.is_file():
        path = path.parent
    if path.name == "checkpoints":
        path = path.parent
    if (path / "config.json").is_file() and (path.parent / "results.json").is_file():
        path = path.parent
    return path


def base_config(train_cfg: Mapping[str, Any], cfg: DictConfig, out_dir: Path) -> DictConfig:
    """The checkpoint's training config with the evaluation overrides of ``cfg`` applied."""
    base = OmegaConf.create(dict(train_cfg))
    if cfg.seed is not None:
        base.seed = int(cfg.seed)
    if cfg.episodes is not None:
        base.eval.episodes_per_task = int(cfg.episodes)
    if cfg.num_envs is not None:
        base.eval.num_envs = int(cfg.num_envs)
    if cfg.parallel is not None:
        base.eval.parallel = bool(cfg.parallel)
    if cfg.get("noise") is not None:  # null: the checkpoint's eval.noise
        base.eval.noise = str(cfg.noise)
    base.eval.video = bool(cfg.video)
    base.eval.compile_velocity = bool(cfg.get("compile_velocity", False))
    base.out_dir = str(out_dir)
    extra = OmegaConf.to_container(cfg.env_kwargs, resolve=True) if cfg.env_kwargs else {}
    kwargs = dict(OmegaConf.to_container(base.env.kwargs, resolve=True) or {})
    kwargs.update(extra)
    base.env.kwargs = kwargs
    if cfg.tasks is not None or cfg.group is not None:
        base.env.tasks = list(cfg.tasks) if cfg.tasks is not None else []
        base.env.group = cfg.group
    return base


# ---------------------------------------------------------------------------- the sweep
def sweep_runs(cfg: DictConfig, actor, base: DictConfig) -> list[dict[str, Any]]:
    """The list of evaluation settings (dicts with the :data:`SWEEP_DIMS`, ``refine`` and
    ``refine_method``: the refinement of a run with refinement on, ``None`` with it off)."""
    sweep = cfg.sweep
    urflow = bool(actor.config.use_urflow)
    taus = _list(sweep.refine_tau, float(actor.refine_tau))
    ks = _list(sweep.refine_steps, int(actor.refine_steps))
    methods = [str(m) for m in _list(sweep.get("refine_method"), str(actor.refine_method))]
    unknown = [m for m in methods if m not in REFINE_METHODS]
    if unknown:
        raise utils.ConfigError(
            f"sweep.refine_method: unknown {unknown}; valid: {list(REFINE_METHODS)}."
        )
    if not urflow:
        if (sweep.refine_tau is not None or sweep.refine_steps is not None
                or sweep.get("refine_method") is not None):
            raise utils.ConfigError(
                "sweep.refine_tau / sweep.refine_steps / sweep.refine_method given, but the "
                "checkpoint has no log-variance head (use_urflow=false): there is no "
                "refinement to sweep."
            )
        taus, ks = [None], [0]
    outer = itertools.product(
        _list(sweep.perturbation, base.env.kwargs.get("perturbation")),
        [int(h) for h in _list(sweep.horizon, int(base.eval.max_steps))],
        _list(sweep.replan_interval, base.eval.replan_interval),
        [int(n) for n in _list(sweep.flow_steps, int(actor.flow_steps))],
    )
    runs = []
    for pert, horizon, replan, flow in outer:
        common = dict(perturbation=pert, horizon=horizon, replan_interval=replan, flow_steps=flow)
        if urflow:
            on_ks = [int(k) for k in ks if int(k) > 0]
            for k, tau, method in itertools.product(on_ks, taus, methods):
                runs.append(dict(common, refine=True, refine_steps=k, refine_tau=float(tau),
                                 refine_method=method))
            if bool(sweep.compare_refinement) or len(on_ks) < len(ks):  # K=0 is "refinement off"
                runs.append(dict(common, refine=False, refine_steps=0, refine_tau=None,
                                 refine_method=None))
        else:
            runs.append(dict(common, refine=False, refine_steps=0, refine_tau=None,
                             refine_method=None))
    return runs


def run_one(
    actor, base: DictConfig, tasks: Sequence[str], setting: Mapping[str, Any]
) -> dict[str, Any]:
    """One evaluation (``utils.evaluate_actor``) at ``setting``; returns a results row."""
    ecfg = OmegaConf.create(OmegaConf.to_container(base, resolve=True))  # a deep copy
    ecfg.eval.max_steps = int(setting["horizon"])
    ecfg.eval.replan_interval = setting["replan_interval"]
    kwargs = dict(ecfg.env.kwargs)
    kwargs.pop("perturbation", None)
    if setting["perturbation"] is not None:  # None: the unperturbed suite
        kwargs["perturbation"] = setting["perturbation"]
    ecfg.env.kwargs = kwargs
    actor.set_sampling(flow_steps=setting["flow_steps"])
    if setting["refine"]:
        actor.set_sampling(refine_steps=setting["refine_steps"], refine_tau=setting["refine_tau"],
                           refine_method=setting.get("refine_method"))
    t0 = time.perf_counter()
    res = utils.evaluate_actor(
        actor, ecfg, tasks, refine=bool(setting["refine"]), seed=int(ecfg.seed)
    )
    row = dict(setting)
    row.update(
        success_rate=res.success_rate,
        groups=res.group_success_rates(),
        per_task={
            t: {"success_rate": r.success_rate, "successes": r.successes, "lengths": r.lengths,
                "mean_length": r.mean_length, "seeds": r.seeds}
            for t, r in res.per_task.items()
        },
        refinement=dict(res.refinement),
        activation_rate=res.refinement.get("fraction", float("nan")) if setting["refine"] else 0.0,
        episodes_per_task=int(ecfg.eval.episodes_per_task),
        seed=int(ecfg.seed),
        noise=res.noise,
        time_s=time.perf_counter() - t0,
    )
    return row


def _is_base(
    row: Mapping[str, Any], actor_base: Mapping[str, Any], train_cfg: Mapping[str, Any]
) -> bool:
    return (
        row["refine"] == (actor_base["refine_steps"] > 0)
        and (not row["refine"] or (row["refine_steps"] == actor_base["refine_steps"]
                                   and row["refine_tau"] == actor_base["refine_tau"]
                                   and row.get("refine_method", "paper")
                                   == actor_base.get("refine_method", "paper")))
        and row["flow_steps"] == actor_base["flow_steps"]
        and row["horizon"] == int(train_cfg["eval"]["max_steps"])
        and row["replan_interval"] == train_cfg["eval"].get("replan_interval")
        and row["perturbation"] == (train_cfg["env"].get("kwargs") or {}).get("perturbation")
    )


def train_time_comparison(
    rows, actor_base, train_cfg, payload, run_dir: Path, base: DictConfig, tasks
) -> dict | None:
    """The train run's final success rate next to this evaluation's at the same settings."""
    path = run_dir / "results.json"
    if not path.is_file():
        return None
    train_res = json.loads(path.read_text())
    same = (
        int(train_res.get("train_steps", -1)) == int(payload["step"])
        and int(base.seed) == int(train_cfg["seed"])
        and int(base.eval.episodes_per_task) == int(train_cfg["eval"]["episodes_per_task"])
        and base.eval.get("noise") == train_cfg["eval"].get("noise")
        and list(tasks) == list(train_res["tasks"])
    )
    match = [r for r in rows if _is_base(r, actor_base, train_cfg)]
    if not same or not match:
        return {"comparable": False, "train_success_rate": train_res.get("mean_success_rate")}
    ev = match[0]["success_rate"]
    tr = train_res["mean_success_rate"]
    # the log-variance statistics accumulate over every chunk sampled in the rollouts: they agree
    # only when weights, normalization and observations are identical (a check even at SR 0)
    s_tr = (train_res.get("refinement") or {}).get("logvar_mean")
    s_ev = match[0]["refinement"].get("logvar_mean")
    s_match = (None if s_tr is None or s_ev is None
               else bool(abs(s_tr - s_ev) <= 1e-9 * max(1.0, abs(s_tr))))
    return {"comparable": True, "train_success_rate": tr, "eval_success_rate": ev,
            "match": tr == ev, "logvar_mean_match": s_match, "train_results": str(path)}


# ---------------------------------------------------------------------------- outputs
def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return "nan" if math.isnan(x) else f"{x:.{digits}f}"
    return str(x)


def _clean(obj: Any) -> Any:
    if isinstance(obj, float) and math.isnan(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def _label(row: Mapping[str, Any]) -> str:
    ref = (f"URFlow K={row['refine_steps']} tau={row['refine_tau']}" if row["refine"]
           else "no refinement")
    if row["refine"] and row.get("refine_method", "paper") != "paper":
        ref += f" ({row['refine_method']})"
    parts = [ref, f"N={row['flow_steps']}", f"H={row['horizon']}"]
    if row["replan_interval"] is not None:
        parts.append(f"replan={row['replan_interval']}")
    if row["perturbation"] is not None:
        parts.append(f"pert={row['perturbation']}")
    return ", ".join(parts)


def format_tables(results: Mapping[str, Any]) -> str:
    rows = results["runs"]
    first = rows[results.get("primary_run", 0)]
    groups = sorted({g for r in rows for g in r["groups"]})
    head = ["perturbation", "horizon", "replan", "N", "K", "tau", "refine", "method", "SR",
            *[f"SR[{g}]" for g in groups], "activation", "s_mean"]
    lines = ["## All runs", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["perturbation"], r["horizon"], r["replan_interval"], r["flow_steps"],
                 r["refine_steps"], r["refine_tau"], "on" if r["refine"] else "off",
                 r.get("refine_method"), r["success_rate"],
                 *[r["groups"].get(g) for g in groups],
                 r["activation_rate"], r["refinement"].get("logvar_mean")]
        lines.append("| " + " | ".join(_fmt(c) for c in cells) + " |")
    # Table I shape: per task (and group) of the primary run, refinement on / off
    off = next((r for r in rows
                if not r["refine"] and all(r[d] == first[d] for d in SWEEP_DIMS[:4])), None)
    lines += ["", f"## Per task ({_label(first)})", "",
              "| task | SR | SR (no refinement) |", "|---|---|---|"]
    for t, v in first["per_task"].items():
        lines.append(
            f"| {t} | {_fmt(v['success_rate'])} | "
            f"{_fmt(off['per_task'][t]['success_rate']) if off and off is not first else '-'} |"
        )
    for g, v in first["groups"].items():
        lines.append(f"| [{g}] | {_fmt(v)} | "
                     f"{_fmt(off['groups'].get(g)) if off and off is not first else '-'} |")
    lines.append(f"| **mean** | {_fmt(first['success_rate'])} | "
                 f"{_fmt(off['success_rate']) if off and off is not first else '-'} |")
    perts = list(dict.fromkeys(r["perturbation"] for r in rows))
    if len(perts) > 1:  # Table II shape: perturbation x task, at the first sampler setting
        tasks = list(first["per_task"])
        lines += ["", "## Perturbations (refinement on / off)", "",
                  "| perturbation | " + " | ".join(tasks) + " | mean | mean (no refinement) |",
                  "|" + "---|" * (len(tasks) + 3)]
        same = ("horizon", "replan_interval", "flow_steps")
        for p in perts:
            on = next(r for r in rows if r["perturbation"] == p
                      and all(r[d] == first[d]
                              for d in (*same, "refine", "refine_steps", "refine_tau"))
                      and r.get("refine_method") == first.get("refine_method"))
            no = next((r for r in rows if r["perturbation"] == p and not r["refine"]
                       and all(r[d] == first[d] for d in same)), None)
            lines.append(f"| {p if p is not None else 'none'} | "
                         + " | ".join(_fmt(on["per_task"][t]["success_rate"]) for t in tasks)
                         + f" | {_fmt(on['success_rate'])} | "
                         f"{_fmt(no['success_rate']) if no and first['refine'] else '-'} |")
    cal = results.get("calibration")
    if cal:
        lines += ["", "## Log-variance calibration (held-out chunks)", "",
                  "| NLL | NLL (constant var) | Spearman | cover 1σ (0.683) | cover 2σ (0.954) "
                  "| E[r²]/E[exp s] | in training data |",
                  "|---|---|---|---|---|---|---|",
                  f"| {_fmt(cal['nll'])} | {_fmt(cal['nll_constant'])} | {_fmt(cal['spearman'])} | "
                  f"{_fmt(cal['coverage_1sigma'])} | {_fmt(cal['coverage_2sigma'])} | "
                  f"{_fmt(cal['variance_ratio'])} | "
                  f"{cal['in_training_data']} |"]
    comp = results.get("train_time_comparison")
    if comp and comp.get("comparable"):
        lines += ["", f"Train-time final evaluation: SR {_fmt(comp['train_success_rate'])}; "
                  f"this evaluation at the same settings: {_fmt(comp['eval_success_rate'])} "
                  f"(match: {comp['match']})."]
    return "\n".join(lines) + "\n"


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    cols = ["perturbation", "horizon", "replan_interval", "flow_steps", "refine_steps",
            "refine_tau", "refine"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*cols, "refine_method", "task", "success_rate", "episodes", "mean_length",
                    "activation_rate", "logvar_mean"])
        for r in rows:
            base = [*(r[c] for c in cols), r.get("refine_method")]
            extra = [_fmt(r["activation_rate"], 4), _fmt(r["refinement"].get("logvar_mean"), 4)]
            for t, v in r["per_task"].items():
                w.writerow([*base, t, _fmt(v["success_rate"], 4), len(v["successes"]),
                            _fmt(v["mean_length"], 1), *extra])
            for g, v in r["groups"].items():
                w.writerow([*base, f"[{g}]", _fmt(v, 4), "", "", *extra])
            w.writerow([*base, "mean", _fmt(r["success_rate"], 4), r["episodes_per_task"], "",
                        *extra])


def _select(rows, **fixed):
    return [r for r in rows if all(r[k] == v for k, v in fixed.items())]


def make_plots(out_dir: Path, results: Mapping[str, Any]) -> list[str]:
    """The PNG figures; returns their file names (degenerate 1-point plots are skipped)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = results["runs"]
    written: list[str] = []
    first = rows[results.get("primary_run", 0)]
    # the curves are of one refinement method: the primary run's (or the first one swept)
    method = first.get("refine_method") or next(
        (r.get("refine_method") for r in rows if r["refine"]), None)
    rows = [r for r in rows if not r["refine"] or r.get("refine_method") == method]
    pert, replan, flow = first["perturbation"], first["replan_interval"], first["flow_steps"]
    on_rows = [r for r in rows if r["refine"]]
    k0 = (first["refine_steps"] if first["refine"]
          else (on_rows[0]["refine_steps"] if on_rows else 0))
    taus = sorted({r["refine_tau"] for r in on_rows})
    horizons = sorted({r["horizon"] for r in rows})
    fixed = dict(perturbation=pert, replan_interval=replan, flow_steps=flow)
    note = (f"N={flow}, K={k0}" + (f", replan={replan}" if replan is not None else "")
            + (f", {pert}" if pert else ""))

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out_dir / name, dpi=120)
        plt.close(fig)
        written.append(name)

    # per-task bars of the first setting, refinement on / off
    names = list(first["per_task"])
    off = _select(rows, refine=False, horizon=first["horizon"], **fixed)
    fig, ax = plt.subplots(figsize=(max(5, 1.1 * len(names) + 2), 3.5))
    x = range(len(names))
    ax.bar([i - 0.2 for i in x], [first["per_task"][n]["success_rate"] for n in names], 0.4,
           label=_label(first))
    if off and first["refine"]:
        ax.bar([i + 0.2 for i in x], [off[0]["per_task"][n]["success_rate"] for n in names], 0.4,
               label="no refinement")
    ax.set_xticks(list(x), names, rotation=30, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.legend(fontsize=7)
    save(fig, "success_per_task.png")
    if len(horizons) > 1:  # (a) success vs horizon, with / without refinement
        fig, ax = plt.subplots(figsize=(5.5, 3.8))
        for tau in taus:
            sel = sorted(_select(rows, refine=True, refine_steps=k0, refine_tau=tau, **fixed),
                         key=lambda r: r["horizon"])
            ax.plot([r["horizon"] for r in sel], [r["success_rate"] for r in sel], "o-",
                    label=f"URFlow tau={tau}")
        sel = sorted(_select(rows, refine=False, **fixed), key=lambda r: r["horizon"])
        if sel:
            ax.plot([r["horizon"] for r in sel], [r["success_rate"] for r in sel], "s--", color="k",
                    label="no refinement")
        ax.set_xlabel("rollout horizon (max episode steps)")
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"success vs horizon ({note})", fontsize=9)
        ax.legend(fontsize=8)
        save(fig, "success_vs_horizon.png")
    if len(taus) > 1:  # (b) activation rate vs tau, per horizon
        fig, ax = plt.subplots(figsize=(5.5, 3.8))
        for h in horizons:
            sel = sorted(_select(rows, refine=True, refine_steps=k0, horizon=h, **fixed),
                         key=lambda r: r["refine_tau"])
            ax.plot([r["refine_tau"] for r in sel], [r["activation_rate"] for r in sel], "o-",
                    label=f"horizon {h}")
        ax.set_xlabel("tau (log-variance threshold)")
        ax.set_ylabel("refinement activation rate\n(fraction of chunk entries refined)")
        ax.set_title(f"activation vs tau ({note})", fontsize=9)
        ax.legend(fontsize=8)
        save(fig, "activation_vs_tau.png")
    if taus and (len(taus) > 1 or len(horizons) > 1):  # (c) heatmap tau x horizon
        grid = torch.full((len(taus), len(horizons)), float("nan"))
        for i, tau in enumerate(taus):
            for j, h in enumerate(horizons):
                sel = _select(rows, refine=True, refine_steps=k0, refine_tau=tau, horizon=h,
                              **fixed)
                if sel:
                    grid[i, j] = sel[0]["success_rate"]
        fig, ax = plt.subplots(figsize=(1.2 * len(horizons) + 2.5, 0.7 * len(taus) + 2))
        im = ax.imshow(grid.numpy(), vmin=0, vmax=1, cmap="viridis", aspect="auto", origin="lower")
        for i in range(len(taus)):
            for j in range(len(horizons)):
                v = float(grid[i, j])
                ax.text(j, i, "-" if math.isnan(v) else f"{v:.2f}", ha="center", va="center",
                        color="w" if v < 0.6 else "k", fontsize=9)
        ax.set_xticks(range(len(horizons)), horizons)
        ax.set_yticks(range(len(taus)), taus)
        ax.set_xlabel("horizon (max episode steps)")
        ax.set_ylabel("tau")
        ax.set_title(f"success rate ({note})", fontsize=9)
        fig.colorbar(im, ax=ax)
        save(fig, "heatmap_tau_horizon.png")
    for dim, label in (("refine_steps", "K (refinement iterations)"),
                       ("flow_steps", "N (Euler steps)"),
                       ("replan_interval", "replan interval")):
        values = list(dict.fromkeys(r[dim] for r in rows if r["refine"] == first["refine"]))
        if len(values) < 2:
            continue
        keep = {k: v for k, v in dict(fixed, horizon=first["horizon"],
                                      refine_tau=first["refine_tau"],
                                      refine_steps=first["refine_steps"]).items() if k != dim}
        sel = [r for r in _select(rows, refine=first["refine"], **keep)]
        fig, ax = plt.subplots(figsize=(5, 3.5))
        xs = [str(r[dim]) for r in sel]
        ax.plot(xs, [r["success_rate"] for r in sel], "o-")
        ax.set_xlabel(label)
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.02, 1.02)
        save(fig, f"success_vs_{dim}.png")
    return written


def write_outputs(out_dir: Path, results: dict[str, Any]) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    results["plots"] = make_plots(out_dir, results)
    cal = results.get("calibration")
    if cal:
        calibration.plot_reliability(cal, out_dir / "reliability.png")
        results["plots"].append("reliability.png")
    (out_dir / "results.json").write_text(json.dumps(_clean(results), indent=2))
    write_csv(out_dir / "results.csv", results["runs"])
    (out_dir / "table.md").write_text(format_tables(results))


# ---------------------------------------------------------------------------- entry point
def run_calibration(cfg: DictConfig, actor, payload: Mapping[str, Any]) -> dict[str, Any]:
    from sureflow_rl.data import DemonstrationDataset

    train_cfg = OmegaConf.create(payload["config"])
    train_dir = train_cfg.dataset.dir
    directory = cfg.calibration.dataset_dir
    if directory is None and train_cfg.dataset.source == "scripted":
        # the training demonstrations, read back from the per-task cache (dataset.dir is its root)
        dataset = utils.make_dataset(train_cfg, utils.resolve_tasks(train_cfg))
        in_training = True
    else:
        directory = directory or train_dir
        if not Path(directory).is_dir():
            raise FileNotFoundError(
                f"calibration: dataset directory {directory!r} does not exist (set "
                "calibration.dataset_dir=... or calibration.enabled=false)."
            )
        dataset = DemonstrationDataset.load(directory)
        in_training = (train_dir is not None
                       and Path(directory).resolve() == Path(train_dir).resolve())
    spec = PolicySpec.from_dict(payload["policy_spec"])
    keys = [*spec.image_keys.values(), spec.state_key]
    c = cfg.calibration
    metrics = calibration.evaluate_calibration(
        actor, dataset, keys, holdout_episodes=int(c.holdout_episodes),
        num_samples=int(c.num_samples), draws=int(c.draws), seed=int(c.seed), num_bins=int(c.bins),
    )
    # train.py trains on every episode of its dataset: the "held-out" tail of that dataset was seen
    metrics["in_training_data"] = in_training
    return metrics


def evaluate_checkpoint(cfg: DictConfig) -> dict[str, Any]:
    """Loads ``cfg.checkpoint``, runs the sweep (+ calibration), writes and returns the results."""
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    device = utils.resolve_device(cfg.device)
    actor, payload = load_trained_policy(
        cfg.checkpoint, use_ema=bool(cfg.use_ema), device=device,
        task_encoder=str(cfg.task_encoder),
    )
    run_dir = run_dir_of(cfg.checkpoint)
    out_dir = Path(cfg.out_dir) if cfg.out_dir else run_dir / "eval"
    train_cfg = payload["config"]
    base = base_config(train_cfg, cfg, out_dir)
    tasks = utils.resolve_tasks(base)
    actor_base = {"flow_steps": actor.flow_steps, "refine_steps": actor.refine_steps,
                  "refine_tau": actor.refine_tau, "refine_method": actor.refine_method}
    runs = sweep_runs(cfg, actor, base)
    log.info("checkpoint %s (step %d): %d evaluation runs x %d tasks x %d episodes",
             payload.get("_path"), payload["step"], len(runs), len(tasks),
             base.eval.episodes_per_task)
    rows = []
    t0 = time.perf_counter()
    for i, setting in enumerate(runs):
        row = run_one(actor, base, tasks, setting)
        rows.append(row)
        print(f"[{i + 1}/{len(runs)}] {_label(row)}: SR {row['success_rate']:.3f} "
              f"(activation {row['activation_rate']:.3f}, {row['time_s']:.0f} s)", flush=True)
    actor.set_sampling(**actor_base)
    results: dict[str, Any] = {
        "checkpoint": str(payload.get("_path", cfg.checkpoint)),
        "step": int(payload["step"]),
        "use_ema": bool(cfg.use_ema),
        "tasks": tasks,
        "simulator": base.env.simulator,
        "seed": int(base.seed),
        "episodes_per_task": int(base.eval.episodes_per_task),
        "noise": base.eval.get("noise"),
        "sampler_defaults": actor_base,
        "sweep": OmegaConf.to_container(cfg.sweep, resolve=True),
        "runs": rows,
        "eval_time_s": time.perf_counter() - t0,
    }
    primary = [i for i, r in enumerate(rows) if _is_base(r, actor_base, train_cfg)]
    results["primary_run"] = primary[0] if primary else 0
    results["train_time_comparison"] = train_time_comparison(
        rows, actor_base, train_cfg, payload, run_dir, base, tasks
    )
    if cfg.calibration.enabled and actor.config.use_urflow:
        results["calibration"] = run_calibration(cfg, actor, payload)
    write_outputs(out_dir, results)
    results["out_dir"] = str(out_dir)
    return results


@hydra.main(config_path=".", config_name="eval", version_base="1.3")
def main(cfg: DictConfig) -> None:
    results = evaluate_checkpoint(cfg)
    print(format_tables(results))
    print(f"results in {results['out_dir']}")


if __name__ == "__main__":
    # A utils.ConfigError is reported by hydra as one "Error executing job" message (exit code 1).
    main()

"""SUREFlow ablations in one command.

Paper Table III (FCM / MGAD / URFlow) and Table IV (lambda_u, K)::

    python recipes/ablations.py      # the full study on the CPU main-job config
    python recipes/ablations.py out_dir=outputs/abl_mw \
        'train_overrides=["env.tasks=[reach-v3]","train.steps=500"]'
    python recipes/ablations.py \
        "train_overrides=['env.tasks=[reach-v3]', 'train.steps=3', \
                          'model.preset=tiny', 'env.image_size=32']" \
        'variants=[full,fcm]' 'lambda_u=[]' 'refine_steps=[2]' out_dir=/tmp/abl   # smoke test

Every training run is the main job's ``Trainer`` (in process) on the training config
``train_config_name`` (default ``config``, i.e. recipes/config.yaml) composed with
``train_overrides`` and the run's own overrides, into ``<out_dir>/<run>/`` -- a normal run
directory (checkpoints, results.json, plots) that ``recipes/eval.py checkpoint=<out_dir>/<run>``
can evaluate further. Runs:

- Table III: ``variants`` among ``fcm, mgad, urflow, fcm_mgad, mgad_urflow, fcm_urflow, full``
  (+ ``baseline``): ``model.overrides.use_fcm / use_mgad / use_urflow``.
- Table IV, lambda_u: the full model with ``loss.lambda_u=<value>`` (the training config's own value
  is the ``full`` run itself).
- Table IV, K: evaluation only -- the full model's EMA weights with ``refine_steps=K`` on the same
  seeds (the full model's own K is its train-time number).

Writes ``<out_dir>/ablations.json`` and ``<out_dir>/ablations.md`` (SR with refinement, SR without
refinement where the model has a log-variance head, parameter counts). ``reuse=true`` skips a run
whose directory already holds ``ablation_run.json`` with the same training config (resume a long
study).
"""
from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import hydra
import utils  # recipes/utils.py: the script's directory is on sys.path
from omegaconf import DictConfig, OmegaConf

from sureflow_rl.training import load_trained_policy

log = logging.getLogger("sureflow_rl.ablations")

#: Table III rows: name -> (use_fcm, use_mgad, use_urflow), in the paper's order.
VARIANTS: dict[str, tuple[bool, bool, bool]] = {
    "baseline": (False, False, False),
    "fcm": (True, False, False),
    "mgad": (False, True, False),
    "urflow": (False, False, True),
    "fcm_mgad": (True, True, False),
    "mgad_urflow": (False, True, True),
    "fcm_urflow": (True, False, True),
    "full": (True, True, True),
}
LABELS = {
    "baseline": "baseline", "fcm": "+FCM", "mgad": "+MGAD", "urflow": "+URFlow",
    "fcm_mgad": "+FCM+MGAD", "mgad_urflow": "+MGAD+URFlow", "fcm_urflow": "+FCM+URFlow",
    "full": "SUREFlow (full)",
}


def compose_train_config(name: str, overrides: Sequence[str]) -> DictConfig:
    """The training config ``name`` composed with ``overrides`` (inside the running hydra app)."""
    from hydra import compose

    return compose(config_name=name, overrides=list(overrides))


def variant_overrides(name: str) -> list[str]:
    if name not in VARIANTS:
        raise utils.ConfigError(f"variants: unknown variant {name!r}; valid: {list(VARIANTS)}.")
    fcm, mgad, urflow = VARIANTS[name]
    out = [
        f"++model.overrides.use_fcm={str(fcm).lower()}",
        f"++model.overrides.use_mgad={str(mgad).lower()}",
        f"++model.overrides.use_urflow={str(urflow).lower()}",
    ]
    if not urflow:  # no log-variance head: "refinement off" would evaluate the same policy twice
        out.append("eval.compare_refinement=false")
    return out


def count_parameters(actor) -> int:
    return int(sum(p.numel() for p in actor.parameters()))


def train_run(name: str, train_cfg: DictConfig, out_dir: Path, reuse: bool) -> dict[str, Any]:
    """Trains + evaluates one run with the main job's Trainer (``utils.make_trainer``), or
    reuses a finished one."""
    run_dir = out_dir / name
    cfg = train_cfg.copy()
    cfg.out_dir = str(run_dir)
    cfg_dict = OmegaConf.to_container(cfg, resolve=True)
    marker = run_dir / "ablation_run.json"
    previous = utils.finished_run(marker, cfg_dict) if reuse else None
    if previous is not None:
        log.info("ablation %s: reusing %s", name, run_dir)
        return previous
    trainer, results, train_time = utils.train_and_evaluate(cfg)
    entry = {
        "name": name,
        "run_dir": str(run_dir),
        "config": cfg_dict,
        "use_fcm": trainer.actor.config.use_fcm,
        "use_mgad": trainer.actor.config.use_mgad,
        "use_urflow": trainer.actor.config.use_urflow,
        "lambda_u": float(cfg.loss.lambda_u),
        "refine_steps": int(trainer.actor.refine_steps),
        "params": count_parameters(trainer.actor),
        "success_rate": results["mean_success_rate"],
        "success_rate_no_refine": results.get("mean_success_rate_no_refine"),
        "per_task": {t: r["success_rate"] for t, r in results["tasks"].items()},
        "groups": results["groups"],
        "refinement": results["refinement"],
        "train_time_s": train_time,
    }
    marker.write_text(json.dumps(entry, indent=2))
    return entry


def eval_refine_steps(full: Mapping[str, Any], ks: Sequence[int]) -> list[dict[str, Any]]:
    """Table IV K rows: the full model evaluated with K refinement iterations (same seeds)."""
    actor, payload = load_trained_policy(full["run_dir"])
    cfg = OmegaConf.create(payload["config"])
    tasks = utils.resolve_tasks(cfg)
    rows = []
    for k in ks:
        if int(k) == int(full["refine_steps"]):
            rows.append(dict(full, name=f"K={k}", refine_steps=int(k)))
            continue
        actor.set_sampling(refine_steps=int(k))
        res = utils.evaluate_actor(actor, cfg, tasks, refine=True, seed=int(cfg.seed))
        rows.append(dict(full, name=f"K={k}", refine_steps=int(k), success_rate=res.success_rate,
                         success_rate_no_refine=full["success_rate_no_refine"],
                         per_task=res.success_rates, groups=res.group_success_rates(),
                         refinement=res.refinement))
    return rows


def _f(x: Any) -> str:
    return "-" if x is None else (f"{x:.3f}" if isinstance(x, float) else str(x))


def format_markdown(table: Mapping[str, Any]) -> str:
    tick = {True: "✓", False: ""}
    lines = ["## Table III: components", "",
             "| variant | FCM | MGAD | URFlow | params | SR | SR (no refinement) |",
             "|---|---|---|---|---|---|---|"]
    for r in table["components"]:
        lines.append(f"| {LABELS.get(r['name'], r['name'])} | {tick[r['use_fcm']]} | "
                     f"{tick[r['use_mgad']]} | {tick[r['use_urflow']]} | {r['params']:,} | "
                     f"{_f(r['success_rate'])} | {_f(r['success_rate_no_refine'])} |")
    if table["lambda_u"]:
        lines += ["", "## Table IV: uncertainty weight lambda_u (full model)", "",
                  "| lambda_u | params | SR | SR (no refinement) | activation |",
                  "|---|---|---|---|---|"]
        for r in table["lambda_u"]:
            lines.append(f"| {r['lambda_u']:g} | {r['params']:,} | {_f(r['success_rate'])} | "
                         f"{_f(r['success_rate_no_refine'])} | "
                         f"{_f(r['refinement'].get('fraction'))} |")
    if table["refine_steps"]:
        lines += ["", "## Table IV: refinement iterations K (full model, evaluation only)", "",
                  "| K | params | SR | activation |", "|---|---|---|---|"]
        for r in table["refine_steps"]:
            lines.append(f"| {r['refine_steps']} | {r['params']:,} | {_f(r['success_rate'])} | "
                         f"{_f(r['refinement'].get('fraction'))} |")
    lines += ["", f"tasks: {', '.join(table['tasks'])}; {table['episodes_per_task']} episodes "
              f"per task, {table['train_steps']} training steps, seed {table['seed']}."]
    return "\n".join(lines) + "\n"


def run_ablations(cfg: DictConfig) -> dict[str, Any]:
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    base_overrides = list(cfg.train_overrides or [])
    variants = list(cfg.variants or [])
    lambdas = [float(x) for x in (cfg.lambda_u or [])]
    ks = [int(k) for k in (cfg.refine_steps or [])]
    for name in variants:
        variant_overrides(name)  # validate before training anything
    base = compose_train_config(cfg.train_config_name, base_overrides + variant_overrides("full"))
    default_lambda = float(base.loss.lambda_u)
    need_full = "full" in variants or bool(ks) or default_lambda in lambdas
    runs: dict[str, dict[str, Any]] = {}
    order = [v for v in variants if v != "full"] + (["full"] if need_full else [])
    for name in order:
        tcfg = compose_train_config(cfg.train_config_name, base_overrides + variant_overrides(name))
        print(f"== ablation {name}", flush=True)
        runs[name] = train_run(name, tcfg, out_dir, bool(cfg.reuse))
    lambda_rows = []
    for lam in lambdas:
        if lam == default_lambda:
            lambda_rows.append(runs["full"])
            continue
        name = f"full_lambda_u_{lam:g}"
        tcfg = compose_train_config(
            cfg.train_config_name,
            base_overrides + variant_overrides("full") + [f"loss.lambda_u={lam}"],
        )
        print(f"== ablation {name}", flush=True)
        lambda_rows.append(train_run(name, tcfg, out_dir, bool(cfg.reuse)))
    k_rows = eval_refine_steps(runs["full"], ks) if ks else []
    table = {
        "components": [runs[v] for v in variants],
        "lambda_u": lambda_rows,
        "refine_steps": k_rows,
        "tasks": utils.resolve_tasks(base),
        "episodes_per_task": int(base.eval.episodes_per_task),
        "train_steps": int(base.train.steps),
        "seed": int(base.seed),
        "train_config_name": cfg.train_config_name,
        "train_overrides": base_overrides,
    }
    (out_dir / "ablations.json").write_text(json.dumps(table, indent=2, default=float))
    (out_dir / "ablations.md").write_text(format_markdown(table))
    return table


@hydra.main(config_path=".", config_name="ablations", version_base="1.3")
def main(cfg: DictConfig) -> None:
    table = run_ablations(cfg)
    print(format_markdown(table))
    print(f"results in {cfg.out_dir}/ablations.md")


if __name__ == "__main__":
    # A utils.ConfigError is reported by hydra as one "Error executing job" message (exit code 1).
    main()

"""recipes/eval.py and recipes/ablations.py run as scripts on a tiny trained run (the ``slow``
tier; eval.py's config errors through its ``main`` in this process), eval.py's table writers,
and the paper configs (recipes/configs/)."""
from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import compose_recipe, import_recipe, run_recipe
from tensordict import TensorDict

from sureflow_rl.data import DemonstrationWriter

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"

TASK = "reach-v3"


def _write_state_dataset(path: Path, steps: int = 14, episodes: int = 3) -> Path:
    """A synthetic state-only reach-v3 dataset (no collection: keeps the test fast)."""
    from sureflow_rl.envs import METAWORLD_INSTRUCTIONS

    g = torch.Generator().manual_seed(0)
    with DemonstrationWriter(path, {"simulator": "metaworld", "tasks": [TASK],
                                    "instructions": {TASK: METAWORLD_INSTRUCTIONS[TASK]}}) as w:
        for _ in range(episodes):
            ep = TensorDict({
                "observation": {"env_obs": torch.randn(steps, 39, generator=g),
                                "state": torch.randn(steps, 4, generator=g)},
                "action": torch.rand(steps, 4, generator=g) * 2 - 1,
            }, batch_size=[steps])
            w.add_episode(ep, task=TASK)
    return path


def _train_overrides(tmp: Path) -> list[str]:
    return [
        "state_only=true", "dataset.source=dir", f"dataset.dir={tmp / 'demos'}",
        f"env.tasks=[{TASK}]", "model.preset=tiny", "train.steps=3", "train.batch_size=4",
        "train.num_threads=1", "train.log_every=1",
        "optim.warmup_steps=1", "logger.backend=", "eval.episodes_per_task=2", "eval.max_steps=8",
        "eval.parallel=false", "eval.num_envs=2", "eval.compare_refinement=false",
    ]


def _script(name: str, *overrides: str) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(RECIPES / name), *overrides], cwd=ROOT,
                          env=dict(os.environ, MUJOCO_GL="egl"), capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny trained and evaluated run: (tmp dir, run dir, its results.json)."""
    tmp = tmp_path_factory.mktemp("evalrecipe")
    _write_state_dataset(tmp / "demos")
    _script("train.py", *_train_overrides(tmp), f"out_dir={tmp / 'run'}")
    return tmp, tmp / "run", json.loads((tmp / "run" / "results.json").read_text())


def _evaluate(checkpoint: Path, out: Path, *overrides: str) -> dict:
    _script("eval.py", f"checkpoint={checkpoint}", f"out_dir={out}", "num_threads=1", *overrides)
    return json.loads((out / "results.json").read_text())


def _base_run(res: dict) -> dict:
    """The run at the checkpoint's own settings (refinement on, tau 0.9, horizon 8)."""
    base = [r for r in res["runs"] if r["refine"] and r["refine_tau"] == 0.9 and r["horizon"] == 8]
    assert len(base) == 1
    return base[0]


def _assert_same_episodes(row: dict, train_results: dict) -> None:
    train = train_results["episodes"]["refine"][TASK]
    for key in ("successes", "lengths", "seeds"):
        assert row["per_task"][TASK][key] == train[key], key


@pytest.mark.slow  # the `trained` run: recipes/train.py as a script
def test_eval_run_dir_reproduces_the_train_time_evaluation(trained):
    tmp, run_dir, train_results = trained
    out = tmp / "eval"
    res = _evaluate(run_dir, out, "calibration.num_samples=16", "calibration.draws=2",
                    "sweep.refine_tau=[0.0,0.9]", "sweep.horizon=[4,8]")
    # 2 tau x 2 horizons + refinement off per horizon
    assert len(res["runs"]) == 6
    base = _base_run(res)
    _assert_same_episodes(base, train_results)
    assert base["success_rate"] == train_results["mean_success_rate"]
    # the log-variance statistics accumulate over every chunk sampled in the rollouts: equal only
    # when the weights, normalization and observations are bit-identical
    assert base["refinement"]["logvar_mean"] == pytest.approx(
        train_results["refinement"]["logvar_mean"], rel=0, abs=1e-12
    )
    comp = res["train_time_comparison"]
    assert comp["comparable"] and comp["match"] and comp["logvar_mean_match"]
    # the initial noise setting (config.yaml: eval.noise=random) is recorded everywhere
    assert res["noise"] == base["noise"] == train_results["noise"] == "random"
    # tau is a threshold on the log-variance: a lower tau refines at least as many entries
    acts = {(r["refine_tau"], r["horizon"]): r["activation_rate"]
            for r in res["runs"] if r["refine"]}
    assert acts[(0.0, 8)] >= acts[(0.9, 8)]
    for name in ("results.json", "results.csv", "table.md", "success_vs_horizon.png",
                 "activation_vs_tau.png", "heatmap_tau_horizon.png", "reliability.png"):
        assert (out / name).is_file(), name
    assert res["calibration"]["in_training_data"] is True
    assert 0 <= res["calibration"]["coverage_1sigma"] <= 1


@pytest.mark.slow  # the `trained` run: recipes/train.py as a script
@pytest.mark.parametrize("which", ["policy", "checkpoint"])
def test_eval_accepts_a_saved_policy_or_a_checkpoint(trained, which):
    """The saved policy train.py writes and its final checkpoint evaluate like the run."""
    tmp, run_dir, train_results = trained
    path = (run_dir / "policy" if which == "policy"
            else sorted((run_dir / "checkpoints").glob("ckpt_*.pt"))[-1])
    res = _evaluate(path, tmp / f"eval_{which}", "calibration.enabled=false",
                    "sweep.compare_refinement=false")
    assert len(res["runs"]) == 1 and res["step"] == 3
    _assert_same_episodes(res["runs"][0], train_results)
    assert res["train_time_comparison"]["match"]


@pytest.mark.slow  # the `trained` run: recipes/train.py as a script
def test_eval_noise_override(trained):
    tmp, run_dir, _ = trained
    res = _evaluate(run_dir, tmp / "eval_det", "noise=deterministic", "calibration.enabled=false",
                    "sweep.compare_refinement=false")
    assert res["noise"] == res["runs"][0]["noise"] == "deterministic"


@pytest.mark.slow  # the `trained` run: recipes/train.py as a script
def test_eval_noise_is_validated(trained):
    tmp, run_dir, _ = trained
    with pytest.raises(ValueError, match=re.escape("eval.noise='zero'")):
        run_recipe("eval", [f"checkpoint={run_dir}", f"out_dir={tmp / 'e'}", "noise=zero"])


@pytest.mark.slow  # the `trained` run: recipes/train.py as a script
def test_checkpoint_without_a_noise_setting_is_explained(trained):
    """A checkpoint whose config has no eval.noise was evaluated with z = 0: the error says so."""
    tmp, run_dir, _ = trained
    ckpt = sorted((run_dir / "checkpoints").glob("ckpt_*.pt"))[-1]
    payload = torch.load(ckpt, weights_only=True)
    del payload["config"]["eval"]["noise"]
    old = tmp / "old" / "checkpoints"
    old.mkdir(parents=True)
    torch.save(payload, old / ckpt.name)
    with pytest.raises(ValueError, match="noise=deterministic"):
        run_recipe("eval", [f"checkpoint={old.parent}", f"out_dir={tmp / 'e_old'}"])


@pytest.mark.slow  # the `trained` run: recipes/train.py as a script
def test_ablations_smoke(trained):
    tmp, _, _ = trained
    out = tmp / "abl"
    quoted = ",".join(f'"{o}"' for o in _train_overrides(tmp) + ["train.steps=2"])
    _script("ablations.py", f"out_dir={out}", f"train_overrides=[{quoted}]",
            "variants=[fcm,full]", "lambda_u=[]", "refine_steps=[2]")
    table = json.loads((out / "ablations.json").read_text())
    assert [r["name"] for r in table["components"]] == ["fcm", "full"]
    fcm, full = table["components"]
    assert (fcm["use_fcm"], fcm["use_mgad"], fcm["use_urflow"]) == (True, False, False)
    assert (full["use_fcm"], full["use_mgad"], full["use_urflow"]) == (True, True, True)
    assert full["params"] > fcm["params"] > 0  # MGAD + the log-variance head add parameters
    assert fcm["success_rate_no_refine"] is None and full["success_rate_no_refine"] is None
    assert [r["refine_steps"] for r in table["refine_steps"]] == [2]
    assert math.isfinite(table["refine_steps"][0]["success_rate"])
    md = (out / "ablations.md").read_text()
    assert "+FCM" in md and "SUREFlow (full)" in md and "| 2 |" in md
    assert table["train_steps"] == 2
    assert (out / "full" / "checkpoints").is_dir() and (out / "full" / "policy").is_dir()


def test_paper_configs_compose():
    from sureflow_rl.envs import METAWORLD_GROUPS, list_tasks
    from sureflow_rl.envs.libero import LIBERO_MAX_EPISODE_STEPS, LIBERO_PRO_PERTURBATIONS
    from sureflow_rl.modules import SUREFlowConfig

    mw = compose_recipe("configs/metaworld_dp3", ["env.group=hard"])
    assert list(list_tasks(mw.env.simulator, group=mw.env.group)) == list(
        METAWORLD_GROUPS["hard"]
    )
    assert mw.dataset.demos_per_task == 10 and mw.eval.episodes_per_task == 20
    assert mw.out_dir == "outputs/metaworld_dp3_hard" and mw.train.steps == 20000
    assert mw.train.batch_size == 64  # the rest comes from config.yaml

    lib = compose_recipe("configs/libero", ["libero.suite=libero_object"])
    assert lib.env.simulator == "libero" and lib.dataset.source == "hdf5"
    assert (lib.optim.lr, lib.optim.weight_decay, lib.train.batch_size) == (1e-4, 0.05, 256)
    assert lib.env.max_episode_steps == LIBERO_MAX_EPISODE_STEPS["libero_object"]
    assert lib.env.kwargs.suite == "libero_object" and len(lib.env.tasks) == 10
    assert lib.env.tasks[0] == "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
    net = SUREFlowConfig.preset(lib.model.preset, **lib.model.overrides)
    sampler = (net.chunk, net.flow_steps, net.refine_tau, net.refine_steps, net.d_model)
    assert sampler == (10, 70, 0.9, 3, 256)
    for suite in ("libero_spatial", "libero_goal", "libero_10"):
        assert len(compose_recipe("configs/libero", [f"libero.suite={suite}"]).env.tasks) == 10

    pro = compose_recipe("configs/libero_pro_eval", ["checkpoint=/x"])
    assert list(pro.sweep.perturbation) == [None, *LIBERO_PRO_PERTURBATIONS]
    assert pro.episodes == 50 and pro.sweep.compare_refinement and pro.checkpoint == "/x"


# Table II shape from synthetic runs (no LIBERO here), through eval.py's own table / CSV / plot
# writers
def _table_row(pert, refine, sr):
    return {"perturbation": pert, "horizon": 220, "replan_interval": None, "flow_steps": 70,
            "refine": refine, "refine_steps": 3 if refine else 0,
            "refine_tau": 0.9 if refine else None,
            "success_rate": sr, "groups": {}, "activation_rate": 0.1 if refine else 0.0,
            "refinement": {"logvar_mean": -1.0}, "episodes_per_task": 2,
            "per_task": {t: {"success_rate": sr, "successes": [True, False], "lengths": [5, 9],
                             "mean_length": 7.0, "seeds": [1, 2]} for t in ("a", "b")}}


def test_perturbation_table_shape(tmp_path):
    eval_recipe = import_recipe("eval")
    perts = [None, "object", "position"]
    runs = [r for p, v in zip(perts, (0.9, 0.5, 0.25))
            for r in (_table_row(p, True, v), _table_row(p, False, v / 2))]
    results = {"runs": runs, "primary_run": 0}
    eval_recipe.write_csv(tmp_path / "r.csv", runs)
    md = eval_recipe.format_tables(results)
    plots = eval_recipe.make_plots(tmp_path, results)
    table = md.split("## Perturbations")[1].strip().splitlines()
    assert table[2].startswith("| perturbation | a | b | mean | mean (no refinement) |")
    assert [line.split(" | ")[0] for line in table[4:7]] == ["| none", "| object", "| position"]
    assert table[5].endswith("| 0.500 | 0.250 |")
    assert len((tmp_path / "r.csv").read_text().splitlines()) == 1 + 6 * 3
    assert plots == ["success_per_task.png"]

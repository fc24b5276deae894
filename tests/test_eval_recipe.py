"""recipes/eval.py, recipes/calibration.py, recipes/ablations.py and the paper configs
(recipes/configs/)."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from sureflow_rl.data import DemonstrationWriter

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
sys.path.insert(0, str(RECIPES))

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


def _compose(name: str, overrides: list[str]):
    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        return compose(name, overrides=overrides)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny trained run: (trainer, in-memory EMA evaluation, run dir)."""
    import train
    import utils

    tmp = tmp_path_factory.mktemp("evalrecipe")
    _write_state_dataset(tmp / "demos")
    cfg = _compose("config", _train_overrides(tmp) + [f"out_dir={tmp / 'run'}"])
    trainer = train.Trainer(cfg)
    trainer.train()
    results = trainer.evaluate(0.0)
    train.write_outputs(trainer.out_dir, results, trainer.history)
    in_memory = utils.evaluate_actor(trainer.ema.module, cfg, trainer.tasks, refine=True,
                                     seed=int(cfg.seed))
    return trainer, in_memory, tmp


def test_eval_checkpoint_reproduces_in_memory_ema(trained):
    import eval as eval_recipe
    import utils

    trainer, in_memory, tmp = trained
    run_dir = tmp / "run"
    out = tmp / "eval"
    cfg = _compose("eval", [f"checkpoint={run_dir}", f"out_dir={out}", "num_threads=1",
                            "calibration.num_samples=16", "calibration.draws=2",
                            "sweep.tau=[0.0,0.9]", "sweep.horizon=[4,8]"])
    res = eval_recipe.evaluate_checkpoint(cfg)
    base = [r for r in res["runs"] if r["refine"] and r["tau"] == 0.9 and r["horizon"] == 8]
    # 2 tau x 2 horizons + refinement off per horizon
    assert len(base) == 1 and len(res["runs"]) == 6
    base = base[0]
    mem = in_memory.per_task[TASK]
    assert base["per_task"][TASK]["successes"] == mem.successes
    assert base["per_task"][TASK]["lengths"] == mem.lengths
    assert base["per_task"][TASK]["seeds"] == mem.seeds
    assert base["success_rate"] == in_memory.success_rate
    # the log-variance statistics accumulate over every chunk sampled in the rollouts: equal only
    # when the weights, normalization and observations are bit-identical
    assert base["refinement"]["logvar_mean"] == pytest.approx(
        in_memory.refinement["logvar_mean"], rel=0, abs=1e-12
    )
    comp = res["train_time_comparison"]
    assert comp["comparable"] and comp["match"] and comp["logvar_mean_match"]
    # the initial noise setting (config.yaml: eval.noise=random) is recorded everywhere
    assert res["noise"] == base["noise"] == "random"
    assert json.loads((run_dir / "results.json").read_text())["noise"] == "random"
    # tau is a threshold on the log-variance: a lower tau refines at least as many entries
    acts = {(r["tau"], r["horizon"]): r["activation_rate"] for r in res["runs"] if r["refine"]}
    assert acts[(0.0, 8)] >= acts[(0.9, 8)]
    for name in ("results.json", "results.csv", "table.md", "success_vs_horizon.png",
                 "activation_vs_tau.png", "heatmap_tau_horizon.png", "reliability.png"):
        assert (out / name).is_file(), name
    saved = json.loads((out / "results.json").read_text())
    assert saved["calibration"]["in_training_data"] is True
    assert 0 <= saved["calibration"]["coverage_1sigma"] <= 1
    # the loaded actor is the EMA actor: identical chunks on the same batch and noise
    actor, _ = utils.load_policy(run_dir)
    batch = trainer.rb.sample()
    a = actor(batch.clone(), generator=torch.Generator().manual_seed(3))["vla_action", "chunk"]
    b = trainer.ema.module(batch.clone(), generator=torch.Generator().manual_seed(3))
    b = b["vla_action", "chunk"]
    assert torch.equal(a, b)


def test_eval_noise_option(trained):
    """eval.noise: validated by evaluate_actor, overridable in eval.py (null: the checkpoint's)."""
    import eval as eval_recipe
    import utils
    from omegaconf import OmegaConf

    trainer, _, tmp = trained
    cfg = _compose("config", _train_overrides(tmp) + ["eval.noise=zero"])
    with pytest.raises(utils.ConfigError, match="eval.noise='zero'"):
        utils.evaluate_actor(trainer.ema.module, cfg, trainer.tasks)
    OmegaConf.set_struct(cfg, False)
    cfg.eval.pop("noise")
    with pytest.raises(utils.ConfigError, match="eval.noise=None"):
        utils.evaluate_actor(trainer.ema.module, cfg, trainer.tasks)
    train_cfg = OmegaConf.to_container(trainer.cfg, resolve=True)
    for override, expected in (("noise=deterministic", "deterministic"), ("noise=null", "random")):
        ecfg = _compose("eval", ["checkpoint=/x", override])
        assert eval_recipe.base_config(train_cfg, ecfg, tmp / "e").eval.noise == expected


def test_calibration_metrics_synthetic():
    import calibration

    g = torch.Generator().manual_seed(0)
    n = 200_000
    s = torch.rand(n, generator=g) * 8 - 4
    r = torch.randn(n, generator=g) * (0.5 * s).exp()
    m = calibration.calibration_metrics(r, s, num_bins=8)
    assert m["coverage_1sigma"] == pytest.approx(0.6827, abs=0.005)
    assert m["coverage_2sigma"] == pytest.approx(0.9545, abs=0.003)
    assert m["variance_ratio"] == pytest.approx(1.0, abs=0.05)
    assert m["nll"] < m["nll_constant"] - 0.3
    # r^2 is a noisy (chi^2_1) draw around exp(s): rho < 1 even when calibrated
    assert m["spearman"] > 0.6
    for b in m["reliability"]:
        assert b["obs_sq_residual"] == pytest.approx(b["pred_variance"], rel=0.15)
    # a shuffled head: no rank information, worse than a constant variance
    shuffled = calibration.calibration_metrics(r, s[torch.randperm(n, generator=g)])
    assert abs(shuffled["spearman"]) < 0.02 and shuffled["nll"] > shuffled["nll_constant"]
    # over-estimated variance: too wide intervals
    wide = calibration.calibration_metrics(r, s + 2.0)
    assert wide["coverage_1sigma"] > 0.9 and wide["variance_ratio"] < 0.2
    # a monotone transform has Spearman exactly 1; the mask drops entries
    assert calibration.spearman(s[:1000], s[:1000].exp()) == pytest.approx(1.0)
    mask = torch.zeros(n, dtype=torch.bool)
    mask[:10] = True
    assert calibration.calibration_metrics(r, s, mask)["n"] == 10
    with pytest.raises(ValueError, match="same shape"):
        calibration.calibration_metrics(r, s[:5])


def test_spearman_matches_scipy_with_ties():
    scipy_stats = pytest.importorskip("scipy.stats")
    import calibration

    g = torch.Generator().manual_seed(1)
    x = torch.randint(0, 5, (300,), generator=g).double()
    y = x + torch.randn(300, generator=g)
    ref_ranks = scipy_stats.rankdata(x.numpy()).tolist()
    assert calibration.rankdata(x).tolist() == pytest.approx(ref_ranks)
    ref_rho = scipy_stats.spearmanr(x.numpy(), y.numpy())[0]
    assert calibration.spearman(x, y) == pytest.approx(ref_rho, abs=1e-10)


def test_ablations_smoke(trained):
    import ablations

    _, _, tmp = trained
    out = tmp / "abl"
    overrides = _train_overrides(tmp) + ["train.steps=2"]
    quoted = ",".join(f'"{o}"' for o in overrides)
    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        cfg = compose("ablations", overrides=[f"out_dir={out}", f"train_overrides=[{quoted}]",
                                              "variants=[fcm,full]", "lambda_u=[]",
                                              "refine_steps=[2]"])
        table = ablations.run_ablations(cfg)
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
    assert json.loads((out / "ablations.json").read_text())["train_steps"] == 2
    assert (out / "full" / "checkpoints").is_dir()


def test_paper_configs_compose():
    from sureflow_rl.envs import METAWORLD_GROUPS
    from sureflow_rl.envs.libero import LIBERO_MAX_EPISODE_STEPS, LIBERO_PRO_PERTURBATIONS
    from sureflow_rl.modules import SUREFlowConfig
    import utils

    mw = _compose("configs/metaworld_dp3", ["env.group=hard"])
    assert utils.resolve_tasks(mw) == list(METAWORLD_GROUPS["hard"])
    assert mw.dataset.demos_per_task == 10 and mw.eval.episodes_per_task == 20
    assert mw.out_dir == "outputs/metaworld_dp3_hard" and mw.train.steps == 20000
    assert mw.train.batch_size == 64  # the rest comes from config.yaml

    lib = _compose("configs/libero", ["libero.suite=libero_object"])
    assert lib.env.simulator == "libero" and lib.dataset.source == "hdf5"
    assert (lib.optim.lr, lib.optim.weight_decay, lib.train.batch_size) == (1e-4, 0.05, 256)
    assert lib.env.max_episode_steps == LIBERO_MAX_EPISODE_STEPS["libero_object"]
    assert lib.env.kwargs.suite == "libero_object" and len(lib.env.tasks) == 10
    assert lib.env.tasks[0] == "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
    net = SUREFlowConfig.preset(lib.model.preset, **lib.model.overrides)
    sampler = (net.chunk, net.flow_steps, net.refine_tau, net.refine_steps, net.d_model)
    assert sampler == (10, 70, 0.9, 3, 256)
    for suite in ("libero_spatial", "libero_goal", "libero_10"):
        assert len(_compose("configs/libero", [f"libero.suite={suite}"]).env.tasks) == 10

    pro = _compose("configs/libero_pro_eval", ["checkpoint=/x"])
    assert list(pro.sweep.perturbation) == [None, *LIBERO_PRO_PERTURBATIONS]
    assert pro.episodes == 50 and pro.sweep.compare_refinement and pro.checkpoint == "/x"


def test_perturbation_table_shape(tmp_path):
    """Table II shape from synthetic runs (no LIBERO here): perturbation x task, on / off."""
    import eval as eval_recipe

    def row(pert, refine, sr):
        return {"perturbation": pert, "horizon": 220, "replan_interval": None, "flow_steps": 70,
                "refine": refine, "refine_steps": 3 if refine else 0,
                "tau": 0.9 if refine else None,
                "success_rate": sr, "groups": {}, "activation_rate": 0.1 if refine else 0.0,
                "refinement": {"logvar_mean": -1.0}, "episodes_per_task": 2,
                "per_task": {t: {"success_rate": sr, "successes": [True, False], "lengths": [5, 9],
                                 "mean_length": 7.0, "seeds": [1, 2]} for t in ("a", "b")}}

    perts = [None, "object", "position"]
    runs = [r for p, v in zip(perts, (0.9, 0.5, 0.25))
            for r in (row(p, True, v), row(p, False, v / 2))]
    results = {"runs": runs, "primary_run": 0}
    md = eval_recipe.format_tables(results)
    table = md.split("## Perturbations")[1].strip().splitlines()
    assert table[2].startswith("| perturbation | a | b | mean | mean (no refinement) |")
    assert [line.split(" | ")[0] for line in table[4:7]] == ["| none", "| object", "| position"]
    assert table[5].endswith("| 0.500 | 0.250 |")
    eval_recipe.write_csv(tmp_path / "r.csv", runs)
    assert len((tmp_path / "r.csv").read_text().splitlines()) == 1 + len(runs) * 3
    assert eval_recipe.make_plots(tmp_path, results) == ["success_per_task.png"]

"""recipes/train.py: smoke run, exact resume, corrupt checkpoints, config errors."""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from _synthetic import write_synthetic_dataset  # noqa: E402

RECIPES = ROOT / "recipes"
sys.path.insert(0, str(RECIPES))


def _write_dataset(path: Path) -> Path:
    return write_synthetic_dataset(path, episodes=3)


def _cfg(tmp_path: Path, *overrides: str):
    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        return compose("config", overrides=[
            f"out_dir={tmp_path / 'run'}",
            "dataset.source=dir",
            f"dataset.dir={tmp_path / 'demos'}",
            "env.tasks=[reach-v3,push-v3]",
            "model.preset=tiny",
            "train.batch_size=4",
            "train.log_every=2",
            "train.num_threads=1",
            "optim.warmup_steps=2",
            *overrides,
        ])


@pytest.fixture
def dataset_dir(tmp_path):
    return _write_dataset(tmp_path / "demos")


def _params(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def test_resume_is_exact(tmp_path, dataset_dir):
    import train

    full = train.Trainer(
        _cfg(tmp_path, "train.steps=6", "train.ckpt_every=3", f"out_dir={tmp_path / 'a'}")
    )
    full.train()

    cfg_b = _cfg(tmp_path, "train.steps=6", "train.ckpt_every=3", f"out_dir={tmp_path / 'b'}")
    interrupted = train.Trainer(cfg_b)
    calls = {"n": 0}
    sample = interrupted.rb.sample

    def crashing_sample(*a, **k):
        calls["n"] += 1
        if calls["n"] == 5:  # crash during step 5, after the step-3 checkpoint
            raise KeyboardInterrupt
        return sample(*a, **k)

    interrupted.rb.sample = crashing_sample
    with pytest.raises(KeyboardInterrupt):
        interrupted.train()
    resumed = train.Trainer(_cfg(tmp_path, "train.steps=6", "train.ckpt_every=3",
                                 f"out_dir={tmp_path / 'b'}", "resume=true"))
    assert resumed.step == 3
    resumed.train()
    pairs = ((full.actor, resumed.actor), (full.ema, resumed.ema))
    for name, (pa, pb) in zip(("actor", "ema"), pairs):
        a, b = _params(pa), _params(pb)
        assert a.keys() == b.keys()
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-6, atol=1e-7, msg=f"{name}.{k}")
    assert int(resumed.loss.step) == int(full.loss.step) == 6


def test_corrupt_newest_checkpoint_falls_back(tmp_path, dataset_dir, caplog):
    import train

    cfg = _cfg(tmp_path, "train.steps=4", "train.ckpt_every=2")
    train.Trainer(cfg).train()
    ckpts = sorted((tmp_path / "run" / "checkpoints").glob("ckpt_*.pt"))
    assert [p.name for p in ckpts] == ["ckpt_000000002.pt", "ckpt_000000004.pt"]
    ckpts[-1].write_bytes(b"not a checkpoint")
    with caplog.at_level(logging.ERROR):
        resumed = train.Trainer(
            _cfg(tmp_path, "train.steps=4", "train.ckpt_every=2", "resume=true")
        )
    assert resumed.step == 2
    assert any("ckpt_000000004.pt" in r.getMessage() for r in caplog.records)


def test_checkpoint_holds_everything(tmp_path, dataset_dir):
    import train
    from sureflow_rl.training import load_checkpoint

    train.Trainer(_cfg(tmp_path, "train.steps=2", "train.ckpt_every=2")).train()
    payload = load_checkpoint(tmp_path / "run" / "checkpoints" / "ckpt_000000002.pt")
    for key in ("actor", "ema", "optimizer", "scheduler", "loss", "replay_buffer", "rng",
                "policy_spec", "config", "step"):
        assert key in payload, key
    assert "action_normalizer.loc" in payload["actor"]
    assert not list((tmp_path / "run" / "checkpoints").glob("*.tmp"))  # atomic: no leftovers
    from utils import load_policy

    actor, _ = load_policy(tmp_path / "run")
    assert bool(actor.action_normalizer.fitted)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["env.tasks=[pussh-v3]"], "pussh-v3.*push-v3"),
        (["dataset.source=hdf5", "dataset.hdf5_dir=/nonexistent/hdf5"], "hdf5_dir"),
        (["+model.overrides.chunk=40"], "chunk=40 is longer than the shortest demonstration"),
        (["dataset.source=dir", "dataset.dir=/nonexistent/demos"], "does not exist"),
    ],
)
def test_bad_config_values(tmp_path, dataset_dir, overrides, match):
    import train
    from utils import ConfigError

    with pytest.raises(ConfigError, match=match):
        train.Trainer(_cfg(tmp_path, "train.steps=1", *overrides))


def test_train_py_smoke_writes_results(tmp_path):
    env = dict(os.environ, MUJOCO_GL="egl")
    cmd = [
        sys.executable, str(RECIPES / "train.py"),
        "env.tasks=[reach-v3]", "dataset.demos_per_task=2", "dataset.num_envs=1",
        f"dataset.dir={tmp_path / 'demos'}", f"out_dir={tmp_path / 'run'}",
        "model.preset=tiny", "env.image_size=32", "train.steps=4", "train.batch_size=4",
        "train.log_every=2", "train.num_threads=1", "eval.episodes_per_task=2", "eval.num_envs=2",
        "eval.parallel=false",
        "eval.max_steps=12",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    task = results["tasks"]["reach-v3"]
    assert task["episodes"] == 2 and 0.0 <= task["success_rate"] <= 1.0
    assert "success_rate_no_refine" in task
    for key in ("mean_success_rate", "mean_success_rate_no_refine", "wall_time_s"):
        assert isinstance(results[key], float)
    assert (tmp_path / "run" / "success.png").exists()
    assert (tmp_path / "run" / "results.csv").exists()
    assert "reach-v3" in proc.stdout
    # per-episode outcomes of both settings on the same seeds, and their paired comparison
    on, off = (results["episodes"][k]["reach-v3"] for k in ("refine", "no_refine"))
    assert on["seeds"] == off["seeds"] and len(on["successes"]) == 2
    cmp = results["refinement_comparison"]["overall"]
    assert cmp["n"] == 2 and cmp["rate_a"] == task["success_rate"]
    assert cmp["rate_b"] == task["success_rate_no_refine"]
    assert results["noise"] == "random" and "paired over 2 episodes" in proc.stdout


def test_make_dataset_shares_the_demonstration_cache(tmp_path):
    """dataset.dir is a per-task cache: a new task list reuses the cached tasks, never refuses."""
    pytest.importorskip("metaworld")
    from utils import make_dataset

    def cfg(tasks, *overrides):
        return _cfg(tmp_path, "dataset.source=scripted", f"dataset.dir={tmp_path / 'cache'}",
                    "state_only=true", "dataset.demos_per_task=1", "dataset.num_envs=1",
                    f"env.tasks=[{','.join(tasks)}]", *overrides)

    one = make_dataset(cfg(["reach-v3"]), ["reach-v3"])
    both = make_dataset(cfg(["button-press-v3", "reach-v3"]), ["button-press-v3", "reach-v3"])
    assert one.tasks == ["reach-v3"] and both.tasks == ["button-press-v3", "reach-v3"]
    assert both.episode_task_ids.tolist() == [0, 1]
    reach = both.episode_slices()[1]
    for key in one.data.keys(True, True):
        if key in ("episode", "task_id"):
            continue
        assert torch.equal(one.data[key].as_subclass(torch.Tensor),
                           both.data[key][reach].as_subclass(torch.Tensor)), key
    assert both.instruction_list[1] == one.instruction_list[0]
    # memory-mapped assembly (dataset.in_memory=false): same tensors
    mapped = make_dataset(cfg(["button-press-v3", "reach-v3"], "dataset.in_memory=false"),
                          ["button-press-v3", "reach-v3"])
    for key in both.data.keys(True, True):
        assert torch.equal(both.data[key].as_subclass(torch.Tensor),
                           mapped.data[key].as_subclass(torch.Tensor)), key

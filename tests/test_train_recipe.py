"""recipes/train.py, run as a script (the ``slow`` tier): checkpoints, the saved policy, exact
resume, corrupt checkpoints, the smoke run; its config errors (its ``main`` called in this
process); and the demonstration cache it relies on."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _synthetic import write_synthetic_dataset

from sureflow_rl import export_policy, load_policy
from sureflow_rl.training import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ROOT / "recipes" / "train.py"


def _overrides(tmp: Path, out: Path) -> list[str]:
    """The synthetic dataset in ``tmp / "demos"``, a tiny model, no final evaluation."""
    return [
        f"out_dir={out}", "dataset.source=dir", f"dataset.dir={tmp / 'demos'}",
        "env.tasks=[reach-v3,push-v3]", "model.preset=tiny", "train.batch_size=4",
        "train.log_every=2", "train.num_threads=1", "optim.warmup_steps=2", "logger.backend=",
        "eval.enabled=false",
    ]


def _train(tmp: Path, out: Path, *overrides: str):
    """``python recipes/train.py`` on the synthetic dataset (tiny model, no final evaluation)."""
    cmd = [sys.executable, str(TRAIN), *_overrides(tmp, out), *overrides]
    proc = subprocess.run(cmd, cwd=ROOT, env=dict(os.environ, MUJOCO_GL="egl"),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


STEPS = ("train.steps=6", "train.ckpt_every=3", "train.keep_checkpoints=3")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A finished 6-step run with checkpoints at steps 3 and 6: (tmp dir, run dir)."""
    tmp = tmp_path_factory.mktemp("train")
    write_synthetic_dataset(tmp / "demos", episodes=3)
    _train(tmp, tmp / "run", *STEPS)
    return tmp, tmp / "run"


def _ckpt(run_dir: Path, step: int) -> Path:
    return run_dir / "checkpoints" / f"ckpt_{step:09d}.pt"


def _resume_copy(run, name: str) -> Path:
    """A copy of the run directory, interrupted after its step-3 checkpoint."""
    tmp, run_dir = run
    copy = tmp / name
    shutil.copytree(run_dir, copy)
    _ckpt(copy, 6).unlink()
    shutil.rmtree(copy / "policy")
    return copy


@pytest.mark.slow
def test_checkpoint_holds_the_training_state(run):
    _, run_dir = run
    payload = torch.load(_ckpt(run_dir, 6), weights_only=True)  # tensors and plain types only
    for key in ("actor", "ema", "optimizer", "scheduler", "loss", "generators", "replay_buffer",
                "rng", "policy_spec", "config", "step", "format_version"):
        assert key in payload, key
    assert set(payload["generators"]) == {"loss", "replay_buffer"}
    assert "action_normalizer.loc" in payload["actor"]
    assert not list((run_dir / "checkpoints").glob("*.tmp"))  # atomic: no leftovers


@pytest.mark.slow
def test_run_writes_the_ema_policy(run):
    tmp, run_dir = run
    policy = load_policy(run_dir / "policy")
    exported = load_policy(export_policy(_ckpt(run_dir, 6), tmp / "exported"))
    for (ka, a), (kb, b) in zip(policy.state_dict().items(), exported.state_dict().items()):
        assert ka == kb and torch.equal(a, b), ka
    meta = json.loads((run_dir / "policy" / "config.json").read_text())["metadata"]
    assert meta["step"] == 6 and meta["use_ema"] is True and meta["config"]["train"]["steps"] == 6


@pytest.mark.slow
def test_resume_is_exact(run):
    tmp, run_dir = run
    resumed = _resume_copy(run, "resumed")
    proc = _train(tmp, resumed, *STEPS, "resume=true")
    assert "at step 3" in proc.stdout + proc.stderr
    full, again = load_checkpoint(_ckpt(run_dir, 6)), load_checkpoint(_ckpt(resumed, 6))
    for name in ("actor", "ema", "optimizer", "loss"):
        torch.testing.assert_close(again[name], full[name], rtol=1e-6, atol=1e-7, msg=name)
    assert torch.equal(again["generators"]["replay_buffer"], full["generators"]["replay_buffer"])
    assert [h["step"] for h in again["history"]] == [h["step"] for h in full["history"]]


@pytest.mark.slow
def test_corrupt_newest_checkpoint_falls_back(run):
    tmp, run_dir = run
    copy = tmp / "corrupt"
    shutil.copytree(run_dir, copy)
    _ckpt(copy, 6).write_bytes(b"not a checkpoint")
    proc = _train(tmp, copy, *STEPS, "resume=true")
    log = proc.stdout + proc.stderr
    assert "Skipping corrupt checkpoint" in log and "ckpt_000000006.pt" in log
    assert "at step 3" in log


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    return write_synthetic_dataset(tmp_path_factory.mktemp("train_demos") / "demos", episodes=3)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["env.tasks=[pussh-v3]"], "pussh-v3.*push-v3"),
        (["dataset.source=hdf5", "dataset.hdf5_dir=/nonexistent/hdf5"], "hdf5_dir"),
        (["+model.overrides.chunk=40"], "chunk=40 is longer than the shortest demonstration"),
        (["dataset.dir=/nonexistent/demos"], "does not exist"),
    ],
)
def test_bad_config_values(demos, tmp_path, overrides, match):
    """The recipe's ``main`` (in this process) refuses the config with an error naming it."""
    from conftest import run_recipe

    with pytest.raises(ValueError, match=match):
        run_recipe("train", [*_overrides(demos.parent, tmp_path / "bad"), "train.steps=1",
                             *overrides])


@pytest.fixture(scope="module")
def lerobot_demos(demos, tmp_path_factory) -> Path:
    pytest.importorskip("pyarrow")
    pytest.importorskip("av")
    from sureflow_rl.data import DemonstrationDataset
    from sureflow_rl.data.lerobot import export_lerobot

    return export_lerobot(DemonstrationDataset.load(demos),
                          tmp_path_factory.mktemp("lerobot") / "dataset")


def test_trains_from_a_lerobot_dataset(demos, lerobot_demos, tmp_path):
    """``dataset.source=lerobot``: imported once into ``dataset.import_dir``, then trained on."""
    from conftest import run_recipe

    source = ["dataset.source=lerobot", f"dataset.dir={lerobot_demos}",
              f"dataset.import_dir={tmp_path / 'imports'}", "env.image_size=32",
              "train.steps=1"]
    run_recipe("train", [*_overrides(demos.parent, tmp_path / "run"), *source])
    imports = list((tmp_path / "imports").iterdir())
    assert len(imports) == 1 and (imports[0] / "COMPLETE").is_file()
    assert load_policy(tmp_path / "run" / "policy").config is not None


@pytest.mark.parametrize("overrides, match", [
    (["env.tasks=[reach-v3]"], r"holds tasks \['reach-v3', 'push-v3'\].*set env.tasks"),
])
def test_lerobot_dataset_must_hold_the_env_tasks(demos, lerobot_demos, tmp_path, overrides,
                                                 match):
    from conftest import run_recipe

    source = ["dataset.source=lerobot", f"dataset.dir={lerobot_demos}",
              f"dataset.import_dir={tmp_path / 'imports'}", "env.image_size=32"]
    with pytest.raises(ValueError, match=match):
        run_recipe("train", [*_overrides(demos.parent, tmp_path / "bad"), "train.steps=1",
                             *source, *overrides])


def test_lerobot_source_refuses_another_directory(demos, tmp_path):
    from conftest import run_recipe

    with pytest.raises(ValueError, match="is not a LeRobot dataset"):
        run_recipe("train", [*_overrides(demos.parent, tmp_path / "bad"), "train.steps=1",
                             "dataset.source=lerobot"])


@pytest.mark.slow
def test_train_py_smoke_writes_results(tmp_path):
    env = dict(os.environ, MUJOCO_GL="egl")
    cmd = [
        sys.executable, str(TRAIN),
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
    assert (tmp_path / "run" / "policy" / "model.safetensors").exists()
    assert "reach-v3" in proc.stdout
    # per-episode outcomes of both settings on the same seeds, and their paired comparison
    on, off = (results["episodes"][k]["reach-v3"] for k in ("refine", "no_refine"))
    assert on["seeds"] == off["seeds"] and len(on["successes"]) == 2
    cmp = results["refinement_comparison"]["overall"]
    assert cmp["n"] == 2 and cmp["rate_a"] == task["success_rate"]
    assert cmp["rate_b"] == task["success_rate_no_refine"]
    assert results["noise"] == "random" and "paired over 2 episodes" in proc.stdout


def test_demonstration_cache_is_shared_across_task_lists(tmp_path):
    """dataset.dir is a per-task cache: a new task list reuses the cached tasks, never refuses."""
    pytest.importorskip("metaworld")
    from sureflow_rl import collect_demonstrations

    def collect(tasks, in_memory=True):
        summary = collect_demonstrations("metaworld", tasks, 1, tmp_path / "cache", pixels=False,
                                         num_envs=1, progress=False)
        return summary.dataset(in_memory=in_memory)

    one = collect(["reach-v3"])
    both = collect(["button-press-v3", "reach-v3"])
    assert one.tasks == ["reach-v3"] and both.tasks == ["button-press-v3", "reach-v3"]
    assert both.episode_task_ids.tolist() == [0, 1]
    reach = both.episode_slices()[1]
    for key in one.data.keys(True, True):
        if key in ("episode", "task_id"):
            continue
        assert torch.equal(one.data[key].as_subclass(torch.Tensor),
                           both.data[key][reach].as_subclass(torch.Tensor)), key
    assert both.instruction_list[1] == one.instruction_list[0]
    # memory-mapped assembly: same tensors
    mapped = collect(["button-press-v3", "reach-v3"], in_memory=False)
    for key in both.data.keys(True, True):
        assert torch.equal(both.data[key].as_subclass(torch.Tensor),
                           mapped.data[key].as_subclass(torch.Tensor)), key

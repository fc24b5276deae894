from __future__ import annotations

import os

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.custom import ToyVLAEnv

from sureflow_rl.collectors import StopAfterSuccess, collect_demonstrations
from sureflow_rl.data import DemonstrationDataset, DemonstrationDatasetError, DemonstrationWriter

SUCCESS_STEPS = 3


def toy_env(task: str, seed: int):
    """Tracking-mode ToyVLAEnv: an oracle succeeds after SUCCESS_STEPS steps, random never."""
    env = ToyVLAEnv(
        action_dim=2, state_dim=4, success_steps=SUCCESS_STEPS, seed=seed,
        image_shape=(3, 8, 8), instruction=f"track the target ({task})",
    )
    return TransformedEnv(env, StepCounter(12))


def oracle(task, env):
    return TensorDictModule(lambda s: s[..., 2:4], in_keys=[("observation", "state")], out_keys=["action"])


def _collect(path, **kw):
    kw = {
        "env_factory": toy_env, "policy": oracle, "progress": False, "stop_after_success": None,
        **kw,
    }
    return collect_demonstrations("toy", ["a", "b"], 3, path, **kw)


def test_collect_round_trip(tmp_path):
    summary = _collect(tmp_path / "d1")
    assert not summary.reused
    assert {t: (s.successes, s.attempts) for t, s in summary.per_task.items()} == {
        "a": (3, 3), "b": (3, 3)
    }
    ds = DemonstrationDataset.load(tmp_path / "d1")
    assert len(ds) == 6 * SUCCESS_STEPS and ds.num_episodes == 6
    assert ds.instructions == {"a": "track the target (a)", "b": "track the target (b)"}
    assert ds.metadata["cameras"] == ["image"]
    # the stored actions are the oracle's: the target read off the stored state of the same step
    assert torch.equal(ds.data["action"].as_subclass(torch.Tensor), ds.data["observation", "state"][:, 2:4])
    assert ds.data["next", "success"].view(6, SUCCESS_STEPS)[:, -1].all()
    assert ds.data["observation", "image"].shape[1:] == (3, 8, 8)
    # deterministic: the same request elsewhere gives identical tensors (seeded envs)
    _collect(tmp_path / "d2")
    ds2 = DemonstrationDataset.load(tmp_path / "d2")
    for key in ds.data.keys(True, True):
        assert torch.equal(ds.data[key].as_subclass(torch.Tensor), ds2.data[key].as_subclass(torch.Tensor)), key


def test_serial_envs_and_stop_after_success(tmp_path):
    summary = collect_demonstrations(
        "toy", ["a"], 4, tmp_path / "d", env_factory=toy_env, policy=oracle, progress=False,
        num_envs=2, parallel=False, stop_after_success=0,
    )
    assert summary.per_task["a"].successes == 4
    ds = DemonstrationDataset.load(tmp_path / "d")
    assert ds.episode_lengths.tolist() == [SUCCESS_STEPS] * 4
    assert len(set(ds.metadata["collection"]["a"]["seeds"])) == 2


def test_stop_after_success_transform():
    env = TransformedEnv(ToyVLAEnv(action_dim=2, state_dim=4, success_steps=1, seed=0), StopAfterSuccess(2))
    env.append_transform(StepCounter(50))
    # ToyVLAEnv terminates at success itself; a policy off-target then never finishes before 50
    td = env.rollout(50, lambda td: td.set("action", td["observation", "state"][..., 2:4]))
    assert td.shape[0] == 1  # terminated by the env at the success step
    with pytest.raises(KeyError, match="success"):
        TransformedEnv(ToyVLAEnv(), StopAfterSuccess(1)).rollout(2)


def _random_for_a(task, env):
    from sureflow_rl.collectors import make_collection_policy

    return make_collection_policy("random" if task == "a" else oracle, "toy", task, env)


def test_failed_attempts_are_counted_not_stored(tmp_path):
    summary = collect_demonstrations(
        "toy", ["a", "b"], 2, tmp_path / "d", env_factory=toy_env, policy=_random_for_a,
        progress=False, max_attempts_factor=2,
    )
    s = summary.per_task["a"]
    assert (s.successes, s.attempts, s.failures) == (0, 4, 4)
    assert summary.per_task["b"].successes == 2
    assert "a" in summary.table()
    ds = DemonstrationDataset.load(tmp_path / "d")
    assert ds.num_episodes == 2 and (ds.data["task_id"] == 1).all()
    assert ds.metadata["per_task"]["a"] == {"episodes": 0, "steps": 0, "attempts": 4, "failures": 4}
    with pytest.raises(RuntimeError, match="no successful episode"):
        collect_demonstrations("toy", ["a"], 1, tmp_path / "e", env_factory=toy_env,
                               policy="random", progress=False)
    assert not (tmp_path / "e").exists()


def test_random_policy_without_success_filter(tmp_path):
    summary = collect_demonstrations(
        "toy", ["a"], 2, tmp_path / "d", env_factory=toy_env, policy="random", progress=False,
        require_success=False,
    )
    assert summary.per_task["a"].successes == 2
    assert DemonstrationDataset.load(tmp_path / "d").episode_lengths.tolist() == [12, 12]


def test_reuse_on_disk_and_refusals(tmp_path):
    path = tmp_path / "d"
    _collect(path)
    marker = path / "COMPLETE"
    mtime = marker.stat().st_mtime_ns
    again = _collect(path)
    assert again.reused and marker.stat().st_mtime_ns == mtime
    assert again.per_task["a"].successes == 3
    with pytest.raises(FileExistsError, match="demos_per_task"):
        collect_demonstrations("toy", ["a", "b"], 4, path, env_factory=toy_env, policy=oracle,
                               progress=False, stop_after_success=None)
    # partial directory (interrupted collection)
    partial = tmp_path / "partial"
    DemonstrationWriter(partial, {}).add_episode(DemonstrationDataset.load(path).episode(0), "a")
    with pytest.raises(DemonstrationDatasetError, match="partial"):
        _collect(partial)
    redone = _collect(partial, overwrite=True)
    assert not redone.reused
    # corrupt directory
    os.truncate(path / "data" / "action.memmap", 8)
    with pytest.raises(DemonstrationDatasetError, match="corrupt"):
        _collect(path)


def test_collect_metaworld(tmp_path):
    pytest.importorskip("metaworld")
    summary = collect_demonstrations(
        "metaworld", ["reach-v3"], 2, tmp_path / "mw", pixels=True, image_size=32, progress=False,
        stop_after_success=5,
    )
    assert summary.per_task["reach-v3"].successes == 2
    ds = DemonstrationDataset.load(tmp_path / "mw")
    assert ds.data["observation", "image"].shape[1:] == (3, 32, 32)
    assert ds.data["observation", "wrist_image"].dtype == torch.uint8
    assert ds.data["observation", "env_obs"].shape[1:] == (39,)
    assert ds.instructions["reach-v3"]
    assert ds.metadata["cameras"] == ["image", "wrist_image"]
    # the episodes end 5 steps after the first success
    for sl in ds.episode_slices():
        succ = ds.data["next", "success"][sl].squeeze(-1)
        first = int(succ.nonzero()[0])
        assert sl.stop - sl.start == first + 6
        assert ds.data["next", "truncated"][sl][-1].item()

"""sureflow_rl.evaluation.calibration: metrics on synthetic residuals, held-out chunks, and the
residuals of the loss on dataset chunks."""
from __future__ import annotations

import pytest
import torch
from _synthetic import write_synthetic_dataset
from tensordict import TensorDict

from sureflow_rl.data import DemoChunkTransform, DemonstrationDataset
from sureflow_rl.modules import LearnedTaskEncoder, SUREFlowActor, SUREFlowConfig
from sureflow_rl.evaluation import calibration

OBS_KEYS = [("observation", "image"), ("observation", "wrist_image"), ("observation", "state")]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = write_synthetic_dataset(tmp_path_factory.mktemp("cal") / "demos", steps=12, episodes=2)
    return DemonstrationDataset.load(path)


@pytest.fixture(scope="module")
def actor(dataset):
    cfg = SUREFlowConfig.preset("tiny", action_dim=4, state_dim=4, chunk=5)
    actor = SUREFlowActor(cfg, task_encoder=LearnedTaskEncoder(dataset.instruction_list, 16))
    actor.fit_normalization({"action": dataset.data["action"].as_subclass(torch.Tensor),
                             ("observation", "state"):
                             dataset.data["observation", "state"].as_subclass(torch.Tensor)})
    return actor.eval()


def test_calibration_metrics_synthetic():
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


def test_calibration_metrics_mask_and_shapes():
    r, s = torch.randn(100), torch.zeros(100)
    mask = torch.zeros(100, dtype=torch.bool)
    mask[:10] = True
    assert calibration.calibration_metrics(r, s, mask)["n"] == 10
    with pytest.raises(ValueError, match="same shape"):
        calibration.calibration_metrics(r, s[:5])


def test_spearman_matches_scipy_with_ties():
    scipy_stats = pytest.importorskip("scipy.stats")
    g = torch.Generator().manual_seed(1)
    x = torch.randint(0, 5, (300,), generator=g).double()
    y = x + torch.randn(300, generator=g)
    assert calibration.rankdata(x).tolist() == pytest.approx(scipy_stats.rankdata(x.numpy()))
    ref_rho = scipy_stats.spearmanr(x.numpy(), y.numpy())[0]
    assert calibration.spearman(x, y) == pytest.approx(ref_rho, abs=1e-10)
    # a monotone transform has Spearman exactly 1
    assert calibration.spearman(y, y.exp()) == pytest.approx(1.0)


def test_heldout_indices_are_the_last_episodes_of_each_task(dataset):
    idx, episodes = calibration.heldout_indices(dataset, holdout_episodes=1)
    assert episodes == [1, 3]  # 2 episodes per task, tasks in storage order
    slices = dataset.episode_slices()
    expected = torch.cat([torch.arange(slices[e].start, slices[e].stop) for e in (1, 3)])
    assert torch.equal(idx, expected)
    with pytest.raises(ValueError, match="'reach-v3' has only 2 episode"):
        calibration.heldout_indices(dataset, holdout_episodes=3)


def test_collect_residuals_recomputed_independently(dataset, actor):
    """r = v_hat(x_t, t) - (z - a) on the normalized expert chunk, t and z from the seeded
    generator in that order; s clamped to the loss's range."""
    idx = torch.arange(0, 12)  # the first episode: fewer steps than num_samples, no shuffle
    res = calibration.collect_residuals(actor, dataset, idx, OBS_KEYS, num_samples=64, draws=1,
                                        batch_size=64, seed=7)
    keys = ["action", "episode", "step", "task_id", *OBS_KEYS]
    td = dataset.data[idx].select(*keys).apply(lambda x: x.as_subclass(torch.Tensor).clone())
    td = DemoChunkTransform(dataset, actor.config.chunk)(TensorDict(dict(td.items()), [12]))
    gen = torch.Generator().manual_seed(7)
    with torch.no_grad():
        a = actor.action_normalizer.normalize(td["vla_action", "chunk"].float())
        t = torch.rand(12, generator=gen)
        z = torch.randn(a.shape, generator=gen)
        x_t = (1 - t.view(-1, 1, 1)) * a + t.view(-1, 1, 1) * z
        v_hat, s_hat = actor.velocity(x_t, t, actor.encode(td))
    torch.testing.assert_close(res["residual"], v_hat - (z - a))
    torch.testing.assert_close(res["logvar"], s_hat.clamp(-8, 8))
    assert torch.equal(res["t"], t)


def test_collect_residuals_masks_padded_chunk_entries(dataset, actor):
    last = dataset.episode_slices()[0].stop - 1  # a chunk from the last step: 1 real action
    res = calibration.collect_residuals(actor, dataset, torch.tensor([last]), OBS_KEYS,
                                        num_samples=1, draws=3)
    assert res["mask"].shape == (3, actor.config.chunk, 1)
    assert res["mask"][:, 0].all() and not res["mask"][:, 1:].any()


def test_collect_residuals_needs_the_log_variance_head(dataset):
    cfg = SUREFlowConfig.preset("tiny", action_dim=4, state_dim=4, chunk=5, use_urflow=False,
                                use_language=False)
    with pytest.raises(ValueError, match="use_urflow"):
        calibration.collect_residuals(SUREFlowActor(cfg), dataset, torch.arange(3), OBS_KEYS)

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from sureflow_rl.data import (
    compute_normalization_stats,
    make_demo_replay_buffer,
    write_demonstrations,
)

LENGTHS = [5, 3, 7]


def _episode(T: int, ep: int) -> TensorDict:
    # action value = 100 * episode + step: the chunk content is readable off the numbers
    value = torch.arange(T, dtype=torch.float32) + 100 * ep
    return TensorDict(
        {
            "observation": {
                "state": value[:, None].expand(T, 3).clone(),
                "image": (value.to(torch.uint8))[:, None, None, None].expand(T, 3, 4, 4).clone(),
            },
            "action": torch.stack([value, -value], -1),
        },
        batch_size=[T],
    )


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("rb") / "ds"
    eps = [("a" if i % 2 == 0 else "b", _episode(T, i)) for i, T in enumerate(LENGTHS)]
    return write_demonstrations(
        path,
        eps,
        {"simulator": "toy", "tasks": ["a", "b"], "instructions": {"a": "do a", "b": "do b"}},
    )


def _all_items(rb):
    batches = list(rb)
    return torch.cat([b["episode"] for b in batches]), batches


def test_chunk_contents_and_padding(dataset):
    H = 4
    rb = make_demo_replay_buffer(dataset, batch_size=4, chunk=H, with_replacement=False, seed=0)
    n = 0
    for batch in rb:
        chunk, pad = batch["vla_action", "chunk"], batch["action_is_pad"]
        assert chunk.shape == (batch.shape[0], H, 2) and pad.shape == (batch.shape[0], H)
        for i in range(batch.shape[0]):
            ep, t = int(batch["episode"][i]), int(batch["step"][i])
            T = LENGTHS[ep]
            expected_steps = [min(t + k, T - 1) for k in range(H)]  # past the end: last action
            expected = torch.tensor([100.0 * ep + s for s in expected_steps])
            assert torch.equal(chunk[i, :, 0], expected)
            assert torch.equal(chunk[i, :, 1], -expected)
            assert pad[i].tolist() == [t + k > T - 1 for k in range(H)]
            assert torch.equal(batch["action"][i], chunk[i, 0])
            assert batch["observation", "state"][i, 0] == 100 * ep + t
            assert batch["language_instruction"][i] == ("do a" if ep % 2 == 0 else "do b")
            assert int(batch["task_id"][i]) == ep % 2
            n += 1
    assert n == sum(LENGTHS)


def test_history_frames(dataset):
    rb = make_demo_replay_buffer(dataset, batch_size=15, chunk=2, history=3, with_replacement=False)
    batch = next(iter(rb))
    img = batch["observation", "image"]
    assert img.shape == (15, 3, 3, 4, 4) and img.dtype == torch.uint8
    for i in range(15):
        ep, t = int(batch["episode"][i]), int(batch["step"][i])
        frames = [max(t - 2, 0), max(t - 1, 0), t]
        assert batch["observation", "state"][i, :, 0].tolist() == [100.0 * ep + f for f in frames]
        assert batch["observation_is_pad"][i].tolist() == [t - 2 < 0, t - 1 < 0, False]


def test_seeded_sampling_is_deterministic(dataset):
    def draws(seed, with_replacement):
        rb = make_demo_replay_buffer(
            dataset, batch_size=6, chunk=3, seed=seed, with_replacement=with_replacement
        )
        return [rb.sample()["vla_action", "chunk"].clone() for _ in range(5)]

    for wr in (True, False):
        a, b, c = draws(1, wr), draws(1, wr), draws(2, wr)
        assert all(torch.equal(x, y) for x, y in zip(a, b))
        assert not all(torch.equal(x, y) for x, y in zip(a, c))


def test_without_replacement_covers_each_step_once_per_epoch(dataset):
    rb = make_demo_replay_buffer(dataset, batch_size=4, chunk=2, with_replacement=False, seed=0)
    for _ in range(2):  # two epochs
        batches = list(rb)
        idx = torch.cat([
            dataset.episode_starts[b["episode"]] + b["step"] for b in batches
        ])
        assert sorted(idx.tolist()) == list(range(len(dataset)))


def test_select_keys_and_errors(dataset):
    rb = make_demo_replay_buffer(
        dataset, batch_size=2, chunk=2, observation_keys=[("observation", "state")], seed=0
    )
    batch = rb.sample()
    assert ("observation", "image") not in batch.keys(True)
    with pytest.raises(KeyError, match="wrist_image"):
        make_demo_replay_buffer(dataset, 2, 2, observation_keys=[("observation", "wrist_image")])
    with pytest.raises(ValueError, match="chunk"):
        make_demo_replay_buffer(dataset, 2, 0)


def test_normalization_stats(dataset):
    stats = compute_normalization_stats(dataset, chunk_size=4)  # several chunks
    actions = torch.cat([_episode(T, i)["action"] for i, T in enumerate(LENGTHS)])
    a = stats["action"]
    assert torch.allclose(a["min"], actions.min(0).values)
    assert torch.allclose(a["max"], actions.max(0).values)
    assert torch.allclose(a["mean"], actions.mean(0))
    assert torch.allclose(a["std"], actions.std(0, unbiased=False), atol=1e-4)
    assert set(stats) == {"action", "observation.state"}
    rb = make_demo_replay_buffer(dataset, batch_size=2, chunk=2)
    stats_rb = compute_normalization_stats(rb, keys=["action"])
    assert torch.equal(stats_rb["action"]["mean"], a["mean"])
    with pytest.raises(KeyError, match="nope"):
        compute_normalization_stats(dataset, keys=["nope"])

"""Our LeRobot export opened by the real ``lerobot`` package (``LeRobotDataset``).

``lerobot`` 0.4 pins torch < 2.11, so these tests run in their own environment:
``bash scripts/lerobot_env.sh`` (``-m lerobot``); elsewhere they skip.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

pytestmark = pytest.mark.lerobot
lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")

from sureflow_rl.data import write_demonstrations  # noqa: E402
from sureflow_rl.data.lerobot import export_lerobot, import_lerobot  # noqa: E402

HW = 64
FPS = 20
LENGTHS = (17, 23, 11)
TASKS = ("pick", "place", "pick")
INSTRUCTIONS = {"pick": "pick up the cube", "place": "place the cube on the plate"}
# what AV1 (yuv420p, CRF 30) costs on these frames, in [0, 1] units (tests/test_lerobot.py
# measures mean 2.1 / max 12 levels of 255 with our own decoder)
MEAN_ERROR, MAX_ERROR = 3.0 / 255, 24.0 / 255


def _episode(rng: np.random.Generator, length: int) -> TensorDict:
    y, x = np.mgrid[0:HW, 0:HW]
    t = np.arange(length)[:, None, None]
    frames = np.stack([x * 3 + t * 2, y * 3 + t, (x + y) * 1.5 + 0 * t], 1)  # [T, 3, H, W]
    frames = (frames + rng.normal(0, 2, frames.shape)).clip(0, 255).astype(np.uint8)
    done = torch.zeros(length, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict({
        "observation": {"image": torch.from_numpy(frames),
                        "state": torch.from_numpy(rng.normal(size=(length, 9)).astype(np.float32))},
        "action": torch.from_numpy(rng.uniform(-1, 1, (length, 7)).astype(np.float32)),
        "next": {"reward": torch.zeros(length, 1), "done": done},
    }, batch_size=[length])


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    rng = np.random.default_rng(0)
    source = write_demonstrations(
        tmp_path_factory.mktemp("src") / "demos",
        [(task, _episode(rng, n)) for task, n in zip(TASKS, LENGTHS)],
        {"simulator": "libero", "tasks": ["pick", "place"], "instructions": INSTRUCTIONS})
    root = export_lerobot(source, tmp_path_factory.mktemp("lr") / "dataset", fps=FPS)
    # pyav: torchcodec needs system FFmpeg libraries, which the machines running these lack
    dataset = lerobot_dataset.LeRobotDataset("local/sureflow_export", root=root,
                                             video_backend="pyav")
    return source, root, dataset


def test_lerobot_reads_the_counts(pair):
    source, _, dataset = pair
    assert (len(dataset), dataset.num_episodes, dataset.fps) == (sum(LENGTHS), 3, FPS)
    assert dataset.meta.total_tasks == 2
    assert dataset.meta.video_keys == ["observation.images.image"]


def test_lerobot_reads_the_episode_boundaries(pair):
    _, _, dataset = pair
    starts = [int(dataset.meta.episodes[i]["dataset_from_index"]) for i in range(3)]
    ends = [int(dataset.meta.episodes[i]["dataset_to_index"]) for i in range(3)]
    assert starts == [0, 17, 40] and ends == [17, 40, 51]


@pytest.mark.parametrize("index", [0, 16, 17, 39, 40, 50])
def test_lerobot_items_match_the_source(pair, index):
    source, _, dataset = pair
    item = dataset[index]
    assert torch.equal(item["observation.state"], source.data["observation", "state"][index])
    assert torch.equal(item["action"], source.data["action"][index])
    assert int(item["episode_index"]) == int(source.data["episode"][index])
    assert int(item["frame_index"]) == int(source.data["step"][index])
    task = source.tasks[int(source.data["task_id"][index])]
    assert item["task"] == INSTRUCTIONS[task]


@pytest.mark.parametrize("index", [0, 16, 17, 39, 40, 50])
def test_lerobot_decodes_frames_within_the_codec_error(pair, index):
    source, _, dataset = pair
    frame = dataset[index]["observation.images.image"]  # float [3, H, W] in [0, 1]
    err = (frame - source.data["observation", "image"][index].float() / 255).abs()
    assert frame.shape == (3, HW, HW)
    assert err.mean() < MEAN_ERROR and err.max() < MAX_ERROR, (err.mean(), err.max())


def test_lerobot_loads_the_stats(pair):
    source, _, dataset = pair
    np.testing.assert_allclose(dataset.meta.stats["action"]["mean"],
                               source.data["action"].double().mean(0), rtol=1e-6)


def test_round_trip_through_lerobot_layout(pair, tmp_path):
    source, root, _ = pair
    back = import_lerobot(root, tmp_path / "back")
    assert torch.equal(back.data["action"], source.data["action"])
    assert back.tasks == source.tasks

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from sureflow_rl.data.storage import (
    MARKER_FILENAME,
    METADATA_FILENAME,
    DemonstrationDataset,
    DemonstrationDatasetError,
    DemonstrationWriter,
    dataset_status,
    write_demonstrations,
)


def _episode(T: int, base: float, image: bool = True) -> TensorDict:
    obs = {"state": torch.arange(T, dtype=torch.float32)[:, None].expand(T, 3) + base}
    if image:
        obs["image"] = torch.randint(0, 256, (T, 3, 8, 8), dtype=torch.uint8)
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict(
        {
            "observation": obs,
            "action": torch.randn(T, 2),
            "success": torch.zeros(T, 1, dtype=torch.bool),
            "language_instruction": "ignored per step",
            "next": {
                "done": done,
                "terminated": done.clone(),
                "truncated": torch.zeros_like(done),
                "reward": torch.randn(T, 1),
                "observation": {"state": torch.randn(T, 3)},  # dropped: next obs = obs of t+1
            },
        },
        batch_size=[T],
    )


META = {
    "simulator": "toy",
    "tasks": ["a", "b"],
    "instructions": {"a": "do a", "b": "do b"},
    "cameras": ["image"],
    "image_size": [8, 8],
    "seed": 3,
}


def test_round_trip(tmp_path):
    eps = [("a", _episode(5, 0)), ("b", _episode(3, 100)), ("a", _episode(4, 200))]
    writer = DemonstrationWriter(tmp_path / "ds", META)
    for task, ep in eps:
        writer.add_episode(ep, task)
    writer.record_failures("b", 2)
    ds = writer.close()
    ds = DemonstrationDataset.load(tmp_path / "ds", verify="full")
    assert len(ds) == 12 and ds.num_episodes == 3
    assert ds.tasks == ["a", "b"] and ds.instructions == {"a": "do a", "b": "do b"}
    assert [(s.start, s.stop) for s in ds.episode_slices()] == [(0, 5), (5, 8), (8, 12)]
    for i, (task, ep) in enumerate(eps):
        stored = ds.episode(i)
        keys = ["action", ("observation", "state"), ("observation", "image"), ("next", "reward")]
        for key in keys:
            assert torch.equal(stored[key].as_subclass(torch.Tensor), ep[key]), key
        assert (stored["task_id"] == ds.tasks.index(task)).all()
        assert torch.equal(stored["step"].as_subclass(torch.Tensor), torch.arange(ep.shape[0]))
        assert (stored["episode"] == i).all()
    keys = set(ds.metadata["keys"])
    assert "next.observation.state" not in keys and "language_instruction" not in keys
    assert ds.metadata["keys"]["observation.image"] == {"shape": [3, 8, 8], "dtype": "uint8"}
    pt = ds.metadata["per_task"]
    assert pt["a"] == {"episodes": 2, "steps": 9, "attempts": 2, "failures": 0}
    assert pt["b"] == {"episodes": 1, "steps": 3, "attempts": 3, "failures": 2}
    for field in ("simulator", "seed", "cameras", "image_size", "sureflow_rl_version", "created"):
        assert field in ds.metadata
    assert ds.metadata["seed"] == 3


def test_done_synthesized_for_plain_arrays(tmp_path):
    ep = TensorDict({"observation": {"state": torch.randn(4, 2)}, "action": torch.randn(4, 1)}, [4])
    ds = write_demonstrations(tmp_path / "ds", [("t", ep)], {"simulator": "hdf5"})
    assert ds.data["next", "done"].squeeze(-1).tolist() == [False, False, False, True]
    assert not ds.data["next", "truncated"].any()
    assert ds.tasks == ["t"]


def test_partial_directory_is_detected(tmp_path):
    writer = DemonstrationWriter(tmp_path / "ds", META)
    writer.add_episode(_episode(3, 0), "a")  # never closed: interrupted collection
    assert dataset_status(tmp_path / "ds") == "partial"
    with pytest.raises(DemonstrationDatasetError, match=r"incomplete.*COMPLETE|COMPLETE.*"):
        DemonstrationDataset.load(tmp_path / "ds")
    with pytest.raises(DemonstrationDatasetError, match=str(tmp_path / "ds")):
        DemonstrationDataset.load(tmp_path / "ds")
    with pytest.raises(FileNotFoundError, match="nope"):
        DemonstrationDataset.load(tmp_path / "nope")


def test_corrupt_directory_is_detected(tmp_path):
    path = tmp_path / "ds"
    write_demonstrations(path, [("a", _episode(5, 0)), ("b", _episode(3, 1))], META)
    # truncated data file
    action_file = path / "data" / "action.memmap"
    data = action_file.read_bytes()
    action_file.write_bytes(data[:-4])
    with pytest.raises(DemonstrationDatasetError, match="action.memmap.*bytes"):
        DemonstrationDataset.load(path)
    # same size, flipped content: only the full checksum sees it
    action_file.write_bytes(bytes([data[0] ^ 0xFF]) + data[1:])
    DemonstrationDataset.load(path)
    with pytest.raises(DemonstrationDatasetError, match="sha256"):
        DemonstrationDataset.load(path, verify="full")
    action_file.write_bytes(data)
    # edited metadata (e.g. a key layout no longer matching the data)
    meta = json.loads((path / METADATA_FILENAME).read_text())
    meta["keys"]["action"]["shape"] = [3]
    (path / METADATA_FILENAME).write_text(json.dumps(meta))
    with pytest.raises(DemonstrationDatasetError, match="checksum"):
        DemonstrationDataset.load(path)
    with pytest.raises(DemonstrationDatasetError, match=r"'action'.*\[2\].*\[3\]"):
        DemonstrationDataset.load(path, verify="none")
    # length mismatch
    meta = json.loads((path / METADATA_FILENAME).read_text())
    meta["keys"]["action"]["shape"] = [2]
    meta["num_steps"] = 9
    (path / METADATA_FILENAME).write_text(json.dumps(meta))
    with pytest.raises(DemonstrationDatasetError, match="num_steps=9"):
        DemonstrationDataset.load(path, verify="none")
    (path / MARKER_FILENAME).unlink()
    assert dataset_status(path) == "partial"


def test_writer_refuses_existing_and_mismatching_episodes(tmp_path):
    path = tmp_path / "ds"
    write_demonstrations(path, [("a", _episode(3, 0))], META)
    with pytest.raises(FileExistsError, match="overwrite"):
        DemonstrationWriter(path, META)
    writer = DemonstrationWriter(path, META, overwrite=True)
    writer.add_episode(_episode(3, 0), "a")
    with pytest.raises(ValueError, match="observation.image"):
        writer.add_episode(_episode(3, 0, image=False), "a")
    with pytest.raises(ValueError, match="batch size"):
        writer.add_episode(_episode(3, 0).unsqueeze(0), "a")
    with pytest.raises(ValueError, match="instruction"):
        writer.add_episode(_episode(3, 0), "a", instruction="something else")
    ds = writer.close()
    assert len(ds) == 3
    with pytest.raises(ValueError, match="no episode"):
        DemonstrationWriter(tmp_path / "empty", META).close()


def test_torchrl_storage_over_dataset(tmp_path):
    ds = write_demonstrations(tmp_path / "ds", [("a", _episode(5, 0))], META)
    storage = ds.to_storage([("observation", "state"), "action"])
    assert len(storage) == 5
    item = storage.get(torch.tensor([1, 3]))
    assert torch.equal(item["observation", "state"][:, 0], torch.tensor([1.0, 3.0]))


def test_concatenate_renumbers_episodes_and_tasks(tmp_path):
    a = write_demonstrations(tmp_path / "a", [("a", _episode(5, 0)), ("a", _episode(2, 10))],
                             {"simulator": "toy", "tasks": ["a"], "instructions": {"a": "do a"}})
    b = write_demonstrations(tmp_path / "b", [("b", _episode(3, 100))],
                             {"simulator": "toy", "tasks": ["b"], "instructions": {"b": "do b"}})
    order = ["b", "none", "a"]
    for prefix in (None, tmp_path / "ab"):
        ds = DemonstrationDataset.concatenate(
            [b, a], order, prefix=prefix,
            metadata={"per_task": {"none": {"attempts": 4, "failures": 4}}},
        )
        if prefix is not None:
            ds = DemonstrationDataset.load(prefix, verify="full")
        assert ds.tasks == order and ds.instruction_list == ["do b", "", "do a"]
        assert ds.episode_task_ids.tolist() == [0, 2, 2]
        assert ds.episode_lengths.tolist() == [3, 5, 2]
        assert ds.data["episode"].tolist() == [0] * 3 + [1] * 5 + [2] * 2
        assert ds.metadata["per_task"]["none"] == {"episodes": 0, "steps": 0, "attempts": 4,
                                                  "failures": 4}
        assert ds.metadata["per_task"]["a"]["steps"] == 7
        for key in ["action", ("observation", "image"), ("next", "reward"), "step"]:
            expected = torch.cat([b.data[key], a.data[key]]).as_subclass(torch.Tensor)
            got = ds.data[key].as_subclass(torch.Tensor)
            assert got.dtype == expected.dtype and torch.equal(got, expected), key
    # the sources are untouched (read through shallow copies)
    assert a.data["task_id"].tolist() == [0] * 7 and a.data["episode"].tolist()[-1] == 1
    with pytest.raises(ValueError, match="not in tasks"):
        DemonstrationDataset.concatenate([a, b], ["a"])
    plain = write_demonstrations(tmp_path / "plain", [("c", _episode(3, 0, image=False))],
                                 {"simulator": "toy"})
    with pytest.raises(ValueError, match=r"key layouts.*observation\.image"):
        DemonstrationDataset.concatenate([a, plain])
    with pytest.raises(FileExistsError, match="ab"):
        DemonstrationDataset.concatenate([a], prefix=tmp_path / "ab")

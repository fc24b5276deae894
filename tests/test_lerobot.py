"""LeRobot v3.0 datasets in and out (sureflow_rl.data.lerobot); the check against the real
``lerobot`` package is tests/test_lerobot_package.py (its own environment)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("av")

from sureflow_rl.data import make_demo_replay_buffer, write_demonstrations  # noqa: E402
from sureflow_rl.data.lerobot import (  # noqa: E402
    LeRobotFormatError,
    export_lerobot,
    import_lerobot,
    validate_lerobot,
)
from sureflow_rl.data.storage import DemonstrationDataset  # noqa: E402

HW = 64
INSTRUCTIONS = {"pick": "pick up the cube", "place": "place the cube on the plate"}
# AV1 (SVT-AV1, yuv420p, CRF 30) on these 64 x 64 frames: measured mean |error| 2.1, max 12
# levels of 255 on smooth frames; the bounds leave room for the codec's build
MEAN_ERROR, MAX_ERROR = 3.0, 24.0


def _frames(rng: np.random.Generator, length: int) -> torch.Tensor:
    """Smooth frames (gradients that move over time, light noise): what a renderer gives."""
    y, x = np.mgrid[0:HW, 0:HW]
    t = np.arange(length)[:, None, None]
    channels = [x * 3 + t * 2, y * 3 + t, (x + y) * 1.5 + 0 * t]  # within 0..255
    base = np.stack(channels, 1)  # [T, 3, H, W]
    noisy = base + rng.normal(0, 2, base.shape)
    return torch.from_numpy(noisy.clip(0, 255).astype(np.uint8))  # [T, 3, H, W]


def _episode(rng: np.random.Generator, length: int) -> TensorDict:
    done = torch.zeros(length, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict({
        "observation": {"image": _frames(rng, length),
                        "wrist_image": _frames(rng, length).flip(-1),
                        "state": torch.from_numpy(rng.normal(size=(length, 9)).astype(np.float32))},
        "action": torch.from_numpy(rng.uniform(-1, 1, (length, 7)).astype(np.float32)),
        "next": {"reward": torch.from_numpy(rng.normal(size=(length, 1)).astype(np.float32)),
                 "done": done, "terminated": done.clone(),
                 "truncated": torch.zeros_like(done)},
    }, batch_size=[length])


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> DemonstrationDataset:
    rng = np.random.default_rng(0)
    episodes = [("pick", _episode(rng, 17)), ("place", _episode(rng, 23)),
                ("pick", _episode(rng, 11))]
    meta = {"simulator": "libero", "tasks": ["pick", "place"], "instructions": INSTRUCTIONS}
    return write_demonstrations(tmp_path_factory.mktemp("src") / "demos", episodes, meta)


@pytest.fixture(scope="module")
def exported(source, tmp_path_factory) -> Path:
    return export_lerobot(source, tmp_path_factory.mktemp("lr") / "dataset")


@pytest.fixture(scope="module")
def imported(exported, tmp_path_factory) -> DemonstrationDataset:
    return import_lerobot(exported, tmp_path_factory.mktemp("back") / "demos")


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


# -- the layout -------------------------------------------------------------------------------
def test_export_writes_the_v30_layout(exported):
    files = sorted(str(p.relative_to(exported)) for p in exported.rglob("*") if p.is_file())
    assert files == [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/info.json", "meta/stats.json", "meta/tasks.parquet",
        "videos/observation.images.image/chunk-000/file-000.mp4",
        "videos/observation.images.wrist_image/chunk-000/file-000.mp4",
    ]


def test_info_describes_the_features_and_counts(exported):
    info = json.loads((exported / "meta/info.json").read_text())
    assert (info["codebase_version"], info["fps"], info["total_episodes"],
            info["total_frames"], info["total_tasks"]) == ("v3.0", 20, 3, 51, 2)
    feats = info["features"]
    assert feats["observation.images.image"]["shape"] == [HW, HW, 3]
    assert feats["observation.images.image"]["info"]["video.codec"] == "av1"
    assert feats["observation.state"] == {"dtype": "float32", "shape": [9], "names": None}
    assert feats["next.done"]["dtype"] == "bool"
    assert {"timestamp", "frame_index", "episode_index", "index", "task_index"} <= set(feats)


def test_episode_table_places_episodes_back_to_back(exported):
    rows = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["length"] for r in rows] == [17, 23, 11]
    assert [r["dataset_from_index"] for r in rows] == [0, 17, 40]
    key = "videos/observation.images.image"
    assert [round(r[f"{key}/from_timestamp"] * 20) for r in rows] == [0, 17, 40]
    assert [r["tasks"] for r in rows] == [[INSTRUCTIONS["pick"]], [INSTRUCTIONS["place"]],
                                          [INSTRUCTIONS["pick"]]]
    assert rows[0]["stats/action/count"] == [17]


def test_frame_table_holds_timestamps_and_indices(exported):
    table = pq.read_table(exported / "data/chunk-000/file-000.parquet")
    assert table.num_rows == 51
    assert table.column("index").to_pylist() == list(range(51))
    assert table.column("frame_index").to_pylist()[15:19] == [15, 16, 0, 1]
    np.testing.assert_allclose(table.column("timestamp").to_numpy()[:3], [0, 0.05, 0.1],
                               rtol=1e-6)
    assert table.column("task_index").to_pylist()[16:18] == [0, 1]
    assert pa.types.is_fixed_size_list(table.schema.field("observation.state").type)


def test_tasks_table_is_indexed_by_the_text(exported):
    table = pq.read_table(exported / "meta/tasks.parquet")
    assert table.column("__index_level_0__").to_pylist() == list(INSTRUCTIONS.values())
    assert json.loads(table.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]


def test_stats_match_the_frames(source, exported):
    stats = json.loads((exported / "meta/stats.json").read_text())
    action = source.data["action"].double()
    np.testing.assert_allclose(stats["action"]["mean"], action.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats["action"]["max"], action.max(0).values, rtol=1e-6)
    assert np.asarray(stats["observation.images.image"]["mean"]).shape == (3, 1, 1)


# -- the round trip ---------------------------------------------------------------------------
def test_round_trip_gives_back_vectors_flags_and_boundaries(source, imported):
    for key in ("action", ("observation", "state"), ("next", "reward"), ("next", "done"),
                ("next", "terminated"), "episode", "step", "task_id"):
        assert torch.equal(imported.data.get(key), source.data.get(key)), key


def test_round_trip_gives_back_tasks_and_instructions(source, imported):
    assert imported.tasks == source.tasks
    assert imported.instructions == source.instructions
    assert imported.metadata["simulator"] == "libero"


def test_round_trip_frames_within_the_codec_error(source, imported):
    for key in (("observation", "image"), ("observation", "wrist_image")):
        err = (imported.data.get(key).float() - source.data.get(key).float()).abs()
        assert err.mean() < MEAN_ERROR and err.max() < MAX_ERROR, (key, err.mean(), err.max())


def test_near_lossless_encoding_is_tighter(source, tmp_path):
    out = export_lerobot(source, tmp_path / "x264", vcodec="libx264", crf=0, pix_fmt="yuv444p")
    back = import_lerobot(out, tmp_path / "back")
    err = (back.data["observation", "image"].float() - source.data["observation", "image"].float())
    assert err.abs().max() <= 2


def test_imported_dataset_feeds_the_replay_buffer(imported):
    rb = make_demo_replay_buffer(imported, batch_size=4, chunk=4, seed=0)
    batch = rb.sample()
    assert batch["vla_action", "chunk"].shape == (4, 4, 7)
    assert batch["observation", "image"].dtype == torch.uint8


def test_key_map_imports_only_the_named_columns(exported, tmp_path):
    ds = import_lerobot(exported, tmp_path / "d", {"observation.state": ("observation", "proprio"),
                                                   "action": "action"})
    stored = {k for k in ds.keys if isinstance(k, tuple) and k[0] == "observation"}
    assert stored == {("observation", "proprio")}


def test_image_size_resizes_on_import(exported, tmp_path):
    ds = import_lerobot(exported, tmp_path / "d", image_size=32)
    assert ds.data["observation", "image"].shape[-2:] == (32, 32)


def test_task_names_come_from_the_text_without_our_entry(exported, tmp_path):
    ds_dir = _copy(exported, tmp_path / "foreign")
    info = json.loads((ds_dir / "meta/info.json").read_text())
    del info["sureflow_rl"]
    (ds_dir / "meta/info.json").write_text(json.dumps(info))
    ds = import_lerobot(ds_dir, tmp_path / "d", task_names={INSTRUCTIONS["place"]: "put"})
    assert ds.tasks == ["pick_up_the_cube", "put"]
    assert ds.metadata["simulator"] == "lerobot"


def test_export_refuses_two_tasks_with_one_instruction(tmp_path):
    rng = np.random.default_rng(1)
    ds = write_demonstrations(tmp_path / "d", [("a", _episode(rng, 5)), ("b", _episode(rng, 5))],
                              {"simulator": "libero", "instructions": {"a": "go", "b": "go"}})
    with pytest.raises(ValueError, match="share the instruction 'go'"):
        export_lerobot(ds, tmp_path / "out")
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.partial").exists()


def test_export_needs_a_rate_for_an_unknown_simulator(tmp_path):
    rng = np.random.default_rng(2)
    ds = write_demonstrations(tmp_path / "d", [("a", _episode(rng, 5))], {"simulator": "toy"})
    with pytest.raises(ValueError, match="simulator 'toy'; pass fps"):
        export_lerobot(ds, tmp_path / "out")


def test_export_refuses_an_existing_directory(source, exported):
    with pytest.raises(FileExistsError, match="overwrite=True"):
        export_lerobot(source, exported)


# -- bad input: refused with the name, nothing written ---------------------------------------
def _refused(ds_dir: Path, out: Path, match: str, **kwargs) -> None:
    with pytest.raises(LeRobotFormatError, match=match):
        import_lerobot(ds_dir, out, **kwargs)
    assert not out.exists()


def test_missing_column_is_named(exported, tmp_path):
    _refused(exported, tmp_path / "d", r"no column\(s\) \['observation.velocity'\]",
             key_map={"observation.velocity": ("observation", "v"), "action": "action"})


def test_a_data_file_without_a_column_is_named(exported, tmp_path):
    ds_dir = _copy(exported, tmp_path / "bad")
    path = ds_dir / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.drop(["observation.state"]), path)
    _refused(ds_dir, tmp_path / "d", r"file-000.parquet: no column\(s\) \['observation.state'\]")


def test_mismatched_lengths_are_named(exported, tmp_path):
    ds_dir = _copy(exported, tmp_path / "bad")
    path = ds_dir / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.slice(0, 50), path)  # the last episode loses a frame
    _refused(ds_dir, tmp_path / "d", "episode 2 has 10 frames, the episode table says 11")


def test_unknown_feature_shape_is_named(exported, tmp_path):
    ds_dir = _copy(exported, tmp_path / "bad")
    info = json.loads((ds_dir / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [3, 3]
    (ds_dir / "meta/info.json").write_text(json.dumps(info))
    _refused(ds_dir, tmp_path / "d", r"'observation.state' is float32 of shape \(3, 3\)")


def test_older_format_is_refused(exported, tmp_path):
    ds_dir = _copy(exported, tmp_path / "bad")
    info = json.loads((ds_dir / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (ds_dir / "meta/info.json").write_text(json.dumps(info))
    _refused(ds_dir, tmp_path / "d", "codebase_version 'v2.1'")


def test_missing_video_file_is_named(exported, tmp_path):
    ds_dir = _copy(exported, tmp_path / "bad")
    (ds_dir / "videos/observation.images.wrist_image/chunk-000/file-000.mp4").unlink()
    _refused(ds_dir, tmp_path / "d", "episode 0: its video file .*wrist_image.* is missing")


def test_a_short_video_is_named(source, exported, tmp_path):
    ds_dir = _copy(exported, tmp_path / "bad")
    rng = np.random.default_rng(3)
    short = write_demonstrations(tmp_path / "short", [("pick", _episode(rng, 20))],
                                 {"simulator": "libero", "instructions": INSTRUCTIONS})
    other = export_lerobot(short, tmp_path / "short_lr")
    video = "videos/observation.images.image/chunk-000/file-000.mp4"
    (ds_dir / video).write_bytes((other / video).read_bytes())  # 20 frames for 51
    _refused(ds_dir, tmp_path / "d", "20 frames, but episode 2 needs frames up to 51")


def test_validate_lists_the_episodes(exported):
    episodes = validate_lerobot(exported)
    assert [(e.index, e.length, e.task) for e in episodes] == [
        (0, 17, "pick"), (1, 23, "place"), (2, 11, "pick")]
    assert [e.videos["observation.images.image"][1] for e in episodes] == [0, 17, 40]

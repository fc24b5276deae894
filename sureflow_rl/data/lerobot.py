"""LeRobot datasets (format v3.0) in and out of sureflow_rl's demonstration storage.

A LeRobot v3.0 dataset directory, as ``lerobot`` 0.4 writes it::

    meta/info.json                                  codebase_version "v3.0", fps, features, paths
    meta/stats.json                                 per-feature min/max/mean/std/count/quantiles
    meta/tasks.parquet                              the task strings (the index) -> task_index
    meta/episodes/chunk-000/file-000.parquet        one row per episode: length, tasks, where its
                                                    frames (data/...) and videos (videos/<key>/...)
                                                    are, from_timestamp / to_timestamp, stats/...
    data/chunk-000/file-000.parquet                 one row per frame, several episodes per file
    videos/<video_key>/chunk-000/file-000.mp4       one file per camera, episodes back to back

:func:`export_lerobot` writes a :class:`~sureflow_rl.data.storage.DemonstrationDataset` in this
layout, camera frames as mp4 video features (AV1 by default, LeRobot's own default);
:func:`import_lerobot` reads such a directory from local disk (nothing is downloaded), decodes the
frames once and writes our storage, which the replay buffer samples as usual
(:func:`~sureflow_rl.data.replay_buffer.make_demo_replay_buffer`).

Keys. LeRobot names columns with dots: ``observation.images.<camera>``, ``observation.state``,
``action``, ``next.reward``. By default (``key_map=None``) a column ``observation.images.<cam>``
maps to ``("observation", <cam>)`` when ``<cam>`` ends with ``image`` (LeRobot's LIBERO datasets
use ``image`` and ``wrist_image``, our names) and to ``("observation", "<cam>_image")`` otherwise;
every other dotted name is split into a nested key. A ``key_map`` ``{column: key}`` imports only
the columns it names. The per-frame columns LeRobot adds itself (``timestamp``, ``frame_index``,
``episode_index``, ``index``, ``task_index``) are read for the layout, not stored.

Tasks. LeRobot stores the instruction text only. Our storage keeps a task name beside it; the
export records the names in ``info.json`` (``"sureflow_rl": {"task_names": ...}``, which
``lerobot`` ignores) and the import reads them back; a dataset from elsewhere gets its names from
the text (``"pick up the cube"`` -> ``"pick_up_the_cube"``) or from ``task_names``.

Why by hand: ``lerobot`` itself cannot share this environment (it pins torch < 2.11) and TorchRL's
``LeRobotExperienceReplay`` reads hub snapshots through ``huggingface_hub`` and decodes with
torchcodec, which needs system FFmpeg libraries; this module needs only ``pyarrow`` and ``av``
(PyAV wheels bundle FFmpeg). The column-to-key mapping of each episode is TorchRL's
(:func:`torchrl.data.datasets.lerobot.lerobot_columns_to_tensordict`).
"""
from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import os
import re
import shutil
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data.datasets.lerobot import lerobot_columns_to_tensordict
from torchrl.data.vla import ACTION_KEY

from sureflow_rl.data.images import parse_image_size, resize_images

logger = logging.getLogger(__name__)

__all__ = [
    "LEROBOT_CODEBASE_VERSION",
    "CONTROL_HZ",
    "LeRobotEpisode",
    "LeRobotFormatError",
    "default_lerobot_column",
    "default_lerobot_key",
    "export_lerobot",
    "import_lerobot",
    "load_or_import_lerobot",
    "read_lerobot_episodes",
    "validate_lerobot",
]

LEROBOT_CODEBASE_VERSION = "v3.0"
#: Control rates of the simulators (Hz): a LeRobot dataset's ``fps``, frames being control steps.
#: Meta-World: 5 MuJoCo steps of 2.5 ms per action; LIBERO and robosuite: ``control_freq=20``.
CONTROL_HZ = {"metaworld": 80, "libero": 20, "robosuite": 20}

_INFO_PATH = "meta/info.json"
_STATS_PATH = "meta/stats.json"
_TASKS_PATH = "meta/tasks.parquet"
_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
_CHUNKS_SIZE = 1000            # files per chunk directory (LeRobot's default)
_DATA_FILE_MB = 100            # LeRobot's defaults for when a new file is started
_VIDEO_FILE_MB = 200
_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_IMAGE_PREFIX = "observation.images."
# the per-frame bookkeeping columns LeRobot writes itself (DEFAULT_FEATURES in lerobot)
_LEROBOT_INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
# our storage's bookkeeping entries, never exported as features
_OUR_INDEX_KEYS = ("episode", "step", "task_id", "success")


class LeRobotFormatError(ValueError):
    """A LeRobot dataset directory that cannot be read: names the file, column or episode."""


def _require(module: str, extra: str = "lerobot"):
    if importlib.util.find_spec(module) is None:
        raise ImportError(
            f"LeRobot datasets need {module}: `pip install sureflow_rl[{extra}]` (pyarrow, av)."
        )
    return importlib.import_module(module)


def _tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _nested(parts: Sequence[str]) -> NestedKey:
    return parts[0] if len(parts) == 1 else tuple(parts)


def default_lerobot_key(column: str) -> NestedKey:
    """Our key for LeRobot column ``column`` (the default import mapping).

    Examples:
        >>> default_lerobot_key("observation.images.wrist_image")
        ('observation', 'wrist_image')
        >>> default_lerobot_key("observation.images.top")
        ('observation', 'top_image')
        >>> default_lerobot_key("observation.state"), default_lerobot_key("action")
        (('observation', 'state'), 'action')
    """
    if column.startswith(_IMAGE_PREFIX):
        cam = column[len(_IMAGE_PREFIX):]
        return ("observation", cam if cam.endswith("image") else f"{cam}_image")
    return _nested(column.split("."))


def default_lerobot_column(key: NestedKey, is_image: bool) -> str:
    """The LeRobot column of our key ``key`` (the default export mapping).

    Examples:
        >>> default_lerobot_column(("observation", "image"), True)
        'observation.images.image'
        >>> default_lerobot_column(("next", "reward"), False)
        'next.reward'
    """
    parts = _tuple(key)
    if is_image:
        return _IMAGE_PREFIX + parts[-1]
    return ".".join(parts)


def _is_image(value: torch.Tensor) -> bool:
    """An image entry of our storage: uint8 ``[T, 3, H, W]``."""
    return value.dtype == torch.uint8 and value.ndim == 4 and value.shape[1] == 3


# --------------------------------------------------------------------------------------------
# export
# --------------------------------------------------------------------------------------------
@dataclass
class _Feature:
    key: NestedKey          # ours
    column: str             # LeRobot's
    video: bool
    shape: tuple[int, ...]  # per frame, LeRobot's order ([H, W, 3] for videos)
    dtype: str


def _export_features(dataset, key_map: Mapping[NestedKey, str] | None) -> list[_Feature]:
    """The features to write, from the dataset's stored keys (or ``key_map``'s)."""
    data = dataset.data
    # every stored entry but the root bookkeeping ones (episode, step, task_id, success)
    stored = [k for k in data.keys(include_nested=True, leaves_only=True)
              if not (isinstance(k, str) and k in _OUR_INDEX_KEYS)]
    if key_map is not None:
        missing = [k for k in key_map if _tuple(k) not in {_tuple(s) for s in stored}]
        if missing:
            raise KeyError(f"export_lerobot: the dataset has no {missing}; it has {stored}.")
        chosen = [(k, str(c)) for k, c in key_map.items()]
    else:
        chosen = [(k, default_lerobot_column(k, _is_image(data.get(k)))) for k in stored]
    if ACTION_KEY not in {_nested(_tuple(k)) for k, _ in chosen}:
        raise KeyError("export_lerobot: no 'action' among the exported keys.")
    features = []
    for key, column in chosen:
        if "/" in column or column in _LEROBOT_INDEX_COLUMNS:
            raise ValueError(f"export_lerobot: {column!r} (for {key!r}) is not a valid column "
                             f"name (no '/', none of {_LEROBOT_INDEX_COLUMNS}).")
        value = data.get(key)
        if _is_image(value):
            h, w = int(value.shape[2]), int(value.shape[3])
            features.append(_Feature(key, column, True, (h, w, 3), "video"))
        elif value.ndim <= 2 and value.dtype != torch.uint8:
            shape = (1,) if value.ndim == 1 else (int(value.shape[1]),)
            dtype = str(value.dtype).replace("torch.", "")
            features.append(_Feature(key, column, False, shape, dtype))
        else:
            raise ValueError(
                f"export_lerobot: {key!r} has per-step shape {tuple(value.shape[1:])} and dtype "
                f"{value.dtype}; LeRobot features here are images (uint8 [3, H, W]) or vectors.")
    return features


def _vector_stats(x: np.ndarray) -> dict[str, list]:
    """LeRobot's per-feature statistics of ``x`` ``[N, D]`` (over the frames)."""
    x = x.astype(np.float64)
    stats = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
    for q in _QUANTILES:
        stats[f"q{int(round(q * 100)):02d}"] = np.quantile(x, q, axis=0)
    out = {k: v.tolist() for k, v in stats.items()}
    out["count"] = [int(x.shape[0])]
    return out


def _image_stats(frames: np.ndarray, max_frames: int = 100) -> dict[str, list]:
    """LeRobot's image statistics: per channel, in [0, 1], shaped ``[3, 1, 1]``, over at most
    ``max_frames`` evenly spaced frames (LeRobot samples frames too)."""
    n = frames.shape[0]
    idx = np.linspace(0, n - 1, min(n, max_frames)).round().astype(int)
    px = frames[idx].reshape(-1, 3).astype(np.float64) / 255.0  # [N*H*W, 3] from [N, H, W, 3]
    stats = _vector_stats(px)
    out = {k: [[[v]] for v in vals] for k, vals in stats.items() if k != "count"}
    out["count"] = [int(len(idx))]
    return out


class _VideoWriter:
    """One camera's mp4 files: episodes encoded back to back, a new file past the size limit."""

    def __init__(self, root: Path, feature: _Feature, fps: int, options: dict[str, Any]):
        # SVT-AV1 prints its configuration to stderr for every file it opens; errors only,
        # unless the user asked for its log level
        os.environ.setdefault("SVT_LOG", "1")
        self.av = _require("av")
        self.root, self.feature, self.fps, self.options = root, feature, fps, options
        self.chunk = self.file = -1
        self.container = self.stream = None
        self.frames_in_file = 0
        self.bytes_in_file = 0

    def _open_next(self) -> None:
        self.close()
        self.file += 1
        if self.chunk < 0 or self.file >= _CHUNKS_SIZE:
            self.chunk, self.file = self.chunk + 1, 0
        path = self.root / _VIDEO_PATH.format(video_key=self.feature.column,
                                              chunk_index=self.chunk, file_index=self.file)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = self.av.open(str(path), "w")
        opts = {k: str(v) for k, v in self.options.items() if k not in ("vcodec", "pix_fmt")}
        self.stream = self.container.add_stream(self.options["vcodec"], rate=self.fps,
                                                options=opts)
        h, w, _ = self.feature.shape
        self.stream.width, self.stream.height = w, h
        self.stream.pix_fmt = self.options["pix_fmt"]
        self.frames_in_file = self.bytes_in_file = 0

    def write_episode(self, frames: np.ndarray) -> dict[str, Any]:
        """Encodes ``frames`` ``[T, H, W, 3]``; returns the episode's ``videos/<key>/...`` row."""
        if self.container is None or self.bytes_in_file >= _VIDEO_FILE_MB * 2**20:
            self._open_next()
        start = self.frames_in_file
        time_base = Fraction(1, self.fps)
        for image in frames:
            frame = self.av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts, frame.time_base = self.frames_in_file, time_base
            self.frames_in_file += 1
            self._mux(self.stream.encode(frame))
        key = f"videos/{self.feature.column}"
        return {f"{key}/chunk_index": self.chunk, f"{key}/file_index": self.file,
                f"{key}/from_timestamp": start / self.fps,
                f"{key}/to_timestamp": self.frames_in_file / self.fps}

    def _mux(self, packets) -> None:
        for packet in packets:
            self.bytes_in_file += packet.size
            self.container.mux(packet)

    def close(self) -> None:
        if self.container is not None:
            self._mux(self.stream.encode())  # flush the encoder
            self.container.close()
            self.container = self.stream = None

    def info(self) -> dict[str, Any]:
        """``features[<key>]["info"]`` of info.json (what lerobot's ``get_video_info`` reads)."""
        path = self.root / _VIDEO_PATH.format(video_key=self.feature.column, chunk_index=0,
                                              file_index=0)
        with self.av.open(str(path)) as container:
            stream = container.streams.video[0]
            return {"video.height": stream.height, "video.width": stream.width,
                    "video.codec": stream.codec_context.codec.canonical_name,
                    "video.pix_fmt": stream.pix_fmt, "video.is_depth_map": False,
                    "video.fps": self.fps, "video.channels": 3, "has_audio": False}


def _arrow_column(pa, values: np.ndarray, feature: _Feature):
    """A data-parquet column: scalars as values, vectors as fixed-size lists (what
    ``datasets.Sequence(length=D)`` stores)."""
    values = np.ascontiguousarray(values)
    if feature.shape == (1,):
        return pa.array(values.reshape(-1))
    flat = pa.array(values.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, feature.shape[0])


def _tasks_table(pa, instructions: Sequence[str]):
    """``meta/tasks.parquet``: a pandas frame indexed by the task text, as lerobot writes it with
    ``DataFrame.to_parquet`` (the index column and the pandas metadata that restores it)."""
    table = pa.table({"task_index": pa.array(range(len(instructions)), pa.int64()),
                      "__index_level_0__": pa.array(list(instructions), pa.string())})
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _instructions(dataset) -> list[str]:
    """One instruction text per task, distinct (LeRobot identifies a task by its text)."""
    texts = [dataset.instructions.get(t) or t.replace("_", " ") for t in dataset.tasks]
    seen: dict[str, str] = {}
    for task, text in zip(dataset.tasks, texts):
        if text in seen:
            raise ValueError(f"export_lerobot: tasks {seen[text]!r} and {task!r} share the "
                             f"instruction {text!r}; LeRobot keys tasks by their text.")
        seen[text] = task
    return texts


def export_lerobot(
    dataset,
    out_dir: str | os.PathLike,
    *,
    fps: int | None = None,
    key_map: Mapping[NestedKey, str] | None = None,
    robot_type: str | None = None,
    vcodec: str = "libsvtav1",
    pix_fmt: str = "yuv420p",
    crf: int = 30,
    gop: int = 2,
    overwrite: bool = False,
) -> Path:
    """Write a demonstration dataset as a LeRobot v3.0 dataset (camera frames as mp4 videos).

    The directory is written under a temporary name and renamed when complete, so ``out_dir``
    holds a whole dataset or nothing. The encoder settings are LeRobot's defaults (AV1 through
    SVT-AV1, ``yuv420p``, CRF 30, a key frame every 2 frames): frames come back within the codec's
    error, not bit-exact (``libx264`` with ``crf=0`` and ``pix_fmt="yuv444p"`` is near lossless).

    Args:
        dataset: a :class:`~sureflow_rl.data.storage.DemonstrationDataset`.
        out_dir: the dataset directory to create.
        fps: frames per second (the control rate); ``None``: from the dataset's simulator
            (:data:`CONTROL_HZ`).
        key_map: ``{our_key: column}``: what is exported, under which names; ``None``: every
            stored observation, the action and the ``("next", ...)`` flags, named by
            :func:`default_lerobot_column`.
        robot_type: info.json's ``robot_type`` (``None``: the dataset's simulator).
        vcodec, pix_fmt, crf, gop: the video encoder, its pixel format, quality and key-frame
            interval.
        overwrite: replace an existing ``out_dir``.

    Returns:
        ``out_dir``.

    Raises:
        FileExistsError: ``out_dir`` exists and ``overwrite`` is false (nothing is written).
        KeyError / ValueError: a key that the dataset lacks, a column name LeRobot refuses, a
            feature shape LeRobot cannot store, two tasks with one instruction, an unknown fps.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from sureflow_rl.data import write_demonstrations
        >>> ep = TensorDict({"observation": {
        ...     "image": torch.randint(0, 255, (4, 3, 64, 64), dtype=torch.uint8),
        ...     "state": torch.randn(4, 9)}, "action": torch.randn(4, 7)}, batch_size=[4])
        >>> ds = write_demonstrations(tempfile.mkdtemp() + "/d", [("reach", ep)],
        ...                           {"simulator": "libero"})
        >>> out = export_lerobot(ds, tempfile.mkdtemp() + "/lerobot")
        >>> sorted(p.name for p in out.iterdir())
        ['data', 'meta', 'videos']
        >>> info = json.loads((out / "meta" / "info.json").read_text())
        >>> feature = info["features"]["observation.images.image"]
        >>> info["codebase_version"], info["fps"], feature["dtype"], feature["shape"]
        ('v3.0', 20, 'video', [64, 64, 3])
    """
    pa = _require("pyarrow")
    pq = _require("pyarrow.parquet")
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"export_lerobot: {out} exists (pass overwrite=True).")
    simulator = dataset.metadata.get("simulator")
    if fps is None:
        if simulator not in CONTROL_HZ:
            raise ValueError(f"export_lerobot: no control rate known for simulator "
                             f"{simulator!r}; pass fps=...")
        fps = CONTROL_HZ[simulator]
    features = _export_features(dataset, key_map)
    texts = _instructions(dataset)
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    options = {"vcodec": vcodec, "pix_fmt": pix_fmt, "g": gop, "crf": crf}
    if vcodec == "libsvtav1":
        options["preset"] = 12  # LeRobot's default: the fastest SVT-AV1 preset
    writers = {f.column: _VideoWriter(tmp, f, int(fps), options) for f in features if f.video}
    try:
        episodes, stats = _write_frames(pa, pq, tmp, dataset, features, writers, int(fps))
    finally:
        for w in writers.values():
            w.close()
    _write_meta(pa, pq, tmp, dataset, features, writers, episodes, stats, texts, int(fps),
                robot_type or simulator)
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    logger.info("exported %d episodes (%d frames) to %s", len(episodes), len(dataset), out)
    return out


def _write_frames(pa, pq, root: Path, dataset, features, writers, fps: int):
    """The data parquet and the videos, episode by episode; returns the episode rows and the
    frames' per-feature values for the statistics."""
    task_ids = dataset.data["task_id"]
    rows: list[dict[str, Any]] = []
    vectors: dict[str, list[np.ndarray]] = {f.column: [] for f in features if not f.video}
    image_samples: dict[str, list[np.ndarray]] = {f.column: [] for f in features if f.video}
    writer = None
    path = root / _DATA_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    frame0 = 0
    for index, sl in enumerate(dataset.episode_slices()):
        episode = dataset.data[sl]
        length = sl.stop - sl.start
        task_index = int(task_ids[sl.start])
        columns: dict[str, Any] = {}
        row: dict[str, Any] = {"episode_index": index, "tasks": [task_index], "length": length,
                               "data/chunk_index": 0, "data/file_index": 0,
                               "dataset_from_index": frame0, "dataset_to_index": frame0 + length}
        for f in features:
            value = episode.get(f.key).numpy()
            if f.video:
                frames = value.transpose(0, 2, 3, 1)  # [T, 3, H, W] -> [T, H, W, 3]
                row.update(writers[f.column].write_episode(frames))
                image_samples[f.column].append(frames[:: max(1, length // 10)])
                row.update(_flat_stats(f.column, _image_stats(frames)))
            else:
                value = value.reshape(length, -1)
                columns[f.column] = _arrow_column(pa, value, f)
                vectors[f.column].append(value)
                row.update(_flat_stats(f.column, _vector_stats(value)))
        steps = np.arange(length)
        columns.update({
            "timestamp": pa.array((steps / fps).astype(np.float32)),
            "frame_index": pa.array(steps.astype(np.int64)),
            "episode_index": pa.array(np.full(length, index, np.int64)),
            "index": pa.array(np.arange(frame0, frame0 + length, dtype=np.int64)),
            "task_index": pa.array(np.full(length, task_index, np.int64)),
        })
        table = pa.table(columns)
        if writer is None:
            writer = pq.ParquetWriter(path, table.schema, compression="snappy")
        writer.write_table(table)
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
        rows.append(row)
        frame0 += length
    writer.close()
    stats = {c: _vector_stats(np.concatenate(v)) for c, v in vectors.items()}
    stats.update({c: _image_stats(np.concatenate(v)) for c, v in image_samples.items()})
    return rows, stats


def _flat_stats(column: str, stats: Mapping[str, list]) -> dict[str, Any]:
    """An episode row's ``stats/<column>/<stat>`` entries (lerobot's ``flatten_dict``)."""
    return {f"stats/{column}/{name}": np.asarray(v).tolist() for name, v in stats.items()}


def _write_meta(pa, pq, root: Path, dataset, features, writers, episodes, stats, texts,
                fps: int, robot_type) -> None:
    meta = root / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    for row in episodes:
        row["tasks"] = [texts[i] for i in row["tasks"]]
    ep_path = root / _EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episodes), ep_path)
    pq.write_table(_tasks_table(pa, texts), root / _TASKS_PATH)
    feats: dict[str, Any] = {}
    for f in features:
        if f.video:
            feats[f.column] = {"dtype": "video", "shape": list(f.shape),
                               "names": ["height", "width", "channels"],
                               "info": writers[f.column].info()}
        else:
            feats[f.column] = {"dtype": f.dtype, "shape": list(f.shape), "names": None}
    for name, dtype in zip(_LEROBOT_INDEX_COLUMNS, ("float32", "int64", "int64", "int64",
                                                     "int64")):
        feats[name] = {"dtype": dtype, "shape": [1], "names": None}
    info = {
        "codebase_version": LEROBOT_CODEBASE_VERSION, "robot_type": robot_type,
        "total_episodes": len(episodes), "total_frames": len(dataset),
        "total_tasks": len(texts), "chunks_size": _CHUNKS_SIZE,
        "data_files_size_in_mb": _DATA_FILE_MB, "video_files_size_in_mb": _VIDEO_FILE_MB,
        "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
        "data_path": _DATA_PATH,
        "video_path": _VIDEO_PATH if writers else None, "features": feats,
        # ignored by lerobot; gives the import our task names and simulator back
        "sureflow_rl": {"task_names": dict(zip(texts, dataset.tasks)),
                        "simulator": dataset.metadata.get("simulator"),
                        "keys": {f.column: ".".join(_tuple(f.key)) for f in features}},
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "stats.json").write_text(json.dumps(stats, indent=4))


# --------------------------------------------------------------------------------------------
# import
# --------------------------------------------------------------------------------------------
@dataclass
class LeRobotEpisode:
    """One validated episode of a LeRobot dataset: where its frames and videos are."""

    index: int
    length: int
    task: str               # our task name
    instruction: str        # LeRobot's task text
    data_file: Path
    videos: dict[str, tuple[Path, int]]  # column -> (file, first frame in it)


def _load_info(root: Path) -> dict[str, Any]:
    path = root / _INFO_PATH
    if not path.is_file():
        raise LeRobotFormatError(f"{root}: no {_INFO_PATH}: not a LeRobot dataset directory.")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise LeRobotFormatError(f"{path}: not valid JSON ({err}).") from err
    for key in ("codebase_version", "fps", "features", "data_path"):
        if key not in info:
            raise LeRobotFormatError(f"{path}: no {key!r}.")
    version = str(info["codebase_version"])
    if not version.startswith("v3."):
        raise LeRobotFormatError(
            f"{path}: codebase_version {version!r}; this reader reads format v3.x "
            "(convert older datasets with lerobot's convert_dataset_v21_to_v30).")
    return info


def _import_columns(info: dict[str, Any], key_map: Mapping[str, NestedKey] | None,
                    path: Path) -> dict[str, NestedKey]:
    features = info["features"]
    if key_map is None:
        key_map = {c: default_lerobot_key(c) for c in features
                   if c not in _LEROBOT_INDEX_COLUMNS}
    missing = [c for c in key_map if c not in features]
    if missing:
        raise LeRobotFormatError(f"{path}: no column(s) {missing}; the features are "
                                 f"{sorted(features)}.")
    if ACTION_KEY not in {_nested(_tuple(k)) for k in key_map.values()}:
        raise LeRobotFormatError(f"{path}: no column maps to 'action' (key_map {dict(key_map)}).")
    for column in key_map:
        ft = features[column]
        shape = tuple(ft.get("shape", ()))
        if ft.get("dtype") == "video":
            if len(shape) != 3 or shape[-1] != 3:
                raise LeRobotFormatError(f"{path}: video column {column!r} has shape {shape}; "
                                         "expected [H, W, 3].")
        elif ft.get("dtype") in ("image", "string") or len(shape) != 1:
            raise LeRobotFormatError(
                f"{path}: column {column!r} is {ft.get('dtype')} of shape {shape}; this reader "
                "imports video features and vectors (shape [D]).")
    return dict(key_map)


def _episode_rows(pq, root: Path) -> list[dict[str, Any]]:
    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        raise LeRobotFormatError(f"{root}: no meta/episodes/*/*.parquet.")
    rows = []
    for file in files:
        table = pq.read_table(file)
        keep = [c for c in table.column_names if not c.startswith("stats/")]
        rows.extend(table.select(keep).to_pylist())
    return sorted(rows, key=lambda r: int(r["episode_index"]))


def _slug(text: str) -> str:
    return re.sub(r"[^0-9a-zA-Z]+", "_", text).strip("_").lower() or "task"


def validate_lerobot(
    root: str | os.PathLike,
    key_map: Mapping[str, NestedKey] | None = None,
    *,
    task_names: Mapping[str, str] | None = None,
) -> list[LeRobotEpisode]:
    """Checks a LeRobot v3.0 dataset directory before anything is read in full.

    Checks info.json (version, the mapped columns and their shapes), the episode table (its
    columns, one task per episode, contiguous frame ranges), the data files (they exist and hold
    the mapped columns) and the video files (they exist and hold every episode's frames).

    Args:
        root: the dataset directory.
        key_map: ``{column: our_key}``; ``None``: every feature (:func:`default_lerobot_key`).
        task_names: ``{task text: our task name}`` (default: from info.json's ``sureflow_rl``
            entry, else from the text).

    Returns:
        the episodes, in order.

    Raises:
        LeRobotFormatError: the first problem found, naming the file, column or episode.
    """
    pq = _require("pyarrow.parquet")
    root = Path(root)
    info = _load_info(root)
    columns = _import_columns(info, key_map, root / _INFO_PATH)
    rows = _episode_rows(pq, root)
    tasks = _task_texts(pq, root)
    names = {**(info.get("sureflow_rl") or {}).get("task_names", {}), **dict(task_names or {})}
    video_cols = [c for c in columns if info["features"][c]["dtype"] == "video"]
    fps = float(info["fps"])
    episodes = []
    for row in rows:
        where = f"{root}: episode {row.get('episode_index')}"
        for need in ("episode_index", "length", "tasks", "data/chunk_index", "data/file_index",
                     "dataset_from_index", "dataset_to_index"):
            if need not in row:
                raise LeRobotFormatError(f"{where}: the episode table has no {need!r}.")
        length = int(row["length"])
        if int(row["dataset_to_index"]) - int(row["dataset_from_index"]) != length:
            raise LeRobotFormatError(f"{where}: dataset_from/to_index span "
                                     f"{row['dataset_from_index']}..{row['dataset_to_index']}, "
                                     f"but length is {length}.")
        texts = list(row["tasks"])
        if len(texts) != 1:
            raise LeRobotFormatError(f"{where}: {len(texts)} tasks {texts}; our storage keeps "
                                     "one task per episode.")
        text = str(texts[0])
        if tasks and text not in tasks:
            raise LeRobotFormatError(f"{where}: task {text!r} is not in {_TASKS_PATH}.")
        data_file = root / info["data_path"].format(chunk_index=int(row["data/chunk_index"]),
                                                    file_index=int(row["data/file_index"]))
        if not data_file.is_file():
            raise LeRobotFormatError(f"{where}: its data file {data_file} is missing.")
        videos = {}
        for col in video_cols:
            videos[col] = _video_span(root, info, row, col, length, fps, where)
        episodes.append(LeRobotEpisode(int(row["episode_index"]), length,
                                       names.get(text, _slug(text)), text, data_file, videos))
    _check_data_files(pq, episodes, columns, info)
    _check_video_files(episodes, video_cols)
    return episodes


def _task_texts(pq, root: Path) -> set[str]:
    path = root / _TASKS_PATH
    if not path.is_file():
        raise LeRobotFormatError(f"{root}: no {_TASKS_PATH}.")
    table = pq.read_table(path)
    name = next((c for c in ("task", "__index_level_0__") if c in table.column_names), None)
    if name is None:
        raise LeRobotFormatError(f"{path}: no task text column (index or 'task').")
    return {str(t) for t in table.column(name).to_pylist()}


def _video_span(root: Path, info, row, col: str, length: int, fps: float, where: str):
    """(file, first frame) of episode ``row``'s frames of video ``col``."""
    key = f"videos/{col}"
    for need in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
        if f"{key}/{need}" not in row:
            raise LeRobotFormatError(f"{where}: the episode table has no '{key}/{need}'.")
    path = root / info["video_path"].format(video_key=col,
                                            chunk_index=int(row[f"{key}/chunk_index"]),
                                            file_index=int(row[f"{key}/file_index"]))
    if not path.is_file():
        raise LeRobotFormatError(f"{where}: its video file {path} is missing.")
    start = float(row[f"{key}/from_timestamp"]) * fps
    span = (float(row[f"{key}/to_timestamp"]) - float(row[f"{key}/from_timestamp"])) * fps
    if abs(start - round(start)) > 1e-3 or abs(span - length) > 0.5:
        raise LeRobotFormatError(
            f"{where}: {col} spans {row[f'{key}/from_timestamp']}..{row[f'{key}/to_timestamp']} s"
            f" at {fps} fps, which is not {length} frames from a frame boundary.")
    return path, int(round(start))


def _check_data_files(pq, episodes: Sequence[LeRobotEpisode], columns, info) -> None:
    """Every data file holds the mapped vector columns and each episode's frame count."""
    vector_cols = [c for c in columns if info["features"][c]["dtype"] != "video"]
    by_file: dict[Path, list[LeRobotEpisode]] = {}
    for ep in episodes:
        by_file.setdefault(ep.data_file, []).append(ep)
    for path, eps in by_file.items():
        schema = pq.read_schema(path)
        missing = [c for c in [*vector_cols, "episode_index", "frame_index"]
                   if c not in schema.names]
        if missing:
            raise LeRobotFormatError(f"{path}: no column(s) {missing}.")
        counts = np.bincount(pq.read_table(path, columns=["episode_index"])
                             .column(0).to_numpy(), minlength=1)
        for ep in eps:
            n = int(counts[ep.index]) if ep.index < len(counts) else 0
            if n != ep.length:
                raise LeRobotFormatError(f"{path}: episode {ep.index} has {n} frames, the "
                                         f"episode table says {ep.length}.")


def _check_video_files(episodes: Sequence[LeRobotEpisode], video_cols) -> None:
    """Every video file holds the frames its episodes reach (from the stream's frame count)."""
    if not video_cols:
        return
    av = _require("av")
    needed: dict[Path, tuple[int, int]] = {}
    for ep in episodes:
        for col in video_cols:
            path, start = ep.videos[col]
            end = start + ep.length
            if end > needed.get(path, (0, -1))[0]:
                needed[path] = (end, ep.index)
    for path, (end, index) in needed.items():
        with av.open(str(path)) as container:
            frames = int(container.streams.video[0].frames)
        if frames and frames < end:
            raise LeRobotFormatError(f"{path}: {frames} frames, but episode {index} needs "
                                     f"frames up to {end}.")


class _VideoReader:
    """Sequential decoding of the files of one camera (episodes are read in file order; a jump
    backwards or to another file seeks)."""

    def __init__(self, fps: float):
        self.av = _require("av")
        self.fps = fps
        self.path: Path | None = None
        self.container = None
        self.frames: Iterator[Any] | None = None
        self.next_index = 0

    def _open(self, path: Path, start: int) -> None:
        self.close()
        self.container = self.av.open(str(path))
        stream = self.container.streams.video[0]
        stream.thread_type = "AUTO"
        if start > 0:
            self.container.seek(int(start / self.fps / stream.time_base), stream=stream,
                                backward=True, any_frame=False)
        self.frames = self.container.decode(stream)
        self.path, self.next_index = path, -1

    def read(self, path: Path, start: int, length: int) -> np.ndarray:
        """Frames ``start .. start + length`` of ``path`` as ``[length, H, W, 3]`` uint8."""
        if self.path != path or start < self.next_index or self.next_index < 0 and start:
            self._open(path, start)
        out = []
        while len(out) < length:
            frame = next(self.frames, None)
            if frame is None:
                raise LeRobotFormatError(f"{path}: ends before frame {start + len(out)}.")
            index = int(round(float(frame.pts * frame.time_base) * self.fps))
            if index < start + len(out):
                continue  # decoded from the key frame before the start
            if index != start + len(out):
                raise LeRobotFormatError(f"{path}: frame {start + len(out)} is missing (the next "
                                         f"decoded frame is {index}).")
            out.append(frame.to_ndarray(format="rgb24"))
        self.next_index = start + length
        return np.stack(out)

    def close(self) -> None:
        if self.container is not None:
            self.container.close()
            self.container = self.frames = None


def _vector(table, column: str, shape: tuple[int, ...]) -> np.ndarray:
    """Column ``column`` of a data file as ``[rows, D]`` (fixed-size or plain lists, scalars)."""
    array = table.column(column).combine_chunks()
    if hasattr(array, "flatten") and array.type.num_fields == 1:
        flat = array.flatten().to_numpy(zero_copy_only=False)
        width = len(flat) // max(len(array), 1)
        if width * len(array) != len(flat) or width != shape[0]:
            raise LeRobotFormatError(f"column {column!r}: rows of {width} values, features say "
                                     f"{shape}.")
        return flat.reshape(len(array), width)
    values = array.to_numpy(zero_copy_only=False)
    if shape != (1,):
        raise LeRobotFormatError(f"column {column!r}: scalars, features say {shape}.")
    return values.reshape(-1, 1)


def read_lerobot_episodes(
    root: str | os.PathLike,
    key_map: Mapping[str, NestedKey] | None = None,
    *,
    image_size: int | Sequence[int] | None = None,
    task_names: Mapping[str, str] | None = None,
    episodes: Sequence[LeRobotEpisode] | None = None,
) -> Iterator[tuple[LeRobotEpisode, TensorDictBase]]:
    """Streams a LeRobot v3.0 dataset as ``(episode, TensorDict [T])`` in our key schema.

    Images come out ``uint8 [T, 3, H, W]`` (resized to ``image_size`` when given), vectors
    ``[T, D]`` in their stored dtype, ``("next", ...)`` flags ``[T, 1]``.

    Args:
        root, key_map, task_names: see :func:`validate_lerobot`.
        image_size: optional resize of every camera to ``(H, W)`` (or an int).
        episodes: the already validated episodes (default: validated here).
    """
    pq = _require("pyarrow.parquet")
    root = Path(root)
    info = _load_info(root)
    columns = _import_columns(info, key_map, root / _INFO_PATH)
    if episodes is None:
        episodes = validate_lerobot(root, key_map, task_names=task_names)
    fps = float(info["fps"])
    size = parse_image_size(image_size)
    vector_cols = [c for c in columns if info["features"][c]["dtype"] != "video"]
    readers = {c: _VideoReader(fps) for c in columns if info["features"][c]["dtype"] == "video"}
    table_path, columns_np, order, frame = None, {}, None, None
    try:
        for ep in episodes:
            if ep.data_file != table_path:
                # the data file's columns as arrays, once per file (it holds many episodes)
                table_path = ep.data_file
                table = pq.read_table(table_path,
                                      columns=[*vector_cols, "episode_index", "frame_index"])
                order = table.column("episode_index").to_numpy()
                frame = table.column("frame_index").to_numpy()
                columns_np = {col: _vector(table, col, tuple(info["features"][col]["shape"]))
                              for col in vector_cols}
            rows = np.flatnonzero(order == ep.index)
            rows = rows[np.argsort(frame[rows], kind="stable")]
            data: dict[str, Any] = {col: torch.from_numpy(np.ascontiguousarray(values[rows]))
                                    for col, values in columns_np.items()}
            for col, reader in readers.items():
                path, start = ep.videos[col]
                frames = torch.from_numpy(reader.read(path, start, ep.length))
                data[col] = resize_images(frames.permute(0, 3, 1, 2).contiguous(), size)
            yield ep, lerobot_columns_to_tensordict(data, key_map=columns)
    finally:
        for reader in readers.values():
            reader.close()


def import_lerobot(
    root: str | os.PathLike,
    out_dir: str | os.PathLike,
    key_map: Mapping[str, NestedKey] | None = None,
    *,
    image_size: int | Sequence[int] | None = None,
    task_names: Mapping[str, str] | None = None,
    simulator: str | None = None,
    metadata: Mapping[str, Any] | None = None,
    overwrite: bool = False,
):
    """Import a LeRobot v3.0 dataset directory into our demonstration storage.

    The whole directory is validated first (:func:`validate_lerobot`): a bad dataset raises
    naming the column, file or episode, and nothing is written. Then the episodes stream one at
    a time into a :class:`~sureflow_rl.data.storage.DemonstrationWriter`, their frames decoded
    once (training then reads memory-mapped uint8, never a video).

    Args:
        root: the LeRobot dataset directory.
        out_dir: the demonstration dataset to create.
        key_map, task_names: see :func:`validate_lerobot`.
        image_size: see :func:`read_lerobot_episodes`.
        simulator: the metadata's simulator (default: info.json's ``sureflow_rl`` entry, else
            ``"lerobot"``).
        metadata: extra metadata entries.
        overwrite: replace an existing dataset at ``out_dir``.

    Returns:
        the written :class:`~sureflow_rl.data.storage.DemonstrationDataset`.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from sureflow_rl.data import write_demonstrations
        >>> ep = TensorDict({"observation": {"state": torch.randn(6, 4)},
        ...                  "action": torch.randn(6, 2)}, batch_size=[6])
        >>> ds = write_demonstrations(tempfile.mkdtemp() + "/d", [("reach", ep)],
        ...                           {"instructions": {"reach": "reach the goal"}})
        >>> src = export_lerobot(ds, tempfile.mkdtemp() + "/lerobot", fps=10)
        >>> back = import_lerobot(src, tempfile.mkdtemp() + "/back")
        >>> back.tasks, back.instructions, torch.equal(back.data["action"], ds.data["action"])
        (['reach'], {'reach': 'reach the goal'}, True)
    """
    from sureflow_rl.data.storage import DemonstrationWriter

    root = Path(root)
    info = _load_info(root)
    episodes = validate_lerobot(root, key_map, task_names=task_names)
    ours = info.get("sureflow_rl") or {}
    columns = _import_columns(info, key_map, root / _INFO_PATH)
    meta: dict[str, Any] = {
        "simulator": simulator or ours.get("simulator") or "lerobot",
        "source": "lerobot", "source_dir": str(root), "fps": info["fps"],
        "lerobot_codebase_version": info["codebase_version"],
        "key_map": {c: ".".join(_tuple(k)) for c, k in columns.items()},
    }
    if image_size is not None:
        meta["image_size"] = [image_size] * 2 if isinstance(image_size, int) else list(image_size)
    meta.update(dict(metadata or {}))
    logger.info("importing %d LeRobot episodes (%d frames) from %s", len(episodes),
                sum(e.length for e in episodes), root)
    writer = DemonstrationWriter(out_dir, meta, overwrite=overwrite)
    for ep, td in read_lerobot_episodes(root, key_map, image_size=image_size,
                                        episodes=episodes):
        writer.add_episode(td, task=ep.task, instruction=ep.instruction)
    # on an error above the directory stays partial (no COMPLETE marker): loading refuses it
    return writer.close()


def _fingerprint(root: Path, key_map, image_size) -> str:
    """What an import depends on: the metadata files' bytes, the data and video files' sizes
    and modification times, the key map and the image size."""
    h = hashlib.sha256()
    h.update(json.dumps([str(root.resolve()), None if key_map is None else
                         {c: list(_tuple(k)) for c, k in key_map.items()},
                         image_size], sort_keys=True).encode())
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = str(path.relative_to(root))
        h.update(rel.encode())
        if rel.startswith("meta/"):
            h.update(path.read_bytes())
        else:
            stat = path.stat()
            h.update(f"{stat.st_size}:{stat.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def load_or_import_lerobot(
    root: str | os.PathLike,
    cache_dir: str | os.PathLike | None = None,
    key_map: Mapping[str, NestedKey] | None = None,
    *,
    image_size: int | Sequence[int] | None = None,
    task_names: Mapping[str, str] | None = None,
):
    """The LeRobot dataset ``root`` in our storage, imported once.

    The import lands in ``<cache_dir>/<name>-<fingerprint>`` (``cache_dir=None``: the user
    cache's ``lerobot/``), the fingerprint covering the dataset's files and the import options:
    a later call with the same dataset and options loads it; a changed dataset is imported anew.

    Args:
        root, key_map, image_size, task_names: see :func:`import_lerobot`.
        cache_dir: where imports are kept.

    Returns:
        the :class:`~sureflow_rl.data.storage.DemonstrationDataset`.
    """
    from sureflow_rl._cache_root import cache_root
    from sureflow_rl.data.storage import DemonstrationDataset, dataset_status

    root = Path(root)
    _load_info(root)  # a clear error before anything is hashed
    size = list(image_size) if isinstance(image_size, (list, tuple)) else image_size
    base = Path(cache_dir) if cache_dir is not None else cache_root() / "lerobot"
    out = base / f"{root.name}-{_fingerprint(root, key_map, size)}"
    if dataset_status(out) == "complete":
        return DemonstrationDataset.load(out)
    return import_lerobot(root, out, key_map, image_size=image_size, task_names=task_names,
                          overwrite=True)

"""Import LIBERO / robomimic HDF5 demonstrations into sureflow_rl's demonstration storage.

LIBERO (and robomimic) ship demonstrations as one HDF5 file per task::

    data/                               attrs: problem_info (JSON, "language_instruction"),
                                               env_args (JSON), bddl_file_name
    data/demo_<i>/                      attrs: num_samples
    data/demo_<i>/actions               (T, 7) float
    data/demo_<i>/obs/agentview_rgb     (T, H, W, 3) uint8, upside down (OpenGL)
    data/demo_<i>/obs/eye_in_hand_rgb   (T, H, W, 3) uint8, upside down
    data/demo_<i>/obs/joint_states      (T, 7)     obs/gripper_states (T, 2)
    data/demo_<i>/obs/ee_states         (T, 6)     obs/ee_pos (T, 3), obs/ee_ori (T, 3)
    data/demo_<i>/rewards, dones        (T,)
    data/demo_<i>/states, robot_states  (T, D)

:func:`read_hdf5_demos` validates such files (from the dataset shapes only, before any data is
read) and streams them one demonstration at a time as ``TensorDict`` episodes in our key schema
(``("observation", "image")`` uint8 ``[T, 3, H, W]`` upright, ``("observation", "state")``
float32, ``"action"`` float32, ...). :func:`import_hdf5` writes those episodes into the
demonstration storage of :mod:`sureflow_rl.data.storage`.

Why by hand: neither TorchRL nor tensordict reads robomimic-layout HDF5 files
(``torchrl.data.datasets`` downloads fixed datasets from hubs, which cannot run offline here, and
loads whole files), so this module reads them with ``h5py`` directly, streaming demo by demo.

Image orientation: LIBERO renders, and stores, its camera images upside down. With
``flip_images=True`` (the default) images are rotated by 180 degrees (``img[::-1, ::-1]``), which
is what LIBERO's own loaders and TorchRL's ``LiberoEnv(flip_image=True)`` do, so imported
demonstrations match what :func:`sureflow_rl.envs.libero.make_libero_env` observes.

The examples read ``libero_dir``, a directory standing in for a downloaded LIBERO suite: it holds
``open_the_drawer_demo.hdf5``, 2 demos of 5 steps in the schema above with 8x8 images (written by
``sureflow_rl/conftest.py`` when the examples run under pytest).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import logging
import os
import re
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import numpy as np
import torch
from tensordict import NestedKey, TensorDict
from torchrl.data.vla import ACTION_KEY, IMAGE_KEY, OBSERVATION_KEY, STATE_KEY

from sureflow_rl.data.images import parse_image_size, resize_images

_has_h5py = importlib.util.find_spec("h5py") is not None

logger = logging.getLogger(__name__)

__all__ = [
    "LIBERO_KEY_MAP",
    "ROBOMIMIC_KEY_MAP",
    "HDF5Demo",
    "list_hdf5_files",
    "validate_hdf5",
    "read_hdf5_demos",
    "import_hdf5",
    "export_hdf5",
    "LIBERO_SOURCE_DIMS",
    "ROBOMIMIC_SOURCE_DIMS",
]

SourceKey = Union[str, tuple[str, ...]]

#: LIBERO's obs names -> our keys. A tuple of sources is concatenated along the last dim
#: (9-d proprio: 7 joint positions + 2 gripper finger positions, matching ``make_libero_env``).
LIBERO_KEY_MAP: dict[SourceKey, NestedKey] = {
    "agentview_rgb": IMAGE_KEY,
    "eye_in_hand_rgb": (OBSERVATION_KEY, "wrist_image"),
    ("joint_states", "gripper_states"): STATE_KEY,
}

#: robomimic / robosuite obs names -> our keys (robomimic image datasets).
ROBOMIMIC_KEY_MAP: dict[SourceKey, NestedKey] = {
    "agentview_image": IMAGE_KEY,
    "robot0_eye_in_hand_image": (OBSERVATION_KEY, "wrist_image"),
    ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"): STATE_KEY,
}

#: Widths of the obs entries that a key map concatenates (what :func:`export_hdf5` splits back).
LIBERO_SOURCE_DIMS: dict[str, int] = {"joint_states": 7, "gripper_states": 2}
ROBOMIMIC_SOURCE_DIMS: dict[str, int] = {
    "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2,
}

_DEMO_RE = re.compile(r"^demo_(\d+)$")


def _require_h5py():
    if not _has_h5py:
        raise ImportError(
            "Reading HDF5 demonstrations needs h5py: `pip install sureflow_rl[sim]` "
            "(or `pip install h5py`)."
        )
    import h5py

    return h5py


def _as_tuple_key(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _is_image_key(key: NestedKey, image_keys: Sequence[NestedKey] | None) -> bool:
    key = _as_tuple_key(key)
    if image_keys is not None:
        return key in {_as_tuple_key(k) for k in image_keys}
    # our schema: ("observation", "image"), ("observation", "wrist_image"), ...
    return key[-1].endswith("image")


def _normalize_key_map(
    key_map: Mapping[SourceKey, NestedKey],
) -> list[tuple[tuple[str, ...], NestedKey]]:
    if not key_map:
        raise ValueError("key_map must map at least one obs key to an output key.")
    out = []
    seen: set[tuple[str, ...]] = set()
    for src, dst in key_map.items():
        sources = (src,) if isinstance(src, str) else tuple(src)
        if not sources or not all(isinstance(s, str) for s in sources):
            raise ValueError(f"key_map source {src!r} must be a str or a tuple of str.")
        dst_t = _as_tuple_key(dst)
        if dst_t in seen:
            raise ValueError(f"key_map maps several sources to the same output key {dst!r}.")
        seen.add(dst_t)
        out.append((sources, dst_t if len(dst_t) > 1 else dst_t[0]))
    return out


def list_hdf5_files(paths_or_dir: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """Resolve a file, a directory (searched recursively for ``*.hdf5`` / ``*.h5``) or a list.

    Raises:
        FileNotFoundError: a named path does not exist, or a directory holds no HDF5 file.

    Examples:
        >>> import tempfile
        >>> list_hdf5_files(tempfile.mkdtemp())  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        FileNotFoundError: no *.hdf5 / *.h5 file under ...
    """
    if isinstance(paths_or_dir, (str, os.PathLike)):
        paths_or_dir = [paths_or_dir]
    files: list[Path] = []
    for p in paths_or_dir:
        p = Path(p)
        if p.is_dir():
            found = sorted(q for q in p.rglob("*") if q.is_file() and q.suffix in (".hdf5", ".h5"))
            if not found:
                raise FileNotFoundError(f"no *.hdf5 / *.h5 file under {p}")
            files.extend(found)
        elif p.is_file():
            files.append(p)
        else:
            raise FileNotFoundError(f"HDF5 demonstration file not found: {p}")
    return files


def _task_from_path(path: Path) -> str:
    # LIBERO names its files "<task>_demo.hdf5"
    stem = path.stem
    return stem[: -len("_demo")] if stem.endswith("_demo") else stem


def _decode_attr(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray) and value.dtype.kind in "SO" and value.size == 1:
        return _decode_attr(value.reshape(-1)[0])
    return value


@dataclass
class HDF5Demo:
    """One validated demonstration: where it is and what it holds.

    Attributes:
        path: the HDF5 file.
        demo: the demo group name (``"demo_3"``).
        task: the task name (LIBERO: the file name without ``_demo.hdf5``).
        instruction: the language instruction.
        length: number of steps ``T``.
        episode: the ``[T]`` TensorDict (filled in by :func:`read_hdf5_demos`).
    """

    path: Path
    demo: str
    task: str
    instruction: str
    length: int
    episode: TensorDict | None = field(default=None, repr=False)

    def __iter__(self):
        # so that ``for task, instruction, episode in read_hdf5_demos(...)`` works
        yield self.task
        yield self.instruction
        yield self.episode


def _read_instruction(f, path: Path, instruction) -> str:
    if instruction is not None:
        if callable(instruction):
            return str(instruction(path))
        if isinstance(instruction, Mapping):
            task = _task_from_path(path)
            if task not in instruction:
                raise KeyError(f"{path}: no instruction given for task {task!r} in `instruction`.")
            return str(instruction[task])
        return str(instruction)
    attrs = f["data"].attrs
    if "problem_info" not in attrs:
        raise KeyError(
            f"{path}: data.attrs has no 'problem_info' (LIBERO's JSON with "
            "'language_instruction'); for robomimic files pass instruction=..."
        )
    raw = _decode_attr(attrs["problem_info"])
    try:
        info = json.loads(raw) if isinstance(raw, str) else dict(raw)
    except (json.JSONDecodeError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: data.attrs['problem_info'] is not valid JSON: {err}") from err
    text = info.get("language_instruction")  # LIBERO's problem_info field, not a TensorDict key
    if not isinstance(text, str) or not text.strip():
        raise ValueError(
            f"{path}: data.attrs['problem_info'] has no non-empty 'language_instruction'."
        )
    return text.strip()


def _sorted_demos(f, path: Path) -> list[str]:
    if "data" not in f:
        raise KeyError(f"{path}: no 'data' group (expected robomimic/LIBERO layout data/demo_<i>).")
    names = [n for n in f["data"].keys() if _DEMO_RE.match(n)]
    if not names:
        raise ValueError(f"{path}: 'data' holds no demo_<i> group.")
    return sorted(names, key=lambda n: int(_DEMO_RE.match(n).group(1)))


def _validate_demo(
    f, path: Path, demo: str, key_map, action_key: str, image_keys, optional_keys
) -> int:
    h5py = _require_h5py()
    grp = f["data"][demo]
    where = f"{path} data/{demo}"
    if action_key not in grp:
        raise KeyError(f"{where}: missing key '{action_key}'.")
    actions = grp[action_key]
    if actions.ndim != 2:
        raise ValueError(f"{where}/{action_key}: expected shape (T, A), got {actions.shape}.")
    length = int(actions.shape[0])
    if length == 0:
        raise ValueError(f"{where}/{action_key}: empty demonstration (T = 0).")
    if "num_samples" in grp.attrs and int(grp.attrs["num_samples"]) != length:
        raise ValueError(
            f"{where}: attrs['num_samples'] = {int(grp.attrs['num_samples'])} but "
            f"'{action_key}' has {length} steps."
        )
    if "obs" not in grp or not isinstance(grp["obs"], h5py.Group):
        raise KeyError(f"{where}: missing group 'obs'.")
    obs = grp["obs"]
    for sources, dst in key_map:
        is_image = _is_image_key(dst, image_keys)
        if is_image and len(sources) != 1:
            raise ValueError(f"key_map: image output {dst!r} must come from a single obs key.")
        for src in sources:
            if src not in obs:
                raise KeyError(f"{where}: missing key 'obs/{src}' (for {dst!r}).")
            d = obs[src]
            if not isinstance(d, h5py.Dataset):
                raise ValueError(f"{where}: 'obs/{src}' is a group, not a dataset.")
            if d.shape[0] != length:
                raise ValueError(
                    f"{where}: ragged lengths: 'obs/{src}' has {d.shape[0]} steps but "
                    f"'{action_key}' has {length}."
                )
            if is_image:
                if d.ndim != 4 or d.shape[-1] != 3 or d.dtype != np.uint8:
                    raise ValueError(
                        f"{where}/obs/{src}: expected a uint8 image of shape (T, H, W, 3), got "
                        f"{d.dtype} {d.shape}."
                    )
            elif d.ndim > 2 or d.dtype.kind not in "biuf":
                raise ValueError(
                    f"{where}/obs/{src}: expected a numeric (T,) or (T, D) array, got "
                    f"{d.dtype} {d.shape}."
                )
    for key in optional_keys:
        if key in grp and grp[key].shape[0] != length:
            raise ValueError(
                f"{where}: ragged lengths: '{key}' has {grp[key].shape[0]} steps but "
                f"'{action_key}' has {length}."
            )
    return length


def validate_hdf5(
    path: str | os.PathLike,
    key_map: Mapping[SourceKey, NestedKey] | None = None,
    *,
    action_key: str = "actions",
    image_keys: Sequence[NestedKey] | None = None,
    instruction: str | Mapping[str, str] | Callable[[Path], str] | None = None,
) -> list[HDF5Demo]:
    """Check one HDF5 file against the LIBERO / robomimic schema, reading only shapes and attrs.

    Args:
        path: the HDF5 file.
        key_map: ``{obs_key or (obs_keys, ...): our_key}``; a tuple of obs keys is concatenated
            along the last dim. Defaults to :data:`LIBERO_KEY_MAP`.
        action_key: the per-demo action dataset. Defaults to ``"actions"``.
        image_keys: output keys holding images. Defaults to those whose last part ends with
            ``"image"``.
        instruction: the language instruction (a str, ``{task: str}``, or ``f(path) -> str``).
            Defaults to ``data.attrs["problem_info"]["language_instruction"]`` (LIBERO).

    Returns:
        the demos (without their episodes), sorted by demo index.

    Raises:
        KeyError: a missing group / key / ``problem_info``, naming the file, demo and key.
        ValueError: ragged lengths, a wrong image shape or dtype, an invalid ``problem_info``.

    Examples:
        >>> demos = validate_hdf5(f"{libero_dir}/open_the_drawer_demo.hdf5")  # 2 demos, 5 steps
        >>> demos[0].task, demos[0].instruction, demos[0].length
        ('open_the_drawer', 'open the drawer', 5)
    """
    h5py = _require_h5py()
    path = Path(path)
    km = _normalize_key_map(LIBERO_KEY_MAP if key_map is None else key_map)
    with h5py.File(path, "r") as f:
        demos = _sorted_demos(f, path)
        text = _read_instruction(f, path, instruction)
        task = _task_from_path(path)
        return [
            HDF5Demo(
                path=path,
                demo=demo,
                task=task,
                instruction=text,
                length=_validate_demo(
                    f, path, demo, km, action_key, image_keys, ("rewards", "dones")
                ),
            )
            for demo in demos
        ]


def _read_image(data: np.ndarray, flip: bool, size: tuple[int, int] | None) -> torch.Tensor:
    if flip:
        # LIBERO/OpenGL frames are upside down: rotate by 180 degrees, like LIBERO's loaders and
        # TorchRL's LiberoEnv(flip_image=True)
        data = data[:, ::-1, ::-1]
    img = torch.from_numpy(np.ascontiguousarray(data)).permute(0, 3, 1, 2)  # [T, 3, H, W]
    return resize_images(img, size).contiguous()


def _read_episode(
    grp, key_map, action_key: str, image_keys, flip: bool, size: tuple[int, int] | None
) -> TensorDict:
    length = int(grp[action_key].shape[0])
    obs = grp["obs"]
    td = TensorDict({}, batch_size=[length])
    for sources, dst in key_map:
        if _is_image_key(dst, image_keys):
            td.set(dst, _read_image(obs[sources[0]][()], flip, size))
        else:
            parts = [np.asarray(obs[s][()], dtype=np.float32).reshape(length, -1) for s in sources]
            td.set(dst, torch.from_numpy(np.concatenate(parts, axis=-1)))
    td.set(ACTION_KEY, torch.from_numpy(np.asarray(grp[action_key][()], dtype=np.float32)))
    if "rewards" in grp:
        reward = np.asarray(grp["rewards"][()], np.float32).reshape(length, 1)
        td.set(("next", "reward"), torch.from_numpy(reward))
    if "dones" in grp:
        # robomimic / LIBERO "dones": the task is completed once this step's action is played
        success = torch.from_numpy(np.asarray(grp["dones"][()]).astype(bool).reshape(length, 1))
        td.set(("next", "success"), success)
        # success of the observation at step t = success after step t - 1
        td.set("success", torch.cat([torch.zeros(1, 1, dtype=torch.bool), success[:-1]]))
    # ("next", "done" / "terminated" / "truncated") are synthesized by the storage writer
    # (done at the last step): a demonstration file holds exactly one episode per demo group
    return td


def read_hdf5_demos(
    path: str | os.PathLike,
    key_map: Mapping[SourceKey, NestedKey] | None = None,
    *,
    image_size: int | Sequence[int] | None = None,
    flip_images: bool = True,
    action_key: str = "actions",
    image_keys: Sequence[NestedKey] | None = None,
    instruction: str | Mapping[str, str] | Callable[[Path], str] | None = None,
) -> Iterator[HDF5Demo]:
    """Stream the demonstrations of one LIBERO / robomimic HDF5 file, one at a time.

    The whole file is validated first (shapes and attrs only), so a broken file raises before
    any episode is yielded; then each demo is read and converted on its own (one demo in RAM).

    Each item unpacks as ``task, instruction, episode``; ``episode`` is a ``[T]`` TensorDict
    with the ``key_map`` outputs (images uint8 ``[T, 3, H, W]``, upright when
    ``flip_images=True``; the rest float32 ``[T, D]``), ``"action"`` float32 ``[T, A]`` and,
    when the file has ``rewards`` / ``dones``: ``("next", "reward")`` float32 ``[T, 1]``,
    ``("next", "success")`` bool ``[T, 1]`` (= ``dones``) and ``"success"`` (the success of the
    observation at step ``t``, i.e. ``dones`` shifted by one step) — the layout of
    :class:`sureflow_rl.data.storage.DemonstrationWriter` episodes.

    Args:
        path: the HDF5 file.
        key_map: see :func:`validate_hdf5`. Defaults to :data:`LIBERO_KEY_MAP`.
        image_size: resize images to ``(H, W)`` (an int for square) with antialiased bilinear
            interpolation. Defaults to ``None`` (keep the stored size).
        flip_images: rotate images by 180 degrees (LIBERO stores them upside down).
        action_key, image_keys, instruction: see :func:`validate_hdf5`.

    Examples:
        >>> for task, instruction, episode in read_hdf5_demos(
        ...     f"{libero_dir}/open_the_drawer_demo.hdf5", image_size=16
        ... ):
        ...     print(task, episode["observation", "image"].shape)
        open_the_drawer torch.Size([5, 3, 16, 16])
        open_the_drawer torch.Size([5, 3, 16, 16])
    """
    h5py = _require_h5py()
    size = parse_image_size(image_size)
    km = _normalize_key_map(LIBERO_KEY_MAP if key_map is None else key_map)
    demos = validate_hdf5(
        path, key_map, action_key=action_key, image_keys=image_keys, instruction=instruction
    )
    with h5py.File(demos[0].path, "r") as f:
        for demo in demos:
            # one demo read at a time; the validated list itself holds no episode
            episode = _read_episode(
                f["data"][demo.demo], km, action_key, image_keys, flip_images, size
            )
            yield dataclasses.replace(demo, episode=episode)


def import_hdf5(
    paths_or_dir: str | os.PathLike | Iterable[str | os.PathLike],
    out_dir: str | os.PathLike,
    key_map: Mapping[SourceKey, NestedKey] | None = None,
    image_size: int | Sequence[int] | None = None,
    flip_images: bool = True,
    *,
    action_key: str = "actions",
    image_keys: Sequence[NestedKey] | None = None,
    instruction: str | Mapping[str, str] | Callable[[Path], str] | None = None,
    metadata: Mapping[str, Any] | None = None,
    overwrite: bool = False,
):
    """Convert LIBERO / robomimic HDF5 demonstration files into our demonstration storage.

    All files are validated before anything is written (a broken file raises and leaves no
    dataset); then demos are streamed one at a time into a
    :class:`sureflow_rl.data.storage.DemonstrationWriter`, which spills each episode to disk, so
    memory stays at about one demo. Each file is one task (LIBERO: ``<task>_demo.hdf5``, task =
    the file name without ``_demo.hdf5``); its instruction comes from ``problem_info`` (or
    ``instruction``) and is stored once per task in the metadata.

    Args:
        paths_or_dir: an HDF5 file, a directory (searched recursively) or a list of files.
        out_dir: the dataset directory to create (must not exist, or be empty, unless
            ``overwrite``).
        key_map: ``{obs_key or (obs_keys, ...): our_key}``. Defaults to :data:`LIBERO_KEY_MAP`
            (use :data:`ROBOMIMIC_KEY_MAP` for robomimic image datasets).
        image_size: optional resize to ``(H, W)`` (or an int). Without it every file must hold
            images of the same size.
        flip_images: rotate images by 180 degrees to upright (LIBERO stores them upside down).
        action_key, image_keys, instruction: see :func:`validate_hdf5`.
        metadata: extra metadata entries (``{"suite": "libero_spatial"}``); ``simulator``
            defaults to ``"libero"``.
        overwrite: replace an existing dataset at ``out_dir``.

    Returns:
        the written :class:`sureflow_rl.data.storage.DemonstrationDataset`.

    Examples:
        >>> import tempfile
        >>> from sureflow_rl.data.hdf5 import import_hdf5
        >>> ds = import_hdf5(libero_dir, tempfile.mkdtemp() + "/libero_spatial")
        >>> ds.tasks, ds.num_episodes, ds.data["observation", "image"].shape
        (['open_the_drawer'], 2, torch.Size([10, 3, 8, 8]))
    """
    from sureflow_rl.data.storage import DemonstrationWriter

    files = list_hdf5_files(paths_or_dir)
    size = parse_image_size(image_size)
    km = _normalize_key_map(LIBERO_KEY_MAP if key_map is None else key_map)
    # validate every file up front: a broken file must not leave a half-written dataset behind
    validated = [
        validate_hdf5(
            p, key_map, action_key=action_key, image_keys=image_keys, instruction=instruction
        )
        for p in files
    ]
    tasks: list[str] = []
    instructions: dict[str, str] = {}
    for demos in validated:
        task, text = demos[0].task, demos[0].instruction
        if task in instructions and instructions[task] != text:
            raise ValueError(
                f"{demos[0].path}: task {task!r} already imported with instruction "
                f"{instructions[task]!r}, this file says {text!r}."
            )
        if task not in instructions:
            tasks.append(task)
            instructions[task] = text
    stored_size = size if size is not None else _common_image_size(files, km, image_keys)
    meta: dict[str, Any] = {
        "simulator": "libero",
        "tasks": tasks,
        "instructions": instructions,
        "source": "hdf5",
        "source_files": [str(p) for p in files],
        "flip_images": bool(flip_images),
        "key_map": {"+".join(src): ".".join(_as_tuple_key(dst)) for src, dst in km},
    }
    if stored_size is not None:
        meta["image_size"] = list(stored_size)
    meta.update(dict(metadata or {}))
    n_steps = sum(d.length for demos in validated for d in demos)
    n_demos = sum(len(demos) for demos in validated)
    logger.info(
        "importing %d demos (%d steps, %d tasks) from %d files into %s",
        n_demos,
        n_steps,
        len(tasks),
        len(files),
        out_dir,
    )
    writer = DemonstrationWriter(out_dir, meta, overwrite=overwrite)
    for path in files:
        for demo in read_hdf5_demos(
            path,
            key_map,
            image_size=size,
            flip_images=flip_images,
            action_key=action_key,
            image_keys=image_keys,
            instruction=instruction,
        ):
            writer.add_episode(demo.episode, task=demo.task, instruction=demo.instruction)
    # on an error above the directory stays partial (no COMPLETE marker): loading refuses it
    return writer.close()


def _common_image_size(files: Sequence[Path], key_map, image_keys) -> tuple[int, int] | None:
    """Checks that each image key has one (H, W) over all demos (the storage needs one layout).

    Returns that size when all image keys share it, else ``None``.
    """
    h5py = _require_h5py()
    seen: dict[Any, tuple[tuple[int, int], str]] = {}
    for path in files:
        with h5py.File(path, "r") as f:
            for demo in _sorted_demos(f, path):
                for sources, dst in key_map:
                    if not _is_image_key(dst, image_keys):
                        continue
                    where = f"{path} data/{demo}/obs/{sources[0]}"
                    hw = tuple(int(x) for x in f["data"][demo]["obs"][sources[0]].shape[1:3])
                    if dst not in seen:
                        seen[dst] = (hw, where)
                    elif hw != seen[dst][0]:
                        raise ValueError(
                            f"{where}: images are {hw}, but {seen[dst][1]} are {seen[dst][0]}: "
                            "pass image_size=... to resize them to one size."
                        )
    sizes = {hw for hw, _ in seen.values()}
    return sizes.pop() if len(sizes) == 1 else None


def _split_sources(
    value: np.ndarray, sources: tuple[str, ...], source_dims: Mapping[str, int], where: str
) -> dict[str, np.ndarray]:
    """``value`` [T, D] back into its concatenated obs entries (widths from ``source_dims``)."""
    if len(sources) == 1:
        return {sources[0]: value}
    missing = [s for s in sources if s not in source_dims]
    if missing:
        raise KeyError(f"{where}: source_dims gives no width for obs key(s) {missing}.")
    widths = [int(source_dims[s]) for s in sources]
    if sum(widths) != value.shape[-1]:
        raise ValueError(
            f"{where}: {value.shape[-1]} columns, but {dict(zip(sources, widths))} sum to "
            f"{sum(widths)}."
        )
    parts = np.split(value, np.cumsum(widths)[:-1], axis=-1)
    return dict(zip(sources, parts))


def _write_demo(grp, episode, key_map, image_keys, flip: bool, source_dims, where: str) -> None:
    """One ``data/demo_<i>`` group from a [T] episode of our storage (the inverse of
    :func:`_read_episode`)."""
    length = int(episode.shape[0])
    grp.attrs["num_samples"] = length
    obs = grp.create_group("obs")
    for sources, dst in key_map:
        if dst not in episode.keys(include_nested=True):
            raise KeyError(f"{where}: the episode has no {dst!r} (for obs/{'+'.join(sources)}).")
        value = episode.get(dst).numpy()
        if _is_image_key(dst, image_keys):
            image = value.transpose(0, 2, 3, 1)  # [T, 3, H, W] -> [T, H, W, 3]
            if flip:
                image = image[:, ::-1, ::-1]  # back to LIBERO's upside-down frames
            obs.create_dataset(sources[0], data=np.ascontiguousarray(image))
        else:
            for name, part in _split_sources(
                value.reshape(length, -1), sources, source_dims, where
            ).items():
                obs.create_dataset(name, data=part)
    grp.create_dataset("actions", data=episode.get(ACTION_KEY).numpy())
    if ("next", "reward") in episode.keys(include_nested=True):
        grp.create_dataset("rewards", data=episode.get(("next", "reward")).numpy().reshape(-1))
    if ("next", "success") in episode.keys(include_nested=True):
        dones = episode.get(("next", "success")).numpy().reshape(-1).astype(np.uint8)
        grp.create_dataset("dones", data=dones)


def export_hdf5(
    dataset,
    out_dir: str | os.PathLike,
    key_map: Mapping[SourceKey, NestedKey] | None = None,
    *,
    flip_images: bool = True,
    source_dims: Mapping[str, int] | None = None,
    image_keys: Sequence[NestedKey] | None = None,
    env_args: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> list[Path]:
    """Write a demonstration dataset as LIBERO / robomimic HDF5 files, one per task.

    The inverse of :func:`import_hdf5`: ``<out_dir>/<task>_demo.hdf5`` holds the task's episodes
    as ``data/demo_<i>`` groups (``actions``, ``obs/<key>`` from ``key_map``, ``rewards`` from
    ``("next", "reward")``, ``dones`` from ``("next", "success")``) and
    ``data.attrs["problem_info"]`` (JSON with the ``language_instruction``), ``env_args`` (JSON)
    and ``bddl_file_name`` when ``env_args`` has one. Images are stored ``[T, H, W, 3]``, upside
    down when ``flip_images`` (LIBERO's layout), so that ``import_hdf5(out_dir)`` gives back the
    same tensors. Why by hand: see the module docstring (no library writes this layout).

    Args:
        dataset: a :class:`~sureflow_rl.data.storage.DemonstrationDataset` (e.g.
            :meth:`~sureflow_rl.collectors.CollectionSummary.dataset` of LIBERO
            demonstrations collected by the scripted expert).
        out_dir: the directory of the files (created).
        key_map: ``{obs_key or (obs_keys, ...): our_key}``. Defaults to :data:`LIBERO_KEY_MAP`.
        flip_images: store images rotated by 180 degrees (LIBERO's upside-down frames).
        source_dims: widths of the obs keys a key-map entry concatenates (default
            :data:`LIBERO_SOURCE_DIMS` + :data:`ROBOMIMIC_SOURCE_DIMS`).
        image_keys: see :func:`validate_hdf5`.
        env_args: written as ``data.attrs["env_args"]`` (JSON; default: the dataset's
            simulator and task).
        overwrite: replace existing files.

    Returns:
        the written files, in task order.

    Raises:
        FileExistsError: a file exists and ``overwrite`` is false (nothing is written).
        KeyError / ValueError: an episode lacks a key of ``key_map`` or has a width that
            ``source_dims`` does not split (names the task, episode and key).

    Examples:
        >>> import tempfile
        >>> ds = import_hdf5(libero_dir, tempfile.mkdtemp() + "/imported")
        >>> files = export_hdf5(ds, tempfile.mkdtemp())
        >>> [f.name for f in files], validate_hdf5(files[0])[1].length
        (['open_the_drawer_demo.hdf5'], 5)
    """
    h5py = _require_h5py()
    km = _normalize_key_map(LIBERO_KEY_MAP if key_map is None else key_map)
    dims = {**LIBERO_SOURCE_DIMS, **ROBOMIMIC_SOURCE_DIMS, **dict(source_dims or {})}
    out = Path(out_dir)
    files = [out / f"{task}_demo.hdf5" for task in dataset.tasks]
    existing = [str(f) for f in files if f.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"export_hdf5: {existing} exist (pass overwrite=True).")
    out.mkdir(parents=True, exist_ok=True)
    task_ids = [int(dataset.data["task_id"][sl.start]) for sl in dataset.episode_slices()]
    for task_id, (task, path) in enumerate(zip(dataset.tasks, files)):
        tmp = path.with_name(path.name + ".tmp")
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            instruction = dataset.instructions.get(task, task.replace("_", " "))
            data.attrs["problem_info"] = json.dumps({"language_instruction": instruction})
            args = dict(env_args or {"simulator": dataset.metadata.get("simulator"), "task": task})
            data.attrs["env_args"] = json.dumps(args, default=str)
            if "bddl_file_name" in args:
                data.attrs["bddl_file_name"] = str(args["bddl_file_name"])
            demos = [i for i, t in enumerate(task_ids) if t == task_id]
            for n, index in enumerate(demos):
                where = f"export_hdf5: task {task!r} episode {index}"
                _write_demo(data.create_group(f"demo_{n}"), dataset.episode(index), km,
                            image_keys, flip_images, dims, where)
            data.attrs["total"] = sum(int(data[f"demo_{n}"].attrs["num_samples"])
                                      for n in range(len(demos)))
        os.replace(tmp, path)  # a complete file or none
    logger.info("exported %d tasks (%d episodes) to %s", len(files), dataset.num_episodes, out)
    return files

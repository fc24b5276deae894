"""Evaluation videos: one mp4 per episode, from the camera the policy sees.

:class:`EpisodeVideos` cuts each recorded episode out of its wave's rollout (the reset frame and
the frame after every step, up to the episode's end) and hands it to TorchRL's
:class:`~torchrl.record.VideoRecorder`, which dumps it into an :class:`Mp4Logger` -- a
:class:`~torchrl.record.CSVLogger` writing
``<video_dir>/eval/videos/<task>_seed<seed>_<episode>.mp4``.

The mp4 encoder is the ffmpeg binary that the ``imageio-ffmpeg`` wheel ships (``pip install
imageio-ffmpeg``, part of the ``sim`` extra): TorchRL's own mp4 writer needs ``torchcodec``, and
neither it nor ``torchvision`` installs beside the CPU build of torch this package pins.
"""
from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.record import CSVLogger, VideoRecorder

__all__ = ["DEFAULT_CAMERA_KEY", "EpisodeVideos", "Mp4Logger", "write_mp4"]

#: The camera recorded when the policy reads none (e.g. the scripted expert).
DEFAULT_CAMERA_KEY = ("observation", "image")


def _require_imageio_ffmpeg():
    try:
        import imageio_ffmpeg
    except ImportError as err:
        raise ImportError(
            "writing mp4 videos needs imageio-ffmpeg (it ships its own ffmpeg): "
            "`pip install imageio-ffmpeg` (in the sureflow_rl[sim] extra)."
        ) from err
    return imageio_ffmpeg


def write_mp4(path: str | os.PathLike, frames: torch.Tensor, fps: int = 30) -> Path:
    """Writes ``frames`` (``[T, H, W, 3]`` uint8, RGB) as an H.264 mp4 at ``path``.

    An odd height / width is padded to the next even size by repeating the last row / column
    (H.264 in yuv420p needs even sizes).

    Raises:
        ValueError: ``frames`` is not ``[T, H, W, 3]`` with ``T >= 1``.

    Examples:
        >>> import tempfile, torch
        >>> frames = torch.zeros(4, 16, 16, 3, dtype=torch.uint8)
        >>> path = write_mp4(tempfile.mkdtemp() + "/v.mp4", frames)
        >>> path.stat().st_size > 0
        True
    """
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] < 1:
        raise ValueError(
            f"write_mp4({path}): frames must be [T, H, W, 3] with T >= 1, got "
            f"{tuple(frames.shape)}."
        )
    imageio_ffmpeg = _require_imageio_ffmpeg()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = frames.to("cpu", torch.uint8)
    if frames.shape[1] % 2:
        frames = torch.cat([frames, frames[:, -1:]], dim=1)
    if frames.shape[2] % 2:
        frames = torch.cat([frames, frames[:, :, -1:]], dim=2)
    frames = frames.contiguous()
    height, width = int(frames.shape[1]), int(frames.shape[2])
    writer = imageio_ffmpeg.write_frames(
        str(path), (width, height), fps=float(fps), codec="libx264", pix_fmt_in="rgb24",
        pix_fmt_out="yuv420p", macro_block_size=1, quality=8, ffmpeg_log_level="error",
    )
    writer.send(None)  # start the ffmpeg process
    try:
        for frame in frames:
            writer.send(frame.numpy())
    finally:
        writer.close()
    return path


class Mp4Logger(CSVLogger):
    """A :class:`~torchrl.record.CSVLogger` whose videos are mp4 files written by imageio-ffmpeg.

    ``log_video(name, video, step)`` writes ``<log_dir>/<exp_name>/videos/<name>_<step>.mp4``
    (``step``: a per-name counter when ``None``); ``video`` is ``[N, T, C, H, W]`` uint8 as
    :class:`~torchrl.record.VideoRecorder` dumps it (the ``N`` clips are written one after the
    other). Scalars and texts are the CSV logger's.

    Examples:
        >>> import tempfile, torch
        >>> logger = Mp4Logger("eval", log_dir=tempfile.mkdtemp())
        >>> logger.log_video("clip", torch.zeros(1, 3, 3, 16, 16, dtype=torch.uint8), step=0)
        >>> sorted(p.name for p in (Path(logger.log_dir) / "eval" / "videos").iterdir())
        ['clip_0.mp4']
    """

    def __init__(self, exp_name: str, log_dir: str | None = None, video_fps: int = 30) -> None:
        _require_imageio_ffmpeg()
        super().__init__(exp_name, log_dir=log_dir, video_format="mp4", video_fps=video_fps)

    def log_video(
        self, name: str, video: torch.Tensor, step: int | None = None, **kwargs: Any
    ) -> None:
        if video.dim() != 5 or video.shape[2] not in (1, 3):
            raise ValueError(
                f"Mp4Logger.log_video({name!r}): expected [N, T, C, H, W] with C in (1, 3), got "
                f"{tuple(video.shape)}."
            )
        experiment = self.experiment
        if step is None:
            step = experiment.videos_counter[name]
            experiment.videos_counter[name] += 1
        frames = video.flatten(0, 1).permute(0, 2, 3, 1)
        frames = frames.expand(*frames.shape[:-1], 3)
        path = Path(experiment.log_dir) / "videos" / f"{name}_{step}.mp4"
        write_mp4(path, frames, fps=int(kwargs.get("fps", self.video_fps)))


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", str(name)).strip(".") or "_"


def _is_image(value: Any) -> bool:
    if not isinstance(value, torch.Tensor) or value.ndim < 5:  # [B, T, C, H, W] / [B, T, H, W, C]
        return False
    return value.shape[-3] in (1, 3) or value.shape[-1] in (1, 3)


class EpisodeVideos:
    """Records the first ``episodes`` episodes of every task, one mp4 each.

    Args:
        video_dir: the logger's directory; files land in ``<video_dir>/eval/videos/``.
        episodes: episodes recorded per task (episode indices ``0 .. episodes - 1``, so the same
            ones for any ``num_envs``).
        camera_key: the image entry to record (``None``: the first image entry the policy reads,
            else ``("observation", "image")``).
        fps: frames per second of the files.

    Examples:
        >>> import tempfile
        >>> from torchrl.envs.custom import ToyVLAEnv
        >>> env = ToyVLAEnv(action_dim=2, state_dim=4, image_shape=(3, 16, 16))
        >>> rollout = env.rollout(5).unsqueeze(0)
        >>> videos = EpisodeVideos(tempfile.mkdtemp())
        >>> paths = videos.record("a", rollout, [0], [7], [5], policy=None)
        >>> [p.name for p in paths]
        ['a_seed7_0.mp4']
    """

    def __init__(
        self,
        video_dir: str | os.PathLike,
        episodes: int = 1,
        camera_key: NestedKey | None = None,
        fps: int = 30,
    ) -> None:
        if episodes < 0:
            raise ValueError(f"EpisodeVideos: episodes must be >= 0, got {episodes}.")
        self.video_dir = Path(video_dir)
        self.episodes = int(episodes)
        self.camera_key = None if camera_key is None else unravel_key(camera_key)
        self.logger = Mp4Logger("eval", log_dir=str(self.video_dir), video_fps=fps)

    @property
    def directory(self) -> Path:
        """Where the mp4 files are written."""
        return Path(self.logger.experiment.log_dir) / "videos"

    def wants(self, episode: int) -> bool:
        return episode < self.episodes

    def _key(self, policy: Any, rollout: TensorDictBase) -> NestedKey:
        if self.camera_key is not None:
            candidates = [self.camera_key]
        else:
            read = [unravel_key(k) for k in getattr(policy, "in_keys", None) or []]
            candidates = [k for k in read if _is_image(rollout.get(k, None))]
            candidates.append(DEFAULT_CAMERA_KEY)
        for key in candidates:
            if _is_image(rollout.get(key, None)):
                return key
        images = [k for k in rollout.keys(True, True) if _is_image(rollout.get(k))]
        raise KeyError(
            f"evaluate(video_dir=...): no camera image at {candidates[0]!r} in the rollout "
            f"(image entries: {images}); render images (pixels=True) or pass the camera key."
        )

    def record(
        self,
        task: str,
        rollout: TensorDictBase,
        episode_ids: Sequence[int | None],
        seeds: Sequence[int],
        lengths: Sequence[int],
        policy: Any,
    ) -> list[Path]:
        """Writes the wanted episodes of a ``[B, T]`` wave rollout (row ``k``: episode
        ``episode_ids[k]``, seeded ``seeds[k]``, ``lengths[k]`` steps; ``None``: a row to skip);
        returns their files."""
        rows = [k for k, i in enumerate(episode_ids) if i is not None and self.wants(i)]
        if not rows:
            return []
        key = self._key(policy, rollout)
        next_key = ("next", *key) if isinstance(key, tuple) else ("next", key)
        tag = _slug(task)
        recorder = VideoRecorder(self.logger, tag=tag, in_keys=[key], skip=1, make_grid=False)
        paths = []
        for k in rows:
            n = int(lengths[k])
            frames = torch.cat([rollout[k, :n].get(key), rollout[k, n - 1 : n].get(next_key)])
            if frames.is_floating_point():  # images in [0, 1]
                frames = (frames * 255).round().clamp(0, 255)
            frames = frames.to(torch.uint8)
            recorder(TensorDict({key: frames}, batch_size=[frames.shape[0]]))
            suffix = f"seed{int(seeds[k])}"
            recorder.dump(suffix=suffix, step=int(episode_ids[k]))
            paths.append(self.directory / f"{tag}_{suffix}_{int(episode_ids[k])}.mp4")
        return paths

"""Benchmark: LeRobot frames decoded once at import, or lazily at every training sample.

A LeRobot dataset keeps its camera frames in mp4 files. :func:`sureflow_rl.data.lerobot.
import_lerobot` decodes every frame once and training then samples memory-mapped uint8 frames;
the alternative decodes, for every sampled item, the frame it needs (seek to the key frame
before it, decode forward: PyAV, the decoder this project uses; TorchRL's ``VideoClipRef`` would
decode with torchcodec, which needs system FFmpeg libraries).

* ``export``: :func:`~sureflow_rl.data.lerobot.export_lerobot` of a synthetic dataset (smooth
  moving frames, two 64 px cameras, AV1 like LeRobot) and its seconds;
* ``import``: the eager import (frames decoded once): seconds and frames per second;
* ``sample``: one training batch (``batch`` items, their current frame of both cameras) from
  the imported dataset's replay buffer against the same items decoded from the videos, side by
  side (``compare_ms``): milliseconds each and ``lazy_over_eager``; ``break_even_batches``: the
  training batches after which the import has paid for itself.

Usage::

    python benchmarks/bench_lerobot.py [--quick | --tiny] [--json PATH]
    python benchmarks/run.py --sections lerobot [--quick]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

_HERE = Path(__file__).resolve().parent
if str(_HERE) not in sys.path:
    sys.path.insert(0, str(_HERE))

from _timing import compare_ms, machine_info  # noqa: E402

from sureflow_rl.data import make_demo_replay_buffer, write_demonstrations  # noqa: E402
from sureflow_rl.data.lerobot import export_lerobot, import_lerobot, validate_lerobot  # noqa: E402

CAMERAS = ("image", "wrist_image")


def _episode(rng: np.random.Generator, length: int, hw: int) -> TensorDict:
    y, x = np.mgrid[0:hw, 0:hw] * (64 / hw)
    t = np.arange(length)[:, None, None]
    frames = np.stack([x * 3 + t, y * 3 + t / 2, (x + y) * 1.5 + 0 * t], 1)
    frames = (frames + rng.normal(0, 2, frames.shape)).clip(0, 255).astype(np.uint8)
    return TensorDict({
        "observation": {cam: torch.from_numpy(frames if i == 0 else frames[..., ::-1].copy())
                        for i, cam in enumerate(CAMERAS)} | {
            "state": torch.from_numpy(rng.normal(size=(length, 9)).astype(np.float32))},
        "action": torch.from_numpy(rng.uniform(-1, 1, (length, 7)).astype(np.float32)),
    }, batch_size=[length])


class _LazyFrames:
    """The frame of item ``i`` decoded from its video when asked (PyAV seek + decode)."""

    def __init__(self, root: Path):
        import av

        self.av = av
        self.episodes = validate_lerobot(root)
        self.starts = np.cumsum([0] + [e.length for e in self.episodes])
        self.containers: dict[Path, object] = {}

    def frame(self, column: str, index: int) -> np.ndarray:
        e = int(np.searchsorted(self.starts, index, side="right") - 1)
        path, first = self.episodes[e].videos[column]
        target = first + index - int(self.starts[e])
        if path not in self.containers:
            self.containers[path] = self.av.open(str(path))
        container = self.containers[path]
        stream = container.streams.video[0]
        fps = float(stream.average_rate)
        container.seek(int(target / fps / stream.time_base), stream=stream, backward=True)
        for frame in container.decode(stream):
            if round(float(frame.pts * frame.time_base) * fps) >= target:
                return frame.to_ndarray(format="rgb24")
        raise RuntimeError(f"{path}: no frame {target}")


def run(quick: bool = False, tiny: bool = False) -> dict:
    episodes, length, hw, batch, repeats = (20, 100, 64, 64, 7)
    if quick:
        episodes, length, repeats = 8, 60, 5
    if tiny:
        episodes, length, hw, batch, repeats = 2, 12, 64, 4, 2
    rng = np.random.default_rng(0)
    tmp = Path(tempfile.mkdtemp())
    tasks = [("task%d" % (i % 4), _episode(rng, length, hw)) for i in range(episodes)]
    source = write_demonstrations(tmp / "src", tasks, {"simulator": "libero", "instructions": {
        f"task{i}": f"do task {i}" for i in range(4)}})
    t0 = time.perf_counter()
    root = export_lerobot(source, tmp / "lerobot")
    export_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    imported = import_lerobot(root, tmp / "imported")
    import_s = time.perf_counter() - t0
    frames = episodes * length
    rb = make_demo_replay_buffer(imported, batch_size=batch, chunk=16, seed=0, in_memory=True)
    lazy = _LazyFrames(root)
    index = torch.randint(0, frames, (batch,), generator=torch.Generator().manual_seed(0))

    def eager():
        return rb.sample()

    def lazy_batch():
        return [[lazy.frame(f"observation.images.{cam}", int(i)) for cam in CAMERAS]
                for i in index]

    medians, ratios = compare_ms({"eager": eager, "lazy": lazy_batch}, warmup=1, repeats=repeats)
    saved = medians["lazy"] - medians["eager"]
    return {
        "machine": machine_info(),
        "config": {"episodes": episodes, "frames_per_episode": length, "cameras": len(CAMERAS),
                   "image_size": hw, "batch": batch, "codec": "libsvtav1, yuv420p, crf 30, g 2",
                   "repeats": repeats},
        "export": {"seconds": round(export_s, 3)},
        "import": {"seconds": round(import_s, 3),
                   "frames_per_second": round(frames * len(CAMERAS) / import_s, 1)},
        "sample": {"eager_ms": round(medians["eager"], 3), "lazy_ms": round(medians["lazy"], 3),
                   "lazy_over_eager": round(ratios["lazy"], 2),
                   "break_even_batches": (round(1e3 * import_s / saved, 1) if saved > 0
                                          else None)},
    }


def print_table(res: dict) -> None:
    c, s = res["config"], res["sample"]
    print(f"lerobot frames ({c['episodes']} episodes x {c['frames_per_episode']} frames, "
          f"{c['cameras']} cameras at {c['image_size']} px, batch {c['batch']}):")
    print(f"  export {res['export']['seconds']:.2f} s; import {res['import']['seconds']:.2f} s "
          f"({res['import']['frames_per_second']:.0f} frames/s)")
    print(f"  batch from the import {s['eager_ms']:.2f} ms, decoded per item {s['lazy_ms']:.1f} ms "
          f"(x{s['lazy_over_eager']}); the import pays for itself after "
          f"{s['break_even_batches']} batches")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--tiny", action="store_true", help="smoke sizes: figures mean nothing")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    res = run(args.quick, tiny=args.tiny)
    res["command"] = " ".join(["python", *sys.argv])
    print_table(res)
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()

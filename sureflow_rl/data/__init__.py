"""Demonstration datasets (on-disk memmapped TensorDicts) and replay buffers over them.

See ``docs/data.md`` for the on-disk layout and the sampling semantics.
"""
from __future__ import annotations

from sureflow_rl.data.replay_buffer import (
    DemoChunkTransform,
    compute_normalization_stats,
    make_demo_replay_buffer,
)
from sureflow_rl.data.storage import (
    DemonstrationDataset,
    DemonstrationDatasetError,
    DemonstrationWriter,
    dataset_status,
    key_to_str,
    write_demonstrations,
)
from sureflow_rl.data.synthetic import synthetic_batch

__all__ = [
    "DemoChunkTransform",
    "DemonstrationDataset",
    "DemonstrationDatasetError",
    "DemonstrationWriter",
    "compute_normalization_stats",
    "dataset_status",
    "key_to_str",
    "make_demo_replay_buffer",
    "synthetic_batch",
    "write_demonstrations",
]

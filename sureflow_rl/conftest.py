"""pytest set-up for the docstring examples (``pytest --doctest-modules sureflow_rl``).

Every module of the package is imported for collection. The optional dependencies are imported
lazily (CONTRIBUTING: ``_has_<name>`` flags), so modules whose dependency is missing still
collect: ``sureflow_rl.envs.libero`` (LIBERO lives in its own venv, ``scripts/libero_env.sh``) and
the CUDA paths of ``sureflow_rl.ops`` (``mamba_ssm`` / ``causal_conv1d``). The examples that
need LIBERO's assets or CUDA are marked ``+SKIP``.
"""

from __future__ import annotations

import json
import os

# MuJoCo reads MUJOCO_GL at its first import: render headless (scripts/test.sh exports it too).
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest


def _write_libero_demo_file(path: str, n_demos: int = 2, steps: int = 5, hw: int = 8) -> None:
    """A small file in LIBERO's schema (see :mod:`sureflow_rl.data.hdf5`), all zeros."""
    import h5py

    shapes = {
        "actions": (steps, 7),
        "obs/agentview_rgb": (steps, hw, hw, 3),
        "obs/eye_in_hand_rgb": (steps, hw, hw, 3),
        "obs/joint_states": (steps, 7),
        "obs/gripper_states": (steps, 2),
    }
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": "open the drawer"})
        for i in range(n_demos):
            for key, shape in shapes.items():
                dtype = np.uint8 if key.endswith("_rgb") else np.float32
                data.create_dataset(f"demo_{i}/{key}", data=np.zeros(shape, dtype))


@pytest.fixture(autouse=True)
def _hdf5_example_files(request, doctest_namespace, tmp_path_factory):
    """``libero_dir`` for the examples of :mod:`sureflow_rl.data.hdf5`.

    A directory holding ``open_the_drawer_demo.hdf5`` (2 demos of 5 steps, 8x8 images), standing
    in for a downloaded LIBERO suite.
    """
    name = request.node.name
    if name.startswith("sureflow_rl.data.hdf5") and "libero_dir" not in doctest_namespace:
        libero_dir = tmp_path_factory.mktemp("libero_spatial")
        _write_libero_demo_file(str(libero_dir / "open_the_drawer_demo.hdf5"))
        doctest_namespace["libero_dir"] = str(libero_dir)


def _write_demo_datasets(root) -> None:
    """``<root>/reach`` and ``<root>/push``: single-task datasets of 2 episodes x 20 steps (8x8
    images, 4-d state and actions), standing in for collected demonstrations; ``<root>/pick``:
    the same with 32x32 images (the smallest a policy's image encoder takes)."""
    import torch
    from tensordict import TensorDict

    from sureflow_rl.data import DemonstrationWriter

    g = torch.Generator().manual_seed(0)
    for task, hw in (("reach", 8), ("push", 8), ("pick", 32)):
        meta = {"simulator": "toy", "tasks": [task], "instructions": {task: f"{task} the goal"}}
        with DemonstrationWriter(root / task, meta) as writer:
            for _ in range(2):
                episode = TensorDict({
                    "observation": {
                        "image": torch.randint(0, 256, (20, 3, hw, hw), dtype=torch.uint8,
                                               generator=g),
                        "state": torch.randn(20, 4, generator=g),
                    },
                    "action": torch.rand(20, 4, generator=g) * 2 - 1,
                }, batch_size=[20])
                writer.add_episode(episode, task=task)


@pytest.fixture(autouse=True)
def _demo_example_datasets(request, doctest_namespace, tmp_path_factory):
    """``demo_dir`` for the examples of :mod:`sureflow_rl` (the package docstring),
    :mod:`sureflow_rl.data.storage`, :mod:`sureflow_rl.data.replay_buffer`,
    :mod:`sureflow_rl.training.saved_policy` and :mod:`sureflow_rl.training.trainer` (see
    :func:`_write_demo_datasets`)."""
    name = request.node.name
    wanted = name == "sureflow_rl" or name.startswith(
        ("sureflow_rl.data.storage", "sureflow_rl.data.replay_buffer",
         "sureflow_rl.training.saved_policy", "sureflow_rl.training.trainer")
    )
    if wanted and "demo_dir" not in doctest_namespace:
        root = tmp_path_factory.mktemp("demos")
        _write_demo_datasets(root)
        doctest_namespace["demo_dir"] = str(root)


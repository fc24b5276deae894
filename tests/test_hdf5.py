"""HDF5 (LIBERO / robomimic) demonstration import (sureflow_rl.data.hdf5)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

h5py = pytest.importorskip("h5py")

from sureflow_rl.data.hdf5 import (  # noqa: E402
    LIBERO_KEY_MAP,
    ROBOMIMIC_KEY_MAP,
    export_hdf5,
    import_hdf5,
    list_hdf5_files,
    read_hdf5_demos,
    validate_hdf5,
)
from sureflow_rl.data.storage import DemonstrationDataset, DemonstrationWriter  # noqa: E402

T = 12
HW = 32
INSTRUCTION = "put the bowl on the plate"


def _demo_arrays(rng: np.random.Generator, length: int = T, hw: int = HW) -> dict[str, np.ndarray]:
    dones = np.zeros(length, np.uint8)
    dones[-1] = 1
    return {
        "actions": rng.uniform(-1, 1, (length, 7)),
        "obs/agentview_rgb": rng.integers(0, 256, (length, hw, hw, 3), dtype=np.uint8),
        "obs/eye_in_hand_rgb": rng.integers(0, 256, (length, hw, hw, 3), dtype=np.uint8),
        "obs/joint_states": rng.normal(size=(length, 7)),
        "obs/gripper_states": rng.normal(size=(length, 2)),
        "obs/ee_states": rng.normal(size=(length, 6)),
        "obs/ee_pos": rng.normal(size=(length, 3)),
        "obs/ee_ori": rng.normal(size=(length, 3)),
        "rewards": dones.astype(np.float64),
        "dones": dones,
        "states": rng.normal(size=(length, 47)),
        "robot_states": rng.normal(size=(length, 9)),
    }


def write_libero_file(
    path: Path,
    n_demos: int = 2,
    seed: int = 0,
    instruction: str | None = INSTRUCTION,
    lengths: list[int] | None = None,
    mutate=None,
) -> list[dict[str, np.ndarray]]:
    """A file in exactly LIBERO's schema (``<task>_demo.hdf5``); returns the arrays written."""
    rng = np.random.default_rng(seed)
    demos = []
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if instruction is not None:
            data.attrs["problem_info"] = json.dumps(
                {
                    "problem_name": "libero_tabletop_manipulation",
                    "domain_name": "robosuite",
                    "language_instruction": instruction,
                }
            )
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation"})
        data.attrs["bddl_file_name"] = "libero/libero/bddl_files/libero_spatial/task.bddl"
        data.attrs["num_demos"] = n_demos
        for i in range(n_demos):
            length = (lengths or [T] * n_demos)[i]
            arrays = _demo_arrays(rng, length)
            if mutate is not None:
                mutate(i, arrays)
            grp = data.create_group(f"demo_{i}")
            grp.attrs["num_samples"] = length
            grp.attrs["init_state"] = arrays["states"][0]
            for key, value in arrays.items():
                grp.create_dataset(key, data=value)
            demos.append(arrays)
    return demos


def upright(img: np.ndarray) -> torch.Tensor:
    """LIBERO's loaders: rotate by 180 degrees, then channel-first."""
    return torch.from_numpy(np.ascontiguousarray(img[:, ::-1, ::-1].transpose(0, 3, 1, 2)))


@pytest.fixture
def libero_dir(tmp_path):
    d = tmp_path / "libero_spatial"
    d.mkdir()
    a = write_libero_file(d / "put_the_bowl_on_the_plate_demo.hdf5", seed=0)
    b = write_libero_file(
        d / "open_the_drawer_demo.hdf5",
        n_demos=1,
        seed=1,
        instruction="open the drawer",
        lengths=[9],
    )
    return d, a, b


def test_read_libero_episodes_flipped_and_exact(libero_dir):
    d, arrays, _ = libero_dir
    demos = list(read_hdf5_demos(d / "put_the_bowl_on_the_plate_demo.hdf5"))
    assert len(demos) == 2
    assert [d.demo for d in demos] == ["demo_0", "demo_1"]
    assert demos[0].episode is not demos[1].episode
    for i, (task, instruction, ep) in enumerate(
        read_hdf5_demos(d / "put_the_bowl_on_the_plate_demo.hdf5")
    ):
        src = arrays[i]
        assert task == "put_the_bowl_on_the_plate" and instruction == INSTRUCTION
        assert ep.batch_size == (T,)
        img = ep["observation", "image"]
        assert img.dtype == torch.uint8 and img.shape == (T, 3, HW, HW)
        assert torch.equal(img, upright(src["obs/agentview_rgb"]))
        assert torch.equal(ep["observation", "wrist_image"], upright(src["obs/eye_in_hand_rgb"]))
        state = np.concatenate([src["obs/joint_states"], src["obs/gripper_states"]], -1)
        assert ep["observation", "state"].dtype == torch.float32
        torch.testing.assert_close(ep["observation", "state"], torch.from_numpy(state).float())
        torch.testing.assert_close(ep["action"], torch.from_numpy(src["actions"]).float())
        assert ep["next", "success"][:, 0].tolist() == [False] * (T - 1) + [True]
        assert ep["success"][:, 0].tolist() == [False] * T  # success of the observation at t
        assert ep["next", "reward"][-1].item() == 1.0


def test_no_flip_and_resize(libero_dir):
    d, arrays, _ = libero_dir
    path = d / "put_the_bowl_on_the_plate_demo.hdf5"
    _, _, ep = next(iter(read_hdf5_demos(path, flip_images=False)))
    raw = torch.from_numpy(arrays[0]["obs/agentview_rgb"]).permute(0, 3, 1, 2)
    assert torch.equal(ep["observation", "image"], raw)
    _, _, small = next(iter(read_hdf5_demos(path, image_size=16)))
    assert small["observation", "image"].shape == (T, 3, 16, 16)
    assert small["observation", "image"].dtype == torch.uint8
    # antialiased downsampling keeps the mean brightness
    big = ep["observation", "image"].float().mean()
    assert abs(small["observation", "image"].float().mean() - big) < 2.0


def test_import_libero_dir_into_storage(libero_dir, tmp_path):
    d, a, b = libero_dir
    ds = import_hdf5(d, tmp_path / "out", metadata={"suite": "libero_spatial"})
    assert isinstance(ds, DemonstrationDataset)
    ds = DemonstrationDataset.load(tmp_path / "out", verify="full")
    # files sorted by name: open_the_drawer first
    assert ds.tasks == ["open_the_drawer", "put_the_bowl_on_the_plate"]
    assert ds.instructions == {
        "open_the_drawer": "open the drawer",
        "put_the_bowl_on_the_plate": INSTRUCTION,
    }
    assert ds.num_episodes == 3 and len(ds) == 9 + 2 * T
    assert ds.metadata["suite"] == "libero_spatial" and ds.metadata["image_size"] == [HW, HW]
    ep = ds.episode(2)  # second demo of put_the_bowl_on_the_plate
    assert ep["task_id"].unique().tolist() == [1]
    assert ep["step"].tolist() == list(range(T))
    assert torch.equal(
        ep["observation", "image"].as_subclass(torch.Tensor), upright(a[1]["obs/agentview_rgb"])
    )
    torch.testing.assert_close(
        ep["action"].as_subclass(torch.Tensor), torch.from_numpy(a[1]["actions"]).float()
    )
    assert ep["next", "done"][:, 0].tolist() == [False] * (T - 1) + [True]
    first = ds.episode(0)
    assert torch.equal(
        first["observation", "wrist_image"].as_subclass(torch.Tensor),
        upright(b[0]["obs/eye_in_hand_rgb"]),
    )
    with pytest.raises(FileExistsError):
        import_hdf5(d, tmp_path / "out")
    import_hdf5(d / "open_the_drawer_demo.hdf5", tmp_path / "out", overwrite=True, image_size=8)
    ds = DemonstrationDataset.load(tmp_path / "out")
    assert ds.tasks == ["open_the_drawer"] and ds.data["observation", "image"].shape == (9, 3, 8, 8)


def test_robomimic_layout_with_key_map(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / "lift_image.hdf5"
    arrays = []
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1})
        for i in (0, 1, 10, 2):  # demo_10 must come after demo_2
            n = 5 + i
            arr = {
                "actions": rng.uniform(-1, 1, (n, 7)).astype(np.float32),
                "obs/agentview_image": rng.integers(0, 256, (n, 20, 20, 3), dtype=np.uint8),
                "obs/robot0_eye_in_hand_image": rng.integers(
                    0, 256, (n, 20, 20, 3), dtype=np.uint8
                ),
                "obs/robot0_eef_pos": rng.normal(size=(n, 3)),
                "obs/robot0_eef_quat": rng.normal(size=(n, 4)),
                "obs/robot0_gripper_qpos": rng.normal(size=(n, 2)),
                "obs/object": rng.normal(size=(n, 10)),
            }
            grp = data.create_group(f"demo_{i}")
            grp.attrs["num_samples"] = n
            for k, v in arr.items():
                grp.create_dataset(k, data=v)
            arrays.append((i, arr))
    key_map = dict(ROBOMIMIC_KEY_MAP)
    key_map["object"] = ("observation", "object_state")
    # robomimic files have no problem_info: the instruction must be given
    with pytest.raises(KeyError, match="problem_info"):
        validate_hdf5(path, key_map)
    demos = list(read_hdf5_demos(path, key_map, instruction="lift the cube", flip_images=False))
    assert [d.demo for d in demos] == ["demo_0", "demo_1", "demo_2", "demo_10"]
    assert [d.length for d in demos] == [5, 6, 7, 15]
    by_index = dict(arrays)
    for task, instruction, ep in read_hdf5_demos(path, key_map, instruction={"lift_image": "lift"}):
        pass
    assert task == "lift_image" and instruction == "lift"
    src = by_index[10]
    state = np.concatenate(
        [src["obs/robot0_eef_pos"], src["obs/robot0_eef_quat"], src["obs/robot0_gripper_qpos"]], -1
    )
    torch.testing.assert_close(ep["observation", "state"], torch.from_numpy(state).float())
    assert ep["observation", "state"].shape == (15, 9)
    assert ep["observation", "object_state"].shape == (15, 10)
    assert torch.equal(ep["observation", "image"], upright(src["obs/agentview_image"]))
    assert "success" not in ep.keys()  # no dones in this file
    ds = import_hdf5(
        path,
        tmp_path / "rm",
        key_map,
        instruction="lift the cube",
        metadata={"simulator": "robosuite"},
    )
    assert ds.metadata["simulator"] == "robosuite" and ds.instructions == {
        "lift_image": "lift the cube"
    }
    assert len(ds) == 5 + 6 + 7 + 15


def test_broken_files_are_rejected_with_file_demo_key(tmp_path):
    def drop(key):
        return lambda i, arrays: arrays.pop(key) if i == 1 else None

    cases = [
        (
            "missing_key",
            dict(mutate=drop("obs/gripper_states")),
            KeyError,
            r"demo_1.*obs/gripper_states",
        ),
        ("missing_actions", dict(mutate=drop("actions")), KeyError, r"demo_1.*'actions'"),
        (
            "ragged",
            dict(
                mutate=lambda i, a: (
                    a.__setitem__("obs/agentview_rgb", a["obs/agentview_rgb"][:-2])
                    if i == 1
                    else None
                )
            ),
            ValueError,
            r"demo_1.*ragged.*obs/agentview_rgb.*10 steps.*12",
        ),
        (
            "ragged_dones",
            dict(mutate=lambda i, a: a.__setitem__("dones", a["dones"][:-1]) if i == 0 else None),
            ValueError,
            r"demo_0.*ragged.*'dones'",
        ),
        (
            "image_channels_first",
            dict(
                mutate=lambda i, a: (
                    a.__setitem__(
                        "obs/eye_in_hand_rgb", a["obs/eye_in_hand_rgb"].transpose(0, 3, 1, 2).copy()
                    )
                    if i == 0
                    else None
                )
            ),
            ValueError,
            r"demo_0/obs/eye_in_hand_rgb.*\(T, H, W, 3\).*\(12, 3, 32, 32\)",
        ),
        (
            "image_float",
            dict(
                mutate=lambda i, a: (
                    a.__setitem__("obs/agentview_rgb", a["obs/agentview_rgb"].astype(np.float32))
                    if i == 1
                    else None
                )
            ),
            ValueError,
            r"demo_1/obs/agentview_rgb.*uint8.*float32",
        ),
        ("no_problem_info", dict(instruction=None), KeyError, r"problem_info"),
    ]
    ok = tmp_path / "good" / "ok_demo.hdf5"
    ok.parent.mkdir()
    write_libero_file(ok)
    for name, kwargs, exc, pattern in cases:
        path = tmp_path / f"{name}_demo.hdf5"
        write_libero_file(path, **kwargs)
        with pytest.raises(exc, match=pattern) as info:
            validate_hdf5(path)
        assert str(path) in str(info.value), name
        # the importer validates everything first: nothing is written
        out = tmp_path / f"out_{name}"
        with pytest.raises(exc, match=pattern):
            import_hdf5([ok, path], out)
        assert not out.exists(), name
        path.unlink()


def test_bad_problem_info_and_layout(tmp_path):
    path = tmp_path / "t_demo.hdf5"
    write_libero_file(path)
    with h5py.File(path, "a") as f:
        f["data"].attrs["problem_info"] = json.dumps({"problem_name": "x"})
    with pytest.raises(ValueError, match=r"t_demo\.hdf5.*language_instruction"):
        validate_hdf5(path)
    with h5py.File(path, "a") as f:
        f["data"].attrs["problem_info"] = "{not json"
    with pytest.raises(ValueError, match="not valid JSON"):
        validate_hdf5(path)
    with h5py.File(path, "a") as f:
        f["data"]["demo_0"].attrs["num_samples"] = 99
        f["data"].attrs["problem_info"] = json.dumps({"language_instruction": "x"})
    with pytest.raises(ValueError, match=r"demo_0.*num_samples.*99"):
        validate_hdf5(path)
    empty = tmp_path / "empty.hdf5"
    with h5py.File(empty, "w") as f:
        f.create_group("data")
    with pytest.raises(ValueError, match=r"empty\.hdf5.*no demo_<i>"):
        validate_hdf5(empty)
    with pytest.raises(FileNotFoundError, match="nope"):
        list_hdf5_files(tmp_path / "nope.hdf5")
    with h5py.File(path, "a") as f:
        f["data"]["demo_0"].attrs["num_samples"] = T
    with pytest.raises(ValueError, match="single obs key"):
        validate_hdf5(path, {("agentview_rgb", "eye_in_hand_rgb"): ("observation", "image")})


def test_mixed_image_sizes_need_resize(tmp_path):
    write_libero_file(tmp_path / "a_demo.hdf5", n_demos=1)
    rng = np.random.default_rng(0)
    with h5py.File(tmp_path / "b_demo.hdf5", "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": "b"})
        grp = data.create_group("demo_0")
        for k, v in _demo_arrays(rng, 4, hw=16).items():
            grp.create_dataset(k, data=v)
    with pytest.raises(ValueError, match=r"b_demo\.hdf5 data/demo_0/obs/agentview_rgb.*image_size"):
        import_hdf5(tmp_path, tmp_path / "out")
    ds = import_hdf5(tmp_path, tmp_path / "out2", image_size=(24, 20))
    assert ds.data["observation", "wrist_image"].shape == (T + 4, 3, 24, 20)
    assert ds.metadata["image_size"] == [24, 20]


def test_default_key_map_matches_libero_env_state():
    # ("observation", "state") = joint_states + gripper_states = make_libero_env's default proprio
    from sureflow_rl.envs.libero import DEFAULT_PROPRIO_KEYS

    assert LIBERO_KEY_MAP[("joint_states", "gripper_states")] == ("observation", "state")
    assert DEFAULT_PROPRIO_KEYS == ("robot0_joint_pos", "robot0_gripper_qpos")


def _collected_like_dataset(root: Path) -> DemonstrationDataset:
    """Two tasks of LIBERO-like episodes in our storage, as the scripted expert collects them:
    upright images, 9-d state, reward = success, the observation's success one step behind."""
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(0)
    tasks = ["put_the_bowl_on_the_plate", "put_the_cup_in_the_basket"]
    meta = {"simulator": "libero", "tasks": tasks,
            "instructions": {t: t.replace("_", " ") for t in tasks}}
    with DemonstrationWriter(root, meta) as writer:
        for n, length in enumerate((7, 9, 5)):
            nxt = torch.zeros(length, 1, dtype=torch.bool)
            nxt[-1] = True
            ep = TensorDict({
                "observation": {
                    "image": torch.randint(0, 256, (length, 3, 8, 6), dtype=torch.uint8,
                                           generator=g),
                    "wrist_image": torch.randint(0, 256, (length, 3, 8, 6), dtype=torch.uint8,
                                                 generator=g),
                    "state": torch.randn(length, 9, generator=g),
                },
                "action": torch.rand(length, 7, generator=g) * 2 - 1,
                "success": torch.cat([torch.zeros(1, 1, dtype=torch.bool), nxt[:-1]]),
                "next": {"reward": nxt.float(), "success": nxt},
            }, batch_size=[length])
            writer.add_episode(ep, task=tasks[n % 2])
    return DemonstrationDataset.load(root)


def test_export_then_import_gives_back_every_tensor(tmp_path):
    ds = _collected_like_dataset(tmp_path / "collected")
    files = export_hdf5(ds, tmp_path / "hdf5")
    assert [f.name for f in files] == [f"{t}_demo.hdf5" for t in ds.tasks]
    back = import_hdf5(tmp_path / "hdf5", tmp_path / "imported")
    assert back.tasks == ds.tasks and back.instructions == ds.instructions
    assert back.num_episodes == ds.num_episodes
    # the importer orders episodes by task file: task 0's two episodes, then task 1's one
    order = [0, 2, 1]
    for i, j in enumerate(order):
        a, b = ds.episode(j), back.episode(i)
        for key in back.keys:
            if key in ("episode", "step"):
                continue
            assert torch.equal(a.get(key), b.get(key)), (key, i)


def test_export_stores_libero_layout(tmp_path):
    ds = _collected_like_dataset(tmp_path / "collected")
    path = export_hdf5(ds, tmp_path / "hdf5")[0]
    first = ds.episode(0)
    with h5py.File(path, "r") as f:
        grp = f["data/demo_0"]
        assert json.loads(f["data"].attrs["problem_info"])["language_instruction"] == (
            "put the bowl on the plate")
        assert grp["obs/agentview_rgb"].shape == (7, 8, 6, 3)
        # stored upside down, as LIBERO renders
        upright = first["observation", "image"].permute(0, 2, 3, 1).numpy()
        np.testing.assert_array_equal(grp["obs/agentview_rgb"][()], upright[:, ::-1, ::-1])
        np.testing.assert_array_equal(grp["obs/gripper_states"][()],
                                      first["observation", "state"][:, 7:].numpy())
        assert grp["dones"][()].tolist() == [0] * 6 + [1]


def test_export_refuses_to_overwrite_and_names_missing_keys(tmp_path):
    ds = _collected_like_dataset(tmp_path / "collected")
    export_hdf5(ds, tmp_path / "hdf5")
    with pytest.raises(FileExistsError, match="put_the_bowl_on_the_plate_demo.hdf5"):
        export_hdf5(ds, tmp_path / "hdf5")
    with pytest.raises(ValueError, match="episode 0: 9 columns"):
        export_hdf5(ds, tmp_path / "other", ROBOMIMIC_KEY_MAP, source_dims={"robot0_eef_pos": 5})
    with pytest.raises(KeyError, match="object_state"):
        export_hdf5(ds, tmp_path / "other", {"object": ("observation", "object_state")})

"""Evaluation videos: one mp4 per episode (task + episode seed in the name), read back with
imageio: frame count = episode length + 1 (the reset frame), frame size = the camera's."""
from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.custom import ToyVLAEnv
from torchrl.record import VideoRecorder

from sureflow_rl.evaluation.runner import episode_seed, evaluate
from sureflow_rl.evaluation.video import EpisodeVideos, Mp4Logger, write_mp4

imageio = pytest.importorskip("imageio")
pytest.importorskip("imageio_ffmpeg")

SIZE = (24, 32)  # H, W: not square, so a swapped size shows


def read_mp4(path):
    """The frames of an mp4 file, [T, H, W, 3] uint8."""
    with imageio.v2.get_reader(str(path), format="ffmpeg") as reader:
        return torch.stack([torch.from_numpy(f) for f in reader])


def toy_env(task: str, seed: int):
    env = ToyVLAEnv(action_dim=2, state_dim=4, success_steps=2, image_shape=(3, *SIZE), seed=seed)
    return TransformedEnv(env, StepCounter(6))


def oracle():
    return TensorDictModule(lambda s: s[..., 2:4], in_keys=[("observation", "state")],
                            out_keys=["action"])


def useless():
    return TensorDictModule(lambda s: torch.full_like(s[..., :2], 5.0),
                            in_keys=[("observation", "state")], out_keys=["action"])


@pytest.mark.parametrize("num_envs", [1, 2])
def test_one_mp4_per_episode_named_by_task_and_seed(tmp_path, num_envs):
    result = evaluate(oracle(), "toy", ["a", "b"], 3, env_factory=toy_env, num_envs=num_envs,
                      parallel=False, noise="deterministic", video_dir=tmp_path, video_episodes=2)
    videos = tmp_path / "eval" / "videos"
    expected = {f"{t}_seed{episode_seed(0, t, i)}_{i}.mp4" for t in ("a", "b") for i in range(2)}
    assert {p.name for p in videos.iterdir()} == expected  # episodes 0, 1 for any num_envs
    for task in ("a", "b"):
        r = result.per_task[task]
        for i in range(2):
            frames = read_mp4(videos / f"{task}_seed{r.seeds[i]}_{i}.mp4")
            assert frames.shape == (r.lengths[i] + 1, *SIZE, 3)


def test_video_frames_are_the_episode_images(tmp_path):
    """The episode runs to the env's limit (6 steps): 7 frames, the reset image first."""
    evaluate(useless(), "toy", ["a"], 1, env_factory=toy_env, parallel=False,
             noise="deterministic", video_dir=tmp_path)
    (path,) = (tmp_path / "eval" / "videos").iterdir()
    frames = read_mp4(path).float()
    assert frames.shape == (7, *SIZE, 3)
    env = toy_env("a", 0)
    images = []
    for i in range(2):
        env.set_seed(episode_seed(0, "a", i))
        images.append(env.reset()["observation", "image"].permute(1, 2, 0).float())

    def corr(x, y):  # of the luminance: yuv420p keeps it at full resolution, not the colors
        luma = torch.tensor([0.299, 0.587, 0.114])
        return torch.corrcoef(torch.stack([(x @ luma).flatten(), (y @ luma).flatten()]))[0, 1]

    # the toy images are noise: lossy H.264 keeps the reset image, not another episode's
    assert corr(frames[0], images[0]) > 0.8 and corr(frames[0], images[1]).abs() < 0.3


def test_metaworld_episode_video(tmp_path):
    pytest.importorskip("metaworld")
    result = evaluate("expert", "metaworld", ["reach-v3"], 1, max_steps=12, parallel=False,
                      env_kwargs={"pixels": True, "image_size": 32}, video_dir=tmp_path)
    r = result.per_task["reach-v3"]
    (path,) = (tmp_path / "eval" / "videos").iterdir()
    assert path.name == f"reach-v3_seed{r.seeds[0]}_0.mp4"
    assert read_mp4(path).shape == (r.lengths[0] + 1, 32, 32, 3)


def test_video_recorder_into_mp4_logger(tmp_path):
    """TorchRL's VideoRecorder as an env transform, dumped into the mp4 logger."""
    logger = Mp4Logger("run", log_dir=str(tmp_path))
    recorder = VideoRecorder(logger, tag="toy", in_keys=[("observation", "image")], skip=1)
    env = toy_env("a", 0)
    env.append_transform(recorder)
    env.rollout(4, break_when_any_done=False)
    recorder.dump()
    frames = read_mp4(tmp_path / "run" / "videos" / "toy_0.mp4")
    assert frames.shape == (5, *SIZE, 3)  # the reset frame + 4 steps


def test_write_mp4_colors_and_odd_sizes(tmp_path):
    frames = torch.zeros(3, 7, 9, 3, dtype=torch.uint8)
    frames[..., 0] = 200
    back = read_mp4(write_mp4(tmp_path / "red.mp4", frames)).float()
    assert back.shape == (3, 8, 10, 3)  # padded to even sizes
    assert (back[..., 0].mean() - 200).abs() < 8 and back[..., 1:].mean() < 8
    with pytest.raises(ValueError, match=r"\[T, H, W, 3\]"):
        write_mp4(tmp_path / "bad.mp4", torch.zeros(3, 8, 8))


def test_missing_camera_is_a_clear_error(tmp_path):
    with pytest.raises(KeyError, match="nope"):
        evaluate(oracle(), "toy", ["a"], 1, env_factory=toy_env, parallel=False,
                 noise="deterministic", video_dir=tmp_path, video_key=("observation", "nope"))


def test_camera_key_follows_the_policy(tmp_path):
    """A policy reading ("observation", "wrist") gets that camera recorded."""
    from tensordict import TensorDict

    rollout = TensorDict(
        {
            "observation": {"image": torch.zeros(1, 3, 3, 8, 8, dtype=torch.uint8),
                            "wrist": torch.full((1, 3, 3, 8, 8), 255, dtype=torch.uint8)},
            "next": {"observation": {"image": torch.zeros(1, 3, 3, 8, 8, dtype=torch.uint8),
                                     "wrist": torch.full((1, 3, 3, 8, 8), 255,
                                                         dtype=torch.uint8)}},
        },
        batch_size=[1, 3],
    )
    policy = TensorDictModule(lambda x: x, in_keys=[("observation", "wrist")], out_keys=["y"])
    (path,) = EpisodeVideos(tmp_path).record("t", rollout, [0], [5], [2], policy)
    frames = read_mp4(path).float()
    assert frames.shape == (3, 8, 8, 3) and frames.mean() > 240

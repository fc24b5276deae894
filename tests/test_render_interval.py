"""render_interval: an env renders only the frames a chunk-executing policy reads, and an
evaluation with ``render_interval="auto"`` acts exactly as one rendering every step."""
from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MultiStepActorWrapper

from sureflow_rl.evaluation.episodes import EnvSpec, SavedPolicy, observation_interval
from sureflow_rl.evaluation.runner import EvaluationRun, evaluate
from sureflow_rl.envs import SimulatorEnv, make_env

pytest.importorskip("metaworld")

TASK = "reach-v3"
STEPS = 7  # renders at the reset and at steps 3 and 6 with render_interval=3
IMAGES = ("image", "wrist_image")


def _trajectory(render_interval: int) -> dict:
    """Observations of a reset and STEPS fixed actions, and the steps the renderer ran at."""
    env = make_env("metaworld", TASK, pixels=True, image_size=32,
                   render_interval=render_interval, seed=0)
    base = env.base_env
    render, rendered_at = base._renderer.render, []

    def counted():
        rendered_at.append(base._steps_since_reset)
        return render()

    base._renderer.render = counted
    actions = torch.rand(STEPS, 4, generator=torch.Generator().manual_seed(1)) * 2 - 1
    td = env.reset()
    obs = [td["observation"].clone()]
    for a in actions:
        td = env.step(td.set("action", a))["next"]
        obs.append(td["observation"].clone())
    spec = env.observation_spec.clone()
    env.close()
    return {"obs": torch.stack(obs), "rendered_at": rendered_at, "spec": spec}


@pytest.fixture(scope="module")
def every_step():
    return _trajectory(1)


@pytest.fixture(scope="module")
def every_third():
    return _trajectory(3)


def test_renders_only_every_interval_steps_from_the_reset(every_step, every_third):
    assert every_step["rendered_at"] == list(range(STEPS + 1))
    assert every_third["rendered_at"] == [0, 3, 6]


def test_rendered_frames_equal_rendering_every_step_and_repeat_in_between(every_step,
                                                                          every_third):
    ref, obs = every_step["obs"], every_third["obs"]
    for key in IMAGES:
        for t in range(STEPS + 1):
            assert torch.equal(obs[key][t], ref[key][t - t % 3]), (key, t)
        assert not torch.equal(ref[key][1], ref[key][0])  # the scene does move
    assert every_third["spec"] == every_step["spec"]


def test_state_trajectory_does_not_depend_on_the_interval(every_step, every_third):
    for key in ("state", "env_obs"):
        assert torch.equal(every_third["obs"][key], every_step["obs"][key])


def test_env_with_interval_passes_check_env_specs():
    env = make_env("metaworld", TASK, pixels=True, image_size=32, render_interval=2, seed=0)
    check_env_specs(env)
    env.close()


def _sureflow_policy(chunk: int) -> MultiStepActorWrapper:
    from sureflow_rl.envs import METAWORLD_INSTRUCTIONS
    from sureflow_rl.modules import LearnedTaskEncoder, SUREFlowActor, SUREFlowConfig

    torch.manual_seed(0)
    cfg = SUREFlowConfig.preset("tiny", action_dim=4, state_dim=4, chunk=chunk, flow_steps=2)
    encoder = LearnedTaskEncoder([METAWORLD_INSTRUCTIONS[TASK]], cfg.task_embedding_dim)
    return MultiStepActorWrapper(SUREFlowActor(cfg, task_encoder=encoder).eval(), n_steps=chunk)


def test_auto_evaluation_acts_as_rendering_every_step():
    chunk = 5
    policy = _sureflow_policy(chunk)
    actions: list[torch.Tensor] = []
    policy.register_forward_hook(lambda m, args, out: actions.append(out["action"].clone()))
    runs = {}
    # 7: the policy reads stale frames at its planning steps (the images decide the actions)
    for interval in ("auto", 1, 7):
        actions.clear()
        result = evaluate(policy, "metaworld", [TASK], 2, num_envs=2, parallel=False,
                          max_steps=12, env_kwargs={"image_size": 32}, render_interval=interval)
        runs[interval] = (result, torch.stack(actions))
    (auto, auto_actions), (ref, ref_actions) = runs["auto"], runs[1]
    a, r = auto.per_task[TASK], ref.per_task[TASK]
    assert (a.seeds, a.successes, a.lengths) == (r.seeds, r.successes, r.lengths)
    assert torch.equal(auto_actions, ref_actions)
    assert not torch.equal(runs[7][1], ref_actions)
    assert auto.render_interval == auto.to_dict()["render_interval"] == chunk
    assert ref.to_dict()["render_interval"] == 1


def test_auto_resolution(tmp_path):
    from sureflow_rl.training import save_policy

    policy = _sureflow_policy(4)
    replanning = MultiStepActorWrapper(policy.actor, n_steps=4, replan_interval=2)
    module = TensorDictModule(torch.nn.Identity(), in_keys=["x"], out_keys=["action"])
    assert observation_interval(policy, "metaworld") == 4
    assert observation_interval(replanning, "robosuite") == 2
    assert observation_interval(SavedPolicy("not/loaded", replan_interval=3), "metaworld") == 3
    save_policy(policy.actor, tmp_path / "policy")
    assert observation_interval(str(tmp_path / "policy"), "metaworld") == 4  # its chunk
    for other in ("expert", "random", module, lambda task, env: module):
        assert observation_interval(other, "metaworld") == 1
    assert observation_interval(policy, "libero") == 4  # make_libero_env takes it too
    # envs rendering every step, videos, custom envs: 1
    for sim in ("dm_control", "toy"):
        assert observation_interval(policy, sim) == 1
    assert observation_interval(policy, "metaworld", videos=True) == 1
    assert observation_interval(policy, "metaworld", env_factory=lambda t, s: None) == 1
    assert observation_interval(policy, "metaworld", 6) == 6  # explicit: as given


def test_invalid_render_intervals_raise(tmp_path):
    policy = _sureflow_policy(4)
    for bad in (0, -1, 2.5, True, "3"):
        with pytest.raises(ValueError, match="render_interval"):
            make_env("metaworld", TASK, pixels=False, render_interval=bad)
        with pytest.raises(ValueError, match="render_interval"):
            observation_interval(policy, "metaworld", bad)
    with pytest.raises(ValueError, match="render_interval=4.*video_dir"):
        evaluate(policy, "metaworld", [TASK], 1, video_dir=tmp_path, render_interval=4)
    assert not any(tmp_path.iterdir())  # refused before anything was written
    with pytest.raises(ValueError, match="render_interval=2.*'dm_control'"):
        observation_interval(policy, "dm_control", 2)
    with pytest.raises(ValueError, match="render_interval=2.*env_factory"):
        observation_interval(policy, "metaworld", 2, env_factory=lambda t, s: None)
    with pytest.raises(ValueError, match="render_interval"):
        EnvSpec("metaworld", {"render_interval": 2})
    with pytest.raises(ValueError, match="render_interval"):
        EvaluationRun(policy, EnvSpec("metaworld", render_interval=2), 1, render_interval=3)


def test_render_interval_reaches_make_env_as_a_base_option():
    options, rest = SimulatorEnv.split_options({"render_interval": 10, "control_freq": 20})
    assert options == {"render_interval": 10} and rest == {"control_freq": 20}
    run = EvaluationRun("expert", EnvSpec("metaworld", {"pixels": True, "image_size": 32}), 1,
                        render_interval=3)
    assert run.env.render_interval == 3
    env = run.env.make(TASK)
    assert env.base_env.render_interval == 3
    env.close()

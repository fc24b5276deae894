"""The scripted LIBERO pick-and-place expert (sureflow_rl.collectors.libero_experts).

The ``libero``-marked tests need the LIBERO virtual environment: ``bash scripts/libero_env.sh``
builds it and runs them (``.venv-libero/bin/python -m pytest tests/test_libero_experts.py -m
libero``). The goal-parsing tests need no simulator and run in the main environment too.
"""

from __future__ import annotations

import os
from types import SimpleNamespace

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from sureflow_rl.collectors import libero_experts  # noqa: E402  (importable without LIBERO)

SPATIAL_GOAL = {
    "goal_state": [["on", "akita_black_bowl_1", "plate_1"]],
    "obj_of_interest": ["akita_black_bowl_1", "plate_1"],
}


# ------------------------------------------------------------------ without a simulator


def test_parse_on_and_in_goals():
    goal = libero_experts.parse_pick_place_goal(SPATIAL_GOAL, task="spatial_0")
    assert (goal.relation, goal.obj, goal.target) == ("on", "akita_black_bowl_1", "plate_1")
    goal = libero_experts.parse_pick_place_goal(
        {"goal_state": [["In", "milk_1", "basket_1_contain_region"]]}, task="object_6"
    )
    assert (goal.relation, goal.obj, goal.target) == ("in", "milk_1", "basket_1_contain_region")


@pytest.mark.parametrize(
    "goal_state",
    [
        [["open", "wooden_cabinet_1_middle_region"]],  # LIBERO-Goal: open the middle drawer
        [["turnon", "flat_stove_1"]],
        [  # LIBERO-10: two objects into the basket
            ["in", "alphabet_soup_1", "basket_1_contain_region"],
            ["in", "cream_cheese_1", "basket_1_contain_region"],
        ],
        [],
    ],
)
def test_unscriptable_goal_raises_naming_the_task(goal_state):
    with pytest.raises(ValueError, match="cannot script LIBERO task 'my_task'"):
        libero_experts.parse_pick_place_goal({"goal_state": goal_state}, task="my_task")


def test_episode_starts_on_init_a_new_simulator_or_a_timestep_that_went_back():
    starts = libero_experts._EpisodeStarts()
    sim = object()
    assert starts(SimpleNamespace(sim=sim, timestep=0), False)  # the first call
    assert not starts(SimpleNamespace(sim=sim, timestep=1), False)  # the next step
    assert starts(SimpleNamespace(sim=sim, timestep=2), True)  # the env says so
    rebuilt = object()
    assert starts(SimpleNamespace(sim=rebuilt, timestep=3), False)  # a hard reset
    assert not starts(SimpleNamespace(sim=rebuilt, timestep=4), False)
    assert starts(SimpleNamespace(sim=rebuilt, timestep=4), False)  # a soft reset
    starts.forget()
    assert starts(SimpleNamespace(sim=rebuilt, timestep=5), False)


def test_expert_refuses_an_env_without_simulator():
    with pytest.raises(TypeError, match="make_libero_env"):
        libero_experts.LiberoPickPlaceExpert(SimpleNamespace())


def test_an_expert_refuses_a_batched_tensordict_naming_itself():
    from tensordict import TensorDict

    from sureflow_rl.collectors.libero_experts.scene import _episode_env

    class SomeExpert:  # what _episode_env reads of an expert: its class name, env, in_keys
        env, in_keys = SimpleNamespace(), ["is_init"]

    with pytest.raises(ValueError, match=r"SomeExpert acts in one env: .* batch size \(2,\)"):
        _episode_env(SomeExpert(), TensorDict({}, batch_size=[2]))


def test_expert_refuses_an_unscriptable_env_goal():
    problem = {"goal_state": [["open", "wooden_cabinet_1_middle_region"]]}
    env = SimpleNamespace(
        robosuite_env=SimpleNamespace(parsed_problem=problem),
        task_files=SimpleNamespace(name="open_the_middle_drawer_of_the_cabinet"),
    )
    with pytest.raises(ValueError, match="open_the_middle_drawer_of_the_cabinet"):
        libero_experts.LiberoPickPlaceExpert(env)


# ------------------------------------------------------------------ in the LIBERO venv


@pytest.fixture(scope="module")
def libero():
    pytest.importorskip("libero")
    import sureflow_rl.envs.libero as libero_mod

    return libero_mod


@pytest.mark.libero
def test_goal_from_bddl_and_unscriptable_task(libero):
    goal = libero_experts.libero_pick_place_goal(0, "libero_object")
    assert (goal.relation, goal.obj, goal.target) == (
        "in",
        "alphabet_soup_1",
        "basket_1_contain_region",
    )
    with pytest.raises(ValueError, match="open_the_middle_drawer_of_the_cabinet"):
        libero_experts.libero_pick_place_goal(
            "open_the_middle_drawer_of_the_cabinet", "libero_goal"
        )


@pytest.mark.libero
@pytest.mark.parametrize("suite", ["libero_spatial", "libero_object"])
def test_expert_succeeds_on_init_state_0(libero, suite):
    import torch

    from sureflow_rl.collectors.experts import make_expert

    # nothing rendered: the expert reads the simulator, the images are black frames
    env = libero.make_libero_env(
        0, suite, image_size=8, wrist_camera=None, render_images=False, seed=0
    )
    try:
        # the registry entry: the task must be the env's
        expert = make_expert("libero", env.task_files.name, env=env)
        assert isinstance(expert, libero_experts.LiberoPickPlaceExpert)
        assert expert.goal.relation == {"libero_spatial": "on", "libero_object": "in"}[suite]
        td = env.rollout(env.max_episode_steps, expert, break_when_any_done=True)
        assert td["next", "success"].any(), f"expert failed {suite} task 0 init state 0"
        assert td["next", "terminated"][-1].item()
        assert len(td) < env.max_episode_steps
        assert int(td["observation", "image"].max()) == 0  # black: nothing was rendered
        actions = td["action"]
        assert actions.shape[-1] == 7 and actions.abs().max() <= 1.0
        assert actions.dtype == torch.float32
        # a second episode: the expert notices the reset and starts over
        td = env.rollout(env.max_episode_steps, expert, break_when_any_done=True)
        assert td["next", "success"].any()
    finally:
        env.close()


def test_make_expert_libero_needs_the_env():
    from sureflow_rl.collectors.experts import make_expert

    with pytest.raises(ValueError, match="env="):
        make_expert("libero", "pick_up_the_alphabet_soup_and_place_it_in_the_basket")


def test_parse_goals_keeps_the_bddl_order_and_names_an_unscriptable_predicate():
    goals = libero_experts.parse_pick_place_goals(
        {"goal_state": [["In", "a_1", "basket_1_region"], ["On", "b_1", "plate_1"]]}, task="t")
    assert [(g.relation, g.obj, g.target) for g in goals] == [
        ("in", "a_1", "basket_1_region"), ("on", "b_1", "plate_1")]
    with pytest.raises(ValueError, match=r"'t'.*\['turnon', 'flat_stove_1'\]"):
        libero_experts.parse_pick_place_goals(
            {"goal_state": [["on", "pot_1", "stove_1_region"], ["turnon", "flat_stove_1"]]}, "t")


@pytest.mark.libero
def test_sequential_expert_puts_both_objects_in_the_basket(libero):
    from sureflow_rl.collectors.experts import make_expert

    # LIBERO-10 task 0: put both the alphabet soup and the tomato sauce in the basket
    env = libero.make_libero_env(0, "libero_10", image_size=8, wrist_camera=None,
                                 render_images=False, seed=0)
    try:
        expert = make_expert("libero", env.task_files.name, env=env)
        assert isinstance(expert, libero_experts.LiberoSequentialExpert)
        assert [g.obj for g in expert.goals] == ["alphabet_soup_1", "tomato_sauce_1"]
        td = env.rollout(env.max_episode_steps, expert, break_when_any_done=True)
        assert td["next", "success"].any() and expert.current == 1
        assert not td["next", "success"][: len(td) // 2].any()  # not done after the first object
    finally:
        env.close()


def _check(successes):
    return {"successes": successes, "lengths": [10] * len(successes), "time_s": 1.0,
            "init_states": list(range(len(successes)))}


def test_an_expert_record_of_another_version_is_kept_as_earlier():
    old = {"suite": "s", "tasks": {"t": _check([True] * 10)}}  # no version stated: version 1
    new = libero_experts.expert_check_file(old, "s", 2)
    assert new["expert_version"] == 2 and new["tasks"] == {} and new["placements"] == {}
    assert new["earlier"]["1"]["tasks"] == old["tasks"]
    new["tasks"]["t"] = _check([True])
    again = libero_experts.expert_check_file(new, "s", 2)  # the same version: kept as it is
    assert again["tasks"] == new["tasks"] and list(again["earlier"]) == ["1"]


def test_expert_summary_flags_a_rate_below_the_earlier_interval():
    data = {"expert_version": 2,
            "tasks": {"a": _check([True] * 7 + [False] * 3), "b": _check([True] * 10)},
            "placements": {"a": _check([True, False])},
            "earlier": {"1": {"tasks": {"a": _check([True] * 20), "b": _check([True] * 20)}}}}
    out = libero_experts.summarize_expert_checks(data)
    assert out["tasks"]["a"]["success_rate"] == 0.7 and out["min"] == 0.7
    assert out["mean"] == pytest.approx(0.85) and out["placements"]["mean"] == 0.5
    earlier = out["earlier"]["1"]["tasks"]
    # 20 / 20 before: Wilson's lower bound 0.84, above 0.7 but not above 1.0
    assert earlier["a"]["below_earlier_ci"] and not earlier["b"]["below_earlier_ci"]


@pytest.mark.libero
def test_an_object_that_slips_out_of_the_hand_on_the_way_is_grasped_again(libero):
    # the bowl is put back on the table under the carrying hand (as a bowl held at a tilted rim
    # falls out of it): the expert grasps it again where it lies instead of carrying nothing to
    # the plate
    env = libero.make_libero_env(0, "libero_spatial", image_size=8, wrist_camera=None,
                                 render_images=False, seed=0)
    try:
        expert = libero_experts.make_libero_expert(env.task_files.name, env=env)
        td = env.reset()
        rs = env.robosuite_env  # after the (hard) reset: its simulator is the new one
        addr = rs.sim.model.get_joint_qpos_addr(rs.objects_dict[expert.goal.obj].joints[0])
        rest = rs.sim.data.qpos[addr[0]:addr[1]].copy()
        carried, success = 0, False
        for _ in range(env.max_episode_steps):
            td = env.step(expert(td))
            success = bool(td["next", "success"])
            if success:
                break
            carried += expert.phase == "carry"
            if carried == 5 and expert._retries == 0:
                rs.sim.data.qpos[addr[0]:addr[1]] = rest  # dropped where it was picked up
                rs.sim.data.qvel[:] = 0.0
                rs.sim.forward()
            td = td["next"]
        assert carried >= 5 and expert._retries >= 1 and success
    finally:
        env.close()

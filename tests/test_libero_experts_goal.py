"""The scripted LIBERO experts beyond pick-and-place (sureflow_rl.collectors.libero_experts):
joint goals (Open / Close / TurnOn / TurnOff), pushing, and their order in a sequence.

The goal-parsing and planning tests need no simulator and run in the main environment too; the
``libero``-marked ones need the LIBERO virtual environment (``bash scripts/libero_env.sh``).
"""

from __future__ import annotations

import os
from types import SimpleNamespace

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from sureflow_rl.collectors import libero_experts  # noqa: E402  (importable without LIBERO)

# ------------------------------------------------------------------ without a simulator


def test_parse_libero_goals_reads_joint_and_pick_place_predicates_in_order():
    goals = libero_experts.parse_libero_goals(
        {"goal_state": [["Close", "white_cabinet_1_bottom_region"],
                        ["In", "akita_black_bowl_1", "white_cabinet_1_bottom_region"],
                        ["Turnon", "flat_stove_1"], ["open", "microwave_1"],
                        ["TurnOff", "flat_stove_1"]]},
        task="t",
    )
    assert [g.relation for g in goals] == ["close", "in", "turnon", "open", "turnoff"]
    assert isinstance(goals[0], libero_experts.LiberoJointGoal)
    assert goals[0].predicate == ["close", "white_cabinet_1_bottom_region"]
    assert isinstance(goals[1], libero_experts.LiberoPickPlaceGoal)
    assert goals[1].predicate == ["in", "akita_black_bowl_1", "white_cabinet_1_bottom_region"]
    assert all(g.task == "t" for g in goals)


@pytest.mark.parametrize(
    "predicate",
    [["stack", "a_1", "b_1"], ["open", "a_1", "b_1"], ["on", "a_1"], ["up", "a_1"]],
)
def test_parse_libero_goals_names_the_task_and_an_unsupported_predicate(predicate):
    with pytest.raises(ValueError, match=rf"'my_task'.*{predicate[0]!r}"):
        libero_experts.parse_libero_goals(
            {"goal_state": [["turnon", "flat_stove_1"], predicate]}, task="my_task")
    with pytest.raises(ValueError, match="no goal predicate"):
        libero_experts.parse_libero_goals({"goal_state": []}, task="my_task")


def _fake_env(goal_state, sites=None, holds=()):
    """An env whose robosuite env has a parsed problem, regions and predicates, but no
    simulator (the experts read the simulator only once they act)."""
    rs = SimpleNamespace(
        parsed_problem={"goal_state": goal_state},
        object_sites_dict=sites or {},
        sim=None,
        _eval_predicate=lambda predicate: list(predicate) in [list(h) for h in holds],
    )
    return SimpleNamespace(robosuite_env=rs, task_files=SimpleNamespace(name="t")), rs


def test_sequence_opens_and_turns_first_and_closes_last():
    env, rs = _fake_env([["close", "cab_1_bottom_region"], ["in", "bowl_1", "cab_1_bottom_region"],
                         ["on", "pot_1", "stove_1_cook_region"], ["turnon", "stove_1"]],
                        sites={"cab_1_bottom_region": SimpleNamespace(joints=["cab_1_bottom"])},
                        holds=[["open", "cab_1_bottom_region"]])  # the drawer starts open
    expert = libero_experts.LiberoSequentialExpert(env)
    experts = expert._make_plan(rs)
    assert [e.goal.relation for e in experts] == ["turnon", "in", "on", "close"]
    assert [type(e).__name__ for e in experts] == [
        "LiberoJointExpert", "LiberoPickPlaceExpert", "LiberoPickPlaceExpert", "LiberoJointExpert"]


def test_sequence_opens_a_closed_drawer_before_placing_into_it():
    env, rs = _fake_env([["in", "bowl_1", "cab_1_top_region"]],
                        sites={"cab_1_top_region": SimpleNamespace(joints=["cab_1_top"])})
    experts = libero_experts.LiberoSequentialExpert(env)._make_plan(rs)
    assert [(e.goal.relation, e.goal.task) for e in experts] == [("open", "t"), ("in", "t")]
    assert experts[0].goal.target == "cab_1_top_region"
    # already open: nothing is added
    rs._eval_predicate = lambda predicate: list(predicate) == ["open", "cab_1_top_region"]
    assert len(libero_experts.LiberoSequentialExpert(env)._make_plan(rs)) == 1


def test_objects_put_on_one_region_get_their_own_parts_of_it():
    env, rs = _fake_env([["on", "pot_1", "stove_1_cook_region"],
                         ["on", "pot_2", "stove_1_cook_region"], ["on", "mug_1", "plate_1"]])
    experts = libero_experts.LiberoSequentialExpert(env)._make_plan(rs)
    slots = [e.slot for e in experts]
    assert slots[2] is None and slots[0] == tuple(-v for v in slots[1]) and slots[0] != (0.0, 0.0)


def test_joint_goal_positions_come_from_the_fixture_ranges():
    props = {"articulation": {"default_open_ranges": [-0.16, -0.14],
                              "default_close_ranges": [0.0, 0.005]}}
    drawer = SimpleNamespace(object_properties=props)
    joint = SimpleNamespace(limits=(-0.16, 0.01))

    def goal_q(relation, fixture=drawer):
        goal = libero_experts.LiberoJointGoal("t", relation, "cab_1_top_region")
        return libero_experts._JointScene._joint_goal(joint, fixture, goal)

    assert goal_q("open") == pytest.approx((-0.15, False))
    assert goal_q("close") == (0.01, True)  # pushed to the joint's limit on the closed side
    knob = SimpleNamespace(object_properties={"articulation": {
        "default_turnon_ranges": [0.5, 2.1], "default_turnoff_ranges": [-0.005, 0.0]}})
    assert goal_q("turnon", knob)[0] == pytest.approx(0.98)
    with pytest.raises(ValueError, match=r"'t'.*default_turnon_ranges"):
        goal_q("turnon")  # a drawer declares no on / off ranges


def test_make_libero_expert_gives_a_sequence_for_a_joint_goal():
    env, _ = _fake_env([["turnon", "flat_stove_1"]])
    expert = libero_experts.make_libero_expert("t", env=env)
    assert isinstance(expert, libero_experts.LiberoSequentialExpert)
    assert [g.relation for g in expert.goals] == ["turnon"]


# ------------------------------------------------------------------ in the LIBERO venv


@pytest.fixture(scope="module")
def libero():
    pytest.importorskip("libero")
    import sureflow_rl.envs.libero as libero_mod

    return libero_mod


@pytest.mark.libero
@pytest.mark.parametrize("suite", ["libero_goal", "libero_10"])
def test_every_goal_and_libero_10_task_parses(libero, suite):
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    tasks = libero.list_libero_tasks(suite)
    assert len(tasks) == 10
    for task in tasks:
        files = libero.resolve_libero_task(task, suite)
        goals = libero_experts.parse_libero_goals(
            robosuite_parse_problem(str(files.bddl_file)), task=files.name)
        assert goals and all(g.relation in libero_experts.SUPPORTED_RELATIONS for g in goals)


def _rollout(libero, task, suite, init_state):
    from sureflow_rl.collectors.experts import make_expert

    env = libero.make_libero_env(task, suite, image_size=8, wrist_camera=None,
                                 render_images=False, seed=0, init_state_mode="episode")
    try:
        env.set_episode_index(init_state)
        expert = make_expert("libero", env.task_files.name, env=env)
        td = env.rollout(env.max_episode_steps, expert, break_when_any_done=True)
        actions = td["action"]
        assert actions.shape[-1] == 7 and actions.abs().max() <= 1.0
        return expert, td
    finally:
        env.close()


@pytest.mark.libero
def test_turns_the_stove_on(libero):
    expert, td = _rollout(libero, "turn_on_the_stove", "libero_goal", 0)
    assert isinstance(expert.experts[0], libero_experts.LiberoJointExpert)
    assert td["next", "success"].any(), "the stove's knob was not turned on"


@pytest.mark.libero
def test_pushes_the_plate_to_the_front_of_the_stove(libero):
    expert, td = _rollout(libero, "push_the_plate_to_the_front_of_the_stove", "libero_goal", 1)
    assert isinstance(expert.experts[0], libero_experts.LiberoPushExpert)
    assert td["next", "success"].any(), "the plate did not reach the front of the stove"


@pytest.mark.libero
def test_turns_the_stove_on_and_puts_the_moka_pot_on_it(libero):
    expert, td = _rollout(
        libero, "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it", "libero_10", 0)
    assert [g.relation for g in expert.plan] == ["turnon", "on"]
    assert td["next", "success"].any() and expert.current == 1


@pytest.mark.libero
def test_opens_a_drawer_whose_handle_is_under_another_by_pulling_it(libero):
    # the top drawer's handle lies 6 cm over the middle one's: a hand coming down on the middle
    # handle stops on the top one, so the middle handle is grasped from the front and pulled
    expert, td = _rollout(libero, "open_the_middle_drawer_of_the_cabinet", "libero_goal", 0)
    joint = expert.experts[0]
    assert joint._mode == "pull"
    tool = joint._plan.rot[:, 2]
    assert abs(tool[2]) < 0.3 and float(tool @ joint._plan.motion) < -0.9  # into the drawer
    assert td["next", "success"].any(), "the middle drawer was not opened"


def _goal_scene(libero, task, init_state):
    env = libero.make_libero_env(task, "libero_goal", image_size=8, wrist_camera=None,
                                 render_images=False, seed=0, init_state_mode="episode")
    env.set_episode_index(init_state)
    env.reset()
    return env


@pytest.mark.libero
def test_an_object_the_opened_drawer_would_cover_is_moved_out_first(libero):
    from sureflow_rl.collectors.libero_experts.scene import _robosuite_env, _Scene

    env = _goal_scene(libero, "open_the_top_drawer_and_put_the_bowl_inside", 2)
    try:
        rs = _robosuite_env(env)
        expert = libero_experts.make_libero_expert(env.task_files.name, env=env)
        plan = [e.goal for e in expert._make_plan(rs)]
        assert [type(g).__name__ for g in plan] == [
            "LiberoClearGoal", "LiberoJointGoal", "LiberoPickPlaceGoal"]
        clear, opening, place = plan
        assert clear.obj == place.obj == "akita_black_bowl_1"
        part = libero_experts._JointScene(rs, opening)
        scene = _Scene(rs, place)
        lo, hi = scene.box(scene.obj_geoms)
        p_lo, p_hi = part.opened_box()
        # where it stands now the opened drawer would hang over it ...
        assert np.all(lo[:2] < p_hi[:2]) and np.all(p_lo[:2] < hi[:2])
        # ... at the clearing point it leaves the hand's margin around it
        shift = np.array(clear.point[:2]) - scene.obj_pos[:2]
        margin = expert.clear_margin
        apart = (lo[:2] + shift - margin >= p_hi[:2]) | (p_lo[:2] >= hi[:2] + shift + margin)
        assert apart.any() and np.linalg.norm(shift) <= expert.clear_reach + 0.005
    finally:
        env.close()


@pytest.mark.libero
def test_a_boxed_in_object_is_moved_out_beyond_its_neighbours(libero):
    # init state 4, seeded as the evaluation seeds it: the bowl stands between the plate, the
    # wine bottle and the cream cheese, and the first free point lies 20 cm towards the robot
    from sureflow_rl.collectors.libero_experts.scene import _robosuite_env, _Scene
    from sureflow_rl.evaluation.runner import episode_seed

    env = libero.make_libero_env("open_the_top_drawer_and_put_the_bowl_inside", "libero_goal",
                                 image_size=8, wrist_camera=None, render_images=False, seed=0,
                                 init_state_mode="episode")
    try:
        env.set_seed(episode_seed(0, env.task_files.name, 4))
        env.set_episode_index(4)
        env.reset()
        rs = _robosuite_env(env)
        expert = libero_experts.make_libero_expert(env.task_files.name, env=env)
        plan = [e.goal for e in expert._make_plan(rs)]
        assert type(plan[0]).__name__ == "LiberoClearGoal"
        shift = np.array(plan[0].point[:2]) - _Scene(rs, plan[-1]).obj_pos[:2]
        assert 0.15 < np.linalg.norm(shift) <= expert.clear_reach + 0.005
    finally:
        env.close()


@pytest.mark.libero
def test_a_grasp_whose_hand_would_cross_a_fixture_on_the_carry_is_ranked_last(libero):
    # "put the bowl on the plate", init state 8: a rim grasp on the bowl's side towards the
    # cabinet puts the hand across the top drawer's handle on the way to the plate (it stuck
    # there until the episode's end); the hand on the far side carries it in ~100 steps
    check = libero_experts.check_libero_expert("put_the_bowl_on_the_plate", "libero_goal", [8])
    assert check.successes == [True] and check.lengths[0] < 150


@pytest.mark.libero
def test_a_drawer_that_opens_away_from_the_object_needs_no_clearing(libero):
    from sureflow_rl.collectors.libero_experts.scene import _robosuite_env
    from sureflow_rl.collectors.libero_experts.sequential import _clear_goal, _opener

    env = _goal_scene(libero, "open_the_top_drawer_and_put_the_bowl_inside", 2)
    try:
        rs = _robosuite_env(env)
        place = libero_experts.make_libero_expert(env.task_files.name, env=env).goals[0]
        part = libero_experts._JointScene(rs, _opener(rs, place))
        assert _clear_goal(rs, part, place, 0.02) is not None
        lo, hi = part.opened_box()
        away = np.array([0.0, -0.5, 0.0])  # the same drawer half a metre further back
        moved = SimpleNamespace(opened_box=lambda: (lo + away, hi + away),
                                geom_boxes=part.geom_boxes)
        assert _clear_goal(rs, moved, place, 0.02) is None
    finally:
        env.close()


@pytest.mark.libero
def test_an_expert_check_episode_does_not_depend_on_the_episodes_before(libero):
    # LIBERO places the fixtures anew at every reset and an init state restores only the
    # objects: each episode is seeded as the evaluation seeds it, so init state 2 stands among
    # the same fixtures after init state 1 as in a fresh env (seeded once, it did not)
    task = "push_the_plate_to_the_front_of_the_stove"
    alone = libero_experts.check_libero_expert(task, "libero_goal", [2])
    after = libero_experts.check_libero_expert(task, "libero_goal", [1, 2])
    assert after.lengths[1:] == alone.lengths and after.successes[1:] == alone.successes


@pytest.mark.libero
def test_a_sequence_is_planned_once_the_objects_have_landed(libero):
    # LIBERO-10's living room 2, init state 4: after the reset's settle steps the milk and the
    # orange juice are still falling onto the table (the cream cheese ends up between them)
    from sureflow_rl.collectors.libero_experts.scene import _max_object_speed, _robosuite_env

    env = libero.make_libero_env(1, "libero_10", image_size=8, wrist_camera=None,
                                 render_images=False, seed=0, init_state_mode="episode")
    try:
        env.set_episode_index(4)
        td = env.reset()
        expert = libero_experts.make_libero_expert(env.task_files.name, env=env)
        rs = _robosuite_env(env)
        assert _max_object_speed(rs.sim, rs=rs) > 0.02
        td = expert(td)
        assert expert.experts == [] and td["action"][:6].abs().max() == 0  # held still
        for _ in range(60):
            if expert.experts:
                break
            td = env.step(td)["next"]
            td = expert(td)
        assert expert.experts and _max_object_speed(rs.sim, rs=rs) < 0.02
    finally:
        env.close()


# ------------------------------------------------------------------ enclosed regions (a microwave)


def test_box_distance_is_the_gap_or_minus_the_least_overlap():
    from sureflow_rl.collectors.libero_experts.scene import _box_distance

    gaps = np.array([[0.03, 0.04, -0.1],      # apart: 5 cm diagonally
                     [-0.01, -0.02, -0.05]])  # overlapping: 1 cm out along x frees them
    assert np.allclose(_box_distance(gaps), [0.05, 0.0])
    assert np.allclose(_box_distance(gaps, signed=True), [0.05, -0.01])


def _one_geom_scene(half, yaw):
    from sureflow_rl.collectors.libero_experts.scene import _Scene

    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    sim = SimpleNamespace(model=SimpleNamespace(geom_aabb=np.array([[0.0, 0.0, 0.0, *half]])),
                          data=SimpleNamespace(geom_xmat=rot.reshape(1, 9),
                                               geom_xpos=np.zeros((1, 3))))
    scene = _Scene.__new__(_Scene)
    scene.sim = sim
    return scene, rot


def test_corners_in_pieces_tile_the_box_and_bound_a_turned_door_tightly():
    # a door panel 26 cm wide, 2.4 cm thick, swung 14 degrees off an axis: its bounding box
    # along the world axes is 8.6 cm deep, the boxes of its four pieces 3.9 cm each
    half = np.array([0.13, 0.012, 0.09])
    scene, rot = _one_geom_scene(half, np.deg2rad(14))
    whole = scene.corners(np.array([0]))
    pieces = scene.corners(np.array([0]), pieces=4).reshape(4, 8, 3)
    assert np.array_equal(scene.corners(np.array([0]), pieces=1), whole)
    local = pieces @ rot  # back in the geom's frame: inside the box, tiling its long side
    assert np.all(np.abs(local) <= half + 1e-12)
    assert np.allclose(sorted(local[:, :, 0].min(1)), [-0.13, -0.065, 0.0, 0.065])
    depth = lambda c: np.ptp(c[..., 1], axis=-1)  # noqa: E731  (extent along world y)
    assert depth(whole) > 0.085 and np.all(depth(pieces) < 0.04)


def _microwave_env(libero, init_state=0):
    env = libero.make_libero_env(
        "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it", "libero_10",
        image_size=8, wrist_camera=None, render_images=False, seed=0,
        init_state_mode="episode")
    env.set_episode_index(init_state)
    return env


def _door(rs):
    model = rs.sim.model
    return model.get_joint_qpos_addr("microwave_1_microjoint")


@pytest.mark.libero
def test_the_microwave_is_entered_from_its_door_side_and_a_basket_from_above(libero):
    from sureflow_rl.collectors.libero_experts.scene import _robosuite_env, _Scene

    env = _microwave_env(libero)
    try:
        env.reset()
        rs = _robosuite_env(env)
        goal = libero_experts.LiberoPickPlaceGoal("t", "in", "white_yellow_mug_1",
                                                  "microwave_1_heating_region")
        case, out, floor = _Scene(rs, goal).enclosure()
        # the opening faces -y (the door's side); the mug stands on the floor plate's top,
        # 2.4 cm over the microwave's base
        assert np.allclose(out, [0.0, -1.0], atol=1e-6)
        base = rs.sim.data.body_xpos[rs.obj_body_id["microwave_1"]][2]
        assert floor == pytest.approx(base + 0.024, abs=1e-3)
    finally:
        env.close()
    env = libero.make_libero_env(0, "libero_object", image_size=8, wrist_camera=None,
                                 render_images=False, seed=0, init_state_mode="episode")
    try:
        env.set_episode_index(0)
        env.reset()
        rs = _robosuite_env(env)
        goal = libero_experts.parse_pick_place_goal(rs.parsed_problem, task="t")
        assert _Scene(rs, goal).enclosure() is None  # a basket: lowered into from above
    finally:
        env.close()


def _run(env, expert, td, steps):
    for _ in range(steps):
        out = env.step(expert(td))
        if out["next", "success"].any():
            return True
        td = env.step_mdp(out)
    return False


@pytest.mark.libero
def test_puts_the_mug_in_the_microwave_by_its_handle_and_closes_the_door(libero):
    # the heating region lies 14.4 cm under the microwave's top and the mug is 10.3 cm tall:
    # held by its rim the hand would stand under the top; held by the handle (the far end of
    # the mug from the opening) it stays outside while the mug slides in
    from sureflow_rl.collectors.libero_experts.scene import _robosuite_env

    env = _microwave_env(libero)
    try:
        td = env.reset()
        expert = libero_experts.make_libero_expert(env.task_files.name, env=env)
        assert _run(env, expert, td, env.max_episode_steps)
        assert [g.relation for g in expert.plan] == ["in", "close"]
        place = expert.experts[0]
        out = place._scene.enclosure()[1]
        point = place._grasp[0]
        mug = _robosuite_env(env).sim.data.body_xpos[place._scene.obj_body]
        assert (point[:2] - mug[:2]) @ out > 0.05  # grasped ~6 cm out, on the handle
    finally:
        env.close()


@pytest.mark.libero
def test_a_door_swung_back_into_the_way_is_pushed_wide_first(libero):
    # the door 14 degrees short of square stands where the hand holding the mug by its handle
    # has to be at the opening (every grasp's placement overlaps it): pushed to the end of its
    # range, then the mug goes in and the door is closed
    from sureflow_rl.collectors.libero_experts.scene import _robosuite_env

    env = _microwave_env(libero)
    try:
        td = env.reset()
        rs = _robosuite_env(env)
        rs.sim.data.qpos[_door(rs)] = -1.325
        rs.sim.forward()
        expert = libero_experts.make_libero_expert(env.task_files.name, env=env)
        assert _run(env, expert, td, env.max_episode_steps)
        first = expert.plan[0]
        assert first.relation == "open" and first.wide and first.target == "microwave_1"
        assert [g.relation for g in expert.plan[1:]] == ["in", "close"]
    finally:
        env.close()

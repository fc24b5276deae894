"""Scripted experts for LIBERO from privileged simulator state.

LIBERO ships human demonstrations, not scripted policies; these experts play the role Meta-World's
scripted policies play for :class:`~sureflow_rl.collectors.experts.MetaWorldExpert`: they read the
task's BDDL goal, the object, fixture and target poses and the fixtures' joints from the simulator
(``env.sim``), and drive LIBERO's OSC_POSE controller (7-d action: delta position, delta rotation
(axis-angle), gripper -1 open / +1 close, all in ``[-1, 1]``).

- :class:`LiberoPickPlaceExpert`: ``(On <object> <target>)`` / ``(In <object> <region>)``, a
  top-down grasp planned from the object's collision geometry once the scene has settled.
- :class:`LiberoJointExpert`: ``(Open|Close|TurnOn|TurnOff <part>)`` of a drawer, a door or a
  knob, moved along the joint's axis read from the MuJoCo model.
- :class:`LiberoPushExpert`: an ``On <object> <region>`` whose object is too wide to grasp and flat
  (a plate), dragged over the table.
- :class:`LiberoSequentialExpert`: any goal of those predicates, one sub-expert at a time (joint
  goals that open or turn first, ``Close`` last, an ``Open`` before placing into a closed part).

:func:`make_libero_expert` (``make_expert("libero", ...)``) picks the expert for a task's goal;
a predicate none scripts raises ``ValueError`` naming the task and the predicate
(``docs/libero.md`` lists what is measured).

The expert needs the env itself (not only the tensordict) because the poses it reads are not part
of the observation: build it with the env it acts in, an unbatched env from
:func:`sureflow_rl.envs.libero.make_libero_env` (possibly inside a ``TransformedEnv``). With
``render_images=False`` nothing is rendered and the steps are ~4x faster (success checks, expert
evaluation); for demonstrations keep the default rendered images.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from sureflow_rl.envs._common import ACTION_KEY

logger = logging.getLogger(__name__)

#: BDDL goal predicates this expert scripts.
PICK_PLACE_RELATIONS = ("on", "in")

#: Phase names, in order (``LiberoPickPlaceExpert.phase`` returns one of them).
PHASES = ("approach", "descend", "close", "lift", "carry", "lower", "release", "retreat")

# The gripper's top-down orientation in LIBERO's world frame (what the robot starts with, up to a
# few degrees): tool z points down, the fingers close along world y.
_R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_CLOSING_AXIS = np.array([0.0, 1.0, 0.0])  # world y at yaw 0
# OSC_POSE scales a unit action to 0.05 m and 0.5 rad (LIBERO's controller config)
_POS_SCALE = 0.05
_ROT_SCALE = 0.5
_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)


@dataclass(frozen=True)
class LiberoPickPlaceGoal:
    """What a LIBERO pick-and-place task asks: put ``obj`` on / in ``target``.

    Attributes:
        task: the task (problem) the goal was read from, for error messages.
        relation: ``"on"`` or ``"in"`` (the BDDL predicate).
        obj: the object to pick (a movable object of the scene, ``"akita_black_bowl_1"``).
        target: an object / fixture (``"plate_1"``) or a region site
            (``"basket_1_contain_region"``).
    """

    task: str
    relation: str
    obj: str
    target: str

    @property
    def predicate(self) -> list[str]:
        """The predicate as the env evaluates it (``_eval_predicate``)."""
        return [self.relation, self.obj, self.target]


def parse_pick_place_goal(problem: Mapping, task: str | None = None) -> LiberoPickPlaceGoal:
    """Reads the pick-and-place goal of a parsed BDDL problem.

    Args:
        problem: LIBERO's parsed problem (``env.robosuite_env.parsed_problem``, or
            ``libero.libero.envs.bddl_utils.robosuite_parse_problem(bddl_file)``): its
            ``goal_state`` (``[["on", "akita_black_bowl_1", "plate_1"]]``) and ``obj_of_interest``.
        task: the task name used in error messages (default: the problem's instruction).

    Raises:
        ValueError: the goal is not exactly one ``On`` / ``In`` predicate of two arguments.

    Examples:
        >>> goal = parse_pick_place_goal({"goal_state": [["on", "akita_black_bowl_1", "plate_1"]],
        ...                               "obj_of_interest": ["akita_black_bowl_1", "plate_1"]})
        >>> goal.relation, goal.obj, goal.target
        ('on', 'akita_black_bowl_1', 'plate_1')
    """
    task = _problem_task(problem, task)
    goal_state = [list(g) for g in problem.get("goal_state", [])]
    if len(goal_state) != 1:
        raise ValueError(
            f"LiberoPickPlaceExpert cannot script LIBERO task {task!r}: its goal has "
            f"{len(goal_state)} predicates {goal_state}; it scripts a single {_SUPPORTED} "
            "(make_libero_expert / LiberoSequentialExpert script the others)."
        )
    return parse_pick_place_goals(problem, task)[0]


_SUPPORTED = " or ".join(f"({r.capitalize()} <object> <target>)" for r in PICK_PLACE_RELATIONS)


def _problem_task(problem: Mapping, task: str | None) -> str:
    if task is not None:
        return str(task)
    words = problem.get("language_instruction", "")
    return " ".join(words) if isinstance(words, (list, tuple)) else str(words)


def parse_pick_place_goals(problem: Mapping, task: str | None = None) -> list[LiberoPickPlaceGoal]:
    """Reads every predicate of a parsed BDDL goal as a pick-and-place goal, in the BDDL's order.

    Raises:
        ValueError: a predicate is not ``On`` / ``In`` of two arguments (names the task and it).

    Examples:
        >>> goals = parse_pick_place_goals({"goal_state": [["in", "soup_1", "basket_1_region"],
        ...                                                ["in", "sauce_1", "basket_1_region"]]})
        >>> [g.obj for g in goals]
        ['soup_1', 'sauce_1']
    """
    task = _problem_task(problem, task)
    goal_state = [list(g) for g in problem.get("goal_state", [])]
    if not goal_state:
        raise ValueError(f"LIBERO task {task!r}: its BDDL has no goal predicate.")
    interest = [str(o) for o in problem.get("obj_of_interest", [])]
    goals = []
    for raw in goal_state:
        predicate = [str(p).lower() for p in raw]
        if predicate[0] not in PICK_PLACE_RELATIONS or len(predicate) != 3:
            raise ValueError(
                f"LiberoPickPlaceExpert cannot script LIBERO task {task!r}: its goal "
                f"{goal_state} holds {raw}; it scripts {_SUPPORTED} predicates only."
            )
        relation, obj, target = predicate
        if interest and obj not in interest:
            # the goal predicate is what the env's success check evaluates: trust it
            logger.warning(
                "LIBERO task %r: goal object %r is not among obj_of_interest %s", task, obj,
                interest,
            )
        goals.append(LiberoPickPlaceGoal(task=task, relation=relation, obj=obj, target=target))
    return goals


#: BDDL goal predicates on a fixture part's joint this expert scripts (a drawer, a door, a knob).
JOINT_RELATIONS = ("open", "close", "turnon", "turnoff")

#: Every BDDL goal predicate the LIBERO experts script.
SUPPORTED_RELATIONS = PICK_PLACE_RELATIONS + JOINT_RELATIONS


@dataclass(frozen=True)
class LiberoJointGoal:
    """A LIBERO goal on a fixture part's joint: ``(Open target)``, ``(Close target)``,
    ``(TurnOn target)`` or ``(TurnOff target)``.

    Attributes:
        task: the task (problem) the goal was read from, for error messages.
        relation: ``"open"``, ``"close"``, ``"turnon"`` or ``"turnoff"`` (the BDDL predicate).
        target: a fixture with a joint (``"microwave_1"``, ``"flat_stove_1"``) or the region of
            one of its parts (``"wooden_cabinet_1_middle_region"``: the middle drawer).
    """

    task: str
    relation: str
    target: str

    @property
    def predicate(self) -> list[str]:
        """The predicate as the env evaluates it (``_eval_predicate``)."""
        return [self.relation, self.target]


LiberoGoal = LiberoPickPlaceGoal | LiberoJointGoal


def parse_libero_goals(problem: Mapping, task: str | None = None) -> list[LiberoGoal]:
    """Reads every predicate of a parsed BDDL goal, in the BDDL's order.

    ``On`` / ``In`` of two arguments give :class:`LiberoPickPlaceGoal`, ``Open`` / ``Close`` /
    ``TurnOn`` / ``TurnOff`` of one give :class:`LiberoJointGoal`.

    Raises:
        ValueError: no predicate, or one of another name or arity (names the task and it).

    Examples:
        >>> goals = parse_libero_goals({"goal_state": [["Turnon", "flat_stove_1"],
        ...                                            ["On", "moka_pot_1", "stove_1_region"]]})
        >>> [(g.relation, type(g).__name__) for g in goals]
        [('turnon', 'LiberoJointGoal'), ('on', 'LiberoPickPlaceGoal')]
    """
    task = _problem_task(problem, task)
    goal_state = [list(g) for g in problem.get("goal_state", [])]
    if not goal_state:
        raise ValueError(f"LIBERO task {task!r}: its BDDL has no goal predicate.")
    goals: list[LiberoGoal] = []
    for raw in goal_state:
        predicate = [str(p).lower() for p in raw]
        if predicate[0] in PICK_PLACE_RELATIONS and len(predicate) == 3:
            goals.extend(parse_pick_place_goals({**problem, "goal_state": [raw]}, task))
        elif predicate[0] in JOINT_RELATIONS and len(predicate) == 2:
            goals.append(LiberoJointGoal(task=task, relation=predicate[0], target=predicate[1]))
        else:
            raise ValueError(
                f"the LIBERO experts cannot script LIBERO task {task!r}: its goal {goal_state} "
                f"holds {raw}; they script {_SUPPORTED} and (Open|Close|TurnOn|TurnOff <fixture>) "
                "predicates only."
            )
    return goals


def libero_pick_place_goal(
    task: int | str, suite: str = "libero_spatial", perturbation: str | None = None
) -> LiberoPickPlaceGoal:
    """The pick-and-place goal of a LIBERO task, read from its BDDL file (no env is built).

    Args:
        task: task name or index within ``suite`` (as in
            :func:`~sureflow_rl.envs.libero.make_libero_env`).
        suite: the LIBERO suite.
        perturbation: a LIBERO-PRO perturbation.

    Raises:
        ValueError: the task's goal is not a single ``On`` / ``In`` (the message names the task).

    Examples:
        >>> libero_pick_place_goal(0, "libero_object").target  # doctest: +SKIP
        'basket_1_contain_region'
    """
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    from sureflow_rl.envs.libero import resolve_libero_task

    files = resolve_libero_task(task, suite, perturbation)
    problem = robosuite_parse_problem(str(files.bddl_file))
    return parse_pick_place_goal(problem, task=f"{files.suite}/{files.name}")


def _robosuite_env(env):
    """The LIBERO robosuite env behind a TorchRL env (``TransformedEnv`` unwrapped)."""
    base = getattr(env, "base_env", env)
    rs = getattr(base, "robosuite_env", None)
    if rs is None:  # a plain torchrl LiberoEnv: its ControlEnv holds the robosuite env
        rs = getattr(getattr(base, "_env", None), "env", None)
    if rs is None or not hasattr(rs, "parsed_problem"):
        raise TypeError(
            "LiberoPickPlaceExpert reads the simulator of the env it acts in: pass the unbatched "
            "env of sureflow_rl.envs.libero.make_libero_env (or a TransformedEnv around it); got "
            f"{type(env).__name__}, which exposes no LIBERO robosuite env (ParallelEnv / SerialEnv "
            "workers are not reachable)."
        )
    return rs


def _rotvec(rot: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (angle in ``[0, pi]``)."""
    cos = np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    sin = np.sin(angle)
    if sin < 1e-6:
        if angle < 1e-3:
            return 0.5 * axis
        # 180 degrees: the axis is the eigenvector of eigenvalue 1
        w, v = np.linalg.eigh((rot + rot.T) / 2.0)
        return np.pi * v[:, np.argmax(w)]
    return angle * axis / (2.0 * sin)


def _hold() -> np.ndarray:
    """The action that keeps the hand where it is, open."""
    return np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _EpisodeStarts:
    """Tells the first call of an episode from the next step of the same one.

    A scripted expert keeps per-episode state but is not told of resets by a collector that only
    calls it: a new episode shows as ``is_init``, a rebuilt simulator (LIBERO's hard reset) or a
    timestep that did not advance (a soft reset).
    """

    def __init__(self) -> None:
        self.forget()

    def forget(self) -> None:
        """The next call starts an episode."""
        self._sim = None
        self._timestep: int | None = None

    def __call__(self, rs, is_init: bool) -> bool:
        timestep = int(getattr(rs, "timestep", 0))
        new = (
            is_init
            or self._sim is not rs.sim
            or (self._timestep is not None and timestep <= self._timestep)
        )
        self._sim, self._timestep = rs.sim, timestep
        return new


class _Scene:
    """Privileged poses of one episode's objects (body ids and geoms are per MjSim)."""

    def __init__(self, rs, goal: LiberoPickPlaceGoal, slot: Sequence[float] | None = None):
        self.rs = rs
        self.sim = rs.sim
        self.goal = goal
        self.slot = slot  # (u, v): where in an ``On`` region, in halves of its size
        if goal.obj not in rs.objects_dict:
            raise ValueError(
                f"LIBERO task {goal.task!r}: goal object {goal.obj!r} is not a movable object of "
                f"the scene ({sorted(rs.objects_dict)})."
            )
        self.obj_body = rs.obj_body_id[goal.obj]
        if goal.target in rs.obj_body_id:
            self.target_site = None
            self.target_body = rs.obj_body_id[goal.target]
        elif goal.target in rs.object_sites_dict:
            self.target_site = goal.target
            parent = rs.object_sites_dict[goal.target].parent_name
            self.target_body = rs.obj_body_id.get(parent)
        else:
            raise ValueError(
                f"LIBERO task {goal.task!r}: goal target {goal.target!r} is neither an object, a "
                f"fixture nor a region of the scene."
            )
        self.obj_geoms = self._collision_geoms(self.obj_body)
        self.target_geoms = (
            self._collision_geoms(self.target_body) if self.target_body is not None else None
        )
        # everything the hand may hit on its way down (the target included)
        self.obstacle_geoms = [
            self._collision_geoms(b) for n, b in rs.obj_body_id.items() if n != goal.obj
        ]
        self._init_robot(rs)

    def _init_robot(self, rs) -> None:
        """The robot's base, wrist joint, fingers and end-effector site; the movable objects."""
        model = self.sim.model
        self.movable_bodies = np.array([rs.obj_body_id[n] for n in rs.objects_dict], dtype=int)
        robot = rs.robots[0]
        self.base = np.array(
            self.sim.data.body_xpos[model.body_name2id(robot.robot_model.root_body)]
        )
        wrist = robot.robot_model.joints[-1]
        self._wrist_qpos = model.get_joint_qpos_addr(wrist)
        self.wrist_range = tuple(float(v) for v in model.jnt_range[model.joint_name2id(wrist)])
        prefix = rs.robots[0].gripper.naming_prefix
        self.fingers = (
            model.body_name2id(f"{prefix}leftfinger"),
            model.body_name2id(f"{prefix}rightfinger"),
        )
        self.eef_site = rs.robots[0].eef_site_id

    def _collision_geoms(self, root: int) -> np.ndarray:
        model = self.sim.model
        inside = np.zeros(model.nbody, dtype=bool)
        # a body belongs to the object if the root is among its ancestors (or is the root)
        for b in range(model.nbody):
            p = b
            while p != 0 and p != root:
                p = model.body_parentid[p]
            inside[b] = p == root
        geoms = np.flatnonzero(
            inside[model.geom_bodyid] & ((model.geom_contype | model.geom_conaffinity) > 0)
        )
        return geoms

    def corners(self, geoms: np.ndarray) -> np.ndarray:
        """World positions of the corners of the geoms' local bounding boxes, ``[8 G, 3]``."""
        data, model = self.sim.data, self.sim.model
        aabb = model.geom_aabb[geoms]  # [G, 6]: center, half size (geom frame)
        local = aabb[:, None, :3] + _CORNERS[None] * aabb[:, None, 3:]  # [G, 8, 3]
        rot = data.geom_xmat[geoms].reshape(-1, 3, 3)
        world = data.geom_xpos[geoms][:, None] + np.einsum("gij,gkj->gki", rot, local)
        return world.reshape(-1, 3)

    def box(self, geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.corners(geoms)
        return c.min(0), c.max(0)

    @property
    def eef(self) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.eef_site])

    @property
    def eef_rot(self) -> np.ndarray:
        return np.array(self.sim.data.site_xmat[self.eef_site]).reshape(3, 3)

    @property
    def wrist_joint(self) -> float:
        """The last arm joint (the wrist's rotation about the tool axis), rad."""
        return float(self.sim.data.qpos[self._wrist_qpos])

    @property
    def obj_pos(self) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[self.obj_body])

    @property
    def obj_rot(self) -> np.ndarray:
        return np.array(self.sim.data.body_xmat[self.obj_body]).reshape(3, 3)

    def target_point(self) -> np.ndarray:
        """Where the object's origin has to go (x, y) and the surface it lands on (z)."""
        data = self.sim.data
        if self.target_site is not None:
            pos = np.array(data.get_site_xpos(self.target_site))
            site = self.rs.object_sites_dict[self.target_site]
            size = np.abs(np.array(data.get_site_xmat(self.target_site)).reshape(3, 3) @ site.size)
            if self.goal.relation == "in":
                # the object's origin must end inside the region box: aim at its lower part
                pos[2] = pos[2] - size[2]
            elif isinstance(self.goal, LiberoPickPlaceGoal):
                pos[:2] = pos[:2] + self._free_offset(pos, size)
            return pos
        pos = np.array(data.body_xpos[self.target_body])
        pos[2] = self.box(self.target_geoms)[1][2]
        return pos

    def entry(self) -> np.ndarray:
        """Where (x, y, from the target point) the object is lowered before it slides into an
        ``In`` region of a drawer: out of the fixture's case, so that nothing of it comes down
        on the case's front (zero when it is clear, or the region is no drawer's)."""
        if getattr(self, "_entry", None) is not None:
            return self._entry
        self._entry = np.zeros(2)
        drawer = self._drawer()
        if drawer is None:
            return self._entry
        case_geoms, out = drawer
        front = float((self.corners(case_geoms)[:, :2] @ out).max())
        target = self.target_point()[:2]
        inner = float(((self.corners(self.obj_geoms)[:, :2] - self.obj_pos[:2]) @ -out).max())
        short = front + 0.005 - (float(target @ out) - inner)
        if short > 0:
            self._entry = out * short
        return self._entry

    def _drawer(self) -> tuple[np.ndarray, np.ndarray] | None:
        """For an ``In`` region on a drawer (a body on a slide joint): the collision geoms of the
        fixture's case (its root body) and the horizontal direction the drawer comes out in."""
        if self.goal.relation != "in" or self.target_site is None:
            return None
        model = self.sim.model
        try:
            body = int(model.site_bodyid[model.site_name2id(self.target_site)])
        except ValueError:
            return None
        jnt = model.body_jntadr[body]
        if jnt < 0 or model.jnt_type[jnt] != 2 or self.target_body is None:
            return None
        case = np.array([g for g in self._collision_geoms(self.target_body)
                         if not self._moves(int(model.geom_bodyid[g]))], dtype=int)
        if not len(case):
            return None
        site = model.site_name2id(self.target_site)
        out = np.array(self.sim.data.site_xpos[site])[:2] - np.array(
            self.sim.data.body_xpos[self.target_body])[:2]
        axis = (np.asarray(self.sim.data.xmat[body]).reshape(3, 3) @ model.jnt_axis[jnt])[:2]
        axis = axis / max(float(np.linalg.norm(axis)), 1e-9)
        return case, axis * (1.0 if float(out @ axis) >= 0 else -1.0)

    def _moves(self, body: int) -> bool:
        """Whether ``body`` is on a hinge or slide joint below the target fixture's root."""
        model = self.sim.model
        while body not in (0, self.target_body):
            jnt = model.body_jntadr[body]
            if jnt >= 0 and model.jnt_type[jnt] in (2, 3):
                return True
            body = int(model.body_parentid[body])
        return False

    def _free_offset(self, center: np.ndarray, size: np.ndarray) -> np.ndarray:
        """Where in an ``On`` region the object goes, from the region's center: the center
        unless another object stands there (a second moka pot on the same burner), else the
        point of the region furthest from the others. Chosen once per episode, kept after."""
        if getattr(self, "_offset", None) is not None:
            return self._offset
        if self.slot is not None:
            # one of several objects the goal puts on this region: its own part of it
            self._offset = np.asarray(self.slot, dtype=float) * size[:2]
            return self._offset
        own = self.box(self.obj_geoms)
        radius = 0.5 * float(np.max(own[1][:2] - own[0][:2]))
        others = [self.box(self._collision_geoms(b)) for n, b in self.rs.obj_body_id.items()
                  if n != self.goal.obj and n in self.rs.objects_dict]

        def clearance(xy: np.ndarray) -> float:
            gaps = [np.linalg.norm(np.maximum(np.maximum(lo[:2] - xy, xy - hi[:2]), 0.0))
                    for lo, hi in others]
            return min(gaps, default=np.inf) - radius

        steps = np.linspace(-0.7, 0.7, 8)
        grid = [center[:2] + size[:2] * np.array([u, v]) for u in steps for v in steps]
        if clearance(center[:2]) > 0.005:
            self._offset = np.zeros(2)
        else:
            best = max(grid, key=lambda xy: min(clearance(xy), 0.02)
                       - 0.1 * float(np.linalg.norm(xy - center[:2])))
            self._offset = best - center[:2]
        return self._offset

    def max_object_speed(self) -> float:
        """The fastest movable object's speed (m/s; its angular speed counted as that of a point
        5 cm from its center)."""
        bodies = self.movable_bodies
        if not len(bodies):
            return 0.0
        cvel = np.asarray(self.sim.data.cvel[bodies])  # [B, 6]: angular, linear
        return float(max(np.linalg.norm(cvel[:, 3:], axis=1).max(),
                         0.05 * np.linalg.norm(cvel[:, :3], axis=1).max()))

    def gripper_width(self) -> float:
        left, right = (self.sim.data.body_xpos[f] for f in self.fingers)
        return float(np.linalg.norm(np.asarray(right) - np.asarray(left)))


def _wrist_yaw(scene: _Scene, point: np.ndarray, yaw: float, wrist_margin: float) -> float:
    """``yaw`` or the same grasp turned by 180 degrees (a parallel gripper is symmetric):
    ``yaw`` when it keeps the last wrist joint ``wrist_margin`` from its limit and is at most a
    quarter turn (and a bit) from the hand's yaw now; else, of those that keep the margin, the
    nearer to the hand's yaw (a hand left turned by an earlier goal); else the one furthest
    from the limit."""
    # top-down, the hand's yaw is about (base joint) - (last joint) + const: predict the
    # last joint after turning the base towards the grasp point and the hand to ``yaw``
    now = scene.eef_rot @ _R_DOWN.T
    yaw_now = np.arctan2(now[1, 0], now[0, 0])
    base_turn = np.arctan2(*(point - scene.base)[1::-1]) - np.arctan2(
        *(scene.eef - scene.base)[1::-1]
    )

    def margin(y: float) -> float:
        q = scene.wrist_joint + base_turn - (y - yaw_now)
        low, high = scene.wrist_range
        return min(q - low, high - q)

    def turn(y: float) -> float:
        return abs(float(np.angle(np.exp(1j * (y - yaw_now)))))

    if margin(yaw) >= wrist_margin and turn(yaw) <= np.pi / 2 + 0.1:
        return yaw
    options = [y for y in (yaw - np.pi, yaw, yaw + np.pi) if -np.pi <= y <= np.pi]
    clear = [y for y in options if margin(y) >= wrist_margin]
    if not clear:
        return max(options, key=margin)
    # the least turn from the hand's yaw now (a hand left turned by an earlier goal)
    return min(clear, key=turn)


def _hand_clearance(scene: _Scene, point: np.ndarray, yaw: float, hover: float) -> float:
    """Distance between the scene's obstacles and the hand at ``point`` turned by ``yaw`` (0: they
    touch): two boxes, the open fingers and the hand above them up to ``hover`` and 10 cm more."""
    c, s = np.cos(yaw), np.sin(yaw)
    # hand frame: u = the closing axis, v = across it, z up; (low, high) of two boxes:
    # the open fingers, and the hand above them up to the hover height
    frame = np.array([[-s, c, 0.0], [c, s, 0.0], [0.0, 0.0, 1.0]])
    boxes = (
        (np.array([-0.05, -0.012, -0.015]), np.array([0.05, 0.012, 0.06])),
        (np.array([-0.11, -0.035, 0.06]), np.array([0.11, 0.035, hover + 0.1])),
    )
    best = np.inf
    for geoms in scene.obstacle_geoms:
        if not len(geoms):
            continue
        local = (scene.corners(geoms) - point).reshape(-1, 8, 3) @ frame.T  # [G, 8, 3]
        g_lo, g_hi = local.min(1), local.max(1)
        for b_lo, b_hi in boxes:
            gap = np.maximum(np.maximum(b_lo - g_hi, g_lo - b_hi), 0.0)
            best = min(best, float(np.linalg.norm(gap, axis=1).min()))
    return best


class LiberoPickPlaceExpert(TensorDictModuleBase):
    """Scripted OSC_POSE pick-and-place expert for a LIBERO ``On`` / ``In`` task.

    Reads the goal ``(On obj target)`` / ``(In obj target_region)`` from the task's BDDL
    (``env.robosuite_env.parsed_problem``) and, at every step, the poses of the object, the
    target and the gripper from ``env.sim.data``; writes ``"action"`` (7-d, ``[-1, 1]``).

    Phases (one episode at a time; back to ``approach`` at a reset, see below):

    0. ``approach``: move above the grasp point (at no lower height than the gripper's), turning
       the gripper about the vertical.
    1. ``descend``: down to the grasp height (``grasp_depth`` below the object's top, at most
       half its height), gripper open.
    2. ``close``: close the gripper for ``close_steps`` steps.
    3. ``lift``: up to the carry height; if the object did not come along, open and start over
       with the next grasp (at most ``max_retries`` times; also when ``approach`` does not
       arrive within ``phase_timeout`` steps).
    4. ``carry``: move the object (its origin, with the offset measured in hand) above the target.
    5. ``lower``: lower it until its bottom is ``place_clearance`` above the target surface (or
       until it stops moving down).
    6. ``release``: open the gripper for ``release_steps`` steps.
    7. ``retreat``: move up.

    Grasps come from the object's collision geometry (the bounding boxes of its geoms, in the
    world): an object narrower than ``max_opening`` is grasped at its center, the fingers closing
    across its narrowest horizontal extent; a wider one (a bowl) at its rim, one finger inside
    and one outside, on one of four sides. The candidates are ordered by the clearance between
    the open hand and every other object or fixture, then by the distance to the robot's base
    (the arm is near full extension at the far end of LIBERO's tables); the wrist turns by
    ``yaw``, or by ``yaw + 180`` degrees where ``yaw`` would bring its last joint within
    ``wrist_margin`` of the joint's limit. If the object moves before it is grasped (a bowl
    tipping off the ramekin), the grasp is planned again.

    A new episode is detected from ``"is_init"`` (:class:`~torchrl.envs.InitTracker`) when the
    tensordict has it, and otherwise from the simulator (a new ``MjSim`` or the step counter going
    back) — so ``env.rollout(n, expert)`` works as is; :meth:`reset` forces it.

    Args:
        env: the LIBERO env the expert acts in (:func:`~sureflow_rl.envs.libero.make_libero_env`,
            unbatched, possibly inside a ``TransformedEnv``).
        out_key: the action key.
        is_init_key: the episode-start flag read when present.
        gain: proportional gain from position error (m) to the unit action.
        max_retries: grasp attempts after the first one.
        goal: the goal to script (default: the task's single ``On`` / ``In`` goal; one of
            several, for :class:`LiberoSequentialExpert`).
        slot: ``(u, v)``, where in an ``On`` region the object goes, in halves of the region's
            size from its center (:class:`LiberoSequentialExpert` spreads several objects put
            on one region); default: the center, or the point furthest from the other objects
            when one stands there.

    Raises:
        ValueError: the task's goal is not a single ``On`` / ``In`` (the message names the task).
        TypeError: ``env`` is not a LIBERO env whose simulator is reachable.

    Examples:
        >>> from sureflow_rl.envs.libero import make_libero_env  # doctest: +SKIP
        >>> env = make_libero_env(0, "libero_spatial", render_images=False)  # doctest: +SKIP
        >>> td = env.rollout(220, LiberoPickPlaceExpert(env))  # doctest: +SKIP
        >>> bool(td["next", "success"].any())  # doctest: +SKIP
        True
    """

    hover = 0.10  # above the grasp point before descending (m)
    grasp_depth = 0.03  # grasp height below the object's top (m)
    rim_inset = 0.012  # rim grasps: the grasp point inside the object's outer edge (m)
    max_opening = 0.07  # wider than this (narrowest horizontal extent, m): grasp at the rim
    carry_clearance = 0.06  # object bottom above the target's top while carrying (m)
    lift_height = 0.12  # minimum lift of the object above where it rested (m)
    place_clearance = 0.01  # object bottom above the target surface at release (m)
    close_steps = 10
    release_steps = 6
    xy_tol = 0.008
    z_tol = 0.008
    rot_tol = 0.06  # rad
    stall_steps = 4  # lowering: this many steps with < 1 mm of motion ends it
    phase_timeout = 60  # steps in one moving phase before moving on
    replan_shift = 0.01  # the object moved this far (m) or turned 10 degrees before the grasp
    max_replans = 5  # per episode
    wrist_margin = 0.4  # rad from the last wrist joint's limit, predicted: grasp turned by 180
    min_clearance = 0.015  # a centred grasp with the open hand closer to another object: search
    settle_speed = 0.02  # plan once every movable object is slower than this (m/s)
    max_settle_steps = 40  # or once this many steps were spent waiting

    def __init__(
        self,
        env,
        *,
        out_key: NestedKey = ACTION_KEY,
        is_init_key: NestedKey = "is_init",
        gain: float = 10.0,
        max_retries: int = 2,
        goal: LiberoPickPlaceGoal | None = None,
        slot: Sequence[float] | None = None,
    ):
        super().__init__()
        # a TorchRL env is an nn.Module: keep it out of the expert's submodules (state_dict,
        # .to(), ...), the expert only reads its simulator
        object.__setattr__(self, "env", env)
        rs = _robosuite_env(env)
        task = getattr(getattr(env, "task_files", None), "name", None)
        self.goal = parse_pick_place_goal(rs.parsed_problem, task=task) if goal is None else goal
        if getattr(rs, "sim", None) is not None:
            _Scene(rs, self.goal)  # the goal's object and target exist in the scene
        self.in_keys = [is_init_key]
        self.out_keys = [out_key]
        self.gain = float(gain)
        self.max_retries = int(max_retries)
        self.slot = None if slot is None else tuple(float(v) for v in slot)
        self._starts = _EpisodeStarts()
        self.reset()

    # ----------------------------------------------------------------- episode state
    def reset(self) -> None:
        """Starts the next call from the first phase (a new episode)."""
        self._starts.forget()
        self._restart()

    def _restart(self) -> None:
        self._scene: _Scene | None = None
        self._phase = 0
        self._count = 0
        self._retries = 0
        self._replans = 0
        self._candidates = None  # grasps for the object's pose, best first
        self._planned_pose = None  # (position, rotation) of the object the grasps are for
        self._grasp = None  # (grasp point [3], gripper rotation [3, 3])
        self._grasped_at = None  # (gripper z, object z) when the gripper closed
        self._carry_z = None
        self._hold_z = None
        self._prev_z = None
        self._stalled = 0
        self._waited = 0  # steps spent waiting for the scene to settle before planning
        self._slid = False  # lowered outside a drawer's case, sliding in (or no need to)
        self._slide_z = None

    @property
    def phase(self) -> str:
        """The current phase's name (one of :data:`PHASES`)."""
        return PHASES[self._phase]

    def released(self) -> bool:
        """Whether the hand has let go and risen (the next goal of a sequence may start)."""
        if self._scene is None:
            return True
        risen = self._hold_z is not None and self._scene.eef[2] >= self._hold_z + 0.5 * self.hover
        return self.phase == "retreat" and risen

    # ----------------------------------------------------------------- planning
    def _grasp_candidates(self, scene: _Scene) -> list[tuple[np.ndarray, np.ndarray]]:
        """Grasps ``(point [3], gripper rotation [3, 3])`` for the object's current pose, best
        first."""
        corners = scene.corners(scene.obj_geoms)
        lo, hi = corners.min(0), corners.max(0)
        center = scene.obj_pos
        xy = corners[:, :2] - center[:2]
        yaws = np.deg2rad(np.arange(-90, 90, 3))
        axes = np.stack([-np.sin(yaws), np.cos(yaws)], 1)  # the closing axis: world y at yaw 0
        proj = xy @ axes.T  # [C, Y]
        extent = proj.max(0) - proj.min(0)
        z = max(hi[2] - self.grasp_depth, lo[2] + 0.5 * (hi[2] - lo[2]))
        grasps = []
        if extent.min() > self.max_opening:
            # wide overall but perhaps not where the fingers close (a moka pot's lid above its
            # body and handle): the geometry at the grasp height only
            band = self._band(scene, z)
            if band is not None:
                corners, xy = band, band[:, :2] - center[:2]
                proj = xy @ axes.T
                extent = proj.max(0) - proj.min(0)
                if extent.min() <= self.max_opening:
                    best = int(np.argmin(extent + 0.02 * np.abs(yaws)))
                    mid = 0.5 * (proj[:, best].max() + proj[:, best].min())
                    center = center.copy()
                    center[:2] = center[:2] + mid * axes[best]
        if extent.min() <= self.max_opening:
            # across the narrowest extent, preferring small turns among near-minimal extents
            best = int(np.argmin(extent + 0.02 * np.abs(yaws)))
            centred = (np.array([center[0], center[1], z]), yaws[best])
            if self._hand_clearance(scene, *centred) >= self.min_clearance:
                return self._oriented(scene, [centred])
            grasps = self._off_centre_grasps(center, corners, z, yaws, extent, best)
            return self._oriented(scene, sorted(grasps, key=lambda g: self._score(scene, *g),
                                                reverse=True))
        elif not self._open_top(scene):
            # wide and closed on top (a moka pot): by a part sticking out of it, a handle
            grasps = self._handle_grasps(scene)
        if not grasps:
            # wider than the opening in every direction (a bowl): one finger inside the rim,
            # one outside, on any of four sides
            for yaw in (0.0, -np.pi / 2):
                i = int(np.argmin(np.abs(yaws - yaw)))
                axis = np.array([*axes[i], 0.0])
                radius = 0.5 * (proj[:, i].max() - proj[:, i].min()) - self.rim_inset
                for sign in (1.0, -1.0):
                    point = center + sign * radius * axis
                    # the rim's height there (a tilted bowl's rim is not level)
                    near = np.linalg.norm(corners[:, :2] - point[:2], axis=1) < 0.025
                    top = corners[near, 2].max() if near.any() else hi[2]
                    z_rim = max(top - self.grasp_depth, lo[2])
                    grasps.append((np.array([point[0], point[1], z_rim]), yaws[i]))

        grasps.sort(key=lambda g: self._score(scene, g[0], g[1]), reverse=True)
        return self._oriented(scene, grasps)

    @staticmethod
    def _open_top(scene: _Scene) -> bool:
        """Whether nothing of the object covers its center in its upper half (a bowl, a mug:
        a finger fits inside the rim)."""
        per_geom = scene.corners(scene.obj_geoms).reshape(-1, 8, 3)
        lo, hi = per_geom.min(1), per_geom.max(1)
        mid = 0.5 * (lo[:, 2].min() + hi[:, 2].max())
        c = scene.obj_pos[:2]
        covers = np.all((lo[:, :2] <= c) & (c <= hi[:, :2]), axis=1) & (hi[:, 2] > mid)
        return not bool(covers.any())

    def _handle_grasps(self, scene: _Scene) -> list[tuple[np.ndarray, float]]:
        """Grasps across a narrow part of a wide object (a handle): points along rays from the
        object's center where the object's geometry under the point is narrower than the
        opening across the ray and the open finger pads on either side are free of it."""
        per_geom = scene.corners(scene.obj_geoms).reshape(-1, 8, 3)
        lo, hi = per_geom.min(1), per_geom.max(1)
        c = scene.obj_pos[:2]
        grasps = []
        for angle in np.deg2rad(np.arange(0, 360, 15)):
            ray = np.array([np.cos(angle), np.sin(angle)])
            across = np.array([-ray[1], ray[0]])
            for r in np.arange(0.03, 0.13, 0.01):
                point = c + r * ray
                under = np.all((lo[:, :2] - 0.002 <= point) & (point <= hi[:, :2] + 0.002), 1)
                if not under.any():
                    continue
                z = float(hi[under, 2].max()) - 0.015
                # the geoms at the pads' height (up to the fingers' length above them)
                band = (hi[:, 2] >= z - 0.012) & (lo[:, 2] <= z + 0.05)
                rel = per_geom[band][:, :, :2] - point  # [G, 8, 2]
                along, side = rel @ ray, rel @ across
                strip = (along.min(1) <= 0.008) & (along.max(1) >= -0.008)
                if not strip.any():
                    continue
                width = float(side[strip].max() - side[strip].min())
                pads_free = bool(np.all((side[strip].max(1) < 0.034)
                                        & (side[strip].min(1) > -0.034)))
                if width <= self.max_opening - 0.02 and pads_free:
                    yaw = float(np.arctan2(-across[0], across[1]))  # closing axis along across
                    yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2
                    grasps.append((np.array([point[0], point[1], z]), yaw))
        return grasps

    @staticmethod
    def _band(scene: _Scene, z: float) -> np.ndarray | None:
        """Corners of the object's geoms that reach the finger pads' height at grasp height
        ``z`` (``None`` if none do)."""
        per_geom = scene.corners(scene.obj_geoms).reshape(-1, 8, 3)
        z_lo, z_hi = per_geom[:, :, 2].min(1), per_geom[:, :, 2].max(1)
        keep = (z_hi >= z - 0.012) & (z_lo <= z + 0.004)
        return per_geom[keep].reshape(-1, 3) if keep.any() else None

    def _score(self, scene: _Scene, point: np.ndarray, yaw: float, cost: float = 0.0) -> float:
        """Ranks a grasp: a hand clear of the other objects first, then the side nearer the
        robot (the arm is close to full extension at the far end of LIBERO's tables), less
        ``cost`` (how far an off-centre grasp is from the centred one)."""
        clear = min(self._hand_clearance(scene, point, yaw), 0.03) / 0.03
        reach = float(np.linalg.norm(point[:2] - scene.base[:2]))
        return 2.0 * clear - 5.0 * reach - cost

    def _off_centre_grasps(self, center, corners, z, yaws, extent, best) -> list[tuple]:
        """Grasps of a narrow object whose centred grasp (at ``center``) leaves the hand on
        another object: shifted along the object's long side and turned by small angles (that
        still fit in the opening), each ``(point, yaw, cost)``; the centred grasp is among
        them."""
        grasps = []
        for turn in (0, -3, 3, -7, 7):  # yaw cells of 3 degrees: 0, +-9, +-21 degrees
            i = best + turn
            if not 0 <= i < len(yaws) or (turn and extent[i] > self.max_opening - 0.005):
                continue
            long_axis = np.array([np.cos(yaws[i]), np.sin(yaws[i])])  # across the closing axis
            along = (corners[:, :2] - center[:2]) @ long_axis
            # the finger pads (~2 cm wide) stay on the object
            reach = max(0.0, min(along.max(), -along.min()) - 0.012)
            for frac in (0.0, -0.5, 0.5, -1.0, 1.0):
                shift = frac * reach
                if frac and abs(shift) < 0.008:
                    continue
                point = np.array([*(center[:2] + shift * long_axis), z])
                cost = 3.0 * abs(shift) + 0.3 * abs(yaws[i] - yaws[best])
                grasps.append((point, yaws[i], cost))
        return grasps

    def _oriented(self, scene: _Scene, grasps) -> list[tuple[np.ndarray, np.ndarray]]:
        """``(point, gripper rotation)`` of ``(point, yaw, ...)`` grasps, the wrist kept off
        its limit."""
        return [(g[0], _rot_z(self._wrist_yaw(scene, g[0], g[1])) @ _R_DOWN) for g in grasps]

    def _wrist_yaw(self, scene: _Scene, point: np.ndarray, yaw: float) -> float:
        """``yaw`` or the same grasp turned by 180 degrees: :func:`_wrist_yaw`."""
        return _wrist_yaw(scene, point, yaw, self.wrist_margin)

    def _hand_clearance(self, scene: _Scene, point: np.ndarray, yaw: float) -> float:
        """Distance between the other objects and the open hand at ``point`` (0: they touch)."""
        return _hand_clearance(scene, point, yaw, self.hover)

    def _plan(self, scene: _Scene) -> None:
        """Picks the next grasp (the best one for the object's current pose, then the others
        at each retry) and the carry height."""
        if self._candidates is None:
            self._candidates = self._grasp_candidates(scene)
        self._planned_pose = (scene.obj_pos, scene.obj_rot)
        self._grasp = self._candidates[self._retries % len(self._candidates)]
        lo, _ = scene.box(scene.obj_geoms)
        grasp_above_bottom = self._grasp[0][2] - lo[2]
        target_top = scene.target_point()[2]
        if scene.target_geoms is not None:
            target_top = max(target_top, scene.box(scene.target_geoms)[1][2])
        self._carry_z = max(
            self._grasp[0][2] + self.lift_height,
            target_top + self.carry_clearance + grasp_above_bottom,
        )

    def _moved(self, scene: _Scene) -> bool:
        pos, rot = self._planned_pose
        turn = np.linalg.norm(_rotvec(scene.obj_rot @ rot.T))
        return bool(np.linalg.norm(scene.obj_pos - pos) > self.replan_shift or turn > 0.17)

    def _retry(self) -> bool:
        """Starts over with the next grasp; ``False`` once ``max_retries`` are spent."""
        if self._retries >= self.max_retries:
            return False
        self._retries += 1
        self._candidates = None  # the object may have moved: plan again from its pose
        self._grasp = None
        self._phase, self._count, self._waited = 0, 0, 0
        return True

    # ----------------------------------------------------------------- control
    def _act(self, scene: _Scene) -> np.ndarray:
        eef = scene.eef
        if self._grasp is None:
            if not self._settled(scene):
                return _hold()
            self._plan(scene)
        point, rot = self._grasp
        grip = -1.0
        goal = eef.copy()
        self._count += 1
        phase = self._phase
        if phase in (0, 1) and self._replans < self.max_replans and self._moved(scene):
            # the object moved before the gripper reached it (it tipped over, was pushed):
            # plan again from its new pose (a bounded number of times: a gripper that keeps
            # pushing it would loop)
            self._replans += 1
            self._candidates = None
            self._plan(scene)
            point, rot = self._grasp
            phase, self._count = 0, 0
        if phase == 0:  # approach: above the grasp point, turned
            goal = point + np.array([0.0, 0.0, self.hover])
            if np.linalg.norm((eef - goal)[:2]) > 0.03:
                # travel at (at least) the current height: never sweep down through the scene
                goal[2] = max(goal[2], eef[2])
            rot_err = np.linalg.norm(_rotvec(rot @ scene.eef_rot.T))
            if (
                np.linalg.norm((eef - goal)[:2]) < self.xy_tol
                and abs(eef[2] - goal[2]) < 0.02
                and rot_err < self.rot_tol
            ):
                phase, self._count = 1, 0
                self._prev_z, self._stalled = None, 0
            elif self._count > self.phase_timeout and self._retry():
                # out of reach or blocked (the hand on a fixture): another grasp
                return np.concatenate([np.zeros(6), [-1.0]])
        if phase == 1:  # descend
            goal = point.copy()
            if abs(eef[2] - goal[2]) < self.z_tol or self._stall(eef) or (
                self._count > self.phase_timeout
            ):
                phase, self._count = 2, 0
        if phase == 2:  # close in place
            goal = point.copy()
            grip = 1.0
            if self._count >= self.close_steps:
                phase, self._count = 3, 0
                self._grasped_at = (eef[2], scene.obj_pos[2])
        if phase == 3:  # lift
            grip = 1.0
            goal = np.array([eef[0], eef[1], self._carry_z])
            if eef[2] > self._carry_z - 0.03 or self._count > self.phase_timeout:
                eef_rise = eef[2] - self._grasped_at[0]
                obj_rise = scene.obj_pos[2] - self._grasped_at[1]
                if obj_rise < 0.5 * eef_rise and self._retry():
                    # the object stayed behind: open and try another grasp from its new pose
                    return np.concatenate([np.zeros(6), [-1.0]])
                phase, self._count = 4, 0
        if phase in (4, 5):
            target = scene.target_point()
            if not self._slid:
                target[:2] = target[:2] + scene.entry()  # lowered outside a drawer's case
            offset = scene.obj_pos[:2] - eef[:2]  # the object's origin relative to the gripper
        if phase == 4:  # carry above the target
            grip = 1.0
            goal = np.array([*(target[:2] - offset), self._carry_z])
            if (
                np.linalg.norm(scene.obj_pos[:2] - target[:2]) < self.xy_tol
                and abs(eef[2] - goal[2]) < 0.03
            ) or self._count > self.phase_timeout:
                phase, self._count = 5, 0
                self._prev_z, self._stalled = None, 0
        if phase == 5:  # lower onto / into the target
            grip = 1.0
            bottom = scene.box(scene.obj_geoms)[0][2]
            drop = bottom - (target[2] + self.place_clearance)
            goal = np.array([*(target[:2] - offset), eef[2] - drop])
            if self._slid and not np.allclose(scene.entry(), 0.0):
                # lowered beside the opening: slide in at this height
                goal[2] = self._slide_z
                if np.linalg.norm(scene.obj_pos[:2] - target[:2]) < self.xy_tol or self._stall(
                        eef) or self._count > self.phase_timeout:
                    phase, self._count = 6, 0
                    self._hold_z = eef[2]
            elif drop < self.z_tol or self._stall(eef) or self._count > self.phase_timeout:
                if not self._slid and not np.allclose(scene.entry(), 0.0):
                    self._slid, self._slide_z = True, eef[2] - drop
                    self._count, self._prev_z, self._stalled = 0, None, 0
                else:
                    phase, self._count = 6, 0
                    self._hold_z = eef[2]
        if phase == 6:  # release
            goal = np.array([eef[0], eef[1], self._hold_z])
            if self._count >= self.release_steps:
                phase, self._count = 7, 0
        if phase == 7:  # retreat upwards
            goal = np.array([eef[0], eef[1], self._hold_z + self.hover])
        self._phase = phase
        delta = np.clip(self.gain * (goal - eef), -1.0, 1.0)
        rot_delta = np.clip(_rotvec(rot @ scene.eef_rot.T) / _ROT_SCALE, -1.0, 1.0)
        return np.concatenate([delta, rot_delta, [grip]])

    def _settled(self, scene: _Scene) -> bool:
        """Whether the objects have come to rest (the grasps and their clearances are measured
        against where the objects lie, not against objects still falling into place after the
        reset or knocked by a failed grasp); waits at most ``max_settle_steps``."""
        if scene.max_object_speed() < self.settle_speed or self._waited >= self.max_settle_steps:
            return True
        self._waited += 1
        return False

    def _stall(self, eef: np.ndarray) -> bool:
        """Whether the gripper stopped moving down (resting on something)."""
        if self._prev_z is not None and self._prev_z - eef[2] < 1e-3:
            self._stalled += 1
        else:
            self._stalled = 0
        self._prev_z = eef[2]
        return self._stalled >= self.stall_steps

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_size.numel() != 1:
            raise ValueError(
                f"LiberoPickPlaceExpert acts in one env: got a tensordict of batch size "
                f"{tuple(tensordict.batch_size)} (use one expert per unbatched env)."
            )
        rs = _robosuite_env(self.env)
        is_init = tensordict.get(self.in_keys[0], None)
        if self._starts(rs, bool(is_init is not None and is_init.any())):
            self._restart()
        if self._scene is None:
            self._scene = _Scene(rs, self.goal, self.slot)
        action = torch.as_tensor(self._act(self._scene), dtype=torch.float32)
        device = tensordict.device if tensordict.device is not None else torch.device("cpu")
        tensordict.set(
            self.out_keys[0], action.to(device).reshape(*tensordict.batch_size, action.shape[-1])
        )
        return tensordict


#: Phases of :class:`LiberoJointExpert` and :class:`LiberoPushExpert`, in order.
JOINT_PHASES = ("approach", "descend", "grasp", "move", "release", "retreat")

# the articulation ranges LIBERO's fixtures declare for each predicate (``object_properties``)
_RANGE_KEYS = {
    "open": ("default_open_ranges", "default_close_ranges"),
    "close": ("default_close_ranges", "default_open_ranges"),
    "turnon": ("default_turnon_ranges", "default_turnoff_ranges"),
    "turnoff": ("default_turnoff_ranges", "default_turnon_ranges"),
}


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """The rotation matrix of ``angle`` about the unit ``axis`` (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * k @ k


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else v


class _JointScene(_Scene):
    """The fixture part a :class:`LiberoJointGoal` moves (a drawer, a door, a knob): its joint,
    read from the MuJoCo model, and the robot."""

    def __init__(self, rs, goal: LiberoJointGoal):
        self.rs = rs
        self.sim = rs.sim
        self.goal = goal
        model = self.sim.model
        names, owner = self._joint_names(rs, goal)
        ids = []
        for name in names:
            try:
                jid = model.joint_name2id(name)
            except ValueError:
                continue
            if model.jnt_type[jid] in (2, 3):  # slide, hinge
                ids.append(jid)
        if not ids:
            raise ValueError(
                f"LIBERO task {goal.task!r}: ({goal.relation} {goal.target}) names a part without "
                f"a slide or hinge joint (joints {names})."
            )
        self.joint = ids[0]
        self.slide = bool(model.jnt_type[self.joint] == 2)
        self.body = int(model.jnt_bodyid[self.joint])
        self._qadr = int(model.jnt_qposadr[self.joint])
        self.limits = tuple(float(v) for v in model.jnt_range[self.joint])
        self.q_goal, self.up = self._joint_goal(rs.get_object(owner), goal)
        self.geoms = self._collision_geoms(self.body)
        self._init_robot(rs)

    @staticmethod
    def _joint_names(rs, goal: LiberoJointGoal) -> tuple[list[str], str]:
        if goal.target in rs.object_sites_dict:
            site = rs.object_sites_dict[goal.target]
            return list(getattr(site, "joints", None) or []), site.parent_name
        if goal.target in rs.objects_dict or goal.target in rs.fixtures_dict:
            return list(getattr(rs.get_object(goal.target), "joints", None) or []), goal.target
        raise ValueError(
            f"LIBERO task {goal.task!r}: ({goal.relation} {goal.target}) names neither an object, "
            "a fixture nor a region of the scene."
        )

    def _joint_goal(self, fixture, goal: LiberoJointGoal) -> tuple[float, bool]:
        """The joint position to drive to and whether it lies up the joint's range."""
        props = getattr(fixture, "object_properties", {}).get("articulation", {})
        key, other = _RANGE_KEYS[goal.relation]
        want, away = props.get(key) or [], props.get(other) or []
        if not want or not away:
            raise ValueError(
                f"LIBERO task {goal.task!r}: the fixture of ({goal.relation} {goal.target}) "
                f"declares no {key} / {other} to script it from."
            )
        lo, hi = min(want), max(want)
        up = float(np.mean(want)) > float(np.mean(away))
        if goal.relation == "close":
            # pushed to the joint's limit: the closed range ends at it (or within millimetres)
            return (self.limits[1] if up else self.limits[0]), up
        if goal.relation == "open":
            return 0.5 * (lo + hi), up
        # a knob: a third into the range, well past the predicate's threshold
        return (lo + 0.3 * (hi - lo) if up else hi - 0.3 * (hi - lo)), up

    @property
    def q(self) -> float:
        return float(self.sim.data.qpos[self._qadr])

    @property
    def axis(self) -> np.ndarray:
        """The joint's axis in the world."""
        model, data = self.sim.model, self.sim.data
        rot = np.asarray(data.xmat[self.body]).reshape(3, 3)
        return rot @ np.asarray(model.jnt_axis[self.joint])

    @property
    def anchor(self) -> np.ndarray:
        return np.array(self.sim.data.xanchor[self.joint])

    def motion(self, point: np.ndarray, sign: float) -> np.ndarray:
        """The unit direction ``point`` (on the part) moves in as the joint moves by ``sign``."""
        if self.slide:
            return sign * _unit(self.axis)
        return _unit(sign * np.cross(self.axis, point - self.anchor))

    def remaining(self) -> float:
        """``q_goal - q``."""
        return self.q_goal - self.q

    def is_knob(self) -> bool:
        """A small part turning about a vertical axis (a stove knob): twisted in place."""
        lo, hi = self.box(self.geoms)
        return (not self.slide) and abs(_unit(self.axis)[2]) > 0.9 and float(
            np.max(hi[:2] - lo[:2])) < 0.15

    def geom_boxes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """World bounding box of each collision geom of the part."""
        corners = self.corners(self.geoms).reshape(-1, 8, 3)
        return [(c.min(0), c.max(0)) for c in corners]


class _ScriptedExpert(TensorDictModuleBase):
    """What the LIBERO experts other than :class:`LiberoPickPlaceExpert` share: the env, the
    episode starts and the phase bookkeeping."""

    phases = JOINT_PHASES
    hover = 0.10  # above the first waypoint before descending (m)
    xy_tol = 0.01
    z_tol = 0.008
    rot_tol = 0.08  # rad
    close_steps = 10
    release_steps = 6
    stall_steps = 6
    phase_timeout = 80  # steps in one moving phase before moving on
    wrist_margin = 0.4  # rad from the last wrist joint's limit: the hand turned by 180 degrees

    def __init__(self, env, goal, *, out_key: NestedKey = ACTION_KEY,
                 is_init_key: NestedKey = "is_init", gain: float = 10.0):
        super().__init__()
        # a TorchRL env is an nn.Module: keep it out of the expert's submodules
        object.__setattr__(self, "env", env)
        self.goal = goal
        self.in_keys = [is_init_key]
        self.out_keys = [out_key]
        self.gain = float(gain)
        self._starts = _EpisodeStarts()
        self.reset()

    def reset(self) -> None:
        """Starts the next call from the first phase (a new episode)."""
        self._starts.forget()
        self._restart()

    def _restart(self) -> None:
        self._scene = None
        self._phase, self._count = 0, 0
        self._hold_z = None
        self._prev, self._stalled = None, 0

    @property
    def phase(self) -> str:
        """The current phase's name (one of :attr:`phases`)."""
        return self.phases[self._phase]

    def released(self) -> bool:
        """Whether the hand has let go and risen (the next goal of a sequence may start)."""
        if self._scene is None:
            return True
        return self.phase == "retreat" and self._hold_z is not None and (
            self._scene.eef[2] >= self._hold_z + 0.5 * self.hover)

    def _goto(self, scene: _Scene, goal: np.ndarray, rot: np.ndarray, grip: float) -> np.ndarray:
        delta = np.clip(self.gain * (goal - scene.eef), -1.0, 1.0)
        rot_delta = np.clip(_rotvec(rot @ scene.eef_rot.T) / _ROT_SCALE, -1.0, 1.0)
        return np.concatenate([delta, rot_delta, [grip]])

    def _stall(self, value: np.ndarray, tol: float = 1e-3) -> bool:
        """Whether ``value`` (a position, a joint) stopped changing for ``stall_steps`` steps."""
        value = np.atleast_1d(np.asarray(value, dtype=float))
        if self._prev is not None and float(np.abs(value - self._prev).max()) < tol:
            self._stalled += 1
        else:
            self._stalled = 0
        self._prev = value
        return self._stalled >= self.stall_steps

    def _next(self, phase: int) -> None:
        self._phase, self._count = phase, 0
        self._prev, self._stalled = None, 0

    def _travel(self, scene: _Scene, point: np.ndarray, rot: np.ndarray, grip: float):
        """Approach: above ``point`` at no lower height than the hand's, turned to ``rot``;
        the action and whether it has arrived."""
        eef = scene.eef
        goal = point + np.array([0.0, 0.0, self.hover])
        if np.linalg.norm((eef - goal)[:2]) > 0.03:
            goal[2] = max(goal[2], eef[2])  # never sweep down through the scene
        rot_err = np.linalg.norm(_rotvec(rot @ scene.eef_rot.T))
        arrived = (np.linalg.norm((eef - goal)[:2]) < self.xy_tol
                   and abs(eef[2] - goal[2]) < 0.02 and rot_err < self.rot_tol)
        return self._goto(scene, goal, rot, grip), arrived or self._count > 2 * self.phase_timeout

    def _make_scene(self, rs) -> _Scene:
        raise NotImplementedError

    def _act(self, scene: _Scene) -> np.ndarray:
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_size.numel() != 1:
            raise ValueError(
                f"{type(self).__name__} acts in one env: got a tensordict of batch size "
                f"{tuple(tensordict.batch_size)} (use one expert per unbatched env)."
            )
        rs = _robosuite_env(self.env)
        is_init = tensordict.get(self.in_keys[0], None)
        if self._starts(rs, bool(is_init is not None and is_init.any())):
            self._restart()
        if self._scene is None:
            self._scene = self._make_scene(rs)
        self._count += 1
        action = torch.as_tensor(self._act(self._scene), dtype=torch.float32)
        device = tensordict.device if tensordict.device is not None else torch.device("cpu")
        tensordict.set(
            self.out_keys[0], action.to(device).reshape(*tensordict.batch_size, action.shape[-1])
        )
        return tensordict


class LiberoJointExpert(_ScriptedExpert):
    """Scripted OSC_POSE expert for a LIBERO ``Open`` / ``Close`` / ``TurnOn`` / ``TurnOff`` goal.

    The part the goal names (a drawer, a door, a knob) and its joint come from the MuJoCo model:
    the joint's type, axis and anchor (``jnt_axis`` / ``xanchor``, in the world at every step),
    its position, and the range LIBERO's fixture declares for the predicate
    (``object_properties["articulation"]``). The joint is driven to the middle of the open range
    (``Open``), a third into the on range (``TurnOn``) or the joint's limit on the closed side
    (``Close``). The env's own predicate says when the goal holds.

    - ``Open`` of a drawer (a slide): the handle is the part's collision box that sticks out
      most along the opening motion. The closed gripper comes down on its top, presses on it
      (``press_depth`` below where it came to rest) and drags it along the joint's axis; a hand
      that slid ``max_slip`` ahead of the handle presses again (at most ``max_represses``).
    - ``Open`` of a door (a hinge that is no knob): a top-down grasp of the handle, the inner
      finger aimed at the gap between the handle and the panel, then a turn about the hinge
      (scripted, not measured: no suite task opens a door).
    - ``TurnOn`` / ``TurnOff`` (a knob: a small part turning about a vertical axis): the gripper
      grasps the knob's top across its narrowest extent, centred on the axis, and turns about it.
    - ``Close``: the closed gripper pushes the part's face along the closing motion (a drawer's
      handle; a door's panel at three quarters of its width), tilted by ``push_tilt`` so that
      the fingertips lead and the hand stays clear of the fixture's front.

    Phases (:data:`JOINT_PHASES`): approach (above the first waypoint), descend, grasp (close the
    gripper; skipped when pushing or pressing), move (along the joint until the goal holds and
    the joint is near its goal, or it stops while it holds), release, retreat (up).

    Args:
        env: the LIBERO env (as for :class:`LiberoPickPlaceExpert`).
        goal: the joint goal.
        out_key / is_init_key / gain: as for :class:`LiberoPickPlaceExpert`.

    Raises:
        ValueError: the goal's part has no slide / hinge joint or its fixture declares no range
            for the predicate (names the task).
    """

    grasp_depth = 0.012  # below the top of a handle / knob (m)
    finger_reach = 0.04  # from the gripper's center to an open finger (m)
    push_standoff = 0.02  # between the fingertips and the pushed face before pushing (m)
    push_tilt = 0.6  # rad: the tool axis leans into the push
    push_through = 0.02  # the hand's goal beyond the face (m, or rad / m for a door)
    max_turn = 0.3  # rad a hinge's goal leads its position by at most
    hold_steps = 3
    press_depth = -0.02  # pressing on a drawer's handle: below where the hand came to rest (m)
    lead = 0.05  # pressing: the hand's goal ahead of it along the motion (m)
    max_slip = 0.015  # pressing: the hand this far ahead of the handle has slid (m)
    max_represses = 3

    def __init__(self, env, goal: LiberoJointGoal, **kwargs):
        super().__init__(env, goal, **kwargs)
        rs = _robosuite_env(env)
        if getattr(rs, "sim", None) is not None:
            _JointScene(rs, goal)  # the part and its ranges exist

    def _restart(self) -> None:
        super()._restart()
        self._plan = None  # (first waypoint, gripper rotation, motion direction or None)
        self._mode = None  # "push", "press" or "grasp"
        self._press_z = None
        self._held = 0
        self._represses = 0

    def _make_scene(self, rs) -> _JointScene:
        return _JointScene(rs, self.goal)

    # ----------------------------------------------------------------- planning
    def _sign(self, scene: _JointScene) -> float:
        return 1.0 if scene.remaining() > 0 else -1.0

    def _plan_grasp(self, scene: _JointScene):
        """A top-down grasp of the handle / knob: ``(point, rotation)``."""
        boxes = scene.geom_boxes()
        if scene.is_knob():
            top = max(hi[2] for _, hi in boxes)
            # the knob's grip: the geoms reaching within 2 cm of its top
            upper = np.concatenate([scene.corners(scene.geoms[[i]]) for i, (_, hi) in
                                    enumerate(boxes) if hi[2] > top - 0.02])
            yaw = self._narrow_yaw(upper[:, :2] - scene.anchor[:2])
            point = np.array([*scene.anchor[:2], top - self.grasp_depth])
            return point, _rot_z(yaw) @ _R_DOWN
        sign = self._sign(scene)
        handle, face = self._handle(scene, boxes, sign)
        lo, hi = handle
        center = 0.5 * (lo + hi)
        m = scene.motion(center, sign)
        m_xy = _unit(np.array([m[0], m[1], 0.0]))
        # the inner finger into the gap between the handle and the face behind it
        gap = 0.5 * (face + self._extent(handle, m_xy)[0])
        point = center + m_xy * (gap + self.finger_reach)
        point[2] = hi[2] - self.grasp_depth
        yaw = np.arctan2(-m_xy[0], m_xy[1])  # the closing axis (world y at yaw 0) along m
        return point, _rot_z(yaw) @ _R_DOWN

    @staticmethod
    def _extent(box, direction: np.ndarray) -> tuple[float, float]:
        """(min, max) of a box's corners along ``direction``, relative to the box's center."""
        lo, hi = box
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])]) - 0.5 * (lo + hi)
        proj = corners @ direction
        return float(proj.min()), float(proj.max())

    def _handle(self, scene: _JointScene, boxes, sign: float):
        """The handle (the box sticking out most along the motion) and where the part's face
        behind it lies (along the motion, relative to the handle's center)."""
        def out(box) -> float:
            c = 0.5 * (box[0] + box[1])
            return float((c - scene.anchor) @ scene.motion(c, sign))

        ranked = sorted(boxes, key=out, reverse=True)
        handle = ranked[0]
        center = 0.5 * (handle[0] + handle[1])
        m = scene.motion(center, sign)
        m_xy = _unit(np.array([m[0], m[1], 0.0]))
        side = np.array([-m_xy[1], m_xy[0], 0.0])

        def across(box) -> bool:  # behind the handle's middle, at its height
            lo, hi = self._extent(box, side)
            c = (0.5 * (box[0] + box[1]) - center) @ side
            return c + lo <= 0.0 <= c + hi and box[0][2] <= center[2] <= box[1][2]

        behind = [float(((0.5 * (b[0] + b[1]) - center) @ m_xy) + self._extent(b, m_xy)[1])
                  for b in ranked[1:] if out(b) < out(handle) - 0.005 and across(b)]
        back = self._extent(handle, m_xy)[0]
        face = max([f for f in behind if f < back], default=back - 0.02)
        return handle, face

    @staticmethod
    def _narrow_yaw(xy: np.ndarray) -> float:
        """The yaw whose closing axis spans the least of the points ``xy``."""
        yaws = np.deg2rad(np.arange(-90, 90, 3))
        axes = np.stack([-np.sin(yaws), np.cos(yaws)], 1)
        proj = xy @ axes.T
        extent = proj.max(0) - proj.min(0)
        return float(yaws[int(np.argmin(extent + 0.02 * np.abs(yaws)))])

    def _plan_push(self, scene: _JointScene):
        """Where the closed gripper starts pushing from, tilted into the push."""
        sign = self._sign(scene)
        boxes = scene.geom_boxes()
        if scene.slide:
            m = scene.motion(scene.anchor, sign)
            m_xy = _unit(np.array([m[0], m[1], 0.0]))
            # the face that meets the hand first: the box reaching furthest against the motion
            lows = [(0.5 * (b[0] + b[1])) @ m_xy + self._extent(b, m_xy)[0] for b in boxes]
            k = int(np.argmin(lows))
            contact = 0.5 * (boxes[k][0] + boxes[k][1])
            contact = contact + m_xy * (lows[k] - contact @ m_xy)
        else:
            lo = np.min([b[0] for b in boxes], 0)
            hi = np.max([b[1] for b in boxes], 0)
            radial = 0.5 * (lo + hi) - scene.anchor
            radial[2] = 0.0
            corners = scene.corners(scene.geoms)
            reach = float(np.max(np.linalg.norm((corners - scene.anchor)[:, :2], axis=1)))
            point = scene.anchor + _unit(radial) * 0.75 * reach
            point[2] = 0.5 * (lo[2] + hi[2])
            m = scene.motion(point, sign)
            m_xy = _unit(np.array([m[0], m[1], 0.0]))
            near = corners[np.linalg.norm(corners[:, :2] - point[:2], axis=1) < 0.05]
            face = float(((near - point) @ m_xy).min()) if len(near) else -0.02
            contact = point + m_xy * face
        start = contact - m_xy * (self.push_standoff + 0.01)
        yaw = np.arctan2(m_xy[1], m_xy[0])  # the closing axis across the push: the thin side leads
        rot = _rot_z(_wrist_yaw(scene, start, yaw, self.wrist_margin)) @ _R_DOWN
        lean = _axis_angle(_unit(np.cross(np.array([0.0, 0.0, -1.0]), m_xy)), self.push_tilt)
        return start, lean @ rot, m_xy

    # ----------------------------------------------------------------- control
    def _act(self, scene: _JointScene) -> np.ndarray:
        if self._plan is None:
            self._plan = self._make_plan(scene)
        start, rot = self._plan[0], self._plan[1]
        mode = self._mode
        grip = -1.0 if mode == "grasp" else 1.0
        phase = self._phase
        if phase == 0:
            action, arrived = self._travel(scene, start, rot, grip)
            if not arrived:
                return action
            self._next(phase := 1)
        if phase == 1:  # descend onto the handle / beside the face
            # pressing: aim below the handle's top, it stops the hand
            goal = start - np.array([0.0, 0.0, 0.03 if mode == "press" else 0.0])
            if (mode != "press" and abs(scene.eef[2] - start[2]) < self.z_tol) or self._stall(
                    scene.eef) or self._count > self.phase_timeout:
                self._press_z = scene.eef[2] + self.press_depth
                self._next(phase := 2 if mode == "grasp" else 3)
            else:
                return self._goto(scene, goal, rot, grip)
        if phase == 2:  # close on the handle / knob
            if self._count < self.close_steps:
                return self._goto(scene, start, rot, 1.0)
            self._next(phase := 3)
        if phase == 3:
            return self._move(scene)
        if phase == 4:  # release
            if self._count < self.release_steps:
                return self._goto(scene, np.array([*scene.eef[:2], self._hold_z]), scene.eef_rot,
                                  -1.0)
            self._next(5)
        back = np.zeros(3) if self._plan[2] is None else -0.03 * self._plan[2]
        goal = np.array([*(scene.eef[:2] + back[:2] * (scene.eef[2] < self._hold_z + 0.03)),
                         self._hold_z + self.hover])
        return self._goto(scene, goal, scene.eef_rot, -1.0)

    def _make_plan(self, scene: _JointScene):
        """``(first waypoint, gripper rotation, motion direction or None)`` for this episode's
        mode: push (``Close``), press (``Open`` of a drawer) or grasp (a knob, a door)."""
        if self.goal.relation == "close":
            self._mode = "push"
            return self._plan_push(scene)
        if scene.slide and not scene.is_knob():
            self._mode = "press"
            return self._plan_press(scene)
        self._mode = "grasp"
        return (*self._plan_grasp(scene), None)

    def _plan_press(self, scene: _JointScene):
        """Above the handle's top, the closing axis across the motion (both fingers on it)."""
        sign = self._sign(scene)
        handle, _ = self._handle(scene, scene.geom_boxes(), sign)
        center = 0.5 * (handle[0] + handle[1])
        m = scene.motion(center, sign)
        m_xy = _unit(np.array([m[0], m[1], 0.0]))
        start = np.array([center[0], center[1], handle[1][2]])
        yaw = _wrist_yaw(scene, start, float(np.arctan2(m_xy[1], m_xy[0])), self.wrist_margin)
        return start, _rot_z(yaw) @ _R_DOWN, m_xy

    def _slipped(self, scene: _JointScene) -> bool:
        """A pressing hand ``max_slip`` ahead of the handle it presses on."""
        if self._mode != "press":
            return False
        handle, _ = self._handle(scene, scene.geom_boxes(), self._sign(scene))
        center = 0.5 * (handle[0] + handle[1])
        return float((scene.eef - center)[:2] @ self._plan[2][:2]) > self.max_slip

    def _move(self, scene: _JointScene) -> np.ndarray:
        """Drives the joint towards its goal: along a drawer's axis, about a hinge."""
        grip = 1.0
        rs = scene.rs
        holds = bool(rs._eval_predicate(self.goal.predicate))
        self._held = self._held + 1 if holds else 0
        near = abs(scene.remaining()) < 0.1 * (scene.limits[1] - scene.limits[0])
        stalled = self._stall(scene.q, tol=2e-4)
        if (self._held >= self.hold_steps and (near or self._mode == "push")) or (
                holds and stalled) or self._count > 3 * self.phase_timeout:
            self._hold_z = scene.eef[2]
            self._next(4)
            return self._goto(scene, scene.eef, scene.eef_rot, -1.0)
        if not holds and self._slipped(scene) and self._represses < self.max_represses:
            # the hand slid along the handle: press on it again where it now is
            self._represses += 1
            self._plan = None
            self._next(0)
            return self._goto(scene, scene.eef + np.array([0.0, 0.0, 0.02]), scene.eef_rot, grip)
        eef, rot = scene.eef, scene.eef_rot
        rest = scene.remaining()
        if scene.slide:
            if self._mode == "press":
                goal = eef + self._plan[2] * min(abs(rest) + 0.005, self.lead)
                goal[2] = self._press_z
                return self._goto(scene, goal, self._plan[1], grip)
            through = self.push_through if self._mode == "push" else 0.0
            step = scene.axis * (rest + np.sign(rest) * through)
            return self._goto(scene, eef + step, self._plan[1], grip)
        turn = float(np.clip(rest + np.sign(rest) * (0.1 if self._mode == "push" else 0.0),
                             -self.max_turn, self.max_turn))
        spin = _axis_angle(_unit(scene.axis), turn)
        goal = scene.anchor + spin @ (eef - scene.anchor)
        if scene.is_knob():
            goal = np.array([*scene.anchor[:2], eef[2]])
        return self._goto(scene, goal, spin @ rot, grip)


class LiberoPushExpert(_ScriptedExpert):
    """Scripted OSC_POSE expert that drags a flat object over the table into a region.

    For an ``On <object> <region>`` goal whose object is too wide to grasp and flat (wider than
    ``max_opening`` in every direction and less tall than ``flat_ratio`` times its width: a
    plate): the closed gripper comes down on the object between its center and its edge on the
    side towards the region's center (``inset`` of the way), presses on it (``push_height``
    below where it came to rest) and moves towards the center; friction carries the object
    along (a plate's low, sloped rim lets fingers that push it from inside or behind ride over
    it, and the hand never has to go behind the object, where it may stand against a fixture).
    The object goes to the region's point nearest to it (``margin`` inside the region's edge:
    LIBERO checks the object's origin against the region's box); the direction follows the
    object as it moves. A hand that slid ``max_slip`` ahead of where
    it presses rises and presses again. Done when the env's predicate holds for ``hold_steps``
    steps (or the object stops moving while it holds), then up.

    Args:
        env / goal / out_key / is_init_key / gain: as for :class:`LiberoPickPlaceExpert`.
    """

    max_opening = 0.07  # as LiberoPickPlaceExpert's: wider than this in every direction (m)
    flat_ratio = 0.3
    # the gripper's center from the object's center towards its front edge, as a fraction of
    # the distance (near the rim the pressed plate tilts and its far rim digs into the table)
    inset = 0.2
    push_height = -0.02  # from where the closed fingers came to rest on the object (m)
    lead = 0.05  # the hand's goal ahead of it while pushing (m)
    max_slip = 0.015  # the hand this far ahead of where it presses: it slid, press again (m)
    max_represses = 3
    margin = 0.02  # the object's origin is dragged this far inside the region's edge (m)
    hold_steps = 3

    def __init__(self, env, goal: LiberoPickPlaceGoal, **kwargs):
        super().__init__(env, goal, **kwargs)
        rs = _robosuite_env(env)
        if getattr(rs, "sim", None) is not None:
            _Scene(rs, goal)  # the object and the region exist

    def _restart(self) -> None:
        super()._restart()
        self._rot = None
        self._push_z = None
        self._held = 0
        self._repress = 0

    def _make_scene(self, rs) -> _Scene:
        return _Scene(rs, self.goal)

    @classmethod
    def suits(cls, scene: _Scene) -> bool:
        """Whether the goal's object is to be pushed rather than picked (a plate)."""
        corners = scene.corners(scene.obj_geoms)
        xy = corners[:, :2] - scene.obj_pos[:2]
        yaws = np.deg2rad(np.arange(0, 180, 5))
        proj = xy @ np.stack([np.cos(yaws), np.sin(yaws)], 0)
        width = float((proj.max(0) - proj.min(0)).min())
        height = float(corners[:, 2].max() - corners[:, 2].min())
        return width > cls.max_opening and height < cls.flat_ratio * width

    def _behind(self, scene: _Scene) -> tuple[np.ndarray, np.ndarray, float]:
        """The push direction, the point inside the object's front rim it is pushed from (the
        gripper's center, at the object's bottom) and the distance left."""
        target = scene.target_point()
        if scene.target_site is not None:
            # the region's nearest point (``margin`` inside it): a shorter drag, and none across
            # the region's middle when something stands there
            data = scene.sim.data
            size = np.abs(np.array(data.get_site_xmat(scene.target_site)).reshape(3, 3)
                          @ scene.rs.object_sites_dict[scene.target_site].size)[:2]
            half = np.maximum(size - self.margin, 0.0)
            target[:2] = np.clip(scene.obj_pos[:2], target[:2] - half, target[:2] + half)
        d = target[:2] - scene.obj_pos[:2]
        dist = float(np.linalg.norm(d))
        d = d / max(dist, 1e-6)
        corners = scene.corners(scene.obj_geoms)
        front = float(((corners[:, :2] - scene.obj_pos[:2]) @ d).max())
        point = np.array([*(scene.obj_pos[:2] + d * self.inset * front), corners[:, 2].min()])
        return np.array([d[0], d[1], 0.0]), point, dist

    def _push_yaw(self, scene: _Scene, start: np.ndarray, d: np.ndarray) -> float:
        """The hand's yaw over the start: clear of the other objects and fixtures (only the
        closed fingertips touch the object, so any yaw pushes), the closing axis across the push
        when that is clear too."""
        across = float(np.arctan2(d[1], d[0]))
        yaws = across + np.deg2rad(np.arange(0, 180, 15))
        clear = [min(_hand_clearance(scene, start, y, self.hover), 0.02) for y in yaws]
        yaw = float(yaws[int(np.argmax(np.array(clear) - 1e-3 * np.arange(len(yaws))))])
        return (yaw + np.pi / 2) % np.pi - np.pi / 2  # the same grasp, the nearest wrist turn

    def _act(self, scene: _Scene) -> np.ndarray:
        d, point, dist = self._behind(scene)
        if self._rot is None:
            yaw = _wrist_yaw(scene, point, self._push_yaw(scene, point, d), self.wrist_margin)
            self._rot = _rot_z(yaw) @ _R_DOWN
        phase = self._phase
        if phase == 0:
            action, arrived = self._travel(scene, point, self._rot, 1.0)
            if not arrived:
                return action
            self._next(phase := 1)
        if phase == 1:  # down onto the object
            if self._stall(scene.eef) or self._count > self.phase_timeout:
                self._push_z = scene.eef[2] + self.push_height
                self._next(phase := 3)
            else:
                return self._goto(scene, point, self._rot, 1.0)
        if phase == 3:
            holds = bool(scene.rs._eval_predicate(self.goal.predicate))
            self._held = self._held + 1 if holds else 0
            stalled = self._stall(scene.obj_pos, tol=2e-4)
            if self._held >= self.hold_steps or (holds and stalled) or (
                    self._count > 3 * self.phase_timeout):
                self._hold_z = scene.eef[2]
                self._next(phase := 5)
            else:
                ahead = float((scene.eef - point)[:2] @ d[:2])
                if ahead > self.max_slip and self._repress < self.max_represses:
                    # the hand slid over the object: press on it again where it now lies
                    self._repress += 1
                    self._next(0)
                    return self._goto(scene, scene.eef + np.array([0.0, 0.0, 0.02]), self._rot,
                                      1.0)
                goal = scene.eef + d * min(dist + 0.01, self.lead)
                goal[2] = self._push_z
                return self._goto(scene, goal, self._rot, 1.0)
        return self._goto(scene, np.array([*scene.eef[:2], self._hold_z + self.hover]),
                          self._rot, -1.0)


class LiberoSequentialExpert(TensorDictModuleBase):
    """Scripts a LIBERO goal of one or more predicates, one sub-expert at a time.

    The sub-experts (each planned at the start of an episode, from the simulator's state):

    - :class:`LiberoPickPlaceExpert` for an ``On`` / ``In`` predicate,
    - :class:`LiberoPushExpert` for an ``On <object> <region>`` whose object is too wide to grasp
      and flat (a plate),
    - :class:`LiberoJointExpert` for ``Open`` / ``Close`` / ``TurnOn`` / ``TurnOff``.

    Order: the BDDL's, except that ``Open`` / ``TurnOn`` / ``TurnOff`` come first and ``Close``
    last (a drawer or a door is closed once what goes inside is in), and that an ``In`` / ``On``
    whose region belongs to a closed part (a drawer) is preceded by an ``Open`` of it when the
    goal has none. The next sub-expert takes over once the current predicate holds (the env's own
    ``_eval_predicate``) and the hand has let go and risen -- at once for a predicate that holds
    before it was scripted. The episode succeeds when all hold (LIBERO's conjunction).

    Args:
        env: as for :class:`LiberoPickPlaceExpert`.
        **kwargs: forwarded to every sub-expert (``out_key``, ``is_init_key``, ``gain``;
            ``max_retries`` to the pick-and-place ones).

    Raises:
        ValueError: a predicate the experts do not script (names the task and it).

    Examples:
        >>> from sureflow_rl.envs.libero import make_libero_env  # doctest: +SKIP
        >>> env = make_libero_env(0, "libero_10", render_images=False)  # doctest: +SKIP
        >>> [g.obj for g in LiberoSequentialExpert(env).goals]  # doctest: +SKIP
        ['alphabet_soup_1', 'tomato_sauce_1']
    """

    spread = 0.55  # objects sharing an ``On`` region: up to this far along its diagonal

    def __init__(self, env, **kwargs):
        super().__init__()
        object.__setattr__(self, "env", env)
        rs = _robosuite_env(env)
        task = getattr(getattr(env, "task_files", None), "name", None)
        self.goals = parse_libero_goals(rs.parsed_problem, task=task)
        self._kwargs = dict(kwargs)
        self.in_keys = [kwargs.get("is_init_key", "is_init")]
        self.out_keys = [kwargs.get("out_key", ACTION_KEY)]
        self.experts: list = []
        self._starts = _EpisodeStarts()
        if getattr(rs, "sim", None) is not None:
            self._make_plan(rs)  # the goals' objects, parts and ranges exist in the scene
        self.reset()

    def reset(self) -> None:
        """Starts the next call from the first predicate (a new episode)."""
        self._starts.forget()
        self._restart()

    def _restart(self) -> None:
        self._current = 0
        self.experts = []

    @property
    def current(self) -> int:
        """The index (in :attr:`plan`) of the goal being scripted."""
        return self._current

    @property
    def plan(self) -> list[LiberoGoal]:
        """This episode's goals in the order they are scripted (empty before its first step)."""
        return [e.goal for e in self.experts]

    def _make_plan(self, rs) -> list:
        order = {"open": 0, "turnon": 0, "turnoff": 0, "on": 1, "in": 1, "close": 2}
        goals: list[LiberoGoal] = []
        for goal in sorted(self.goals, key=lambda g: order[g.relation]):
            opener = _opener(rs, goal)
            if opener is not None and opener not in goals and opener not in self.goals:
                goals.append(opener)
            goals.append(goal)
        return [self._expert(rs, g, self._slot(g)) for g in goals]

    def _slot(self, goal: LiberoGoal) -> tuple[float, float] | None:
        """Where an ``On`` goal's object goes in a region several objects are put on: spread
        along the region's diagonal, in the BDDL's order."""
        if not isinstance(goal, LiberoPickPlaceGoal) or goal.relation != "on":
            return None
        sharing = [g for g in self.goals if isinstance(g, LiberoPickPlaceGoal)
                   and g.relation == "on" and g.target == goal.target]
        if len(sharing) < 2:
            return None
        u = float(np.linspace(-self.spread, self.spread, len(sharing))[sharing.index(goal)])
        return (u, u)

    def _expert(self, rs, goal: LiberoGoal, slot=None):
        if isinstance(goal, LiberoJointGoal):
            kwargs = {k: v for k, v in self._kwargs.items() if k != "max_retries"}
            return LiberoJointExpert(self.env, goal, **kwargs)
        if (goal.target in rs.object_sites_dict and getattr(rs, "sim", None) is not None
                and LiberoPushExpert.suits(_Scene(rs, goal))):
            kwargs = {k: v for k, v in self._kwargs.items() if k != "max_retries"}
            return LiberoPushExpert(self.env, goal, **kwargs)
        return LiberoPickPlaceExpert(self.env, goal=goal, slot=slot, **self._kwargs)

    def _done(self, rs, k: int) -> bool:
        expert = self.experts[k]
        return bool(rs._eval_predicate(expert.goal.predicate)) and expert.released()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        rs = _robosuite_env(self.env)
        is_init = tensordict.get(self.in_keys[0], None)
        if self._starts(rs, bool(is_init is not None and is_init.any())):
            self._restart()
        if not self.experts:
            self.experts = self._make_plan(rs)
        while self._current < len(self.experts) - 1 and self._done(rs, self._current):
            self._current += 1
        return self.experts[self._current](tensordict)


def _opener(rs, goal: LiberoGoal) -> LiberoJointGoal | None:
    """``Open <region>`` for an ``On`` / ``In`` into the region of a part that is not open (a
    closed drawer), else ``None``."""
    if not isinstance(goal, LiberoPickPlaceGoal) or goal.target not in rs.object_sites_dict:
        return None
    if not getattr(rs.object_sites_dict[goal.target], "joints", None):
        return None
    if rs._eval_predicate(["open", goal.target]):
        return None
    return LiberoJointGoal(task=goal.task, relation="open", target=goal.target)


def make_libero_expert(
    task: int | str, env=None, **kwargs
) -> LiberoPickPlaceExpert | LiberoSequentialExpert:
    """The scripted expert of LIBERO task ``task`` acting in ``env`` (``make_expert("libero",
    ...)``).

    Args:
        task: the env's task: its name (or the same with spaces) or its index in the suite.
        env: the LIBERO env (:func:`~sureflow_rl.envs.libero.make_libero_env`) of that task.
        **kwargs: forwarded to :class:`LiberoPickPlaceExpert`.

    Returns:
        a :class:`LiberoPickPlaceExpert` for a single ``On`` / ``In`` goal, a
        :class:`LiberoSequentialExpert` for several.

    Raises:
        ValueError: no ``env``, an env of another task, or a goal it cannot script.

    Examples:
        >>> from sureflow_rl.envs.libero import make_libero_env  # doctest: +SKIP
        >>> env = make_libero_env(0, "libero_object", render_images=False)  # doctest: +SKIP
        >>> make_libero_expert(0, env=env).goal.obj  # doctest: +SKIP
        'alphabet_soup_1'
    """
    if env is None:
        raise ValueError(
            f"the LIBERO expert of task {task!r} reads the simulator of the env it acts in: pass "
            "env=make_libero_env(task, ...) (make_expert('libero', task, env=env))."
        )
    files = getattr(getattr(env, "base_env", env), "task_files", None)
    if files is not None:
        same = (
            int(task) == files.task_id
            if isinstance(task, (int, np.integer)) or str(task).isdigit()
            else str(task).strip().replace(" ", "_") == files.name
        )
        if not same:
            raise ValueError(
                f"make_libero_expert: task {task!r} is not the env's task {files.name!r} "
                f"(index {files.task_id} of {files.suite!r})."
            )
    rs = _robosuite_env(env)
    goals = parse_libero_goals(rs.parsed_problem, task=getattr(files, "name", None))
    if len(goals) == 1 and _plain_pick_place(rs, goals[0]):
        return LiberoPickPlaceExpert(env, **kwargs)
    return LiberoSequentialExpert(env, **kwargs)


def _plain_pick_place(rs, goal: LiberoGoal) -> bool:
    """Whether one :class:`LiberoPickPlaceExpert` scripts ``goal`` alone: an ``On`` / ``In``
    whose region belongs to no part that may need opening and whose object is not pushed."""
    if not isinstance(goal, LiberoPickPlaceGoal):
        return False
    site = rs.object_sites_dict.get(goal.target)
    if site is None:
        return True
    if getattr(site, "joints", None):
        return False
    return getattr(rs, "sim", None) is None or not LiberoPushExpert.suits(_Scene(rs, goal))


@dataclass
class ExpertCheck:
    """The scripted expert of one LIBERO task on a list of the suite's init states.

    Attributes:
        suite / task: the task.
        init_states: the init-state indices, in order.
        successes / lengths: per init state (``lengths``: steps to success, or the limit).
        time_s: wall time.
    """

    suite: str
    task: str
    init_states: list[int]
    successes: list[bool]
    lengths: list[int]
    time_s: float

    @property
    def success_rate(self) -> float:
        return sum(self.successes) / max(1, len(self.successes))


def check_libero_expert(
    task: int | str,
    suite: str = "libero_spatial",
    init_states: Sequence[int] | None = None,
    *,
    max_episode_steps: int | None = None,
    seed: int = 0,
) -> ExpertCheck:
    """Runs the scripted expert of ``task`` from each of the suite's init states, rendering nothing.

    Args:
        task: the task's name or index in ``suite``.
        suite: the LIBERO suite.
        init_states: init-state indices (default: all of the task's, 50 in the LIBERO suites).
        max_episode_steps: the episode limit (default: the suite's).
        seed: seeds the simulator.

    Examples:
        >>> check = check_libero_expert(0, "libero_object", [0, 1])  # doctest: +SKIP
        >>> check.success_rate  # doctest: +SKIP
        1.0
    """
    import time

    from sureflow_rl.envs.libero import make_libero_env

    env = make_libero_env(
        task, suite, image_size=8, wrist_camera=None, render_images=False, seed=seed,
        init_state_mode="episode", max_episode_steps=max_episode_steps,
    )
    t0 = time.perf_counter()
    try:
        expert = make_libero_expert(env.task_files.name, env=env)
        ids = list(range(len(env.init_states))) if init_states is None else list(init_states)
        successes, lengths = [], []
        for i in ids:
            env.set_episode_index(int(i))
            td = env.rollout(env.max_episode_steps, expert, break_when_any_done=True)
            done = td["next", "success"].reshape(-1)
            successes.append(bool(done.any()))
            lengths.append(int(done.nonzero()[0, 0]) + 1 if done.any() else len(td))
    finally:
        env.close()
    return ExpertCheck(env.task_files.suite, env.task_files.name, ids, successes, lengths,
                       time.perf_counter() - t0)


__all__ = [
    "ExpertCheck",
    "JOINT_PHASES",
    "JOINT_RELATIONS",
    "PHASES",
    "PICK_PLACE_RELATIONS",
    "SUPPORTED_RELATIONS",
    "LiberoGoal",
    "LiberoJointExpert",
    "LiberoJointGoal",
    "LiberoPickPlaceExpert",
    "LiberoPickPlaceGoal",
    "LiberoPushExpert",
    "LiberoSequentialExpert",
    "libero_pick_place_goal",
    "check_libero_expert",
    "make_libero_expert",
    "parse_libero_goals",
    "parse_pick_place_goal",
    "parse_pick_place_goals",
]

"""A scripted pick-and-place expert for LIBERO from privileged simulator state.

LIBERO ships human demonstrations, not scripted policies; this expert plays the role Meta-World's
scripted policies play for :class:`~sureflow_rl.collectors.experts.MetaWorldExpert`: it reads the
task's BDDL goal (which object goes on / in what) and the object, fixture and target poses from
the simulator (``env.sim.data``), and drives LIBERO's OSC_POSE controller (7-d action: delta
position, delta rotation (axis-angle), gripper -1 open / +1 close, all in ``[-1, 1]``).

It scripts the tasks whose goal is a single ``(On <object> <target>)`` or
``(In <object> <target_region>)``: all of LIBERO-Spatial (pick the black bowl named in the task,
place it on the plate) and LIBERO-Object (pick the named object, place it in the basket), the
suites it was measured on (``docs/libero.md``). The single ``On`` / ``In`` goals of the other
suites are accepted too (LIBERO-Goal's six pick-and-place tasks succeed; pushing a plate or
putting a bowl in a closed drawer do not). Any other goal (open a drawer, turn on the stove, two
objects at once) raises ``ValueError`` naming the task.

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
            "(LiberoSequentialExpert scripts several in a row)."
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

    def __init__(self, rs, goal: LiberoPickPlaceGoal):
        self.rs = rs
        self.sim = rs.sim
        model = self.sim.model
        self.goal = goal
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
            return pos
        pos = np.array(data.body_xpos[self.target_body])
        pos[2] = self.box(self.target_geoms)[1][2]
        return pos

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

    @property
    def phase(self) -> str:
        """The current phase's name (one of :data:`PHASES`)."""
        return PHASES[self._phase]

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
        if extent.min() <= self.max_opening:
            # across the narrowest extent, preferring small turns among near-minimal extents
            best = int(np.argmin(extent + 0.02 * np.abs(yaws)))
            centred = (np.array([center[0], center[1], z]), yaws[best])
            if self._hand_clearance(scene, *centred) >= self.min_clearance:
                return self._oriented(scene, [centred])
            grasps = self._off_centre_grasps(scene, corners, z, yaws, extent, best)
            return self._oriented(scene, sorted(grasps, key=lambda g: self._score(scene, *g),
                                                reverse=True))
        else:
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

    def _score(self, scene: _Scene, point: np.ndarray, yaw: float, cost: float = 0.0) -> float:
        """Ranks a grasp: a hand clear of the other objects first, then the side nearer the
        robot (the arm is close to full extension at the far end of LIBERO's tables), less
        ``cost`` (how far an off-centre grasp is from the centred one)."""
        clear = min(self._hand_clearance(scene, point, yaw), 0.03) / 0.03
        reach = float(np.linalg.norm(point[:2] - scene.base[:2]))
        return 2.0 * clear - 5.0 * reach - cost

    def _off_centre_grasps(self, scene, corners, z, yaws, extent, best) -> list[tuple]:
        """Grasps of a narrow object whose centred grasp leaves the hand on another object:
        shifted along the object's long side and turned by small angles (that still fit in the
        opening), each ``(point, yaw, cost)``; the centred grasp is among them."""
        center = scene.obj_pos
        grasps = []
        for turn in (0, -3, 3, -7, 7):  # yaw cells of 3 degrees: 0, +-9, +-21 degrees
            i = best + turn
            if not 0 <= i < len(yaws) or extent[i] > self.max_opening - 0.005:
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
        """``yaw``, or the same grasp turned by 180 degrees (a parallel gripper is symmetric)
        when ``yaw`` would bring the last wrist joint within ``wrist_margin`` of its limit."""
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

        if margin(yaw) >= self.wrist_margin:
            return yaw
        options = [y for y in (yaw - np.pi, yaw, yaw + np.pi) if -np.pi <= y <= np.pi]
        return max(options, key=margin)

    def _hand_clearance(self, scene: _Scene, point: np.ndarray, yaw: float) -> float:
        """Distance between the other objects and the open hand at ``point`` (0: they touch)."""
        c, s = np.cos(yaw), np.sin(yaw)
        # hand frame: u = the closing axis, v = across it, z up; (low, high) of two boxes:
        # the open fingers, and the hand above them up to the hover height
        frame = np.array([[-s, c, 0.0], [c, s, 0.0], [0.0, 0.0, 1.0]])
        boxes = (
            (np.array([-0.05, -0.012, -0.015]), np.array([0.05, 0.012, 0.06])),
            (np.array([-0.11, -0.035, 0.06]), np.array([0.11, 0.035, self.hover + 0.1])),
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
            if drop < self.z_tol or self._stall(eef) or self._count > self.phase_timeout:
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
            self._scene = _Scene(rs, self.goal)
        action = torch.as_tensor(self._act(self._scene), dtype=torch.float32)
        device = tensordict.device if tensordict.device is not None else torch.device("cpu")
        tensordict.set(
            self.out_keys[0], action.to(device).reshape(*tensordict.batch_size, action.shape[-1])
        )
        return tensordict


class LiberoSequentialExpert(TensorDictModuleBase):
    """Scripts a LIBERO goal of several ``On`` / ``In`` predicates, one pick-and-place at a time.

    LIBERO-10's "put both the alphabet soup and the tomato sauce in the basket": one
    :class:`LiberoPickPlaceExpert` per predicate, in the BDDL's order; the next one takes over
    once the current predicate holds (the env's own check, ``_eval_predicate``) and the hand has
    risen after the release -- at once for a predicate that holds before it was scripted. The
    episode succeeds when all hold (LIBERO's conjunction). A new episode starts from the first.

    Args:
        env: as for :class:`LiberoPickPlaceExpert`.
        **kwargs: forwarded to every :class:`LiberoPickPlaceExpert`.

    Raises:
        ValueError: a predicate of the goal is not ``On`` / ``In`` (names the task).

    Examples:
        >>> from sureflow_rl.envs.libero import make_libero_env  # doctest: +SKIP
        >>> env = make_libero_env(0, "libero_10", render_images=False)  # doctest: +SKIP
        >>> [g.obj for g in LiberoSequentialExpert(env).goals]  # doctest: +SKIP
        ['alphabet_soup_1', 'tomato_sauce_1']
    """

    def __init__(self, env, **kwargs):
        super().__init__()
        object.__setattr__(self, "env", env)
        rs = _robosuite_env(env)
        task = getattr(getattr(env, "task_files", None), "name", None)
        self.goals = parse_pick_place_goals(rs.parsed_problem, task=task)
        self.experts = [LiberoPickPlaceExpert(env, goal=g, **kwargs) for g in self.goals]
        self.in_keys = list(self.experts[0].in_keys)
        self.out_keys = list(self.experts[0].out_keys)
        self._starts = _EpisodeStarts()
        self.reset()

    def reset(self) -> None:
        """Starts the next call from the first predicate (a new episode)."""
        self._starts.forget()
        self._restart()

    def _restart(self) -> None:
        self._current = 0
        for e in self.experts:
            e.reset()

    @property
    def current(self) -> int:
        """The index of the predicate being scripted."""
        return self._current

    def _done(self, rs, k: int) -> bool:
        g, e = self.goals[k], self.experts[k]
        if not rs._eval_predicate([g.relation, g.obj, g.target]):
            return False
        if e._scene is None:  # held before it was scripted
            return True
        risen = e._hold_z is not None and e._scene.eef[2] >= e._hold_z + 0.5 * e.hover
        return e.phase == "retreat" and risen

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        rs = _robosuite_env(self.env)
        is_init = tensordict.get(self.in_keys[0], None)
        if self._starts(rs, bool(is_init is not None and is_init.any())):
            self._restart()
        while self._current < len(self.experts) - 1 and self._done(rs, self._current):
            self._current += 1
        return self.experts[self._current](tensordict)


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
    goal_state = _robosuite_env(env).parsed_problem.get("goal_state", [])
    if len(goal_state) > 1:
        return LiberoSequentialExpert(env, **kwargs)
    return LiberoPickPlaceExpert(env, **kwargs)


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
    "PHASES",
    "PICK_PLACE_RELATIONS",
    "LiberoPickPlaceExpert",
    "LiberoPickPlaceGoal",
    "LiberoSequentialExpert",
    "libero_pick_place_goal",
    "check_libero_expert",
    "make_libero_expert",
    "parse_pick_place_goal",
    "parse_pick_place_goals",
]

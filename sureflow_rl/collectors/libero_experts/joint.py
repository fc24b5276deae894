"""The expert of an ``Open`` / ``Close`` / ``TurnOn`` / ``TurnOff`` goal on a fixture part's
joint (:class:`LiberoJointExpert`) and the part it moves (:class:`_JointScene`: a drawer, a
door, a knob, its joint read from the MuJoCo model)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sureflow_rl.collectors.libero_experts.goals import LiberoJointGoal
from sureflow_rl.collectors.libero_experts.scene import (
    _R_DOWN,
    _robosuite_env,
    _rot_z,
    _rotvec,
    _Scene,
    _wrist_yaw,
)
from sureflow_rl.collectors.libero_experts.scripted import _ScriptedExpert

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


class _JointPlan(NamedTuple):
    """One episode's plan of a :class:`LiberoJointExpert`."""

    start: np.ndarray  # the first waypoint (the hand comes down to it from above)
    rot: np.ndarray  # the hand's rotation throughout
    motion: np.ndarray | None = None  # the part's motion, horizontal (push, press, pull)
    reach: np.ndarray | None = None  # pull: where the hand goes in to from ``start``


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
        fixture = rs.get_object(owner)
        self.q_goal, self.up = self._joint_goal(fixture, goal)
        self.geoms = self._collision_geoms(self.body)
        # the rest of the fixture (a cabinet's other drawers and handles, its frame)
        root = model.body_name2id(fixture.root_body)
        self.fixture_geoms = np.setdiff1d(self._collision_geoms(root), self.geoms)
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
        if goal.relation == "close" or goal.wide:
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

    def geom_boxes(self, geoms: np.ndarray | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
        """World bounding box of each collision geom of the part (or of ``geoms``)."""
        geoms = self.geoms if geoms is None else geoms
        if not len(geoms):
            return []
        corners = self.corners(geoms).reshape(-1, 8, 3)
        return [(c.min(0), c.max(0)) for c in corners]

    def opened_box(self) -> tuple[np.ndarray, np.ndarray]:
        """World bounding box of a drawer (a slide) moved to its goal: where it will be."""
        shift = self.axis * (self.q_goal - self.q)
        boxes = self.geom_boxes()
        return (np.min([b[0] for b in boxes], 0) + shift,
                np.max([b[1] for b in boxes], 0) + shift)

    def covered(self, box, height: float, margin: float = 0.01) -> bool:
        """Whether a geom of the rest of the fixture lies above ``box`` (its footprint grown by
        ``margin``) within ``height`` of its top: a hand coming down on it would stop there."""
        lo, hi = box
        for g_lo, g_hi in self.geom_boxes(self.fixture_geoms):
            over = np.all(g_lo[:2] < hi[:2] + margin) and np.all(g_hi[:2] > lo[:2] - margin)
            if over and hi[2] < g_lo[2] < hi[2] + height:
                return True
        return False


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
      A handle with another part of the fixture within ``hover`` over it (the top drawer's
      handle over the middle one's) is pulled instead: the hand pointing into the drawer
      (``pull_pitch`` below horizontal), its closing axis about vertical, comes down
      ``pull_standoff`` in front of the handle, goes in to it, closes and pulls; after letting
      go it backs out along the pull before rising.
    - ``Open`` of a door (a hinge that is no knob): a top-down grasp of the handle, the inner
      finger aimed at the gap between the handle and the panel, then a turn about the hinge
      (scripted, not measured: no suite task opens a door).
    - ``TurnOn`` / ``TurnOff`` (a knob: a small part turning about a vertical axis): the gripper
      grasps the knob's top across its narrowest extent, centred on the axis, and turns about it.
    - ``Close``: the closed gripper pushes the part's face along the closing motion (a drawer's
      handle; a door's panel at three quarters of its width), tilted by ``push_tilt`` so that
      the fingertips lead and the hand stays clear of the fixture's front.
    - A wide ``Open`` of a door (``LiberoJointGoal.wide``): pushed as ``Close`` is, the other way,
      to the end of the joint's range.
    - A hand whose straight way to the first waypoint crosses the part (a door swung open
      towards it) travels ``over_margin`` above the part's top.

    Phases (:data:`JOINT_PHASES`): approach (above the first waypoint), descend (pulling: and in
    to the handle), grasp (close the gripper; skipped when pushing or pressing), move (along the
    joint until the goal holds and the joint is near its goal, or it stops while it holds),
    release, retreat (up).

    Args:
        env: the LIBERO env (as for :class:`LiberoPickPlaceExpert`).
        goal: the joint goal.
        out_key / is_init_key / gain / travel_gain: as for :class:`LiberoPickPlaceExpert`.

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
    lead = 0.1  # pressing: the hand's goal ahead of it along the motion (m)
    max_slip = 0.015  # pressing: the hand this far ahead of the handle has slid (m)
    max_represses = 3
    pull_pitch = 0.2  # rad: pulling, the tool axis below horizontal (the hand's lower end up)
    pull_offset = 0.004  # pulling: the grasp this far out of the handle's middle (m)
    pull_standoff = 0.08  # pulling: the hand comes down this far in front of the handle (m)
    over_margin = 0.06  # the approach above a part its way crosses (m)

    def __init__(self, env, goal: LiberoJointGoal, **kwargs):
        super().__init__(env, goal, **kwargs)
        rs = _robosuite_env(env)
        if getattr(rs, "sim", None) is not None:
            _JointScene(rs, goal)  # the part and its ranges exist

    def _restart(self) -> None:
        super()._restart()
        self._plan = None  # a _JointPlan
        self._mode = None  # "push", "press", "pull" or "grasp"
        self._inside = False  # pull: the hand has come down in front of the handle
        self._hold_at = None
        self._press_z = None
        self._held = 0
        self._represses = 0
        self._over = None  # the approach's least height (None: the way crosses no part)

    def _make_scene(self, rs) -> _JointScene:
        return _JointScene(rs, self.goal)

    # ----------------------------------------------------------------- planning
    def _sign(self, scene: _JointScene) -> float:
        return 1.0 if scene.remaining() > 0 else -1.0

    def _plan_grasp(self, scene: _JointScene) -> _JointPlan:
        """A top-down grasp of the handle / knob."""
        boxes = scene.geom_boxes()
        if scene.is_knob():
            top = max(hi[2] for _, hi in boxes)
            # the knob's grip: the geoms reaching within 2 cm of its top
            upper = np.concatenate([scene.corners(scene.geoms[[i]]) for i, (_, hi) in
                                    enumerate(boxes) if hi[2] > top - 0.02])
            yaw = self._narrow_yaw(upper[:, :2] - scene.anchor[:2])
            point = np.array([*scene.anchor[:2], top - self.grasp_depth])
            return _JointPlan(point, _rot_z(yaw) @ _R_DOWN)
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
        return _JointPlan(point, _rot_z(yaw) @ _R_DOWN)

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

    def _plan_push(self, scene: _JointScene) -> _JointPlan:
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
        return _JointPlan(start, lean @ rot, m_xy)

    # ----------------------------------------------------------------- control
    def _act(self, scene: _JointScene) -> np.ndarray:
        if self._plan is None:
            self._plan = self._make_plan(scene)
            self._over = self._over_height(scene, self._plan.start)
        plan = self._plan
        start, rot = plan.start, plan.rot
        mode = self._mode
        grip = -1.0 if mode in ("grasp", "pull") else 1.0
        phase = self._phase
        if phase == 0:
            action, arrived = self._travel(scene, start, rot, grip, over=self._over)
            if not arrived:
                return action
            self._next(phase := 1)
        if phase == 1 and mode == "pull":  # down in front of the handle, then in to it
            action = self._reach_in(scene)
            if action is not None:
                return action
            self._next(phase := 2)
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
                return self._goto(scene, start if plan.reach is None else plan.reach, rot, 1.0)
            self._next(phase := 3)
        if phase == 3:
            return self._move(scene)
        if phase == 4:  # release
            if self._count < self.release_steps:
                return self._goto(scene, np.array([*scene.eef[:2], self._hold_z]), scene.eef_rot,
                                  -1.0)
            self._next(5)
        if mode == "pull" and float(
                (scene.eef - self._hold_at)[:2] @ plan.motion[:2]) < self.pull_standoff:
            # out of the handle along the pull before rising: the open fingers straddle it
            goal = self._hold_at + plan.motion * (self.pull_standoff + 0.01)
            return self._goto(scene, goal, rot, -1.0)
        back = np.zeros(3) if plan.motion is None or mode == "pull" else -0.03 * plan.motion
        goal = np.array([*(scene.eef[:2] + back[:2] * (scene.eef[2] < self._hold_z + 0.03)),
                         self._hold_z + self.hover])
        return self._goto(scene, goal, scene.eef_rot, -1.0)

    def _over_height(self, scene: _JointScene, start: np.ndarray) -> float | None:
        """The height the hand travels at to ``start`` when the straight way there crosses the
        part (a door swung open towards the hand: it would push it further open), ``over_margin``
        above the part's top; ``None`` when the way crosses none of it."""
        if scene.slide or scene.is_knob():
            return None  # a drawer's front, a knob: the hand comes to them from the robot's side
        boxes = scene.geom_boxes()
        way = scene.eef[:2] + np.linspace(0.0, 1.0, 21)[:, None] * (start - scene.eef)[:2]
        for lo, hi in boxes:
            inside = np.all((lo[:2] - 0.02 <= way) & (way <= hi[:2] + 0.02), axis=1)
            if inside[1:-1].any():  # not where it starts or ends
                return max(b[1][2] for b in boxes) + self.over_margin
        return None

    def _make_plan(self, scene: _JointScene) -> _JointPlan:
        """This episode's plan and mode: push (``Close``), press (``Open`` of a drawer), pull
        (``Open`` of a drawer whose handle is covered from above) or grasp (a knob, a door)."""
        if self.goal.relation == "close" or (self.goal.wide and not scene.slide):
            self._mode = "push"
            return self._plan_push(scene)
        if scene.slide and not scene.is_knob():
            handle, _ = self._handle(scene, scene.geom_boxes(), self._sign(scene))
            if scene.covered(handle, self.hover):
                self._mode = "pull"
                return self._plan_pull(scene, handle)
            self._mode = "press"
            return self._plan_press(scene)
        self._mode = "grasp"
        return self._plan_grasp(scene)

    def _plan_pull(self, scene: _JointScene, handle) -> _JointPlan:
        """A horizontal grasp of a drawer's handle: the hand pointing into the drawer (pitched
        down by ``pull_pitch``), the closing axis about vertical (the fingers above and below
        the handle), ``pull_standoff`` in front of the handle; in to it, close, pull."""
        center = 0.5 * (handle[0] + handle[1])
        m = scene.motion(center, self._sign(scene))
        m_xy = _unit(np.array([m[0], m[1], 0.0]))
        reach = center + m_xy * self.pull_offset
        pitch = self.pull_pitch
        tool = _unit(-m_xy * np.cos(pitch) - np.array([0.0, 0.0, np.sin(pitch)]))
        up = np.array([0.0, 0.0, 1.0])
        closing = _unit(up - (up @ tool) * tool)
        # columns: the closing axis, the third axis, the tool axis; of the two closing axes
        # (a parallel gripper is symmetric) the one the hand turns to least
        rots = [np.stack([c, np.cross(tool, c), tool], axis=1) for c in (closing, -closing)]
        rot = min(rots, key=lambda r: float(np.linalg.norm(_rotvec(r @ scene.eef_rot.T))))
        return _JointPlan(reach + m_xy * self.pull_standoff, rot, m_xy, reach)

    def _reach_in(self, scene: _JointScene) -> np.ndarray | None:
        """Pull mode's descent: down to the plan's start, then in to the handle; ``None`` once
        the hand is at the handle (or stopped on the way in)."""
        plan = self._plan
        if not self._inside:
            if float(np.linalg.norm(scene.eef - plan.start)) < self.xy_tol or (
                    self._count > self.phase_timeout):
                self._inside = True
                self._count, self._prev, self._stalled = 0, None, 0
            return self._goto(scene, plan.start, plan.rot, -1.0)
        if float(np.linalg.norm(scene.eef - plan.reach)) < 0.005 or self._stall(
                scene.eef) or self._count > self.phase_timeout:
            return None
        return self._goto(scene, plan.reach, plan.rot, -1.0)

    def _plan_press(self, scene: _JointScene) -> _JointPlan:
        """Above the handle's top, the closing axis across the motion (both fingers on it)."""
        sign = self._sign(scene)
        handle, _ = self._handle(scene, scene.geom_boxes(), sign)
        center = 0.5 * (handle[0] + handle[1])
        m = scene.motion(center, sign)
        m_xy = _unit(np.array([m[0], m[1], 0.0]))
        start = np.array([center[0], center[1], handle[1][2]])
        yaw = _wrist_yaw(scene, start, float(np.arctan2(m_xy[1], m_xy[0])), self.wrist_margin)
        return _JointPlan(start, _rot_z(yaw) @ _R_DOWN, m_xy)

    def _slipped(self, scene: _JointScene) -> bool:
        """A pressing hand ``max_slip`` ahead of the handle it presses on."""
        if self._mode != "press":
            return False
        handle, _ = self._handle(scene, scene.geom_boxes(), self._sign(scene))
        center = 0.5 * (handle[0] + handle[1])
        return float((scene.eef - center)[:2] @ self._plan.motion[:2]) > self.max_slip

    def _move(self, scene: _JointScene) -> np.ndarray:
        """Drives the joint towards its goal: along a drawer's axis, about a hinge."""
        grip = 1.0
        rs = scene.rs
        near = abs(scene.remaining()) < 0.1 * (scene.limits[1] - scene.limits[0])
        # swung wide: the predicate (open) held before; the range's end is the goal
        holds = near if self.goal.wide else bool(rs._eval_predicate(self.goal.predicate))
        self._held = self._held + 1 if holds else 0
        stalled = self._stall(scene.q, tol=2e-4)
        if (self._held >= self.hold_steps and (near or self._mode == "push")) or (
                holds and stalled) or self._count > 3 * self.phase_timeout:
            self._hold_z, self._hold_at = scene.eef[2], scene.eef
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
                goal = eef + self._plan.motion * min(abs(rest) + 0.005, self.lead)
                goal[2] = self._press_z
                return self._goto(scene, goal, self._plan.rot, grip)
            through = self.push_through if self._mode == "push" else 0.0
            step = scene.axis * (rest + np.sign(rest) * through)
            return self._goto(scene, eef + step, self._plan.rot, grip)
        turn = float(np.clip(rest + np.sign(rest) * (0.1 if self._mode == "push" else 0.0),
                             -self.max_turn, self.max_turn))
        spin = _axis_angle(_unit(scene.axis), turn)
        goal = scene.anchor + spin @ (eef - scene.anchor)
        if scene.is_knob():
            goal = np.array([*scene.anchor[:2], eef[2]])
        return self._goto(scene, goal, spin @ rot, grip)

"""The top-down pick-and-place expert of an ``On`` / ``In`` goal
(:class:`LiberoPickPlaceExpert`) and its phases."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from sureflow_rl.collectors.libero_experts.goals import (
    LiberoClearGoal,
    LiberoPickPlaceGoal,
    parse_pick_place_goal,
)
from sureflow_rl.collectors.libero_experts.scene import (
    GAIN,
    TRAVEL_GAIN,
    _R_DOWN,
    _ROT_SCALE,
    _box_distance,
    _episode_env,
    _set_up_expert,
    _hand_clearance,
    _hold,
    _robosuite_env,
    _rot_z,
    _rotvec,
    _Scene,
    _wrist_yaw,
    _write_action,
)
from sureflow_rl.envs._common import ACTION_KEY

#: Phase names, in order (``LiberoPickPlaceExpert.phase`` returns one of them).
PHASES = ("approach", "descend", "close", "lift", "carry", "lower", "release", "retreat")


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
    4. ``carry``: move the object (its origin, with the offset measured in hand) above the target;
       an object that slipped ``drop_shift`` out of place in the hand is grasped again (as a
       retry) where it fell.
    5. ``lower``: lower it until its bottom is ``place_clearance`` above the target surface (or
       until it stops moving down).
    6. ``release``: open the gripper for ``release_steps`` steps.
    7. ``retreat``: move up.

    Grasps come from the object's collision geometry (the bounding boxes of its geoms, in the
    world): an object narrower than ``max_opening`` is grasped at its center, the fingers closing
    across its narrowest horizontal extent; a wider one (a bowl) at its rim, one finger inside
    and one outside, on one of four sides. The candidates are ordered by the clearance between
    the open hand and every other object or fixture, at the grasp and along the straight carry
    to the target (a hand across a cabinet's handles on the way stops there), then by the
    distance to the robot's base
    (the arm is near full extension at the far end of LIBERO's tables); the wrist turns by
    ``yaw``, or by ``yaw + 180`` degrees where ``yaw`` would bring its last joint within
    ``wrist_margin`` of the joint's limit. If the object moves before it is grasped (a bowl
    tipping off the ramekin), the grasp is planned again.

    An ``In`` region under a fixture's cover, open on one side (:meth:`_Scene.enclosure`: a
    microwave) is entered sideways: the object is lowered outside the opening and slides in,
    held by a grasp (rim, or a part sticking out: a handle) that keeps the hand outside; the
    grasp and where in the region the object goes are chosen together, for the most room
    (:meth:`_placement`).

    A new episode is detected from ``"is_init"`` (:class:`~torchrl.envs.InitTracker`) when the
    tensordict has it, and otherwise from the simulator (a new ``MjSim`` or the step counter going
    back) — so ``env.rollout(n, expert)`` works as is; :meth:`reset` forces it.

    Args:
        env: the LIBERO env the expert acts in (:func:`~sureflow_rl.envs.libero.make_libero_env`,
            unbatched, possibly inside a ``TransformedEnv``).
        out_key: the action key.
        is_init_key: the episode-start flag read when present.
        gain: proportional gain from position error (m) to the unit action where the hand
            comes down (descend, lower).
        travel_gain: the same on the moves through free space (approach, lift, carry, retreat).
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
    clear_lift = 0.03  # the lift of an object moved out of the way (a LiberoClearGoal, m)
    place_clearance = 0.01  # object bottom above the target surface at release (m)
    close_steps = 10
    release_steps = 6
    xy_tol = 0.008
    z_tol = 0.008
    rot_tol = 0.06  # rad
    stall_steps = 4  # lowering: this many steps with < 1 mm of motion ends it
    phase_timeout = 60  # steps in one moving phase before moving on
    drop_shift = 0.03  # carrying: the object this far (m) from where the lift left it in the hand
    replan_shift = 0.01  # the object moved this far (m) or turned 10 degrees before the grasp
    max_replans = 5  # per episode
    wrist_margin = 0.4  # rad from the last wrist joint's limit, predicted: grasp turned by 180
    min_clearance = 0.015  # a centred grasp with the open hand closer to another object: search
    min_room = 0.005  # enclosed regions: placements with this much room (m) rank equal
    pieces = 4  # enclosed regions: the fixture's geoms cut so (a door swung part-way)
    slide_tol = 0.002  # enclosed regions: the slide in ends this close to the placement (m)
    settle_speed = 0.02  # plan once every movable object is slower than this (m/s)
    max_settle_steps = 40  # or once this many steps were spent waiting

    def __init__(
        self,
        env,
        *,
        out_key: NestedKey = ACTION_KEY,
        is_init_key: NestedKey = "is_init",
        gain: float = GAIN,
        travel_gain: float = TRAVEL_GAIN,
        max_retries: int = 2,
        goal: LiberoPickPlaceGoal | LiberoClearGoal | None = None,
        slot: Sequence[float] | None = None,
    ):
        super().__init__()
        rs = _robosuite_env(env)
        task = getattr(getattr(env, "task_files", None), "name", None)
        goal = parse_pick_place_goal(rs.parsed_problem, task=task) if goal is None else goal
        _set_up_expert(self, env, goal, out_key, is_init_key, gain, travel_gain)
        if getattr(rs, "sim", None) is not None:
            _Scene(rs, self.goal)  # the goal's object and target exist in the scene
        self.max_retries = int(max_retries)
        self.slot = None if slot is None else tuple(float(v) for v in slot)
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
        self._held = None  # the object's origin relative to the gripper once lifted
        self._carry_z = None
        self._hold_z = None
        self._prev_value = None  # what _stall_down watches: a height or an xy distance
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
        if scene.enclosure() is not None:
            return self._enclosed_grasps(scene)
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
            grasps = self._rim_grasps(scene, corners)

        grasps.sort(key=lambda g: self._score(scene, g[0], g[1]), reverse=True)
        return self._oriented(scene, grasps)

    def _rim_grasps(self, scene: _Scene, corners: np.ndarray | None = None
                    ) -> list[tuple[np.ndarray, float]]:
        """Grasps of a wide open object's rim, one finger inside and one outside, on four
        sides; ``corners``: of the geoms at the grasp height (default: all the object's)."""
        full = scene.corners(scene.obj_geoms)
        lo, hi = full.min(0), full.max(0)
        corners = full if corners is None else corners
        center = scene.obj_pos
        yaws = np.deg2rad(np.arange(-90, 90, 3))
        axes = np.stack([-np.sin(yaws), np.cos(yaws)], 1)
        proj = (corners[:, :2] - center[:2]) @ axes.T  # [C, Y]
        grasps = []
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
        return grasps

    def _enclosed_grasps(self, scene: _Scene) -> list[tuple[np.ndarray, np.ndarray]]:
        """Grasps for an enclosed ``In`` region (:meth:`_Scene.enclosure`: the object slides in
        through an opening under a cover), each with where in the region the object goes: the
        hand has to stay outside, so a grasp far out on the object's side facing the opening
        (a mug's handle) is what makes the placement possible. Ranked by the room of their
        best placement (:meth:`_placement`), then as :meth:`_score` ranks them; the placements
        are kept in ``self._placements`` (same order)."""
        grasps = self._rim_grasps(scene) + self._handle_grasps(scene)
        lo, hi = scene.box(scene.obj_geoms)
        if min(hi[:2] - lo[:2]) <= self.max_opening:
            grasps.append((np.array([*scene.obj_pos[:2], hi[2] - self.grasp_depth]), 0.0))
        planned = [(g, *self._placement(scene, g[0], g[1])) for g in grasps]
        planned.sort(key=lambda p: (min(p[2], self.min_room), self._score(scene, *p[0][:2])),
                     reverse=True)
        self._placements = [p[1] for p in planned]
        self.best_room = max((p[2] for p in planned), default=-np.inf)
        return self._oriented(scene, [p[0] for p in planned])

    def _placement(self, scene: _Scene, point: np.ndarray, yaw: float
                   ) -> tuple[np.ndarray, float]:
        """Where in an enclosed region the object grasped at ``point`` goes (its origin, x y)
        and the room it leaves there: the least of the open hand's clearance, the object's
        clearance from the fixture's walls and top, and how far its origin is inside the region
        (a grid over the region; the best room)."""
        _, _, floor = scene.enclosure()
        center, size = scene.region_box()
        obj = scene.corners(scene.obj_geoms).reshape(-1, 8, 3)
        lift = floor + self.place_clearance - obj[:, :, 2].min()  # the object on the floor
        walls = scene.corners(scene.target_geoms, self.pieces).reshape(-1, 8, 3)
        w_lo, w_hi = walls.min(1), walls.max(1)
        walls_up = w_hi[:, 2] > floor + 1e-3  # the floor itself is no wall
        w_lo, w_hi = w_lo[walls_up], w_hi[walls_up]
        o_lo, o_hi = obj.min(1), obj.max(1)
        best, room = center[:2].copy(), -np.inf
        steps = np.linspace(-0.9, 0.9, 13)
        for u in steps:
            for v in steps:
                xy = center[:2] + size[:2] * np.array([u, v])
                shift = np.array([*(xy - scene.obj_pos[:2]), lift])
                gap = np.maximum(w_lo[None] - (o_hi + shift)[:, None],
                                 (o_lo + shift)[:, None] - w_hi[None])  # [O, W, 3]
                fit = float(_box_distance(gap, signed=True).min())
                depth = float(np.min(size[:2] - np.abs(xy - center[:2])))
                # signed: where nothing is free, the least overlap still ranks the placements
                hand = _hand_clearance(scene, point + shift, yaw, self.hover, self.pieces,
                                       signed=True)
                r = min(fit, depth, hand)
                if r > room:
                    best, room = xy, r
        return best, room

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
        """Ranks a grasp: a hand clear of the other objects, at the grasp and on the way to the
        target, first; then the side nearer the robot (the arm is close to full extension at
        the far end of LIBERO's tables), less ``cost`` (how far an off-centre grasp is from the
        centred one)."""
        clear = min(self._hand_clearance(scene, point, yaw), 0.03) / 0.03
        path = min(self._carry_clearance(scene, point, yaw), 0.03) / 0.03
        reach = float(np.linalg.norm(point[:2] - scene.base[:2]))
        return 2.0 * clear + 2.0 * path - 5.0 * reach - cost

    def _carry_clearance(self, scene: _Scene, point: np.ndarray, yaw: float) -> float:
        """The open hand's least clearance on the straight carry from ``point`` to the target, at
        the lowest height the carry starts at (the lift hands over 3 cm short of it)."""
        z = self._carry_height(scene, point) - 0.03
        shift = np.array([*(scene.target_point()[:2] - scene.obj_pos[:2]), 0.0])
        # the first and last sixth are left out: the object lifted from / lowered onto its
        # neighbours (the target's own region, a drawer's case) is not on the way
        return min(self._hand_clearance(scene, np.array([*point[:2], z]) + f * shift, yaw)
                   for f in np.linspace(1 / 6, 5 / 6, 5))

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
        k = self._retries % len(self._candidates)
        self._grasp = self._candidates[k]
        if scene.enclosure() is not None:
            scene.set_placement(self._placements[k])
        self._carry_z = self._carry_height(scene, self._grasp[0])
        if isinstance(self.goal, LiberoClearGoal):
            # moved a few centimetres to a free point beside it: barely lifted
            self._carry_z = self._grasp[0][2] + self.clear_lift

    def _carry_height(self, scene: _Scene, point: np.ndarray) -> float:
        """The hand's height while carrying the object grasped at ``point``: ``lift_height``
        over the grasp, and the object's bottom ``carry_clearance`` over the target's top."""
        lo, _ = scene.box(scene.obj_geoms)
        top = scene.target_point()[2]
        if scene.target_geoms is not None:
            top = max(top, scene.box(scene.target_geoms)[1][2])
        return max(point[2] + self.lift_height, top + self.carry_clearance + point[2] - lo[2])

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
        self._held = None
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
                self._prev_value, self._stalled = None, 0
            elif self._count > self.phase_timeout and self._retry():
                # out of reach or blocked (the hand on a fixture): another grasp
                return _hold()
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
                    return _hold()
                phase, self._count = 4, 0
                self._held = scene.obj_pos - eef
        if phase == 4 and self._held is not None and np.linalg.norm(
                scene.obj_pos - eef - self._held) > self.drop_shift and self._retry():
            # it slipped out of the hand on the way (a bowl held at a tilted rim): grasp it
            # again where it fell rather than carry nothing to the target
            return _hold()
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
                self._prev_value, self._stalled = None, 0
        if phase == 5:  # lower onto / into the target
            grip = 1.0
            bottom = scene.box(scene.obj_geoms)[0][2]
            drop = bottom - (target[2] + self.place_clearance)
            goal = np.array([*(target[:2] - offset), eef[2] - drop])
            if self._slid and not np.allclose(scene.entry(), 0.0):
                # lowered beside the opening: slide in at this height
                goal[2] = self._slide_z
                # a drawer's slide ends as the hand stops going down; an enclosure's (a long
                # horizontal slide) once it stops getting closer
                enclosed = scene.enclosure() is not None
                stalled = self._stall_xy(scene, target) if enclosed else self._stall(eef)
                # an enclosure leaves millimetres inside its region: slide all the way
                tol = self.slide_tol if enclosed else self.xy_tol
                if np.linalg.norm(scene.obj_pos[:2] - target[:2]) < tol or stalled or (
                        self._count > self.phase_timeout):
                    phase, self._count = 6, 0
                    self._hold_z = eef[2]
            elif drop < self.z_tol or self._stall(eef) or self._count > self.phase_timeout:
                if not self._slid and not np.allclose(scene.entry(), 0.0):
                    self._slid, self._slide_z = True, eef[2] - drop
                    self._count, self._prev_value, self._stalled = 0, None, 0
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
        gain = self.travel_gain if phase in (0, 3, 4, 7) else self.gain  # free-space moves
        delta = np.clip(gain * (goal - eef), -1.0, 1.0)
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

    def _stall_xy(self, scene: _Scene, target: np.ndarray) -> bool:
        """Whether the object stopped getting closer to ``target`` (x, y) while sliding: by less
        than 0.3 mm a step (the hand's speed near the target is gain x distance)."""
        return self._stall_down(float(np.linalg.norm(scene.obj_pos[:2] - target[:2])), 3e-4)

    def _stall(self, eef: np.ndarray) -> bool:
        """Whether the gripper stopped moving down (resting on something)."""
        return self._stall_down(eef[2], 1e-3)

    def _stall_down(self, value: float, tol: float) -> bool:
        """Whether ``value`` went down by less than ``tol`` a step for ``stall_steps`` steps."""
        if self._prev_value is not None and self._prev_value - value < tol:
            self._stalled += 1
        else:
            self._stalled = 0
        self._prev_value = value
        return self._stalled >= self.stall_steps

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        rs = _episode_env(self, tensordict)
        if self._scene is None:
            self._scene = _Scene(rs, self.goal, self.slot)
        return _write_action(tensordict, self.out_keys[0], self._act(self._scene))

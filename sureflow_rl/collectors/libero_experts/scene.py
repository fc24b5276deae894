"""Simulator access and geometry the LIBERO experts share: the robosuite env behind a TorchRL
env, episode starts, the privileged poses of one episode's objects and the robot
(:class:`_Scene`), rotations, and the wrist's yaw and the open hand's clearance of a grasp."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase

from sureflow_rl.collectors.libero_experts.goals import LiberoClearGoal, LiberoPickPlaceGoal

# The gripper's top-down orientation in LIBERO's world frame (what the robot starts with, up to a
# few degrees): tool z points down, the fingers close along world y.
_R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_CLOSING_AXIS = np.array([0.0, 1.0, 0.0])  # world y at yaw 0
# OSC_POSE scales a unit action to 0.05 m and 0.5 rad (LIBERO's controller config)
_POS_SCALE = 0.05
_ROT_SCALE = 0.5
# proportional gains from position error (m) to the unit action (saturating at 1): ``GAIN`` where
# the hand comes down on, presses or lowers onto something; ``TRAVEL_GAIN`` on the moves through
# free space (approach, lift, carry, retreat), where the hand slows down within 7 cm of the goal
# instead of 10. A three-goal LIBERO-Goal sequence (move a bowl out, open the top drawer, put
# the bowl inside) then ends within its 300 steps in 17 of 20 checked episodes (262-299 steps);
# at 10 everywhere it ran out of them at four of four traced init states; at 15 everywhere, a
# bowl lowered onto the plate landed on its rim and slid off in 3 of 20 episodes
GAIN = 10.0
TRAVEL_GAIN = 15.0
_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)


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


def _episode_env(expert, tensordict: TensorDictBase):
    """The robosuite env an expert acts in (its ``env``), after restarting the expert when a new
    episode has begun (the tensordict's ``is_init`` entry, ``expert.in_keys[0]``, or the
    simulator's own restart: ``expert._starts``).

    Raises:
        ValueError: a batched tensordict (an expert acts in one unbatched env).
    """
    if tensordict.batch_size.numel() != 1:
        raise ValueError(
            f"{type(expert).__name__} acts in one env: got a tensordict of batch size "
            f"{tuple(tensordict.batch_size)} (use one expert per unbatched env)."
        )
    rs = _robosuite_env(expert.env)
    is_init = tensordict.get(expert.in_keys[0], None)
    if expert._starts(rs, bool(is_init is not None and is_init.any())):
        expert._restart()
    return rs


def _write_action(tensordict: TensorDictBase, key, action: np.ndarray) -> TensorDictBase:
    """``action`` (``[7]``) written at ``key`` as float32 ``[*batch, 7]`` on the tensordict's
    device."""
    action = torch.as_tensor(action, dtype=torch.float32)
    device = tensordict.device if tensordict.device is not None else torch.device("cpu")
    tensordict.set(key, action.to(device).reshape(*tensordict.batch_size, action.shape[-1]))
    return tensordict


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


def _set_up_expert(expert, env, goal, out_key, is_init_key, gain: float,
                   travel_gain: float) -> None:
    """What every single-goal LIBERO expert holds: its env (kept out of its submodules: a TorchRL
    env is an ``nn.Module``, and the expert only reads its simulator), goal, keys, gains and
    episode-start tracker."""
    object.__setattr__(expert, "env", env)
    expert.goal = goal
    expert.in_keys = [is_init_key]
    expert.out_keys = [out_key]
    expert.gain = float(gain)
    expert.travel_gain = float(travel_gain)
    expert._starts = _EpisodeStarts()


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

    def __init__(self, rs, goal: LiberoPickPlaceGoal | LiberoClearGoal,
                 slot: Sequence[float] | None = None):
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
        if isinstance(goal, LiberoClearGoal):  # a point on the table, no body
            self.target_site = self.target_body = None
        elif goal.target in rs.obj_body_id:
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
        self.placement = None  # set_placement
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

    def corners(self, geoms: np.ndarray, pieces: int = 1) -> np.ndarray:
        """World positions of the corners of the geoms' local bounding boxes, ``[8 G, 3]``;
        with ``pieces`` > 1, of that many boxes each geom's box is cut into along its longest
        side, ``[8 G pieces, 3]`` (a turned plate, a door swung part-way, is then bounded
        tightly by the boxes a caller takes along its own axes)."""
        data, model = self.sim.data, self.sim.model
        aabb = model.geom_aabb[geoms]  # [G, 6]: center, half size (geom frame)
        center, half = aabb[:, :3], aabb[:, 3:]
        if pieces > 1:
            # [G, P, 3]: the pieces' centers along the longest local side, their half sizes
            long = np.eye(3)[np.argmax(half, axis=1)] * half  # [G, 3]
            frac = (2 * np.arange(pieces) + 1) / pieces - 1.0  # [P] in (-1, 1)
            center = (center[:, None] + frac[None, :, None] * long[:, None]).reshape(-1, 3)
            half = np.repeat(half - long * (1 - 1 / pieces), pieces, axis=0)
            geoms = np.repeat(geoms, pieces)
        local = center[:, None] + _CORNERS[None] * half[:, None]  # [G, 8, 3]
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
        if isinstance(self.goal, LiberoClearGoal):
            return np.array(self.goal.point, dtype=float)
        if self.target_site is not None:
            pos = np.array(data.get_site_xpos(self.target_site))
            site = self.rs.object_sites_dict[self.target_site]
            size = np.abs(np.array(data.get_site_xmat(self.target_site)).reshape(3, 3) @ site.size)
            if self.goal.relation == "in":
                # the object's origin must end inside the region box: aim at its lower part
                pos[2] = pos[2] - size[2]
                enclosed = self.enclosure()
                if enclosed is not None:
                    # on the enclosure's floor, where the chosen grasp leaves the hand outside
                    pos[2] = max(pos[2], enclosed[2])
                    if self.placement is not None:
                        pos[:2] = self.placement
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
        opening = self._drawer() or self.enclosure()  # (case geoms, out of the opening, ...)
        if opening is None:
            return self._entry
        case_geoms, out = opening[:2]
        front = float((self.corners(case_geoms)[:, :2] @ out).max())
        target = self.target_point()[:2]
        inner = float(((self.corners(self.obj_geoms)[:, :2] - self.obj_pos[:2]) @ -out).max())
        short = front + 0.005 - (float(target @ out) - inner)
        if short > 0:
            self._entry = out * short
        return self._entry

    def set_placement(self, xy: np.ndarray | None) -> None:
        """Where in an enclosed ``In`` region (:meth:`enclosure`) the object's origin goes (the
        grasp decides it: the hand has to stay outside); ``None``: the region's center."""
        self.placement = None if xy is None else np.asarray(xy, dtype=float)
        self._entry = None  # lowered outside the opening: depends on where it goes

    def region_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The target region site's center and its half size along the world axes."""
        data = self.sim.data
        site = self.rs.object_sites_dict[self.target_site]
        rot = np.array(data.get_site_xmat(self.target_site)).reshape(3, 3)
        return np.array(data.get_site_xpos(self.target_site)), np.abs(rot @ site.size)

    def enclosure(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        """For an ``In`` region under a fixture's cover, open on one side (a microwave): the
        fixture's static collision geoms, the horizontal direction out of the opening and the
        height of the floor in the region; ``None`` for a region open from above or a drawer's.

        The object cannot come down into such a region: it is lowered outside the opening and
        slides in (:meth:`entry`), held so that the hand stays outside (the grasp and the
        placement are chosen together: ``LiberoPickPlaceExpert``). The opening is the side
        where a horizontal ray from the region's center meets none of the static geoms (of
        several, the one facing the robot)."""
        if getattr(self, "_enclosure", False) is not False:
            return self._enclosure
        self._enclosure = None
        if (self.goal.relation != "in" or self.target_site is None or self.target_body is None
                or self._drawer() is not None):
            return None
        model = self.sim.model
        case = np.array([g for g in self._collision_geoms(self.target_body)
                         if not self._moves(int(model.geom_bodyid[g]))], dtype=int)
        if not len(case):
            return None
        center, _ = self.region_box()
        per_geom = self.corners(case).reshape(-1, 8, 3)
        lo, hi = per_geom.min(1), per_geom.max(1)
        over = np.all((lo[:, :2] <= center[:2]) & (center[:2] <= hi[:, :2]), axis=1)
        if not np.any(over & (lo[:, 2] > center[2])):
            return None  # nothing over the region: the object comes down into it
        below = over & (hi[:, 2] <= center[2])
        floor = float(hi[below, 2].max()) if below.any() else -np.inf
        level = (lo[:, 2] <= center[2]) & (center[2] <= hi[:, 2])  # walls at mid-height
        rot = np.asarray(self.sim.data.body_xmat[self.target_body]).reshape(3, 3)
        steps = np.linspace(0.0, 0.5, 51)[:, None]
        opening = []
        for axis in (rot[:2, 0], -rot[:2, 0], rot[:2, 1], -rot[:2, 1]):
            axis = axis / max(float(np.linalg.norm(axis)), 1e-9)
            ray = center[:2] + steps * axis  # [S, 2], 1 cm apart: the walls are thicker
            hit = (lo[level, None, :2] <= ray) & (ray <= hi[level, None, :2])  # [G, S, 2]
            if not hit.all(-1).any():
                opening.append(axis)
        if not opening:
            return None
        out = max(opening, key=lambda a: float(a @ (self.base[:2] - center[:2])))
        self._enclosure = (case, out, floor)
        return self._enclosure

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
        """The fastest movable object's speed (:func:`_max_object_speed`)."""
        return _max_object_speed(self.sim, self.movable_bodies)

    def gripper_width(self) -> float:
        left, right = (self.sim.data.body_xpos[f] for f in self.fingers)
        return float(np.linalg.norm(np.asarray(right) - np.asarray(left)))


def _max_object_speed(sim, bodies: np.ndarray | None = None, rs=None) -> float:
    """The fastest of ``bodies``' speeds (default: ``rs``' movable objects), m/s; an angular
    speed counted as that of a point 5 cm from the body's center."""
    if bodies is None:
        bodies = np.array([rs.obj_body_id[n] for n in rs.objects_dict], dtype=int)
    if not len(bodies):
        return 0.0
    cvel = np.asarray(sim.data.cvel[bodies])  # [B, 6]: angular, linear
    return float(max(np.linalg.norm(cvel[:, 3:], axis=1).max(),
                     0.05 * np.linalg.norm(cvel[:, :3], axis=1).max()))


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


def _hand_clearance(scene: _Scene, point: np.ndarray, yaw: float, hover: float,
                    pieces: int = 1, signed: bool = False) -> float:
    """Distance between the scene's obstacles and the hand at ``point`` turned by ``yaw`` (0: they
    touch; ``signed``: minus the least depth the boxes overlap by): two boxes, the open fingers
    and the hand above them up to ``hover`` and 10 cm more; the obstacles' geoms as boxes along
    the hand's axes (of ``pieces`` pieces each: :meth:`_Scene.corners`)."""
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
        local = (scene.corners(geoms, pieces) - point).reshape(-1, 8, 3) @ frame.T  # [G, 8, 3]
        g_lo, g_hi = local.min(1), local.max(1)
        for b_lo, b_hi in boxes:
            gap = np.maximum(b_lo - g_hi, g_lo - b_hi)  # [G, 3], < 0 where they overlap
            best = min(best, float(_box_distance(gap, signed).min()))
    return best


def _box_distance(gap: np.ndarray, signed: bool = False) -> np.ndarray:
    """The distance between boxes from their per-axis gaps ``[..., 3]`` (negative where their
    extents overlap): 0 for boxes that overlap, or with ``signed`` minus the least overlap (how
    far one has to move out of the other)."""
    dist = np.linalg.norm(np.maximum(gap, 0.0), axis=-1)
    if signed:
        dist = np.where(np.all(gap < 0.0, axis=-1), gap.max(-1), dist)
    return dist

"""The expert that drags a flat object too wide to grasp (a plate) over the table into an
``On`` region (:class:`LiberoPushExpert`)."""

from __future__ import annotations

import numpy as np

from sureflow_rl.collectors.libero_experts.goals import LiberoPickPlaceGoal
from sureflow_rl.collectors.libero_experts.scene import (
    _R_DOWN,
    _hand_clearance,
    _robosuite_env,
    _rot_z,
    _Scene,
    _wrist_yaw,
)
from sureflow_rl.collectors.libero_experts.scripted import _ScriptedExpert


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
        env / goal / out_key / is_init_key / gain / travel_gain: as for
            :class:`LiberoPickPlaceExpert`.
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

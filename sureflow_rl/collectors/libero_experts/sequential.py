"""A goal of several predicates, one sub-expert at a time (:class:`LiberoSequentialExpert`),
and the choice of the expert for a task's goal (:func:`make_libero_expert`)."""

from __future__ import annotations

import numpy as np
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from sureflow_rl.collectors.libero_experts.goals import (
    LiberoClearGoal,
    LiberoGoal,
    LiberoJointGoal,
    LiberoPickPlaceGoal,
    parse_libero_goals,
)
from sureflow_rl.collectors.libero_experts.joint import LiberoJointExpert, _JointScene
from sureflow_rl.collectors.libero_experts.pick_place import LiberoPickPlaceExpert
from sureflow_rl.collectors.libero_experts.push import LiberoPushExpert
from sureflow_rl.collectors.libero_experts.scene import (
    _episode_env,
    _EpisodeStarts,
    _hold,
    _max_object_speed,
    _robosuite_env,
    _Scene,
    _write_action,
)
from sureflow_rl.envs._common import ACTION_KEY


class LiberoSequentialExpert(TensorDictModuleBase):
    """Scripts a LIBERO goal of one or more predicates, one sub-expert at a time.

    The sub-experts (each planned at the start of an episode, from the simulator's state, once
    the objects have come to rest: ``LiberoPickPlaceExpert.settle_speed``, at most
    ``max_settle_steps`` with the hand held still):

    - :class:`LiberoPickPlaceExpert` for an ``On`` / ``In`` predicate,
    - :class:`LiberoPushExpert` for an ``On <object> <region>`` whose object is too wide to grasp
      and flat (a plate),
    - :class:`LiberoJointExpert` for ``Open`` / ``Close`` / ``TurnOn`` / ``TurnOff``.

    Order: the BDDL's, except that ``Open`` / ``TurnOn`` / ``TurnOff`` come first and ``Close``
    last (a drawer or a door is closed once what goes inside is in), and that an ``In`` / ``On``
    whose region belongs to a closed part (a drawer) is preceded by an ``Open`` of it when the
    goal has none, and that an object a later goal picks, which a drawer opened would come within
    ``clear_margin`` of (seen from above: every hand over it would stand in the drawer), is first
    moved out of the way (:class:`LiberoClearGoal`, scripted by :class:`LiberoPickPlaceExpert`:
    lifted ``clear_lift``, put down at the nearest free point within ``clear_reach``; done once
    let go). The next sub-expert takes over once the current predicate holds (the env's own
    ``_eval_predicate``) and the hand has let go and risen -- at once for a predicate that holds
    before it was scripted. The episode succeeds when all hold (LIBERO's conjunction).

    Args:
        env: as for :class:`LiberoPickPlaceExpert`.
        **kwargs: forwarded to every sub-expert (``out_key``, ``is_init_key``, ``gain``,
            ``travel_gain``; ``max_retries`` to the pick-and-place ones).

    Raises:
        ValueError: a predicate the experts do not script (names the task and it).

    Examples:
        >>> from sureflow_rl.envs.libero import make_libero_env  # doctest: +SKIP
        >>> env = make_libero_env(0, "libero_10", render_images=False)  # doctest: +SKIP
        >>> [g.obj for g in LiberoSequentialExpert(env).goals]  # doctest: +SKIP
        ['alphabet_soup_1', 'tomato_sauce_1']
    """

    spread = 0.55  # objects sharing an ``On`` region: up to this far along its diagonal
    clear_margin = 0.02  # the open hand's room around an object an opened drawer must leave (m)
    clear_reach = 0.25  # how far an object moved out of the way may go (m): objects around it
    # often leave the first free point 15-22 cm away, towards the robot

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
        self._waited = 0  # steps held still for the scene to settle before planning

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
        goals = self._clear_first(rs, goals)
        goals = self._swing_wide_first(rs, goals)
        return [self._expert(rs, g, self._slot(g)) for g in goals]

    def _swing_wide_first(self, rs, goals: list[LiberoGoal]) -> list[LiberoGoal]:
        """``goals`` with a wide ``Open`` (:class:`LiberoJointGoal` ``wide``) of a fixture's door
        before each ``In`` of its enclosed region (:meth:`_Scene.enclosure`) where no grasp
        leaves ``LiberoPickPlaceExpert.min_room`` for the hand outside the opening (the door
        swung part-way back stands where the hand has to be)."""
        if getattr(rs, "sim", None) is None:
            return goals
        out: list[LiberoGoal] = []
        for goal in goals:
            door = self._door_in_the_way(rs, goal)
            if door is not None:
                out.append(LiberoJointGoal(task=goal.task, relation="open", target=door,
                                           wide=True))
            out.append(goal)
        return out

    def _door_in_the_way(self, rs, goal: LiberoGoal) -> str | None:
        """The fixture whose door to swing wide before ``goal`` (see :meth:`_swing_wide_first`),
        or ``None``."""
        if not isinstance(goal, LiberoPickPlaceGoal) or goal.relation != "in":
            return None
        scene = _Scene(rs, goal)
        if scene.enclosure() is None or scene.target_body is None:
            return None
        parent = rs.object_sites_dict[goal.target].parent_name
        joints = getattr(rs.get_object(parent), "joints", None) or []
        model = rs.sim.model
        if not any(j in model.joint_names and model.jnt_type[model.joint_name2id(j)] == 3
                   for j in joints):
            return None  # no door to swing
        expert = LiberoPickPlaceExpert(self.env, goal=goal, **self._kwargs)
        expert._grasp_candidates(scene)
        return parent if expert.best_room < expert.min_room else None

    def _clear_first(self, rs, goals: list[LiberoGoal]) -> list[LiberoGoal]:
        """``goals`` with a :class:`LiberoClearGoal` before each ``Open`` of a drawer that would
        cover an object a later goal picks (the hand could not come down on it)."""
        if getattr(rs, "sim", None) is None:
            return goals
        out: list[LiberoGoal] = []
        for i, goal in enumerate(goals):
            if isinstance(goal, LiberoJointGoal) and goal.relation == "open":
                part = _JointScene(rs, goal)
                if part.slide and not part.is_knob():
                    for later in goals[i + 1:]:
                        if isinstance(later, LiberoPickPlaceGoal):
                            clear = _clear_goal(rs, part, later, self.clear_margin,
                                                self.clear_reach)
                            if clear is not None:
                                out.append(clear)
            out.append(goal)
        return out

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
        if isinstance(expert.goal, LiberoClearGoal) or getattr(expert.goal, "wide", False):
            # moved and let go (no predicate to hold: the door was open before)
            return expert.phase == "retreat" and expert.released()
        return bool(rs._eval_predicate(expert.goal.predicate)) and expert.released()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        rs = _episode_env(self, tensordict)
        if not self.experts:
            # plan on a scene at rest (objects may still be landing after the reset): what is
            # moved out of the way first depends on where everything lies
            speed = _max_object_speed(rs.sim, rs=rs)
            if speed >= LiberoPickPlaceExpert.settle_speed and (
                    self._waited < LiberoPickPlaceExpert.max_settle_steps):
                self._waited += 1
                return _write_action(tensordict, self.out_keys[0], _hold())
            self.experts = self._make_plan(rs)
        while self._current < len(self.experts) - 1 and self._done(rs, self._current):
            self._current += 1
        return self.experts[self._current](tensordict)


def _clear_goal(rs, part: _JointScene, goal: LiberoPickPlaceGoal, margin: float,
                reach: float = 0.25) -> LiberoClearGoal | None:
    """Where ``goal``'s object goes first when ``part`` opened would come within ``margin`` of
    it (seen from above): the nearest point (2 cm to ``reach`` away; of equal distances, the one
    towards the robot) where the opened part leaves it ``margin`` and nothing else stands within
    1 cm. ``None`` when the opened part leaves it room, or no such point is found."""
    scene = _Scene(rs, goal)
    lo, hi = scene.box(scene.obj_geoms)
    p_lo, p_hi = part.opened_box()

    def near(a_lo, a_hi, b_lo, b_hi, m: float) -> bool:  # the boxes' footprints within m
        return bool(np.all(a_lo[:2] - m < b_hi[:2]) and np.all(b_lo[:2] < a_hi[:2] + m))

    if not near(lo, hi, p_lo, p_hi, margin):
        return None
    # the other objects and fixtures at the object's height (the table under it is none)
    others = [b for g in scene.obstacle_geoms if len(g) for b in part.geom_boxes(g)]
    others = [(b_lo, b_hi) for b_lo, b_hi in others if b_lo[2] < hi[2] and b_hi[2] > lo[2] + 0.005]
    home = scene.base[:2] - scene.obj_pos[:2]
    home = home / max(float(np.linalg.norm(home)), 1e-9)
    angles = np.deg2rad(np.arange(0, 360, 22.5))
    dirs = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], 1)
    dirs = dirs[np.argsort(-(dirs[:, :2] @ home))]  # towards the robot first
    for dist in np.arange(0.02, reach + 0.005, 0.01):
        for d in dirs:
            v = d * dist
            if near(lo + v, hi + v, p_lo, p_hi, margin):
                continue
            if any(near(lo + v, hi + v, b_lo, b_hi, 0.01) for b_lo, b_hi in others):
                continue
            point = scene.obj_pos + v
            return LiberoClearGoal(task=goal.task, obj=goal.obj,
                                   point=(float(point[0]), float(point[1]), float(lo[2])))
    return None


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

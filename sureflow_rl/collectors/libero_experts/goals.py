"""The goals the LIBERO experts script, read from a task's BDDL: ``On`` / ``In``
(:class:`LiberoPickPlaceGoal`) and ``Open`` / ``Close`` / ``TurnOn`` / ``TurnOff``
(:class:`LiberoJointGoal`)."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

logger = logging.getLogger(__name__)

#: BDDL goal predicates this expert scripts.
PICK_PLACE_RELATIONS = ("on", "in")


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
        wide: an ``open`` to the end of the part's open range, pushed (a door swung wide to
            make room at an opening; no BDDL predicate: done once the hand lets go).
    """

    task: str
    relation: str
    target: str
    wide: bool = False

    @property
    def predicate(self) -> list[str]:
        """The predicate as the env evaluates it (``_eval_predicate``)."""
        return [self.relation, self.target]


@dataclass(frozen=True)
class LiberoClearGoal:
    """Not a BDDL goal: move ``obj`` to ``point`` on the surface it stands on, out from under a
    part that is about to open over it (a drawer that would hang over a bowl a later goal picks).

    Attributes:
        task: the task, for error messages.
        obj: the object to move.
        point: ``(x, y, z)``: where its origin goes, ``z`` the surface it is put down on.
    """

    task: str
    obj: str
    point: tuple[float, float, float]
    relation: str = "on"  # put down as for an ``On``
    target: None = None

    @property
    def predicate(self) -> None:
        """None: no predicate of the env says it is done (the expert's release does)."""
        return None


LiberoGoal = LiberoPickPlaceGoal | LiberoJointGoal | LiberoClearGoal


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

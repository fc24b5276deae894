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
  goals that open or turn first, ``Close`` last, an ``Open`` before placing into a closed part,
  an object a drawer would hang over once open moved out of the way first:
  :class:`LiberoClearGoal`).

:func:`make_libero_expert` (``make_expert("libero", ...)``) picks the expert for a task's goal;
a predicate none scripts raises ``ValueError`` naming the task and the predicate
(``docs/libero.md`` lists what is measured).

The expert needs the env itself (not only the tensordict) because the poses it reads are not part
of the observation: build it with the env it acts in, an unbatched env from
:func:`sureflow_rl.envs.libero.make_libero_env` (possibly inside a ``TransformedEnv``). With
``render_images=False`` nothing is rendered and the steps are ~4x faster (success checks, expert
evaluation); for demonstrations keep the default rendered images.

Modules (everything public is importable from this package):

- ``goals``: the goal dataclasses and the BDDL parsing (:func:`parse_libero_goals`).
- ``scene``: simulator access and geometry the experts share (``_Scene``, episode starts,
  rotations, the wrist's yaw and the hand's clearance).
- ``pick_place``: :class:`LiberoPickPlaceExpert` and its :data:`PHASES`.
- ``scripted``: ``_ScriptedExpert``, the base of the joint and push experts, and
  :data:`JOINT_PHASES`.
- ``joint``: :class:`LiberoJointExpert` and the fixture part it moves (``_JointScene``).
- ``push``: :class:`LiberoPushExpert`.
- ``sequential``: :class:`LiberoSequentialExpert` and :func:`make_libero_expert`.
- ``check``: :func:`check_libero_expert` (:class:`ExpertCheck`), the per-suite record of such
  checks across expert versions (:func:`expert_check_file`, :func:`summarize_expert_checks`).
"""

from __future__ import annotations

from sureflow_rl.collectors.libero_experts.check import (
    ExpertCheck,
    check_libero_expert,
    expert_check_file,
    summarize_expert_checks,
)
from sureflow_rl.collectors.libero_experts.goals import (
    JOINT_RELATIONS,
    PICK_PLACE_RELATIONS,
    SUPPORTED_RELATIONS,
    LiberoClearGoal,
    LiberoGoal,
    LiberoJointGoal,
    LiberoPickPlaceGoal,
    libero_pick_place_goal,
    parse_libero_goals,
    parse_pick_place_goal,
    parse_pick_place_goals,
)
from sureflow_rl.collectors.libero_experts.joint import LiberoJointExpert
from sureflow_rl.collectors.libero_experts.pick_place import PHASES, LiberoPickPlaceExpert
from sureflow_rl.collectors.libero_experts.push import LiberoPushExpert
from sureflow_rl.collectors.libero_experts.scripted import JOINT_PHASES
from sureflow_rl.collectors.libero_experts.sequential import (
    LiberoSequentialExpert,
    make_libero_expert,
)

# private names the tests reach through the package
from sureflow_rl.collectors.libero_experts.joint import _JointScene as _JointScene
from sureflow_rl.collectors.libero_experts.scene import _EpisodeStarts as _EpisodeStarts

__all__ = [
    "ExpertCheck",
    "JOINT_PHASES",
    "JOINT_RELATIONS",
    "PHASES",
    "PICK_PLACE_RELATIONS",
    "SUPPORTED_RELATIONS",
    "LiberoClearGoal",
    "LiberoGoal",
    "LiberoJointExpert",
    "LiberoJointGoal",
    "LiberoPickPlaceExpert",
    "LiberoPickPlaceGoal",
    "LiberoPushExpert",
    "LiberoSequentialExpert",
    "libero_pick_place_goal",
    "check_libero_expert",
    "expert_check_file",
    "make_libero_expert",
    "parse_libero_goals",
    "parse_pick_place_goal",
    "parse_pick_place_goals",
    "summarize_expert_checks",
]

"""What a perfect evaluator answers to a completion check (is the task done in the state shown, and if not, where),
and to the precondition question of every step (has an earlier stage's result come undone).

Privileged, like ``signals``: it judges the task file's own success predicates on the state the check shows (the
twin's state after re-registration, which is what the rendered views of that check draw), and names the stage whose
work is undone from the task's stage list. Only the oracle evaluator uses it; a VLM answers from the views.

The unfinished stage, for the first success predicate that fails: the stages that handle a body that predicate
names (as their object or target); of those, the last one. When its object is still in the gripper, the work of that
stage goes on (place it, pour it); when it is not (released off target, knocked off, dropped), the stage that grasps
that object comes first, so the answer is the first stage with that object.

An earlier stage's result no longer holds (``lost_precondition``) when the current stage carries an object that is
not in the gripper (dropped: its grasp stage comes again), or, with the gripper empty, when a success predicate
about objects only earlier stages moved fails (a placed object knocked off: the grasp stage of such an object).
Predicates that name an object this stage or a later one moves are not asked: their work is not done yet.
"""

from __future__ import annotations

import numpy as np

from shared import tasks
from shared.messages import Completion, SceneSpec, TwinState
from shared.tasks.success import Observed, Predicate


def judge_completion(task: tasks.TaskSpec, scene: SceneSpec, state: TwinState) -> Completion:
    """The completion answer for ``state``: complete when every success predicate holds, else the unfinished stage."""
    poses = {b.name: (np.array(b.position), np.array(b.orientation)) for b in state.bodies}
    particles = np.array(state.particles) if state.particles else None
    world = Observed(task, scene, poses, state.attached, particles)
    for rule in task.success:
        ok, detail = rule.judge(world)
        if not ok:
            return Completion(
                complete=False, unfinished_stage=unfinished_stage(task, rule, state), reason=detail[:1000]
            )
    return Completion(complete=True)


def unfinished_stage(task: tasks.TaskSpec, rule: Predicate, state: TwinState) -> int:
    """The stage to go on in when ``rule`` fails (module docstring); the last stage when no stage names its bodies."""
    bodies = {name for _, name in rule.references()}
    handling = [i for i, stage in enumerate(task.stages) if {stage.object, stage.target} & bodies]
    if not handling:
        return len(task.stages) - 1
    last = handling[-1]
    body = task.stages[last].object
    if state.attached == body or task.stages[last].kind == "pull":
        return last  # still held (or a link, never held apart from its pull): its stage's work goes on
    return next(i for i, stage in enumerate(task.stages) if stage.object == body)


CARRYING = ("place", "place_into", "navigate", "carry", "pour")  # stage kinds whose object is in the gripper


def lost_precondition(task: tasks.TaskSpec, stage: int, scene: SceneSpec, state: TwinState) -> int | None:
    """The earliest earlier stage whose result the state shows undone (module docstring), or None."""
    if stage == 0:
        return None
    spec = task.stages[stage]
    if spec.kind in CARRYING and state.attached != spec.object:
        return _grasp_of(task, spec.object, stage)
    if state.attached is not None:
        return None  # holding something: no other grasp can come first
    earlier = {s.object for s in task.stages[:stage]}
    later = {s.object for s in task.stages[stage:]}
    poses = {b.name: (np.array(b.position), np.array(b.orientation)) for b in state.bodies}
    particles = np.array(state.particles) if state.particles else None
    world = Observed(task, scene, poses, state.attached, particles)
    for rule in task.success:
        bodies = {name for _, name in rule.references()}
        if not bodies & earlier or bodies & later:
            continue
        ok, _ = rule.judge(world)
        if not ok:
            grasps = [g for name in bodies if (g := _grasp_of(task, name, stage)) is not None]
            return min(grasps, default=None)
    return None


def _grasp_of(task: tasks.TaskSpec, body: str, before: int) -> int | None:
    """The stage before ``before`` that grasps ``body`` (its first grasp stage, when that comes earlier)."""
    grasp = task.grasp_stage(body)
    return grasp if grasp is not None and grasp < before else None

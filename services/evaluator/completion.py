"""What a perfect evaluator answers to a completion check: is the task done in the state shown, and if not, where.

Privileged, like ``signals``: it judges the task file's own success predicates on the state the check shows (the
twin's state after re-registration, which is what the rendered views of that check draw), and names the stage whose
work is undone from the task's stage list. Only the oracle evaluator uses it; a VLM answers from the views.

The unfinished stage, for the first success predicate that fails: the stages that handle a body that predicate
names (as their object or target); of those, the last one. When its object is still in the gripper, the work of that
stage goes on (place it, pour it); when it is not (released off target, knocked off, dropped), the stage that grasps
that object comes first, so the answer is the first stage with that object.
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

"""Scripted reference solutions: proof that every task is solvable in the twin.

A reference solution drives a ``DigitalTwin`` only through its public operations, exactly as the control loop does:
``filter`` a single proposal (a translational TCP target; the twin interpolates it and applies the stage's
orientation target: a grasp's alignment, or the held object's relation, which the script states as the task file's
truth, ``shared.tasks.true_relation``, where the loop has the evaluators judge it), ``validate`` the whole segment it kept with a gripper command, repeat. The targets come from the
stage goals (``shared.tasks.stage_goal``) plus a generic approach: rise to a height that clears the scene, travel
above the goal, descend, act. Navigation follows the route's via points one at a time, turning in place at each
where the stage asks the held object along the corridor; pulling draws the handle along
its joint; pouring tilts in place. Nothing teleports and nothing bypasses the filter or the gate: a script step the
filter cuts short or the gate rejects fails the run (after a few detours: a higher pass, a split move).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.twin.twin import DigitalTwin
from shared import tasks
from shared.errors import StateError
from shared.messages import (
    FilterRequest,
    Gripper,
    OrientationRelation,
    Proposal,
    ValidateReply,
    ValidateRequest,
)
from shared.sim import cell, ur5e
from shared.sim.shapes import half_height

CLEARANCE = 0.035  # metres between whatever hangs below the TCP and the top of the scene while travelling
HOVER = 0.06  # metres above a goal from which the last straight move down starts
MAX_MOVES = 60


class ScriptFailure(Exception):
    pass


@dataclass
class ReferenceRun:
    task: str
    seed: int
    success: bool
    detail: str
    moves: int = 0
    log: list[str] = field(default_factory=list)


class ReferenceSolver:
    """Runs one task's reference solution on a twin that was just reset."""

    def __init__(self, twin: DigitalTwin) -> None:
        if twin.task is None or twin.scene is None:
            raise StateError("a reference solution runs on a twin that was just reset (it holds no scene)")
        self.twin = twin
        self.task = twin.task
        self.scene = twin.scene
        self.moves = 0
        self.log: list[str] = []
        self.replies: list[ValidateReply] = []  # every validation, in order: the grants a robot would execute

    # ----------------------------------------------------------------------------------------- primitives
    def tcp(self) -> np.ndarray:
        return np.array(self.twin.snapshot().tcp.position)

    def move(self, stage: int, target: np.ndarray, gripper: Gripper = "none") -> ValidateReply:
        """Filter one proposal toward ``target`` and validate the whole segment (a prefix is not enough)."""
        if self.moves >= MAX_MOVES:
            raise ScriptFailure(f"more than {MAX_MOVES} moves")
        here = self.tcp()
        if float(np.linalg.norm(np.asarray(target) - here)) < 1e-4 and gripper == "none":
            target = here + np.array([0.0, 0.0, 1e-3])  # a move of nothing: still one waypoint
        reply = self.twin.filter(
            FilterRequest(
                episode_id=self.twin.episode_id,
                version=self.twin.version,
                stage=stage,
                proposals=[Proposal(id=1, target=tuple(float(v) for v in target))],
                relation=self.relation(stage),
            )
        )
        outcome = reply.outcomes[0]
        if outcome.status != "ok" or outcome.segment is None:
            raise ScriptFailure(f"stage {stage}: filter kept {outcome.reason} toward {np.round(target, 3)}")
        validated = self.twin.validate(
            ValidateRequest(
                episode_id=self.twin.episode_id,
                version=self.twin.version,
                segment=outcome.segment,
                gripper=gripper,
            )
        )
        self.moves += 1
        self.replies.append(validated)
        self.log.append(f"stage {stage} -> {np.round(target, 3).tolist()} {gripper}: {validated.reason}")
        if not validated.ok:
            raise ScriptFailure(f"stage {stage}: validation rejected: {validated.reason}")
        return validated

    def relation(self, stage: int) -> OrientationRelation | None:
        """The stage's orientation relation as it truly is now (the script's privilege; the loop's evaluators judge
        it from the views)."""
        return tasks.true_relation(self.task, stage, self.scene, self.twin.snapshot())

    def travel(self, stage: int, target: np.ndarray, gripper: Gripper = "none") -> ValidateReply:
        """``move``, or on failure the same via its midpoint (two shorter segments)."""
        try:
            return self.move(stage, target, gripper)
        except ScriptFailure:
            middle = (self.tcp() + np.asarray(target)) / 2
            self.move(stage, middle)
            return self.move(stage, target, gripper)

    def safe_height(self, stage: int) -> float:
        """A TCP height from which travelling horizontally clears every body, with what the gripper holds."""
        state = self.twin.snapshot()
        held = state.attached
        top = cell.TABLE_HEIGHT
        for body in self.scene.bodies:
            if body.name in ("table", "pedestal") or body.name == held:
                continue
            position, _ = tasks.body_pose(self.scene, state, body.name)
            top = max(top, float(position[2]) + half_height(body))
        hang = ur5e.FINGERTIP_BELOW_TCP
        if held is not None:
            spec = tasks.body_spec(self.scene, held)
            position, _ = tasks.body_pose(self.scene, state, held)
            hang = max(hang, float(state.tcp.position[2] - (position[2] - half_height(spec))))
        return top + hang + CLEARANCE

    def rise(self, stage: int, height: float) -> None:
        here = self.tcp()
        if here[2] < height - 0.005:
            self.move(stage, np.array([here[0], here[1], height]))

    def approach(self, stage: int, goal: np.ndarray, gripper: Gripper) -> ValidateReply:
        """Rise, travel above ``goal``, descend onto it and act."""
        safe = max(self.safe_height(stage), goal[2] + HOVER)
        self.rise(stage, safe)
        self.travel(stage, np.array([goal[0], goal[1], safe]))
        above = goal + np.array([0.0, 0.0, HOVER])
        if self.tcp()[2] > above[2] + 0.005:
            self.move(stage, above)
        return self.move(stage, goal, gripper)

    # --------------------------------------------------------------------------------------------- stages
    def run(self) -> None:
        for index, stage in enumerate(self.task.stages):
            getattr(self, f"_{stage.kind}")(index, stage)

    def _grasp(self, index: int, stage: tasks.StageSpec) -> None:
        goal = self.twin.stage_goal(index)
        reply = self.approach(index, goal.tcp_position, "close")
        if reply.grasped != stage.object:
            raise ScriptFailure(f"stage {index}: closing caught {reply.grasped!r}, not {stage.object}")

    def _place(self, index: int, stage: tasks.StageSpec) -> None:
        goal = self.twin.stage_goal(index)
        # The orientation target is reached on the way up; the goal is recomputed from where the body is then.
        safe = max(self.safe_height(index), goal.tcp_position[2] + HOVER)
        self.rise(index, safe)
        goal = self.twin.stage_goal(index)
        reply = self.approach(index, goal.tcp_position, "open")
        if reply.released != stage.object:
            raise ScriptFailure(f"stage {index}: opening released {reply.released!r}, not {stage.object}")

    _place_into = _place

    def _pull(self, index: int, stage: tasks.StageSpec) -> None:
        goal = self.twin.stage_goal(index)
        reply = self.move(index, goal.tcp_position, "open")
        if reply.released != stage.object:
            raise ScriptFailure(f"stage {index}: opening released {reply.released!r}, not {stage.object}")
        # Back off upward so the next stage starts clear of the handle.
        self.move(index, self.tcp() + np.array([0.0, 0.0, 0.06]))

    def _navigate(self, index: int, stage: tasks.StageSpec) -> None:
        # Lift just off the floor, then from via point to via point; release at the last one.
        goal = self.twin.stage_goal(index)
        lift = goal.tcp_position[2] - self.tcp()[2]
        if lift > 0:
            self.move(index, self.tcp() + np.array([0.0, 0.0, lift]))
        for _ in range(len(stage.route) + 2):
            goal = self.twin.stage_goal(index)
            if stage.relation is not None:
                # Turn to the new leg where the corridors meet (a move of nothing), not on the way into the next
                # corridor: a narrow passage takes the turtle only once it is turned.
                self.move(index, self.tcp())
            reply = self.travel(index, goal.tcp_position, goal.gripper)
            if reply.released == stage.object:
                return
        raise ScriptFailure(f"stage {index}: the route did not end in a release")

    def _carry(self, index: int, stage: tasks.StageSpec) -> None:
        goal = self.twin.stage_goal(index)
        safe = max(self.safe_height(index), goal.tcp_position[2])
        self.rise(index, safe)
        goal = self.twin.stage_goal(index)
        self.travel(index, np.array([goal.tcp_position[0], goal.tcp_position[1], safe]))
        self.move(index, self.twin.stage_goal(index).tcp_position)

    def _pour(self, index: int, stage: tasks.StageSpec) -> None:
        goal = self.twin.stage_goal(index)
        self.move(index, goal.tcp_position)


def solve(twin: DigitalTwin, task: str, seed: int, episode_id: str = "reference") -> ReferenceRun:
    """Reset ``task`` with ``seed`` on ``twin`` and run its reference solution; success is the task's predicate."""
    twin.reset(episode_id, task, seed)
    solver = ReferenceSolver(twin)
    try:
        solver.run()
    except ScriptFailure as failure:
        ok, detail = twin.task_outcome()
        return ReferenceRun(
            task, seed, False, f"script failed: {failure}; {detail}", solver.moves, solver.log
        )
    ok, detail = twin.task_outcome()
    return ReferenceRun(task, seed, ok, detail, solver.moves, solver.log)

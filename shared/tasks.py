"""Task definitions: scene files in ``configs/tasks/<name>.toml``, seeded resets, semantic stages, success predicates.

A task file declares its objects (primitive geometry, mass, friction, colour, reset ranges), its instruction, its
semantic stages (what each stage must achieve, which body is the intended contact, which orientation relation is
active) and the success predicate judged on a world state. The twin, the oracle evaluator, the control loop and the
simulated world all read the same file through this module.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from shared.config import PROJECT_ROOT, ConfigModel, read_toml, validate
from shared.errors import ConfigError, KinematicsError, TaskError
from shared.geometry import (
    invert,
    matrix_pose,
    pose_matrix,
    quat_from_yaw,
    quat_multiply,
    rigid_transfer,
    wrap_angle,
    yaw_of,
)
from shared.messages import BodySpec, Gripper, Pose, SceneSpec, StageInfo, TaskContext, TwinState
from shared.sim import cell, ur5e
from shared.sim.shapes import footprint_radius, half_height, signed_distance

TASKS_DIR = PROJECT_ROOT / "configs" / "tasks"
# A closing jaw catches a graspable body whose surface is this close to the TCP (or that surrounds it).
GRASP_REACH = 0.008
PLACE_CLEARANCE = 0.006  # a placed body is released this far above its support


class ObjectSpec(ConfigModel):
    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    label: str
    shape: Literal["box", "cylinder", "sphere"]
    size: list[float]
    color: tuple[float, float, float, float]
    mass: float = Field(0.1, ge=0)
    friction: float = Field(0.8, gt=0)
    graspable: bool = False
    x: tuple[float, float]
    y: tuple[float, float]
    yaw_deg: tuple[float, float] = (0.0, 0.0)

    def body(self, position: tuple[float, float, float], yaw: float) -> BodySpec:
        return BodySpec(
            name=self.name,
            shape=self.shape,
            size=self.size,
            color=self.color,
            mass=self.mass,
            friction=self.friction,
            graspable=self.graspable,
            label=self.label,
            pose=Pose(position=position, orientation=tuple(quat_from_yaw(yaw))),
        )


class StageSpec(ConfigModel):
    name: str
    description: str
    kind: Literal["grasp", "place"]
    object: str  # the body grasped (grasp) or carried (place)
    target: str | None = None  # place: the body the object goes onto
    orientation: Literal["none", "grasp_align", "match_yaw"] = "none"
    approach_height: float = Field(0.04, ge=0, description="stay this high above the goal until close to it")

    @model_validator(mode="after")
    def _target_for_place(self) -> StageSpec:
        if self.kind == "place" and not self.target:
            raise ValueError("a place stage needs a target")
        return self


class SuccessSpec(ConfigModel):
    kind: Literal["stacked"]
    top: str
    bottom: str
    xy_tolerance: float = Field(0.02, gt=0)
    yaw_tolerance_deg: float = Field(10.0, gt=0)


class RobotResetSpec(ConfigModel):
    home_jitter: float = Field(0.03, ge=0, description="random offset of the start TCP in x and y, metres")


class TaskSpec(ConfigModel):
    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    instruction: str
    max_steps: int = Field(40, ge=1)
    robot: RobotResetSpec = Field(default_factory=RobotResetSpec)
    objects: list[ObjectSpec] = Field(min_length=1)
    stages: list[StageSpec] = Field(min_length=1)
    success: SuccessSpec

    @model_validator(mode="after")
    def _references(self) -> TaskSpec:
        names = {o.name for o in self.objects}
        for i, stage in enumerate(self.stages):
            for field in ("object", "target"):
                ref = getattr(stage, field)
                if ref is not None and ref not in names:
                    raise ValueError(f"stages.{i}.{field}: no object named {ref!r}")
        for field in ("top", "bottom"):
            if getattr(self.success, field) not in names:
                raise ValueError(f"success.{field}: no object named {getattr(self.success, field)!r}")
        return self

    # ---------------------------------------------------------------------------------------------- reset
    def reset(self, seed: int) -> SceneSpec:
        """Seeded initial scene: objects sampled in their ranges without overlap, the robot near home."""
        rng = np.random.default_rng(seed)
        placed: list[tuple[float, float, float]] = []
        bodies = cell.fixtures()
        table_top = cell.TABLE_HEIGHT
        for obj in self.objects:
            probe = obj.body((0.0, 0.0, 0.0), 0.0)
            radius = footprint_radius(probe)
            for _ in range(200):
                x = float(rng.uniform(*obj.x))
                y = float(rng.uniform(*obj.y))
                if all(math.hypot(x - px, y - py) > radius + pr + 0.02 for px, py, pr in placed):
                    break
            else:
                raise TaskError(
                    f"task {self.name}: cannot place {obj.name} without overlap in its reset range"
                )
            yaw = math.radians(float(rng.uniform(*obj.yaw_deg)))
            placed.append((x, y, radius))
            bodies.append(obj.body((x, y, table_top + half_height(probe) + 1e-4), yaw))
        jitter = self.robot.home_jitter
        home = np.array(cell.HOME_TCP) + np.array(
            [rng.uniform(-jitter, jitter), rng.uniform(-jitter, jitter), 0.0]
        )
        return SceneSpec(
            task=self.name, seed=seed, bodies=bodies, robot_joints=[float(v) for v in home_joints(home)]
        )

    def context(self, stage_index: int) -> TaskContext:
        stage = self.stages[stage_index]
        return TaskContext(
            task=self.name,
            instruction=self.instruction,
            stage=StageInfo(
                index=stage_index, count=len(self.stages), name=stage.name, description=stage.description
            ),
        )


def home_joints(tcp_position: np.ndarray) -> np.ndarray:
    kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    q = kin.ik(np.asarray(tcp_position), np.array(cell.TOOL_DOWN), np.array(cell.HOME_REFERENCE))
    if q is None:
        raise KinematicsError(f"home TCP {tcp_position} is out of reach")
    return q


@functools.cache
def _load(path: Path) -> TaskSpec:
    return validate(TaskSpec, read_toml(path), str(path))


def task_names(directory: Path = TASKS_DIR) -> list[str]:
    return sorted(p.stem for p in directory.glob("*.toml"))


def load_task(name: str, directory: Path = TASKS_DIR) -> TaskSpec:
    path = directory / f"{name}.toml"
    if not path.exists():
        known = ", ".join(task_names(directory)) or "none"
        raise TaskError(f"unknown task {name!r} (known: {known})")
    try:
        task = _load(path)
    except ConfigError as exc:
        raise TaskError(str(exc)) from None
    if task.name != name:
        raise TaskError(f"{path}: name {task.name!r} does not match the file name")
    return task


# ------------------------------------------------------------------------------------------------ goals
@dataclass(frozen=True)
class StageGoal:
    """Where a stage wants the TCP, and what the gripper does there. Computed from the current state."""

    tcp_position: np.ndarray
    tcp_orientation: (
        np.ndarray | None
    )  # the stage's orientation target for the TCP, None: keep the current one
    gripper: Gripper
    target: str  # the body intended contact is allowed with
    held: str | None  # the body that must stay in the gripper during the stage
    approach_height: float
    object_position: np.ndarray | None = None  # place: where the carried body should end up
    object_orientation: np.ndarray | None = None


def _body_spec(scene: SceneSpec, name: str) -> BodySpec:
    for body in scene.bodies:
        if body.name == name:
            return body
    raise TaskError(f"scene has no body {name!r}")


def _symmetric_yaw(spec: BodySpec, desired: float, current: float) -> float:
    """The yaw equivalent to ``desired`` under the body's symmetry that is nearest ``current``."""
    period = math.pi / 2 if spec.shape == "box" and abs(spec.size[0] - spec.size[1]) < 1e-6 else math.pi
    k = round((current - desired) / period)
    return desired + k * period


def grasp_orientation(spec: BodySpec, orientation: np.ndarray, current_tcp: np.ndarray) -> np.ndarray | None:
    """Top-down TCP orientation with the jaw closing across the body's short horizontal side."""
    if spec.shape != "box":
        return None
    yaw = yaw_of(orientation)
    if spec.size[1] > spec.size[0]:
        yaw += math.pi / 2
    current = yaw_of(current_tcp)
    yaw = yaw + math.pi * round(wrap_angle(current - yaw) / math.pi)
    return quat_multiply(quat_from_yaw(yaw), np.array(cell.TOOL_DOWN))


def stage_goal(task: TaskSpec, stage_index: int, scene: SceneSpec, state: TwinState) -> StageGoal:
    stage = task.stages[stage_index]
    obj = state.body(stage.object)
    spec = _body_spec(scene, stage.object)
    obj_position = np.array(obj.position)
    obj_orientation = np.array(obj.orientation)
    tcp_orientation = np.array(state.tcp.orientation)
    if stage.kind == "grasp":
        # Fingertips stop 15 mm below the TCP: keep them 3 mm above the table, grip as low as that allows.
        z = max(obj_position[2], cell.TABLE_HEIGHT + ur5e.FINGERTIP_BELOW_TCP + 0.003)
        orientation = (
            grasp_orientation(spec, obj_orientation, tcp_orientation)
            if stage.orientation == "grasp_align"
            else None
        )
        return StageGoal(
            tcp_position=np.array([obj_position[0], obj_position[1], z]),
            tcp_orientation=orientation,
            gripper="close",
            target=stage.object,
            held=None,
            approach_height=stage.approach_height,
        )
    assert stage.target is not None
    support = state.body(stage.target)
    support_spec = _body_spec(scene, stage.target)
    goal_position = np.array(support.position) + np.array(
        [0.0, 0.0, half_height(support_spec) + half_height(spec) + PLACE_CLEARANCE]
    )
    if stage.orientation == "match_yaw":
        desired = _symmetric_yaw(spec, yaw_of(support.orientation), yaw_of(obj_orientation))
        goal_orientation = quat_from_yaw(desired)
    else:
        goal_orientation = obj_orientation
    if state.grasp is None or state.attached != stage.object:
        # Not holding the object (a grasp that did not happen): aim the TCP where the object should go.
        return StageGoal(
            goal_position,
            None,
            "open",
            stage.target,
            stage.object,
            stage.approach_height,
            goal_position,
            goal_orientation,
        )
    object_in_tcp = pose_matrix(state.grasp.position, state.grasp.orientation)
    tcp_target_orientation = (
        rigid_transfer(goal_orientation, np.array(state.grasp.orientation))
        if stage.orientation != "none"
        else tcp_orientation
    )
    if stage.orientation == "none":
        # Keep the TCP orientation: the object keeps its orientation relative to the world as grasped.
        world_object = pose_matrix(
            goal_position, matrix_pose(pose_matrix((0, 0, 0), tcp_orientation) @ object_in_tcp)[1]
        )
    else:
        world_object = pose_matrix(goal_position, goal_orientation)
    world_tcp = world_object @ invert(object_in_tcp)
    tcp_position, _ = matrix_pose(world_tcp)
    return StageGoal(
        tcp_position=tcp_position,
        tcp_orientation=None if stage.orientation == "none" else tcp_target_orientation,
        gripper="open",
        target=stage.target,
        held=stage.object,
        approach_height=stage.approach_height,
        object_position=goal_position,
        object_orientation=goal_orientation,
    )


# ---------------------------------------------------------------------------------------------- success
def succeeded(
    task: TaskSpec, scene: SceneSpec, poses: dict[str, tuple[np.ndarray, np.ndarray]], attached: str | None
) -> tuple[bool, str]:
    """The task's success predicate on a world state (body poses and what the gripper holds)."""
    rule = task.success
    top_position, top_orientation = poses[rule.top]
    bottom_position, bottom_orientation = poses[rule.bottom]
    top_spec, bottom_spec = _body_spec(scene, rule.top), _body_spec(scene, rule.bottom)
    offset = float(np.hypot(*(top_position[:2] - bottom_position[:2])))
    desired = _symmetric_yaw(top_spec, yaw_of(bottom_orientation), yaw_of(top_orientation))
    yaw_error = abs(math.degrees(wrap_angle(yaw_of(top_orientation) - desired)))
    expected_z = bottom_position[2] + half_height(bottom_spec) + half_height(top_spec)
    resting = abs(top_position[2] - expected_z) < 0.012
    ok = attached is None and resting and offset <= rule.xy_tolerance and yaw_error <= rule.yaw_tolerance_deg
    detail = (
        f"offset {offset * 1000:.1f} mm (<= {rule.xy_tolerance * 1000:.0f}), yaw error {yaw_error:.1f} deg "
        f"(<= {rule.yaw_tolerance_deg:.0f}), {'resting on' if resting else 'not resting on'} {rule.bottom}"
        f"{', still held' if attached else ''}"
    )
    return ok, detail


# --------------------------------------------------------------------------------------- stage semantics
GRASP_MARGIN = 0.004  # metres inside the jaw's reach before a careful evaluator calls "close"
RELEASE_DROP = 0.03  # metres above its goal a carried body may be released from (it drops onto its support)


@dataclass(frozen=True)
class PredictedSignals:
    gripper: Gripper
    stage_transition: bool
    task_complete: bool


def predict_signals(
    task: TaskSpec,
    stage_index: int,
    scene: SceneSpec,
    state: TwinState,
    goal: StageGoal,
    end_position: np.ndarray,
    end_orientation: np.ndarray,
) -> PredictedSignals:
    """The signals that are right if the TCP ends at this pose: what a perfect evaluator would answer.

    Grasp stages close when the object is clearly between the fingers (a margin inside the jaw's reach), and first
    reopen a jaw that closed on nothing; place stages open when the carried body would be released where the task
    counts as done (a short drop onto the support is fine). The last stage's transition is the completion signal.
    """
    spec = task.stages[stage_index]
    last = stage_index == len(task.stages) - 1
    done = PredictedSignals(gripper="none", stage_transition=not last, task_complete=last)
    if spec.kind == "grasp":
        if state.attached is None and state.gripper_closed:
            return PredictedSignals(gripper="open", stage_transition=False, task_complete=False)
        body = state.body(spec.object)
        distance = signed_distance(
            _body_spec(scene, spec.object), np.array(body.position), np.array(body.orientation), end_position
        )
        if state.attached is None and distance <= GRASP_REACH - GRASP_MARGIN:
            return PredictedSignals("close", done.stage_transition, done.task_complete)
    elif state.attached == spec.object and goal.object_position is not None and state.grasp is not None:
        world_tcp = pose_matrix(end_position, end_orientation)
        object_at = (world_tcp @ pose_matrix(state.grasp.position, state.grasp.orientation))[:3, 3]
        offset = object_at - goal.object_position
        tolerance = task.success.xy_tolerance * 0.75  # release only where the task would count as done
        if float(np.linalg.norm(offset[:2])) <= tolerance and -0.01 <= float(offset[2]) <= RELEASE_DROP:
            return PredictedSignals("open", done.stage_transition, done.task_complete)
    return PredictedSignals(gripper="none", stage_transition=False, task_complete=False)

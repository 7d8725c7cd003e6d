"""Stage goals: where the current stage wants the TCP (and the held object), computed from the current state.

Used by the twin (the stage's orientation target and intended contact) and by the oracle evaluator (privileged
knowledge of what the stage must achieve). Orientation targets of a held object become TCP targets by the rigid
transfer of paper Eq. 4, W_R_E* = W_R_O* · O_R_E.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.errors import StateError, TaskError
from shared.geometry import (
    invert,
    matrix_pose,
    pose_matrix,
    quat_from_axis_angle,
    quat_from_yaw,
    quat_multiply,
    quat_to_matrix,
    rigid_transfer,
    wrap_angle,
    yaw_of,
)
from shared.messages import BodySpec, Gripper, SceneSpec, TwinState
from shared.sim import cell
from shared.sim.shapes import half_height
from shared.tasks.objects import GRIP_ABOVE_BOTTOM, BoardObject, DrawerObject
from shared.tasks.poses import body_pose, body_spec, joint_position, nearest_equivalent_yaw, yaw_period
from shared.tasks.spec import TaskSpec
from shared.tasks.stages import StageSpec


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
    object_position: np.ndarray | None = None  # where the carried body should end up
    object_orientation: np.ndarray | None = None
    max_lift: float | None = None  # the held body may not rise more than this above its resting height
    rest_height: float | None = None  # the held body's resting centre height on the table

    def resting_height(self) -> float:
        """The held body's resting centre height (set wherever a stage limits the lift)."""
        if self.rest_height is None:
            raise TaskError(f"the goal of a stage that holds {self.held} has no resting height")
        return self.rest_height

    # Where the stage finally wants the TCP when ``tcp_position`` is an intermediate via point (a route's next
    # vertex): what a cost to go around the obstacles measures toward. None: ``tcp_position`` is final.
    destination: np.ndarray | None = None

    @property
    def final_tcp(self) -> np.ndarray:
        return self.tcp_position if self.destination is None else self.destination


def grasp_axis(task: TaskSpec, spec: BodySpec) -> float | None:
    """The jaw's closing direction in the object's frame (radians from its x axis); None: any."""
    obj = task.object(spec.name)
    if obj is not None and obj.grasp_axis_deg is not None:
        return math.radians(obj.grasp_axis_deg)
    if isinstance(task.link_owner(spec.name), DrawerObject):
        return math.pi / 2  # a drawer's knob: the jaw closes along the front panel, not into it
    if spec.shape in ("box", "mesh") or (spec.shape == "compound" and spec.envelope == "box"):
        return (
            0.0 if spec.size[1] > spec.size[0] else math.pi / 2
        )  # across the short side (of the bounding box)
    return None


def grasp_orientation(
    spec: BodySpec, orientation: np.ndarray, current_tcp: np.ndarray, axis: float | None = None
) -> np.ndarray | None:
    """Top-down TCP orientation with the jaw closing along ``axis`` (object frame; default: the short side).

    With the tool pointing down the jaw closes along the TCP's y axis, which points at world yaw (TCP yaw - 90°);
    of the two jaw directions (the jaw is symmetric) the one nearest the current TCP yaw is taken.
    """
    if axis is None:
        if spec.shape != "box":
            return None
        axis = 0.0 if spec.size[1] > spec.size[0] else math.pi / 2
    yaw = yaw_of(orientation) + axis + math.pi / 2
    current = yaw_of(current_tcp)
    yaw = yaw + math.pi * round(wrap_angle(current - yaw) / math.pi)
    return quat_multiply(quat_from_yaw(yaw), np.array(cell.TOOL_DOWN))


def support_top(scene: SceneSpec, state: TwinState, name: str) -> float:
    if name == "table":
        return cell.TABLE_HEIGHT
    position, _ = body_pose(scene, state, name)
    return float(position[2] + half_height(body_spec(scene, name)))


def _carried_tcp(
    state: TwinState, goal_position: np.ndarray, goal_orientation: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray | None]:
    """The TCP pose that puts the held object at the goal (rigid transfer, paper Eq. 4), and its orientation target.

    Without a goal orientation the TCP keeps its orientation: the object keeps its orientation as grasped.
    """
    grasp = state.grasp
    if grasp is None:  # callers pass only a state that holds the object
        raise StateError("a carried goal needs the object's pose in the gripper (the state holds nothing)")
    object_in_tcp = pose_matrix(grasp.position, grasp.orientation)
    tcp_orientation = np.array(state.tcp.orientation)
    if goal_orientation is None:
        object_orientation = matrix_pose(pose_matrix((0, 0, 0), tcp_orientation) @ object_in_tcp)[1]
        world_object = pose_matrix(goal_position, object_orientation)
        target = None
    else:
        world_object = pose_matrix(goal_position, goal_orientation)
        target = rigid_transfer(goal_orientation, np.array(grasp.orientation))
    tcp_position, _ = matrix_pose(world_object @ invert(object_in_tcp))
    return tcp_position, target


def stage_goal(task: TaskSpec, stage_index: int, scene: SceneSpec, state: TwinState) -> StageGoal:
    stage = task.stages[stage_index]
    spec = body_spec(scene, stage.object)
    obj_position, obj_orientation = body_pose(scene, state, stage.object)
    tcp_orientation = np.array(state.tcp.orientation)
    holding = state.grasp is not None and state.attached == stage.object
    if stage.kind == "grasp":
        point = pose_matrix(obj_position, obj_orientation) @ np.array([*_grasp_point(task, spec), 1.0])
        bottom = obj_position[2] - half_height(spec)
        z = max(float(point[2]), bottom + GRIP_ABOVE_BOTTOM)
        orientation = (
            grasp_orientation(spec, obj_orientation, tcp_orientation, grasp_axis(task, spec))
            if stage.orientation == "grasp_align"
            else None
        )
        return StageGoal(
            tcp_position=np.array([point[0], point[1], z]),
            tcp_orientation=orientation,
            gripper="close",
            target=stage.contact,
            held=None,
            approach_height=stage.approach_height,
        )
    if stage.kind == "pull":
        return _pull_goal(task, stage, scene, state, spec, holding)
    goal_position, goal_orientation, gripper = _object_goal(task, stage, scene, state, spec)
    rest = cell.TABLE_HEIGHT + half_height(spec)
    end = _route_end(stage, scene, state, spec) if stage.kind == "navigate" else None
    if not holding:
        # Not holding the object (a grasp that did not happen): aim the TCP where the object should go.
        return StageGoal(
            goal_position,
            None,
            gripper,
            stage.contact,
            stage.object,
            stage.approach_height,
            goal_position,
            goal_orientation,
            stage.max_lift,
            rest,
            end,
        )
    tcp_position, tcp_target = _carried_tcp(state, goal_position, goal_orientation)
    return StageGoal(
        tcp_position=tcp_position,
        tcp_orientation=tcp_target,
        gripper=gripper,
        target=stage.contact,
        held=stage.object,
        approach_height=stage.approach_height,
        object_position=goal_position,
        object_orientation=goal_orientation,
        max_lift=stage.max_lift,
        rest_height=rest,
        destination=None if end is None else _carried_tcp(state, end, None)[0],
    )


def _grasp_point(task: TaskSpec, spec: BodySpec) -> tuple[float, float, float]:
    obj = task.object(spec.name)
    if obj is not None:
        return obj.grasp_point
    owner = task.link_owner(spec.name)
    if isinstance(owner, DrawerObject):
        return tuple(float(v) for v in owner.geometry.knob_position())  # type: ignore[return-value]
    return (0.0, 0.0, 0.0)


def _object_goal(
    task: TaskSpec, stage: StageSpec, scene: SceneSpec, state: TwinState, spec: BodySpec
) -> tuple[np.ndarray, np.ndarray | None, Gripper]:
    """Where (and how turned) the carried object should end up in this stage, and the gripper command there."""
    target = stage.required_target()
    obj_position, obj_orientation = body_pose(scene, state, stage.object)
    ref_position, ref_orientation = body_pose(scene, state, target)
    period = yaw_period(task, spec)
    if stage.kind in ("place", "place_into"):
        ref = pose_matrix(ref_position, ref_orientation)
        offset = stage.offset
        if stage.kind == "place_into" and stage.slot is not None:
            board = task.object(target)
            if not isinstance(board, BoardObject):  # validation requires a board
                raise TaskError(f"stage {stage.name}: {target!r} has no slots")
            slot = board.slot(stage.slot)
            offset = (slot.x, slot.y)
        point = ref @ np.array([offset[0], offset[1], 0.0, 1.0])
        if stage.kind == "place":
            base = support_top(scene, state, stage.support or target)
        else:  # over the rim of the container (or the board's top)
            base = support_top(scene, state, target)
        goal = np.array([point[0], point[1], base + half_height(spec) + stage.clearance])
        orientation = None
        if stage.orientation == "match_yaw":
            desired = yaw_of(ref_orientation) + math.radians(stage.yaw_offset_deg)
            orientation = quat_from_yaw(nearest_equivalent_yaw(desired, yaw_of(obj_orientation), period))
        return goal, orientation, "open"
    if stage.kind == "navigate":
        goal, _, gripper = _route_goal(stage, scene, state, spec, obj_position)
        orientation = None
        if stage.orientation == "match_yaw":  # one heading in the route's frame, all the way
            desired = yaw_of(ref_orientation) + math.radians(stage.yaw_offset_deg)
            orientation = quat_from_yaw(nearest_equivalent_yaw(desired, yaw_of(obj_orientation), period))
        if stage.orientation == "along_route":
            # The object's x axis (turned by yaw_offset_deg) along the corridor it is travelling.
            heading = route_heading(stage, scene, state, obj_position)
            desired = heading + math.radians(stage.yaw_offset_deg)
            orientation = quat_from_yaw(nearest_equivalent_yaw(desired, yaw_of(obj_orientation), period))
        return goal, orientation, gripper
    # carry and pour: beside the destination, short of its centre along the way the object came
    towards = ref_position[:2] - obj_position[:2]
    distance = float(np.linalg.norm(towards))
    u = towards / distance if distance > 1e-6 else np.array([1.0, 0.0])
    top = support_top(scene, state, target)
    goal = np.array([*(ref_position[:2] - stage.standoff * u), top + stage.hover])
    if stage.kind == "carry":
        return goal, None, "none"
    return goal, tilted(obj_orientation, np.array([u[0], u[1], 0.0]), math.radians(stage.tilt_deg)), "none"


def tilted(orientation: np.ndarray, toward: np.ndarray, tilt: float) -> np.ndarray:
    """The orientation whose z axis is tilted by ``tilt`` from vertical toward ``toward`` (horizontal), reached
    from ``orientation`` by the smallest rotation: a partly tilted cup gets the rest of the tilt, not more."""
    toward = toward / np.linalg.norm(toward)
    goal_axis = math.cos(tilt) * np.array([0.0, 0.0, 1.0]) + math.sin(tilt) * toward
    current_axis = quat_to_matrix(orientation)[:, 2]
    cross = np.cross(current_axis, goal_axis)
    sine, cosine = float(np.linalg.norm(cross)), float(current_axis @ goal_axis)
    if sine < 1e-9:
        if cosine > 0:
            return np.asarray(orientation, dtype=np.float64)
        cross, sine = np.cross(current_axis, np.cross(np.array([0.0, 0.0, 1.0]), toward)), 0.0
    rotation = quat_from_axis_angle(cross / np.linalg.norm(cross), math.atan2(sine, cosine))
    return quat_multiply(rotation, orientation)


def _route_points(stage: StageSpec, scene: SceneSpec, state: TwinState) -> np.ndarray:
    """The route's via points in the world (xy)."""
    frame_position, frame_orientation = body_pose(scene, state, stage.required_target())
    frame = pose_matrix(frame_position, frame_orientation)
    return np.array([(frame @ np.array([x, y, 0.0, 1.0]))[:2] for x, y in stage.route])


def _route_height(stage: StageSpec, spec: BodySpec) -> float:
    """The carried body's centre height along a route: just off the floor, well inside its lift limit."""
    lift = min(0.008, (stage.max_lift or 0.02) / 2)
    return cell.TABLE_HEIGHT + half_height(spec) + lift


def _route_goal(
    stage: StageSpec, scene: SceneSpec, state: TwinState, spec: BodySpec, obj_position: np.ndarray
) -> tuple[np.ndarray, np.ndarray | None, Gripper]:
    """The next via point of the route ahead of the object (release at the last one), kept low."""
    points = _route_points(stage, scene, state)
    index = route_progress(points, obj_position[:2], stage.release_tolerance)
    last = index == len(points) - 1
    return np.array([*points[index], _route_height(stage, spec)]), None, "open" if last else "none"


def route_heading(stage: StageSpec, scene: SceneSpec, state: TwinState, obj_position: np.ndarray) -> float:
    """World yaw of the route leg the object is on: from the last via point passed to the one it heads for."""
    points = _route_points(stage, scene, state)
    index = route_progress(points, obj_position[:2], stage.release_tolerance)
    start = points[index - 1] if index > 0 else obj_position[:2]
    leg = points[index] - start
    if float(np.linalg.norm(leg)) < 1e-6:
        leg = points[index] - obj_position[:2]
    return math.atan2(float(leg[1]), float(leg[0]))


def _route_end(stage: StageSpec, scene: SceneSpec, state: TwinState, spec: BodySpec) -> np.ndarray:
    """Where the route finally takes the object (its last via point)."""
    return np.array([*_route_points(stage, scene, state)[-1], _route_height(stage, spec)])


def route_progress(points: np.ndarray, position: np.ndarray, reached: float) -> int:
    """Index of the route vertex to head for: the first one past the object's closest point on the route.

    The route starts where the object starts; a vertex within ``reached`` of the object counts as passed.
    """
    if len(points) == 1:
        return 0
    best, best_distance, best_t = 0, math.inf, 0.0
    for k in range(len(points) - 1):
        a, b = points[k], points[k + 1]
        ab = b - a
        t = float(np.clip((position - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0))
        distance = float(np.linalg.norm(a + t * ab - position))
        if distance < best_distance - 1e-9:
            best, best_distance, best_t = k, distance, t
    index = best + 1
    if best_t <= 0.0 and best == 0 and float(np.linalg.norm(points[0] - position)) > reached:
        index = 0
    while index < len(points) - 1 and float(np.linalg.norm(points[index] - position)) <= reached:
        index += 1
    return index


def _pull_goal(
    task: TaskSpec, stage: StageSpec, scene: SceneSpec, state: TwinState, spec: BodySpec, holding: bool
) -> StageGoal:
    joint, distance = spec.joint_spec(), stage.required_distance()
    current = joint_position(state, stage.object)
    _, parent_orientation = body_pose(scene, state, joint.parent)
    axis = quat_to_matrix(parent_orientation) @ np.asarray(joint.axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    travel = (distance - current) * axis
    obj_position, _ = body_pose(scene, state, stage.object)
    if holding:
        tcp = np.array(state.tcp.position) + travel
    else:
        _, obj_orientation = body_pose(scene, state, stage.object)
        point = pose_matrix(obj_position, obj_orientation) @ np.array([*_grasp_point(task, spec), 1.0])
        tcp = point[:3] + travel
    return StageGoal(
        tcp_position=tcp,
        tcp_orientation=None,
        gripper="open",
        target=stage.contact,
        held=stage.object,
        approach_height=0.0,
        object_position=obj_position + travel,
        object_orientation=None,
    )

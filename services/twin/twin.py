"""The digital twin's planning state: scene, robot, grasp, whole-segment filter, validation gate, versions, tokens.

``DigitalTwin`` knows nothing about Zenoh; ``service.TwinService`` exposes it. All PyBullet work of one twin runs on
one thread (PyBullet clients are not thread-safe), which the service guarantees.

Filter (paper §III-A): a pure kinematic sweep of every interpolated waypoint: IK and joint limits, self-collision,
collision with non-target bodies and the table, penetration of the intended target beyond a tolerance, invalid held
state. A segment is kept whole, or as the ordered prefix before its first violation, or dropped.

Validation (paper §III-C): the chosen segment is executed with physics (SLERP orientations as given, gripper action
after arrival, settling); on any violation everything is restored to the pre-validation state, on success the state
is committed, the version increases and a token binding the exact segment is issued.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from services.twin.config import TwinConfig
from shared import tasks, tokens
from shared.errors import KinematicsError, StaleStateError, TaskError
from shared.geometry import interpolate_segment
from shared.messages import (
    AxisGoal,
    FilterOutcome,
    FilterReply,
    FilterRequest,
    Proposal,
    ResetReply,
    SceneSpec,
    Segment,
    TwinState,
    ValidateReply,
    ValidateRequest,
)
from shared.sim.world import ROBOT, Contact, World

log = logging.getLogger("ag.twin")


class Violation(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass
class _Saved:
    state_id: int
    q: np.ndarray
    servo_target: np.ndarray
    attached: str | None
    grasp_in_tcp: np.ndarray | None
    gripper_closed: bool
    opening: float
    poses: dict[str, tuple[np.ndarray, np.ndarray]]


class DigitalTwin:
    def __init__(self, config: TwinConfig, cell: str, secret: bytes) -> None:
        self.config = config
        self.cell = cell
        self._secret = secret
        self.world: World | None = None
        self.task: tasks.TaskSpec | None = None
        self.scene: SceneSpec | None = None
        self.episode_id = ""
        self.version = 0

    # ------------------------------------------------------------------------------------------- lifecycle
    def close(self) -> None:
        if self.world is not None:
            self.world.close()
            self.world = None

    def reset(self, episode_id: str, task_name: str, seed: int) -> ResetReply:
        task = tasks.load_task(task_name)
        scene = task.reset(seed)
        self.load_scene(episode_id, task, scene)
        assert self.world is not None
        # Let resting contacts settle so the first committed state is already at rest.
        self.world.step(30)
        self.version += 1
        state = self.snapshot()
        grant = tokens.issue(
            self._secret,
            kind="reset",
            cell=self.cell,
            episode_id=episode_id,
            scene_id=self.world.scene_id,
            from_version=self.version,
            to_version=self.version,
            state=state,
        )
        return ResetReply(scene=scene, state=state, grant=grant)

    def load_scene(self, episode_id: str, task: tasks.TaskSpec, scene: SceneSpec) -> None:
        self.close()
        self.world = World(scene)
        self.task = task
        self.scene = scene
        self.episode_id = episode_id

    def snapshot(self) -> TwinState:
        world = self._world()
        return world.snapshot(self.episode_id, self.version)

    def _world(self) -> World:
        if self.world is None:
            raise StaleStateError("the twin holds no scene yet: reset an episode first")
        return self.world

    def _check_version(self, episode_id: str, version: int) -> None:
        if self.world is None:
            raise StaleStateError("the twin holds no scene yet: reset an episode first")
        if episode_id != self.episode_id:
            raise StaleStateError(f"the twin holds episode {self.episode_id!r}, not {episode_id!r}")
        if version != self.version:
            raise StaleStateError(f"request is for state v{version}, the twin is at v{self.version}")

    def stage_goal(self, stage: int) -> tasks.StageGoal:
        assert self.task is not None and self.scene is not None
        if stage >= len(self.task.stages):
            raise TaskError(f"task {self.task.name} has {len(self.task.stages)} stages, not stage {stage}")
        return tasks.stage_goal(self.task, stage, self.scene, self.snapshot())

    # ---------------------------------------------------------------------------------------------- filter
    def filter(self, request: FilterRequest) -> FilterReply:
        started = time.perf_counter()
        self._check_version(request.episode_id, request.version)
        world = self._world()
        goal = self.stage_goal(request.stage)
        orientation_target = goal.tcp_orientation if request.orientation else None
        start_position, start_orientation = world.tcp()
        start_q = world.q.copy()
        with world.sweep() as bodies:
            outcomes = [
                self._sweep(
                    proposal, start_q, start_position, start_orientation, orientation_target, goal, bodies
                )
                for proposal in request.proposals
            ]
        return FilterReply(
            version=self.version,
            outcomes=outcomes,
            orientation_target=None
            if orientation_target is None
            else tuple(float(x) for x in orientation_target),
            axis_goal=None
            if orientation_target is None or goal.object_orientation is None or goal.held is None
            else AxisGoal(body=goal.held, orientation=tuple(float(x) for x in goal.object_orientation)),
            elapsed_ms=(time.perf_counter() - started) * 1000,
        )

    def interpolate(
        self,
        proposal: Proposal,
        start_position: np.ndarray,
        start_orientation: np.ndarray,
        orientation_target: np.ndarray | None,
    ) -> Segment:
        waypoints, orientations = interpolate_segment(
            start_position,
            np.array(proposal.target),
            self.config.waypoint_spacing,
            start_orientation,
            orientation_target,
        )
        return Segment(id=proposal.id, waypoints=waypoints, orientations=orientations)

    def _sweep(
        self,
        proposal: Proposal,
        start_q: np.ndarray,
        start_position: np.ndarray,
        start_orientation: np.ndarray,
        orientation_target: np.ndarray | None,
        goal: tasks.StageGoal,
        bodies: list[int],
    ) -> FilterOutcome:
        world = self._world()
        segment = self.interpolate(proposal, start_position, start_orientation, orientation_target)
        q = start_q.copy()
        for index in range(1, len(segment.waypoints)):
            reason = self._waypoint_violation(world, segment, index, q, bodies, goal)
            if isinstance(reason, str):
                return self._truncate(segment, index, reason)
            q = reason
        return FilterOutcome(id=proposal.id, status="ok", reason="ok", segment=segment)

    def _waypoint_violation(
        self,
        world: World,
        segment: Segment,
        index: int,
        q_prev: np.ndarray,
        bodies: list[int],
        goal: tasks.StageGoal,
    ) -> np.ndarray | str:
        """The joint solution at waypoint ``index``, or the reason it is infeasible (checks in the paper's order)."""
        position, orientation = segment.waypoints[index], segment.orientations[index]
        q = world.kin.ik(position, orientation, q_prev, self.config.max_joint_step)
        if q is None:
            unconstrained = world.kin.ik(position, orientation, q_prev)
            return "ik" if unconstrained is None else "joint_jump"
        world.set_joints(q)
        contacts = world.contacts(bodies)
        reason = self.classify(world, contacts, goal.target)
        return reason if reason is not None else q

    def classify(
        self, world: World, contacts: list[Contact], target: str, physics: bool = False
    ) -> str | None:
        """First violation among ``contacts`` in the paper's order, or None when the contacts are allowed.

        Kinematic sweeps judge depth only. The physics gate (``physics=True``) allows ``physics_margin`` more depth,
        because contact depths jitter under dynamics and a gate stricter than the filter would refuse every move out
        of a state the filter let the robot reach (observed: an episode stuck, every segment refused at waypoint 1);
        and it also counts a non-target contact pressing harder than ``max_contact_force``, because physics pushes
        bodies apart instead of letting them interpenetrate (a held object driven into the table stays shallow).
        """
        margin = self.config.physics_margin if physics else 0.0
        slop, tolerance = self.config.contact_slop + margin, self.config.penetration_tolerance + margin
        held = world.attached
        order = {"self_collision": 0, "collision": 1, "penetration": 2, "held_collision": 3}
        worst: tuple[int, str] | None = None
        for contact in contacts:
            a, b = contact.a, contact.b
            a_robot, b_robot = a.startswith(f"{ROBOT}:"), b.startswith(f"{ROBOT}:")
            pressing = physics and contact.force > self.config.max_contact_force
            deep = contact.distance < -slop or pressing
            if a_robot and b_robot:
                if not deep:
                    continue
                kind, label = "self_collision", f"self_collision:{a.split(':')[1]}/{b.split(':')[1]}"
            else:
                other = b if a_robot or a == held else a
                mover = a if other == b else b
                if held is not None and held in (a, b) and (a_robot or b_robot):
                    continue  # the gripper holding its object
                if other == target:
                    if contact.distance > -tolerance:
                        continue  # intended contact with the target
                    kind, label = "penetration", f"penetration:{target}"
                elif not deep:
                    continue
                elif mover == held:
                    kind, label = "held_collision", f"held_collision:{other}"
                else:
                    kind, label = "collision", f"collision:{other}"
            rank = order[kind]
            if worst is None or rank < worst[0]:
                worst = (rank, label)
        return None if worst is None else worst[1]

    def _truncate(self, segment: Segment, index: int, reason: str) -> FilterOutcome:
        # Waypoints 0..index-1 were feasible; waypoint 0 is the current TCP.
        if index >= self.config.min_prefix_waypoints:
            prefix = Segment(
                id=segment.id, waypoints=segment.waypoints[:index], orientations=segment.orientations[:index]
            )
            return FilterOutcome(
                id=segment.id, status="prefix", reason=f"prefix:{reason}@{index}", segment=prefix
            )
        return FilterOutcome(id=segment.id, status="dropped", reason=f"dropped:{reason}")

    # ------------------------------------------------------------------------------------------ validation
    def validate(self, request: ValidateRequest) -> ValidateReply:
        started = time.perf_counter()
        self._check_version(request.episode_id, request.version)
        world = self._world()
        goal_target = self._current_target()
        saved = self._save(world)
        grasped = released = None
        try:
            self._check_start(world, request.segment)
            self._follow(world, request.segment, goal_target)
            end_error = float(np.linalg.norm(world.tcp()[0] - request.segment.waypoints[-1]))
            if end_error > self.config.reach_tolerance:
                raise Violation(f"target_not_reached:{end_error * 1000:.1f}mm")
            grasped, released = world.gripper_action(request.gripper, tasks.GRASP_REACH)
            world.step(self.config.settle_steps)
            self._check_settled(world, saved, goal_target, grasped, released)
        except Violation as violation:
            self._restore(world, saved)
            log.info("validation of T%d rejected: %s", request.segment.id, violation.reason)
            return ValidateReply(
                ok=False,
                reason=violation.reason,
                state=self.snapshot(),
                elapsed_ms=(time.perf_counter() - started) * 1000,
            )
        pb.removeState(saved.state_id, physicsClientId=world.client)
        from_version = self.version
        self.version += 1
        state = self.snapshot()
        validated = tokens.issue(
            self._secret,
            kind="segment",
            cell=self.cell,
            episode_id=self.episode_id,
            scene_id=world.scene_id,
            from_version=from_version,
            to_version=self.version,
            state=state,
            segment=request.segment,
            gripper=request.gripper,
        )
        return ValidateReply(
            ok=True,
            reason="ok" if grasped or request.gripper != "close" else "ok:closed_on_nothing",
            state=state,
            validated=validated,
            grasped=grasped,
            released=released,
            task_success=self.task_success(),
            elapsed_ms=(time.perf_counter() - started) * 1000,
        )

    def task_success(self) -> bool:
        assert self.task is not None and self.scene is not None
        world = self._world()
        poses = {name: world.pose(name) for name in world.movable()}
        return tasks.succeeded(self.task, self.scene, poses, world.attached)[0]

    def _current_target(self) -> str:
        """The body intended contact is allowed with: the target of the stage the held/free gripper is in."""
        assert self.task is not None
        world = self._world()
        for stage in self.task.stages:
            if stage.kind == "place" and world.attached == stage.object:
                return stage.target or stage.object
        for stage in self.task.stages:
            if stage.kind == "grasp" and world.attached is None:
                return stage.object
        return self.task.stages[-1].target or self.task.stages[-1].object

    def _check_start(self, world: World, segment: Segment) -> None:
        start, _ = world.tcp()
        if float(np.linalg.norm(segment.waypoints[0] - start)) > 0.005:
            raise Violation("segment does not start at the current TCP")

    def _follow(self, world: World, segment: Segment, target: str) -> None:
        bodies = [world.robot] + ([world.ids[world.attached]] if world.attached else [])

        def check(index: int) -> None:
            reason = self.classify(world, world.current_contacts(bodies), target, physics=True)
            if reason is not None:
                raise Violation(f"{reason}@{index}")

        try:
            world.follow(
                segment.waypoints,
                segment.orientations,
                substeps=world.substeps_for(segment.waypoints, self.config.tool_speed),
                max_joint_step=self.config.max_joint_step,
                check=check,
            )
        except KinematicsError as exc:
            raise Violation(str(exc)) from None

    def _check_settled(
        self, world: World, saved: _Saved, target: str, grasped: str | None, released: str | None
    ) -> None:
        floor = tasks.cell.TABLE_HEIGHT - 0.05
        for name in world.movable():
            position, _ = world.pose(name)
            if position[2] < floor:
                raise Violation(f"dropped:{name}")
            # Touching the intended target is allowed; pushing it away is not (it is checked like any other body).
            if name in (world.attached, grasped, released):
                continue
            before = saved.poses[name][0]
            if float(np.linalg.norm(position - before)) > self.config.disturbance_tolerance:
                raise Violation(f"disturbed:{name}")
            linear, _ = world.velocity(name)
            if float(np.linalg.norm(linear)) > 0.05:
                raise Violation(f"unstable:{name}")
        if world.attached is not None:
            tcp = world.tcp_matrix()
            expected = tcp @ world.grasp_in_tcp
            actual, _ = world.pose(world.attached)
            if float(np.linalg.norm(actual - expected[:3, 3])) > 0.01:
                raise Violation(f"slipped:{world.attached}")

    def _save(self, world: World) -> _Saved:
        return _Saved(
            state_id=pb.saveState(physicsClientId=world.client),
            q=world.q.copy(),
            servo_target=world.servo_target.copy(),
            attached=world.attached,
            grasp_in_tcp=None if world.grasp_in_tcp is None else world.grasp_in_tcp.copy(),
            gripper_closed=world.gripper_closed,
            opening=world.opening,
            poses={name: world.pose(name) for name in world.movable()},
        )

    def _restore(self, world: World, saved: _Saved) -> None:
        world.restore_attachment(saved.attached, saved.grasp_in_tcp, physical=True)
        pb.restoreState(saved.state_id, physicsClientId=world.client)
        pb.removeState(saved.state_id, physicsClientId=world.client)
        world.gripper_closed = saved.gripper_closed
        world.opening = saved.opening
        world.q = saved.q.copy()
        world.hold(saved.servo_target)
        half = saved.opening / 2
        for j in world.finger_joints:
            pb.setJointMotorControl2(
                world.robot,
                j,
                pb.POSITION_CONTROL,
                targetPosition=half,
                force=60,
                physicsClientId=world.client,
            )

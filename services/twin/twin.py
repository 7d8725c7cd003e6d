"""The digital twin's planning state: scene, robot, grasp, whole-segment filter, validation gate, versions, tokens.

``DigitalTwin`` knows nothing about Zenoh; ``service.TwinService`` exposes it. All PyBullet work of one twin runs on
one thread (PyBullet clients are not thread-safe), which the service guarantees.

Filter (paper §III-A): a pure kinematic sweep of every interpolated waypoint: IK and joint limits, self-collision,
collision with non-target bodies and the table, penetration of the intended target beyond a tolerance, invalid held
state (a held body colliding, a held link leaving the gripper or its joint range, a body carried higher than its stage
allows). A segment is kept whole, or as the ordered prefix before its first violation, or dropped. The sweep runs in
a collision-only copy of the scene (``services.twin.sweep``): the physics world is never touched by filtering.

Validation (paper §III-C): the chosen segment is executed with physics (SLERP orientations as given, gripper action
after arrival, settling); on any violation everything is restored to the pre-validation state, on success the state
is committed, the version increases and a token binding the exact segment is issued.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.twin import liquid
from services.twin.real2sim import Real2SimImporter, same_geometry
from services.twin.resync import held_grasp, plan_corrections
from services.twin.sweep import SweepScene
from shared import tasks, tokens
from shared.errors import KinematicsError, MessageError, StaleStateError, TaskError
from shared.geometry import (
    interpolate_segment,
    invert,
    normalize,
    pose_matrices,
    pose_matrix,
    quat_angle,
    rigid_transfer,
    slerp,
)
from shared.messages import (
    FilterOutcome,
    FilterReply,
    FilterRequest,
    LiquidCorrection,
    PerceptionFrame,
    Proposal,
    ResetReply,
    ResyncReply,
    ResyncRequest,
    RollbackReply,
    RollbackRequest,
    SceneSpec,
    Segment,
    TwinState,
    ValidateReply,
    ValidateRequest,
)
from shared.settings.twin import TwinConfig
from shared.sim import cell, ur5e
from shared.sim.bodies import ROBOT, Contact
from shared.sim.bullet import pb
from shared.sim.shapes import half_height
from shared.sim.world import World
from shared.tasks.poses import yaw_period

log = logging.getLogger("ag.twin")


STARTED_JITTER = 0.001  # metres a contact of the committed state may deepen under dynamics without counting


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


@dataclass(frozen=True)
class _Context:
    """What a validation is judged against: the intended contact and the held body's height limit."""

    target: str
    max_lift: float | None = None
    rest_height: float | None = None


class DigitalTwin:
    def __init__(self, config: TwinConfig, cell: str, secret: bytes) -> None:
        self.config = config
        self.cell = cell
        self._secret = secret
        self.world: World | None = None
        self.sweeper: SweepScene | None = None
        self.task: tasks.TaskSpec | None = None
        self.scene: SceneSpec | None = None
        self.episode_id = ""
        self.version = 0
        self._importer = Real2SimImporter()
        # The state before the last committed segment, kept until the next commit: when the robot does not execute
        # that segment (the executor refused it before anything moved) the twin returns to it exactly (``rollback``).
        self._undo: tuple[int, _Saved] | None = None
        # The bodies the robot (or what it held) touched in the gate's physics of each segment committed since the
        # last re-registration, by the version it committed: one of them seen past the safety bound was tipped by
        # the robot, and is taken where seen (issue 30 §3). A rollback drops the versions it undoes.
        self._touched: dict[int, set[str]] = {}

    # ------------------------------------------------------------------------------------------- lifecycle
    def close(self) -> None:
        self._undo = None  # its saved state goes with the world's client
        if self.world is not None:
            self.world.close()
            self.world = None
        if self.sweeper is not None:
            self.sweeper.close()
            self.sweeper = None

    def reset(self, episode_id: str, task_name: str, seed: int) -> ResetReply:
        task = tasks.load_task(task_name)
        return self.start(episode_id, task, task.reset(seed))

    def start(self, episode_id: str, task: tasks.TaskSpec, scene: SceneSpec) -> ResetReply:
        """Begin an episode on ``scene`` (a task's seeded reset, or an imported Real2Sim scene)."""
        self.load_scene(episode_id, task, scene)
        return self._commit_start(episode_id, scene)

    def _commit_start(self, episode_id: str, scene: SceneSpec) -> ResetReply:
        world = self._world()
        # Let resting contacts settle so the first committed state is already at rest.
        world.step(self.config.reset_settle_steps)
        world.settle_particles(self.config.particle_settle_steps)
        self._drop_undo(world)
        self._touched = {}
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

    def import_scene(self, episode_id: str, path: str | Path) -> ResetReply:
        """Begin an episode on a Real2Sim scene file (``services.twin.real2sim``; format in configs/scenes/README.md).

        The file is read and checked completely first: a bad file raises ``ConfigError`` naming the object and the
        field and leaves the running twin as it was. A scene that differs from the current one only in poses (the
        same meshes re-estimated) moves the bodies of the running world instead of rebuilding it.
        """
        imported = self._importer.load(path)
        world = self.world
        if (
            world is None
            or self.scene is None
            or self.task is None
            or self.task.name != imported.task.name
            or not same_geometry(self.scene, imported.scene)
        ):
            return self.start(episode_id, imported.task, imported.scene)
        scene = imported.scene
        world.detach()
        world.move_to(scene)
        self._sweeper().place_all(scene)
        self.scene, self.episode_id = scene, episode_id
        return self._commit_start(episode_id, scene)

    def load_scene(self, episode_id: str, task: tasks.TaskSpec, scene: SceneSpec) -> None:
        world = World(scene)
        try:
            sweeper = SweepScene(scene)
        except BaseException:
            world.close()
            raise
        self.close()
        self.world, self.sweeper = world, sweeper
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

    def _sweeper(self) -> SweepScene:
        if self.sweeper is None:
            raise StaleStateError("the twin holds no scene yet: reset an episode first")
        return self.sweeper

    def _task_scene(self) -> tuple[tasks.TaskSpec, SceneSpec]:
        if self.task is None or self.scene is None:
            raise StaleStateError("the twin holds no scene yet: reset an episode first")
        return self.task, self.scene

    def stage_goal(self, stage: int) -> tasks.StageGoal:
        task, scene = self._task_scene()
        if stage >= len(task.stages):
            raise TaskError(f"task {task.name} has {len(task.stages)} stages, not stage {stage}")
        return tasks.stage_goal(task, stage, scene, self.snapshot())

    # ---------------------------------------------------------------------------------------------- filter
    def filter(self, request: FilterRequest) -> FilterReply:
        started = time.perf_counter()
        self._check_version(request.episode_id, request.version)
        world, sweeper = self._world(), self._sweeper()
        goal = self.stage_goal(request.stage)
        orientation_target = self.orientation_target(request)
        start_position, start_orientation = world.tcp()
        sweeper.sync(world)
        # Contacts the committed state already has (the physics gate lets a state end up to physics_margin deeper
        # than the sweep's slop): a sweep that refused them would drop every motion out of that state, moving away
        # included (observed: all eight candidates "collision:holder" at waypoint 1, six steps in a row, the episode
        # given up). Leaving a contact, or keeping it no deeper, is never refused; going deeper still is.
        in_contact = {(c.a, c.b): c.distance for c in sweeper.contacts() if c.distance < 0}
        segments = [
            self._segment(proposal, start_position, start_orientation, orientation_target)
            for proposal in request.proposals
        ]
        poses = [pose_matrices(segment.waypoints, segment.orientations) for segment in segments]
        # Every candidate's joint path in one pass over the poses (waypoint 0 is where the arm is).
        longest = max((len(p) for p in poses), default=1)
        padded = np.full((len(poses), max(longest - 1, 1), 4, 4), np.nan)  # NaN poses end a shorter path
        for k, matrices in enumerate(poses):
            padded[k, : len(matrices) - 1] = matrices[1:]
        paths = world.kin.ik_paths(padded, world.q, self.config.max_joint_step)
        outcomes = [
            self._sweep(segment, poses[k], paths, k, goal, in_contact) for k, segment in enumerate(segments)
        ]
        return FilterReply(
            version=self.version,
            outcomes=outcomes,
            orientation_target=None
            if orientation_target is None
            else tuple(float(x) for x in orientation_target),
            elapsed_ms=(time.perf_counter() - started) * 1000,
        )

    def orientation_target(self, request: FilterRequest) -> np.ndarray | None:
        """The TCP orientation every segment of this step SLERPs to, or None: it keeps its orientation.

        A grasp stage's alignment (the jaw across the object) is the grasp convention, from the object's geometry,
        whatever the variant. While the stage's object is held, the relation the evaluators judged becomes the
        object's target W_R_O* (``tasks.object_orientation``) and, by rigid transfer (paper Eq. 4,
        W_R_E* = W_R_O* · O_R_E with the grasp's fixed O_R_E), the TCP's; without ``rigid_transfer`` (AG-RCRM) or
        before the evaluators judged a relation, the TCP keeps its orientation while it carries.
        """
        task, scene = self._task_scene()
        if request.stage >= len(task.stages):
            raise TaskError(f"task {task.name} has {len(task.stages)} stages, not stage {request.stage}")
        stage = task.stages[request.stage]
        state = self.snapshot()
        if stage.kind == "grasp":
            return self.stage_goal(request.stage).tcp_orientation
        relation = request.relation
        if relation is None or not request.rigid_transfer:
            return None
        if stage.relation != relation.kind:
            raise MessageError(
                f"FilterRequest.relation: stage {stage.name} asks for "
                f"{stage.relation or 'no'} relation, got {relation.kind!r}"
            )
        if state.attached != stage.object or state.grasp is None:
            return None  # nothing held to turn: the relation waits for the grasp
        target = tasks.object_orientation(relation, task, request.stage, scene, state)
        return rigid_transfer(target, np.array(state.grasp.orientation))

    def interpolate(
        self,
        proposal: Proposal,
        start_position: np.ndarray,
        start_orientation: np.ndarray,
        orientation_target: np.ndarray | None,
    ) -> Segment:
        if orientation_target is not None:
            # The executor refuses a segment that turns the tool too far; a larger turn is split over steps (the
            # next step's target is the rest of the turn, measured from the orientation reached).
            turn = quat_angle(start_orientation, orientation_target)
            limit = math.radians(self.config.max_segment_turn_deg) * (1 - 1e-6)  # strictly within the limit
            if turn > limit:
                orientation_target = slerp(start_orientation, orientation_target, limit / turn)
        waypoints, orientations = interpolate_segment(
            start_position,
            np.array(proposal.target),
            self.config.waypoint_spacing,
            start_orientation,
            orientation_target,
            max_angle=math.radians(self.config.max_waypoint_turn_deg),
        )
        return Segment(id=proposal.id, waypoints=waypoints, orientations=orientations)

    def _segment(
        self,
        proposal: Proposal,
        start_position: np.ndarray,
        start_orientation: np.ndarray,
        orientation_target: np.ndarray | None,
    ) -> Segment:
        if proposal.orientation is not None:
            # the caller's own orientation (a policy's action) over the stage's
            orientation_target = normalize(np.array(proposal.orientation, dtype=np.float64))
        return self.interpolate(proposal, start_position, start_orientation, orientation_target)

    def _sweep(
        self,
        segment: Segment,
        poses: np.ndarray,
        paths: ur5e.IKPaths,
        path: int,
        goal: tasks.StageGoal,
        started: dict[tuple[str, str], float] | None = None,
    ) -> FilterOutcome:
        """One candidate's kinematic sweep along its joint path ``paths.joints[path]`` (pose k is waypoint k+1)."""
        sweeper = self._sweeper()
        limit = goal.max_lift if goal.held is not None and goal.held == sweeper.held else None
        for index in range(1, len(segment.waypoints)):
            world_tcp = poses[index]
            if index - 1 >= paths.reached[path]:
                return self._truncate(segment, index, "joint_jump" if paths.jumped[path] else "ik")
            sweeper.set_arm(paths.joints[path, index - 1])
            held_reason = sweeper.place(
                world_tcp, self.config.held_slack, math.radians(self.config.held_turn_slack_deg)
            )
            reason = self.classify(sweeper.contacts(), goal.target, sweeper.held, started=started)
            if reason is None:
                reason = held_reason
            if reason is None and limit is not None and sweeper.grasp_in_tcp is not None:
                height = float((world_tcp @ sweeper.grasp_in_tcp)[2, 3]) - goal.resting_height()
                if height > limit:
                    reason = f"lifted:{sweeper.held}"
            if reason is not None:
                return self._truncate(segment, index, reason)
        return FilterOutcome(id=segment.id, status="ok", reason="ok", segment=segment)

    def classify(
        self,
        contacts: list[Contact],
        target: str,
        held: str | None,
        physics: bool = False,
        riders: frozenset[str] = frozenset(),
        started: dict[tuple[str, str], float] | None = None,
    ) -> str | None:
        """First violation among ``contacts`` in the paper's order, or None when the contacts are allowed.

        Kinematic sweeps judge depth only. The physics gate (``physics=True``) allows ``physics_margin`` more depth,
        because contact depths jitter under dynamics and a gate stricter than the filter would refuse every move out
        of a state the filter let the robot reach (observed: an episode stuck, every segment refused at waypoint 1);
        and it also counts a non-target contact pressing harder than ``max_contact_force``, because physics pushes
        bodies apart instead of letting them interpenetrate (a held object driven into the table stays shallow).
        Contacts with particles (water) are never violations: a cup is meant to hold and pour them; nor are those of
        the held body with ``riders``, the bodies resting in it (a drawer's walls push the screwdriver it carries).
        ``started``: the depth of every contact the committed state already had; such a contact no deeper than it
        started (1 mm of jitter) is not a violation: the gate judges what a motion does, and a state it committed
        must not make every motion out of it fail (observed: fingers pressed 9 mm into a sponge by settling, every
        segment refused at waypoint 1, moving away included, until the step budget ran out).
        """
        margin = self.config.physics_margin if physics else 0.0
        slop, tolerance = self.config.contact_slop + margin, self.config.penetration_tolerance + margin
        liquid = self.world.particle_name if self.world is not None else None
        order = {"self_collision": 0, "collision": 1, "penetration": 2, "held_collision": 3}
        worst: tuple[int, str] | None = None
        for contact in contacts:
            a, b = contact.a, contact.b
            if liquid is not None and liquid in (a, b):
                continue
            if started is not None and contact.distance >= started.get((a, b), np.inf) - STARTED_JITTER:
                continue  # no deeper than in the committed state: leaving a contact is never refused
            if held is not None and held in (a, b) and (b if a == held else a) in riders:
                continue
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
        context = self._context(world, request.segment)
        saved = self._save(world)
        grasped = released = None
        touched: set[str] = set()
        try:
            self._check_start(world, request.segment)
            self._follow(world, request.segment, context, touched)
            end_error = float(np.linalg.norm(world.tcp()[0] - request.segment.waypoints[-1]))
            if end_error > self.config.reach_tolerance:
                raise Violation(f"target_not_reached:{end_error * 1000:.1f}mm")
            grasped, released = world.finish_segment(
                request.gripper,
                tasks.GRASP_REACH,
                self.config.settle_steps,
                self.config.particle_settle_steps,
            )
            touched |= world.touched_by_robot()
            self._check_settled(world, saved, grasped, released)
        except Violation as violation:
            self._restore(world, saved)
            log.info("validation of T%d rejected: %s", request.segment.id, violation.reason)
            return ValidateReply(
                ok=False,
                reason=violation.reason,
                state=self.snapshot(),
                elapsed_ms=(time.perf_counter() - started) * 1000,
            )
        from_version = self.version
        self._drop_undo(world)
        self._undo = (from_version, saved)
        self.version += 1
        self._touched[self.version] = touched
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

    def rollback(self, request: RollbackRequest) -> RollbackReply:
        """Back to the state before the last committed segment: the robot did not execute it.

        Only that one step can be undone, and only while the twin is still at the state it committed; the version
        returns to the one before, so the executor (which never left it) and the twin agree again.
        """
        if request.episode_id != self.episode_id:
            raise StaleStateError(f"the twin holds episode {self.episode_id!r}, not {request.episode_id!r}")
        world = self._world()
        if self._undo is None or self.version != request.from_version or self._undo[0] != request.to_version:
            have = "nothing" if self._undo is None else f"v{self.version} -> v{self._undo[0]}"
            raise StaleStateError(
                f"cannot roll back v{request.from_version} -> v{request.to_version}: the twin can undo {have}"
            )
        to_version, saved = self._undo
        self._undo = None
        self._restore(world, saved)
        self.version = to_version
        self._touched = {v: bodies for v, bodies in self._touched.items() if v <= to_version}
        log.warning(
            "episode %s: back from v%d to v%d (%s)",
            self.episode_id,
            request.from_version,
            to_version,
            request.reason,
        )
        return RollbackReply(state=self.snapshot())

    def resync(self, request: ResyncRequest, frames: dict[str, list[PerceptionFrame]]) -> ResyncReply:
        """Re-register bodies from observations (``services.twin.resync``); between steps only.

        Articulated links are left to their joints (a pose observation of a drawer is not re-registered). Moving any
        body commits a new version with a ``resync`` grant; the state before it can no longer be rolled back to.
        """
        self._check_version(request.episode_id, request.version)
        world = self._world()
        poses = {n: world.pose(n) for n in world.movable() if world.specs[n].joint is None}
        task = self._task_scene()[0]
        periods = {n: yaw_period(task, world.specs[n]) for n in poses}
        # A missed grasp: the gripper holds nothing, so the body the twin believed held is wherever it is seen.
        let_go = world.attached if request.gripper_empty else None
        # Touched by the robot since the last re-registration (the gate's physics, the executor's measurement): a
        # body of these seen past the safety bound was knocked over by the robot and is taken where seen.
        touched = (
            frozenset(set(request.touched).union(*self._touched.values()))
            if self.config.resync_take_tipped
            else frozenset()
        )
        if let_go is None:
            plan = plan_corrections(
                frames, poses, world.attached, self.config, periods, touched=touched, exact=request.exact
            )
        else:
            plan = plan_corrections(
                frames, poses, None, self.config, periods, always=frozenset({let_go}), touched=touched
            )
        count = sum(len(f) for f in frames.values())
        if plan.halt:
            if let_go is not None:
                plan.halt = f"the grasp of {let_go} missed and re-registration cannot place it: {plan.halt}"
            log.warning("episode %s: %s", self.episode_id, plan.halt)
            return ResyncReply(state=self.snapshot(), halt=plan.halt, frames=count)
        self._touched = {}  # looked at since: a later tipping comes with a later touch
        if let_go is not None:
            world.detach()
            world.close_gripper_empty()  # the jaw stays closed on nothing, as the robot's is
        tcp = world.tcp_matrix()
        for found, correction in plan.moves:
            world.set_pose(found.body, found.position, found.orientation)
            world.set_velocity(found.body, np.zeros(3), np.zeros(3))
            if correction.held:
                # It slipped: the hand holds it where it was seen, and the constraint holds it there from now on.
                world.restore_attachment(found.body, held_grasp(tcp, found), physical=True)
        if plan.moves:
            world.step(self.config.resync_settle_steps)
        # The liquid after the bodies: a container re-registered holds what lies in it where it really is.
        poured: list[LiquidCorrection] = []
        if self.config.resync_liquid and world.particle_ids:
            task, scene = self._task_scene()
            believed = liquid.believed_shares(world, task, scene)
            wanted = liquid.plan_liquid(frames, believed, len(world.particle_ids), self.config, request.exact)
            poured = liquid.set_liquid(world, task, scene, wanted, self.config.particle_settle_steps)
        if not plan.moves and not poured:
            detail = "; ".join(plan.notes) or (
                "no frames captured since the step" if not count else "every observation agrees with the twin"
            )
            return ResyncReply(state=self.snapshot(), frames=count, detail=detail)
        from_version = self.version
        self._drop_undo(world)
        self.version += 1
        state = self.snapshot()
        grant = tokens.issue(
            self._secret,
            kind="resync",
            cell=self.cell,
            episode_id=self.episode_id,
            scene_id=world.scene_id,
            from_version=from_version,
            to_version=self.version,
            state=state,
        )
        log.info(
            "episode %s: re-registered %s (v%d -> v%d)",
            self.episode_id,
            ", ".join(
                [f"{c.body} {c.position_m * 1000:.0f} mm/{c.rotation_deg:.1f} deg" for _, c in plan.moves]
                + [f"{c.container}'s liquid {c.believed:.0%} -> {c.observed:.0%}" for c in poured]
            ),
            from_version,
            self.version,
        )
        return ResyncReply(
            state=state,
            corrections=[c for _, c in plan.moves],
            liquid=poured,
            grant=grant,
            frames=count,
            detail="; ".join(plan.notes),
        )

    def _drop_undo(self, world: World) -> None:
        if self._undo is not None:
            pb.removeState(self._undo[1].state_id, physicsClientId=world.client)
            self._undo = None

    def task_success(self) -> bool:
        return self.task_outcome()[0]

    def task_outcome(self) -> tuple[bool, str]:
        """The task's success predicates on the twin's committed state, with the reason."""
        task, scene = self._task_scene()
        world = self._world()
        poses = {name: world.pose(name) for name in world.movable()}
        return tasks.succeeded(task, scene, poses, world.attached, world.particle_positions())

    def _context(self, world: World, segment: Segment) -> _Context:
        """The stage a validation belongs to, inferred from the state (the request names no stage).

        Holding a body: the first stage that carries it. Free gripper: the grasp stage whose object is nearest the
        segment's end (what the gripper is reaching for): its object is the intended contact.
        """
        stages = self._task_scene()[0].stages
        if world.attached is not None:
            for stage in stages:
                if stage.kind != "grasp" and stage.object == world.attached:
                    spec = world.specs[stage.object]
                    rest = cell.TABLE_HEIGHT + half_height(spec)
                    return _Context(stage.contact, stage.max_lift, rest)
            return _Context(stages[-1].contact)
        grasps = [stage for stage in stages if stage.kind == "grasp"]
        if not grasps:
            return _Context(stages[-1].contact)
        end = segment.waypoints[-1]
        nearest = min(grasps, key=lambda stage: world.distance_to(stage.object, end))
        return _Context(nearest.contact)

    def _check_start(self, world: World, segment: Segment) -> None:
        start, _ = world.tcp()
        if float(np.linalg.norm(segment.waypoints[0] - start)) > 0.005:
            raise Violation("segment does not start at the current TCP")

    def _follow(self, world: World, segment: Segment, context: _Context, touched: set[str]) -> None:
        held = world.attached
        bodies = [world.robot] + ([world.ids[held]] if held else [])
        limit = (context.max_lift or 0.0) + self.config.physics_margin
        riders = self._riders(world, held)
        pb.performCollisionDetection(physicsClientId=world.client)
        started = {(c.a, c.b): c.distance for c in world.current_contacts(bodies) if c.distance < 0}

        def check(index: int) -> None:
            touched.update(world.touched_by_robot())
            reason = self.classify(
                world.current_contacts(bodies),
                context.target,
                held,
                physics=True,
                riders=riders,
                started=started,
            )
            if reason is None and held is not None and context.max_lift is not None:
                if context.rest_height is None:
                    raise TaskError(f"a lift limit on {held} without its resting height")
                if float(world.pose(held)[0][2]) - context.rest_height > limit:
                    reason = f"lifted:{held}"
            if reason is not None:
                raise Violation(f"{reason}@{index}")

        try:
            world.follow(
                segment.waypoints,
                segment.orientations,
                substeps=world.substeps_for(segment.waypoints, self.config.tool_speed),
                max_joint_step=self.config.max_joint_step,
                check=check,
                angular_speed=self.config.tool_angular_speed,
            )
        except KinematicsError as exc:
            raise Violation(str(exc)) from None

    def _riders(self, world: World, held: str | None) -> frozenset[str]:
        """Bodies resting on a held articulated link (what a pulled drawer carries)."""
        if held is None or world.specs[held].joint is None:
            return frozenset()
        contacts = world.contacts([world.ids[held]])
        return frozenset(
            (c.b if c.a == held else c.a)
            for c in contacts
            if held in (c.a, c.b)
            and (c.b if c.a == held else c.a) in world.specs
            and world.specs[c.b if c.a == held else c.a].mass > 0
        )

    def _check_settled(self, world: World, saved: _Saved, grasped: str | None, released: str | None) -> None:
        """Nothing dropped, pushed away or still moving; the held body still where the grasp holds it.

        The intended target is checked like any other body: touching it is allowed, pushing it away is not. A body
        that rests on the held or released one (a screwdriver in a drawer being pulled) may move with it.
        """
        floor = cell.TABLE_HEIGHT - 0.05
        movers = [name for name in (world.attached, grasped, released) if name is not None]
        for name in world.movable():
            position, _ = world.pose(name)
            if position[2] < floor:
                raise Violation(f"dropped:{name}")
            if name in movers:
                if name == released and float(np.linalg.norm(world.velocity(name)[0])) > 0.05:
                    raise Violation(
                        f"unstable:{name}"
                    )  # still moving after its settle: not a state to plan from
                continue
            before = saved.poses[name][0]
            if float(np.linalg.norm(position - before)) > self.config.disturbance_tolerance and not any(
                self._rode_with(world, saved, name, mover) for mover in movers
            ):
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

    def _rode_with(self, world: World, saved: _Saved, name: str, mover: str) -> bool:
        before = invert(pose_matrix(*saved.poses[mover])) @ pose_matrix(*saved.poses[name])
        after = invert(pose_matrix(*world.pose(mover))) @ pose_matrix(*world.pose(name))
        return float(np.linalg.norm(after[:3, 3] - before[:3, 3])) <= self.config.carried_slide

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

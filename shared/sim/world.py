"""A PyBullet world holding one scene: fixtures, task objects, articulated links, particles and the UR5e.

One class serves every simulator user: the twin (physics validation with rollback), the render mirrors and the
oracle (apply a published ``TwinState``, no physics), and the executor's simulated world (physics, perturbed).
Each ``World`` owns its own DIRECT client, so several live side by side in one process. The twin's kinematic
filter does not touch this world at all: it sweeps a collision-only copy (``services.twin.sweep``).

Bodies: primitives, compounds of primitives (``createCollisionShapeArray``), meshes (convex hull when dynamic, the
exact triangles when static) and articulated links: a ``BodySpec`` with a ``joint`` becomes a link of its parent's
multibody (a drawer on a prismatic joint with limits and sliding friction). Particles (a liquid) are small spheres in
their own collision group: they collide with the scene and with each other, not with the robot.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from shared.errors import KinematicsError, StateError
from shared.geometry import invert, matrix_pose, pose_matrix, quat_angle, quat_to_matrix
from shared.messages import BodySpec, BodyState, Pose, SceneSpec, TwinState
from shared.sim import cell, ur5e
from shared.sim.bodies import (
    GROUP_PARTICLE,
    MASK_PARTICLE,
    ROBOT,
    Contact,
    collision_shape,
    load_robot,
    scene_id,
    visual_shape,
)
from shared.sim.bullet import connect_direct, pb
from shared.sim.shapes import grip_distance, grip_part

DEFAULT_ANGULAR_SPEED = 1.0  # rad/s: the fastest the tool turns while following a segment


TOUCH_DISTANCE = 0.001  # metres: a contact point this close (or deeper) is a touch


class World:
    def __init__(
        self,
        scene: SceneSpec,
        *,
        time_step: float = 1.0 / 240.0,
        gravity: bool = True,
        on_connect: Callable[[int], None] | None = None,
    ) -> None:
        self.client = connect_direct()
        if on_connect is not None:
            on_connect(self.client)  # e.g. a renderer plugin, which only sees bodies created after it loads
        self.scene = scene
        self.scene_id = scene_id(scene)
        self.time_step = time_step
        self.kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
        pb.setTimeStep(time_step, physicsClientId=self.client)
        pb.setGravity(0, 0, -9.81 if gravity else 0.0, physicsClientId=self.client)
        pb.setPhysicsEngineParameter(numSolverIterations=60, physicsClientId=self.client)
        self.specs: dict[str, BodySpec] = {}
        self.ids: dict[str, int] = {}  # body name -> multibody id (a link: its parent's multibody)
        self.links: dict[str, int] = {}  # body name -> link index (-1: the base)
        self.names: dict[tuple[int, int], str] = {}
        self.attached: str | None = None
        self.grasp_in_tcp: np.ndarray | None = None  # object pose in the TCP frame (4x4) while attached
        self._constraint: int | None = None
        self.gripper_closed = False
        self.opening = ur5e.MAX_OPENING
        self.particle_ids: list[int] = []
        self.particle_name = scene.particles.name if scene.particles is not None else None
        children: dict[str, list[BodySpec]] = {}
        for body in scene.bodies:
            if body.joint is not None:
                children.setdefault(body.joint.parent, []).append(body)
        for body in scene.bodies:
            if body.joint is None:
                self._add_body(body, children.get(body.name, []))
        missing = set(children) - set(self.ids)
        if missing:
            raise ValueError(f"articulated links name parents that are not in the scene: {sorted(missing)}")
        self._load_robot(np.asarray(scene.robot_joints, dtype=np.float64))
        if scene.particles is not None:
            self._add_particles()

    # ------------------------------------------------------------------------------------------ building
    def _add_body(self, body: BodySpec, links: list[BodySpec]) -> None:
        c = self.client
        col, vis = collision_shape(c, body), visual_shape(c, body)
        link_args: dict[str, list[object]] = {
            key: []
            for key in (
                "linkMasses",
                "linkCollisionShapeIndices",
                "linkVisualShapeIndices",
                "linkPositions",
                "linkOrientations",
                "linkInertialFramePositions",
                "linkInertialFrameOrientations",
                "linkParentIndices",
                "linkJointTypes",
                "linkJointAxis",
            )
        }
        for link in links:
            joint = link.joint_spec()
            link_args["linkMasses"].append(link.mass)
            link_args["linkCollisionShapeIndices"].append(collision_shape(c, link))
            link_args["linkVisualShapeIndices"].append(visual_shape(c, link))
            link_args["linkPositions"].append(list(joint.origin.position))
            link_args["linkOrientations"].append(list(joint.origin.orientation))
            link_args["linkInertialFramePositions"].append(list(link.com or (0.0, 0.0, 0.0)))
            link_args["linkInertialFrameOrientations"].append([0.0, 0.0, 0.0, 1.0])
            link_args["linkParentIndices"].append(0)
            link_args["linkJointTypes"].append(pb.JOINT_PRISMATIC)
            link_args["linkJointAxis"].append(list(joint.axis))
        body_id = pb.createMultiBody(
            baseMass=body.mass,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            basePosition=body.pose.position,
            baseOrientation=body.pose.orientation,
            baseInertialFramePosition=list(body.com or (0.0, 0.0, 0.0)),
            physicsClientId=c,
            **(link_args if links else {}),
        )
        self._dynamics(body_id, -1, body)
        self._register(body, body_id, -1)
        for index, link in enumerate(links):
            joint = link.joint_spec()
            self._dynamics(body_id, index, link)
            pb.changeDynamics(
                body_id,
                index,
                jointLowerLimit=joint.lower,
                jointUpperLimit=joint.upper,
                physicsClientId=c,
            )
            pb.resetJointState(body_id, index, joint.position, 0.0, physicsClientId=c)
            # Sliding friction: a velocity motor with a small force holds the drawer where it is left.
            pb.setJointMotorControl2(
                body_id,
                index,
                pb.VELOCITY_CONTROL,
                targetVelocity=0.0,
                force=joint.friction,
                physicsClientId=c,
            )
            self._register(link, body_id, index)

    def _dynamics(self, body_id: int, link: int, body: BodySpec) -> None:
        extra: dict[str, object] = {}
        if body.inertia is not None:
            extra["localInertiaDiagonal"] = list(body.inertia)
        pb.changeDynamics(body_id, link, lateralFriction=body.friction, physicsClientId=self.client, **extra)

    def _register(self, body: BodySpec, body_id: int, link: int) -> None:
        self.specs[body.name] = body
        self.ids[body.name] = body_id
        self.links[body.name] = link
        self.names[(body_id, link)] = body.name

    def _add_particles(self) -> None:
        spec = self.scene.particles
        if spec is None:
            return
        c = self.client
        col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=spec.radius, physicsClientId=c)
        vis = pb.createVisualShape(
            pb.GEOM_SPHERE, radius=spec.radius, rgbaColor=spec.color, physicsClientId=c
        )
        for position in spec.positions:
            pid = pb.createMultiBody(
                baseMass=spec.mass,
                baseCollisionShapeIndex=col,
                baseVisualShapeIndex=vis,
                basePosition=position,
                # A plain rigid body, not a one-link multibody: about half the cost per step for 100+ spheres.
                useMaximalCoordinates=True,
                physicsClientId=c,
            )
            # Rolling resistance: a puddle comes to rest instead of rolling about like marbles.
            pb.changeDynamics(
                pid,
                -1,
                lateralFriction=spec.friction,
                rollingFriction=0.002,
                spinningFriction=0.002,
                restitution=0.0,
                physicsClientId=c,
            )
            pb.setCollisionFilterGroupMask(pid, -1, GROUP_PARTICLE, MASK_PARTICLE, physicsClientId=c)
            self.particle_ids.append(pid)
            self.names[(pid, -1)] = spec.name

    def _load_robot(self, q: np.ndarray) -> None:
        robot = load_robot(self.client, self.ids.get("pedestal"))
        self.robot, self.link_names = robot.body, robot.link_names
        self.arm_joints, self.finger_joints = robot.arm_joints, robot.finger_joints
        self.tcp_link, self.gripper_links = robot.tcp_link, robot.gripper_links
        for j in range(-1, pb.getNumJoints(self.robot, physicsClientId=self.client)):
            pb.changeDynamics(
                self.robot, j, linearDamping=0.0, angularDamping=0.0, physicsClientId=self.client
            )
        self.q = q.copy()
        self.set_joints(q)
        self.set_fingers(ur5e.MAX_OPENING)
        self.hold()

    def close(self) -> None:
        if self.client is not None and self.client >= 0:
            try:
                pb.disconnect(physicsClientId=self.client)
            finally:
                self.client = -1

    # --------------------------------------------------------------------------------------------- robot
    def set_joints(self, q: np.ndarray, velocities: np.ndarray | None = None) -> None:
        """Teleport the arm (kinematic use: mirrors, restoring a state)."""
        for k, j in enumerate(self.arm_joints):
            v = 0.0 if velocities is None else float(velocities[k])
            pb.resetJointState(self.robot, j, float(q[k]), v, physicsClientId=self.client)
        self.q = np.asarray(q, dtype=np.float64).copy()

    def joint_positions(self) -> np.ndarray:
        states = pb.getJointStates(self.robot, self.arm_joints, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def joint_velocities(self) -> np.ndarray:
        states = pb.getJointStates(self.robot, self.arm_joints, physicsClientId=self.client)
        return np.array([s[1] for s in states])

    def set_fingers(self, opening: float) -> None:
        half = max(0.0, min(ur5e.MAX_OPENING, opening)) / 2
        for j in self.finger_joints:
            pb.resetJointState(self.robot, j, half, 0.0, physicsClientId=self.client)
            pb.setJointMotorControl2(
                self.robot, j, pb.POSITION_CONTROL, targetPosition=half, force=60, physicsClientId=self.client
            )
        self.opening = 2 * half

    def hold(self, q: np.ndarray | None = None) -> None:
        """Servo the arm joints at ``q`` (default: where they are) so physics steps keep it there."""
        target = (self.q if q is None else np.asarray(q, dtype=np.float64)).copy()
        self.servo_target = target  # part of the state a rollback restores: it drives every later step
        pb.setJointMotorControlArray(
            self.robot,
            self.arm_joints,
            pb.POSITION_CONTROL,
            targetPositions=[float(x) for x in target],
            forces=[e * 4 for e in ur5e.JOINT_EFFORT],
            positionGains=[0.3] * 6,
            velocityGains=[1.0] * 6,
            physicsClientId=self.client,
        )

    def tcp(self, q: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        return self.kin.tcp_pose(self.q if q is None else q)

    def tcp_matrix(self, q: np.ndarray | None = None) -> np.ndarray:
        return self.kin.tcp_matrix(self.q if q is None else q)

    def link_pose(self, link: int) -> tuple[np.ndarray, np.ndarray]:
        state = pb.getLinkState(self.robot, link, computeForwardKinematics=True, physicsClientId=self.client)
        return np.array(state[4]), np.array(state[5])

    # -------------------------------------------------------------------------------------------- bodies
    def pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        body, link = self.ids[name], self.links[name]
        if link >= 0:
            state = pb.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=self.client)
            return np.array(state[4]), np.array(state[5])
        position, orientation = pb.getBasePositionAndOrientation(body, physicsClientId=self.client)
        com = self.specs[name].com
        if com is None:
            return np.array(position), np.array(orientation)
        # PyBullet reports the base's centre of mass; the body frame is offset from it by ``com``.
        return np.array(position) - quat_to_matrix(orientation) @ np.asarray(com), np.array(orientation)

    def set_pose(self, name: str, position: np.ndarray, orientation: np.ndarray) -> None:
        """Place a body's base (an articulated link is moved through ``set_joint`` instead)."""
        if self.links[name] >= 0:
            raise ValueError(f"{name} is an articulated link: set its joint position instead")
        com = self.specs[name].com
        if com is not None:
            position = np.asarray(position) + quat_to_matrix(orientation) @ np.asarray(com)
        pb.resetBasePositionAndOrientation(
            self.ids[name],
            [float(x) for x in position],
            [float(x) for x in orientation],
            physicsClientId=self.client,
        )

    def joint(self, name: str) -> float:
        return float(pb.getJointState(self.ids[name], self.links[name], physicsClientId=self.client)[0])

    def set_joint(self, name: str, position: float, velocity: float = 0.0) -> None:
        pb.resetJointState(self.ids[name], self.links[name], position, velocity, physicsClientId=self.client)

    def set_velocity(self, name: str, linear: np.ndarray, angular: np.ndarray) -> None:
        pb.resetBaseVelocity(
            self.ids[name],
            [float(x) for x in linear],
            [float(x) for x in angular],
            physicsClientId=self.client,
        )

    def velocity(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        body, link = self.ids[name], self.links[name]
        if link >= 0:
            state = pb.getLinkState(body, link, computeLinkVelocity=True, physicsClientId=self.client)
            return np.array(state[6]), np.array(state[7])
        linear, angular = pb.getBaseVelocity(body, physicsClientId=self.client)
        return np.array(linear), np.array(angular)

    def movable(self) -> list[str]:
        """Bodies that can move: every body with mass, articulated links included (particles are not bodies)."""
        return [name for name, spec in self.specs.items() if spec.mass > 0]

    def body_states(self) -> list[BodyState]:
        states = []
        for name in self.movable():
            position, orientation = self.pose(name)
            joint = self.joint(name) if self.links[name] >= 0 else None
            states.append(
                BodyState(name=name, position=tuple(position), orientation=tuple(orientation), joint=joint)
            )
        return states

    def particle_positions(self) -> np.ndarray:
        """(n, 3) particle centres (empty without particles)."""
        if not self.particle_ids:
            return np.zeros((0, 3))
        return np.array(
            [pb.getBasePositionAndOrientation(p, physicsClientId=self.client)[0] for p in self.particle_ids]
        )

    def set_particle_positions(self, positions: np.ndarray) -> None:
        """Put every particle at rest at its centre in ``positions`` (n, 3), in ``particle_ids`` order."""
        for pid, position in zip(self.particle_ids, np.asarray(positions, dtype=np.float64), strict=True):
            pb.resetBasePositionAndOrientation(
                pid, [float(v) for v in position], (0, 0, 0, 1), physicsClientId=self.client
            )
            pb.resetBaseVelocity(pid, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=self.client)

    def particle_speed(self) -> float:
        if not self.particle_ids:
            return 0.0
        return max(
            float(np.linalg.norm(pb.getBaseVelocity(p, physicsClientId=self.client)[0]))
            for p in self.particle_ids
        )

    def distance_to(self, name: str, point: np.ndarray) -> float:
        """The grasp rule's distance from ``point`` to the body (``shapes.grip_distance``)."""
        position, orientation = self.pose(name)
        return grip_distance(self.specs[name], position, orientation, point)

    # ------------------------------------------------------------------------------------------- grasping
    def graspable_at(self, point: np.ndarray, reach: float) -> str | None:
        """The graspable body nearest the TCP point if it is within ``reach`` (the grasp rule, shared by all)."""
        best, best_distance = None, math.inf
        for name, spec in self.specs.items():
            if not spec.graspable or name == self.attached:
                continue
            distance = self.distance_to(name, point)
            if distance <= reach and distance < best_distance:
                best, best_distance = name, distance
        return best

    def _gripper_pairs(self, name: str, enable: bool) -> None:
        for link in self.gripper_links:
            pb.setCollisionFilterPair(
                self.robot,
                self.ids[name],
                link,
                self.links[name],
                1 if enable else 0,
                physicsClientId=self.client,
            )

    def attach(self, name: str, physical: bool) -> None:
        """Rigidly attach ``name`` at its current pose relative to the TCP (non-slipping grasp, paper Eq. 4)."""
        position, orientation = self.pose(name)
        world_tcp = self.tcp_matrix()
        grasp_in_tcp = invert(world_tcp) @ pose_matrix(position, orientation)
        self.grasp_in_tcp = grasp_in_tcp
        self.attached = name
        self.gripper_closed = True
        self._gripper_pairs(name, enable=False)
        self.set_fingers(self._jaw_width(name))
        if physical:
            self._make_constraint(name, grasp_in_tcp)

    def _jaw_width(self, name: str) -> float:
        """Extent along the jaw axis of what the fingers close on: how far they close."""
        spec = self.specs[name]
        tcp_position, tcp_orientation = self.tcp()
        jaw_axis = quat_to_matrix(tcp_orientation)[:, 1]
        position, orientation = self.pose(name)
        rotation = quat_to_matrix(orientation)
        part = grip_part(spec, position, orientation, tcp_position)
        if part is not None:  # a compound held by one of its parts (a drawer's knob)
            rotation = rotation @ quat_to_matrix(part.pose.orientation)
            shape, size = part.shape, part.size
        elif spec.shape == "compound":
            shape, size = spec.envelope, spec.size
        elif spec.shape == "mesh":
            shape, size = "box", spec.size
        else:
            shape, size = spec.shape, spec.size
        local_axis = rotation.T @ jaw_axis
        if shape == "box":
            return float(np.sum(np.abs(local_axis) * np.asarray(size)))
        if shape == "cylinder":
            return float(
                2 * size[0] * math.hypot(local_axis[0], local_axis[1]) + size[1] * abs(local_axis[2])
            )
        return 2 * size[0]

    def _make_constraint(self, name: str, grasp_in_tcp: np.ndarray) -> None:
        """The fixed constraint that holds ``name`` at ``grasp_in_tcp`` (its pose in the TCP frame)."""
        position, orientation = matrix_pose(grasp_in_tcp)
        link = self.links[name]
        # The child's constraint frame is given relative to its centre of mass: put it on the body frame.
        child_com = [-float(x) for x in (self.specs[name].com or (0.0, 0.0, 0.0))]
        self._constraint = pb.createConstraint(
            self.robot,
            self.tcp_link,
            self.ids[name],
            link,
            pb.JOINT_FIXED,
            [0, 0, 0],
            parentFramePosition=[float(x) for x in position],
            childFramePosition=child_com,
            parentFrameOrientation=[float(x) for x in orientation],
            childFrameOrientation=[0, 0, 0, 1],
            physicsClientId=self.client,
        )
        pb.changeConstraint(self._constraint, maxForce=400, physicsClientId=self.client)

    def detach(self) -> str | None:
        released = self.attached
        if self._constraint is not None:
            pb.removeConstraint(self._constraint, physicsClientId=self.client)
            self._constraint = None
        if released is not None:
            self._gripper_pairs(released, enable=True)
        self.attached = None
        self.grasp_in_tcp = None
        self.gripper_closed = False
        self.set_fingers(ur5e.MAX_OPENING)
        return released

    def close_gripper_empty(self) -> None:
        self.gripper_closed = True
        self.set_fingers(0.0)

    def restore_attachment(
        self, attached: str | None, grasp_in_tcp: np.ndarray | None, physical: bool
    ) -> None:
        """Make the attachment exactly ``attached``/``grasp_in_tcp`` again (after a rollback)."""
        if attached is not None and grasp_in_tcp is None:
            raise StateError(f"restoring the grasp of {attached!r} needs its pose in the TCP frame")
        unchanged = attached == self.attached and (
            (grasp_in_tcp is None and self.grasp_in_tcp is None)
            or (
                grasp_in_tcp is not None
                and self.grasp_in_tcp is not None
                and np.array_equal(grasp_in_tcp, self.grasp_in_tcp)
            )
        )
        if unchanged and (self._constraint is not None) == (physical and attached is not None):
            return  # keep the very constraint: a recreated one would not carry the solver's warm start
        if self._constraint is not None:
            pb.removeConstraint(self._constraint, physicsClientId=self.client)
            self._constraint = None
        if self.attached is not None and self.attached != attached:
            self._gripper_pairs(self.attached, enable=True)
        self.attached = attached
        self.grasp_in_tcp = None if grasp_in_tcp is None else grasp_in_tcp.copy()
        if attached is not None:
            self._gripper_pairs(attached, enable=False)
            if physical and grasp_in_tcp is not None:  # checked above: an attachment has its transform
                self._make_constraint(attached, grasp_in_tcp)

    # -------------------------------------------------------------------------------------------- contacts
    def contacts(self, bodies: list[int]) -> list[Contact]:
        """Contacts involving any of ``bodies`` after a collision pass (no physics step)."""
        pb.performCollisionDetection(physicsClientId=self.client)
        return self.current_contacts(bodies)

    def current_contacts(self, bodies: list[int]) -> list[Contact]:
        """One entry per touching pair: its deepest penetration and its total normal force."""
        pairs: dict[tuple[str, str], tuple[float, float]] = {}
        queried: set[int] = set()
        for body in bodies:
            for point in pb.getContactPoints(bodyA=body, physicsClientId=self.client):
                if point[2] in queried:
                    continue  # already counted from the other body's side
                a = self._contact_name(point[1], point[3])
                b = self._contact_name(point[2], point[4])
                pair = (a, b) if a <= b else (b, a)
                depth, force = pairs.get(pair, (np.inf, 0.0))
                pairs[pair] = (min(depth, float(point[8])), force + float(point[9]))
            queried.add(body)
        return [Contact(a, b, depth, force) for (a, b), (depth, force) in pairs.items()]

    def touched_by_robot(self) -> set[str]:
        """The movable bodies the robot holds, or it or the body it holds touches now (after the last physics
        step): what a body knocked over by the robot is told apart by (re-registration past its bound, issue 30
        §3). A held body counts: the robot moved it, and a release can leave it anywhere."""
        held = self.attached
        bodies = [self.robot] + ([self.ids[held]] if held is not None else [])
        movable = set(self.movable())
        found = {held} if held is not None else set()
        for contact in self.current_contacts(bodies):
            for name in (contact.a, contact.b):
                if name in movable and contact.distance <= TOUCH_DISTANCE:
                    found.add(name)
        return found

    def _contact_name(self, body: int, link: int) -> str:
        if body == self.robot:
            return f"{ROBOT}:{self.link_names.get(link, str(link))}"
        return self.names.get((body, link), self.names.get((body, -1), str(body)))

    # --------------------------------------------------------------------------------------------- physics
    def step(self, count: int = 1) -> None:
        for _ in range(count):
            pb.stepSimulation(physicsClientId=self.client)
        self.q = self.joint_positions()

    def substeps_for(self, waypoints: np.ndarray, speed: float) -> int:
        """Physics steps per waypoint so that no gap between waypoints is crossed faster than ``speed`` (m/s)."""
        gaps = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
        widest = float(gaps.max()) if len(gaps) else 0.0
        return max(1, math.ceil(widest / (speed * self.time_step)))

    def follow(
        self,
        waypoints: np.ndarray,
        orientations: np.ndarray,
        *,
        substeps: int,
        max_joint_step: float,
        check: Callable[[int], None] | None = None,
        converge_steps: int = 40,
        angular_speed: float = DEFAULT_ANGULAR_SPEED,
    ) -> None:
        """Servo the TCP through the waypoints with physics (IK per waypoint, at least ``substeps`` steps each).

        A waypoint that turns the tool gets as many more steps as keep its rotation under ``angular_speed``
        (rad/s): a pour tilts the cup gently instead of flinging the water in a few steps.
        ``check(index)`` runs after every step and may raise to abort the motion (the twin's validation gate).
        Raises ``KinematicsError`` when a waypoint has no IK solution within ``max_joint_step`` of the last one.
        """
        q = self.servo_target.copy()
        for index in range(1, len(waypoints)):
            solution = self.kin.ik(waypoints[index], orientations[index], q, max_joint_step)
            if solution is None:
                raise KinematicsError(f"ik@{index}")
            turn = quat_angle(orientations[index - 1], orientations[index])
            steps = max(substeps, math.ceil(turn / (angular_speed * self.time_step)))
            # Stream targets interpolated between waypoints, as a servo at a fixed rate does: a target that jumps
            # a centimetre at a time jerks the arm (and whatever it carries) far harder than its speed suggests.
            for k in range(1, steps + 1):
                self.hold(q + (solution - q) * (k / steps))
                self.step()
                if check is not None:
                    check(index)
            q = solution
        for _ in range(converge_steps):  # let the servo settle on the last waypoint
            if float(np.max(np.abs(self.q - q))) < 1e-3:
                break
            self.step()

    def settle_particles(self, max_steps: int, speed: float = 0.05) -> None:
        """Step until every particle moves slower than ``speed`` (m/s), at most ``max_steps`` steps."""
        self._settle(max_steps, lambda: self.particle_speed() >= speed)

    def settle_body(self, name: str, max_steps: int, speed: float = 0.005) -> None:
        """Step until ``name`` moves slower than ``speed`` (m/s, and 10x that in rad/s), at most ``max_steps``."""

        def moving() -> bool:
            linear, angular = self.velocity(name)
            return float(np.linalg.norm(linear)) >= speed or float(np.linalg.norm(angular)) >= 10 * speed

        self._settle(max_steps, moving)

    def _settle(self, max_steps: int, moving: Callable[[], bool]) -> None:
        for start in range(0, max_steps, 10):
            if not moving():
                return
            self.step(min(10, max_steps - start))

    def gripper_action(self, command: str, reach: float) -> tuple[str | None, str | None]:
        """Close (attach the graspable body within ``reach`` of the TCP, or close on nothing) or open.

        Returns (grasped, released). Closing on nothing is a no-op on the world, not an error.
        """
        if command == "close" and self.attached is None:
            name = self.graspable_at(self.tcp()[0], reach)
            if name is None:
                self.close_gripper_empty()
                return None, None
            self.attach(name, physical=True)
            return name, None
        if command == "open":
            return None, self.detach()
        return None, None

    def finish_segment(
        self, gripper: str, reach: float, settle_steps: int, particle_settle_steps: int
    ) -> tuple[str | None, str | None]:
        """How a segment ends, the same in the twin's validation and the simulated world: the gripper action, a
        fixed settle only where the jaw acted (the arm has converged on its last target already), then a released
        body and the particles come to rest adaptively, each within ``particle_settle_steps`` (with 120 particles a
        physics step costs ~4 ms). Returns (grasped, released) as ``gripper_action`` does."""
        grasped, released = self.gripper_action(gripper, reach)
        if gripper != "none":
            self.step(settle_steps)
        if released is not None:
            # A body dropped into a bin may still fall: a state committed before it rests makes every later rollout
            # see it move (a tissue pack at 0.19 m/s after the fixed settle: every validation "disturbed").
            self.settle_body(released, particle_settle_steps)
        self.settle_particles(particle_settle_steps)
        return grasped, released

    def move_to(self, scene: SceneSpec) -> None:
        """Put every body, particle and the arm where ``scene`` has them, at rest (same bodies, new poses)."""
        for body in scene.bodies:
            if body.joint is not None:
                self.set_joint(body.name, body.joint.position)
            else:
                self.set_pose(body.name, np.array(body.pose.position), np.array(body.pose.orientation))
                if body.mass > 0:
                    self.set_velocity(body.name, np.zeros(3), np.zeros(3))
        if scene.particles is not None:
            for pid, position in zip(self.particle_ids, scene.particles.positions, strict=False):
                pb.resetBasePositionAndOrientation(
                    pid, list(position), (0, 0, 0, 1), physicsClientId=self.client
                )
                pb.resetBaseVelocity(pid, (0, 0, 0), (0, 0, 0), physicsClientId=self.client)
        q = np.asarray(scene.robot_joints, dtype=np.float64)
        self.set_joints(q)
        self.hold(q)
        self.scene = scene
        self.scene_id = scene_id(scene)

    # ---------------------------------------------------------------------------------------------- state
    def snapshot(self, episode_id: str, version: int) -> TwinState:
        position, orientation = self.tcp()
        grasp = None
        if self.grasp_in_tcp is not None:
            g_position, g_orientation = matrix_pose(self.grasp_in_tcp)
            grasp = Pose(position=tuple(g_position), orientation=tuple(g_orientation))
        return TwinState(
            episode_id=episode_id,
            scene_id=self.scene_id,
            version=version,
            joints=[float(x) for x in self.q],
            tcp=Pose(position=tuple(position), orientation=tuple(orientation)),
            gripper_closed=self.gripper_closed,
            opening=self.opening,
            attached=self.attached,
            grasp=grasp,
            bodies=self.body_states(),
            particles=[tuple(float(v) for v in p) for p in self.particle_positions()],
        )

    def apply(self, state: TwinState) -> None:
        """Mirror a published state exactly (render workers, oracle): poses, joints, jaw, particles; no physics."""
        self.attached = state.attached
        self.grasp_in_tcp = (
            None if state.grasp is None else pose_matrix(state.grasp.position, state.grasp.orientation)
        )
        self.gripper_closed = state.gripper_closed
        for body in state.bodies:
            if body.name not in self.ids:
                continue
            if self.links[body.name] >= 0:
                if body.joint is not None:
                    self.set_joint(body.name, body.joint)
            else:
                self.set_pose(body.name, np.array(body.position), np.array(body.orientation))
        for pid, position in zip(self.particle_ids, state.particles, strict=False):
            pb.resetBasePositionAndOrientation(pid, list(position), (0, 0, 0, 1), physicsClientId=self.client)
        self.q = np.asarray(state.joints, dtype=np.float64)
        for k, j in enumerate(self.arm_joints):
            pb.resetJointState(self.robot, j, float(self.q[k]), 0.0, physicsClientId=self.client)
        self.set_fingers(state.opening)

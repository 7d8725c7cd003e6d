"""A PyBullet world holding one scene: fixtures, task objects and the UR5e with its gripper.

One class serves every simulator user: the twin (kinematic sweeps and physics validation with rollback), the render
mirrors and the oracle (apply a published ``TwinState``, no physics), and the executor's simulated world (physics,
perturbed). Each ``World`` owns its own DIRECT client, so several live side by side in one process.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from shared.codec import encode
from shared.errors import KinematicsError
from shared.geometry import invert, matrix_pose, pose_matrix, quat_to_matrix
from shared.messages import BodySpec, BodyState, Pose, SceneSpec, TwinState
from shared.sim import cell, ur5e
from shared.sim.shapes import signed_distance

ROBOT = "robot"
PROXY_PARK = (0.0, 0.0, -50.0)  # where unused proxies wait, far below everything


def scene_id(scene: SceneSpec) -> str:
    """Content hash of a scene: mirrors rebuild only when it changes, tokens bind to it."""
    return hashlib.sha256(encode(scene)).hexdigest()[:16]


@dataclass(frozen=True)
class Contact:
    a: str  # "robot:<link>" or a body name
    b: str
    distance: float  # negative = penetration depth (the deepest point of the pair)
    force: float = 0.0  # total normal force, newtons (only meaningful after a physics step)


class World:
    def __init__(
        self,
        scene: SceneSpec,
        *,
        time_step: float = 1.0 / 240.0,
        gravity: bool = True,
        on_connect: Callable[[int], None] | None = None,
    ) -> None:
        self.client = pb.connect(pb.DIRECT)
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
        self._shapes: dict[str, int] = {}
        self.ids: dict[str, int] = {}
        self.names: dict[int, str] = {}
        self.attached: str | None = None
        self.grasp_in_tcp: np.ndarray | None = None  # object pose in the TCP frame (4x4) while attached
        self._constraint: int | None = None
        self.gripper_closed = False
        self.opening = ur5e.MAX_OPENING
        self.proxies: dict[str, int] = {}  # graspable body -> its kinematic stand-in for sweeps
        self._sweeping = False
        for body in scene.bodies:
            self._add_body(body)
        self._load_robot(np.asarray(scene.robot_joints, dtype=np.float64))
        for name in [n for n, s in self.specs.items() if s.graspable]:
            self._add_proxy(name)

    # ------------------------------------------------------------------------------------------ building
    def _add_body(self, body: BodySpec) -> None:
        c = self.client
        if body.shape == "box":
            half = [s / 2 for s in body.size]
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
            vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=body.color, physicsClientId=c)
        elif body.shape == "cylinder":
            radius, height = body.size
            col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=c)
            vis = pb.createVisualShape(
                pb.GEOM_CYLINDER, radius=radius, length=height, rgbaColor=body.color, physicsClientId=c
            )
        else:
            col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=body.size[0], physicsClientId=c)
            vis = pb.createVisualShape(
                pb.GEOM_SPHERE, radius=body.size[0], rgbaColor=body.color, physicsClientId=c
            )
        body_id = pb.createMultiBody(
            baseMass=body.mass,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            basePosition=body.pose.position,
            baseOrientation=body.pose.orientation,
            physicsClientId=c,
        )
        pb.changeDynamics(body_id, -1, lateralFriction=body.friction, physicsClientId=c)
        self.specs[body.name] = body
        self.ids[body.name] = body_id
        self.names[body_id] = body.name
        self._shapes[body.name] = col

    def _add_proxy(self, name: str) -> None:
        """A massless, invisible copy of a graspable body's collision shape, parked out of the scene.

        Kinematic sweeps carry the proxy instead of the held body, so filtering never teleports a dynamic body
        (PyBullet renormalizes a reset quaternion and zeroes velocities: the state would not be restored exactly).
        """
        proxy = pb.createMultiBody(
            baseMass=0,
            baseCollisionShapeIndex=self._shapes[name],
            baseVisualShapeIndex=-1,
            basePosition=PROXY_PARK,
            physicsClientId=self.client,
        )
        # A static body is not tested against static fixtures by default: give the proxy a dynamic body's filter.
        pb.setCollisionFilterGroupMask(proxy, -1, 1, -1, physicsClientId=self.client)
        pb.setCollisionFilterPair(proxy, self.ids[name], -1, -1, 0, physicsClientId=self.client)

        for link in range(-1, pb.getNumJoints(self.robot, physicsClientId=self.client)):
            if link in self.gripper_links:
                pb.setCollisionFilterPair(proxy, self.robot, -1, link, 0, physicsClientId=self.client)
        self.proxies[name] = proxy
        self.names[proxy] = name  # contacts of the proxy read as contacts of the body it stands for

    def _load_robot(self, q: np.ndarray) -> None:
        c = self.client
        flags = pb.URDF_USE_SELF_COLLISION | pb.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
        base_orientation = pb.getQuaternionFromEuler((0, 0, cell.ROBOT_BASE_YAW))
        self.robot = pb.loadURDF(
            str(ur5e.urdf_path()),
            cell.ROBOT_BASE,
            base_orientation,
            useFixedBase=True,
            flags=flags,
            physicsClientId=c,
        )
        self.names[self.robot] = ROBOT
        self.link_names: dict[int, str] = {-1: "base_link"}
        index_of: dict[str, int] = {}
        for j in range(pb.getNumJoints(self.robot, physicsClientId=c)):
            info = pb.getJointInfo(self.robot, j, physicsClientId=c)
            self.link_names[j] = info[12].decode()
            index_of[info[1].decode()] = j
        self.arm_joints = [index_of[name] for name in ur5e.JOINT_NAMES]
        self.finger_joints = [index_of["finger_left_joint"], index_of["finger_right_joint"]]
        self.tcp_link = index_of["tcp_joint"]
        self.gripper_links = {index_of["flange_joint"], *self.finger_joints, self.tcp_link}
        # The base stands on the pedestal: that contact is the mount, not a collision.
        pedestal = self.ids.get("pedestal")
        if pedestal is not None:
            for link in (-1, self.arm_joints[0]):
                pb.setCollisionFilterPair(self.robot, pedestal, link, -1, 0, physicsClientId=c)
        for j in range(-1, pb.getNumJoints(self.robot, physicsClientId=c)):
            pb.changeDynamics(self.robot, j, linearDamping=0.0, angularDamping=0.0, physicsClientId=c)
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
        """Teleport the arm (kinematic use: sweeps and mirrors); inside ``sweep()`` the held proxy follows."""
        for k, j in enumerate(self.arm_joints):
            v = 0.0 if velocities is None else float(velocities[k])
            pb.resetJointState(self.robot, j, float(q[k]), v, physicsClientId=self.client)
        self.q = np.asarray(q, dtype=np.float64).copy()
        if self._sweeping and self.attached is not None and self.grasp_in_tcp is not None:
            position, orientation = matrix_pose(self.tcp_matrix() @ self.grasp_in_tcp)
            pb.resetBasePositionAndOrientation(
                self.proxies[self.attached],
                [float(x) for x in position],
                [float(x) for x in orientation],
                physicsClientId=self.client,
            )

    @contextlib.contextmanager
    def sweep(self) -> Iterator[list[int]]:
        """A kinematic sweep: yields the bodies to check contacts for, and restores the arm exactly afterwards.

        The held body stays where it is, out of the contact checks; its proxy rides with the gripper instead.
        """
        saved_q, saved_v = self.q.copy(), self.joint_velocities()
        held = self.attached
        robot_links = range(-1, pb.getNumJoints(self.robot, physicsClientId=self.client))
        if held is not None:
            for link in robot_links:
                pb.setCollisionFilterPair(
                    self.robot, self.ids[held], link, -1, 0, physicsClientId=self.client
                )
        self._sweeping = True
        try:
            yield [self.robot] + ([self.proxies[held]] if held is not None else [])
        finally:
            self._sweeping = False
            self.set_joints(saved_q, saved_v)
            if held is not None:
                pb.resetBasePositionAndOrientation(
                    self.proxies[held], PROXY_PARK, (0, 0, 0, 1), physicsClientId=self.client
                )
                for link in robot_links:
                    if link not in self.gripper_links:
                        pb.setCollisionFilterPair(
                            self.robot, self.ids[held], link, -1, 1, physicsClientId=self.client
                        )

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
        position, orientation = pb.getBasePositionAndOrientation(self.ids[name], physicsClientId=self.client)
        return np.array(position), np.array(orientation)

    def set_pose(self, name: str, position: np.ndarray, orientation: np.ndarray) -> None:
        pb.resetBasePositionAndOrientation(
            self.ids[name],
            [float(x) for x in position],
            [float(x) for x in orientation],
            physicsClientId=self.client,
        )

    def set_velocity(self, name: str, linear: np.ndarray, angular: np.ndarray) -> None:
        pb.resetBaseVelocity(
            self.ids[name],
            [float(x) for x in linear],
            [float(x) for x in angular],
            physicsClientId=self.client,
        )

    def velocity(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        linear, angular = pb.getBaseVelocity(self.ids[name], physicsClientId=self.client)
        return np.array(linear), np.array(angular)

    def movable(self) -> list[str]:
        return [name for name, spec in self.specs.items() if spec.mass > 0]

    def body_states(self) -> list[BodyState]:
        states = []
        for name in self.movable():
            position, orientation = self.pose(name)
            states.append(BodyState(name=name, position=tuple(position), orientation=tuple(orientation)))
        return states

    def distance_to(self, name: str, point: np.ndarray) -> float:
        position, orientation = self.pose(name)
        return signed_distance(self.specs[name], position, orientation, point)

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

    def attach(self, name: str, physical: bool) -> None:
        """Rigidly attach ``name`` at its current pose relative to the TCP (non-slipping grasp, paper Eq. 6)."""
        position, orientation = self.pose(name)
        world_tcp = self.tcp_matrix()
        self.grasp_in_tcp = invert(world_tcp) @ pose_matrix(position, orientation)
        self.attached = name
        self.gripper_closed = True
        for link in self.gripper_links:
            pb.setCollisionFilterPair(self.robot, self.ids[name], link, -1, 0, physicsClientId=self.client)
        self.set_fingers(self._jaw_width(name))
        if physical:
            self._make_constraint()

    def _jaw_width(self, name: str) -> float:
        """Extent of the held body along the jaw axis: how far the fingers close on it."""
        spec = self.specs[name]
        _, tcp_orientation = self.tcp()
        jaw_axis = quat_to_matrix(tcp_orientation)[:, 1]
        _, orientation = self.pose(name)
        local_axis = quat_to_matrix(orientation).T @ jaw_axis
        if spec.shape == "box":
            return float(np.sum(np.abs(local_axis) * np.asarray(spec.size)))
        return 2 * spec.size[0]

    def _make_constraint(self) -> None:
        assert self.attached is not None and self.grasp_in_tcp is not None
        position, orientation = matrix_pose(self.grasp_in_tcp)
        self._constraint = pb.createConstraint(
            self.robot,
            self.tcp_link,
            self.ids[self.attached],
            -1,
            pb.JOINT_FIXED,
            [0, 0, 0],
            parentFramePosition=[float(x) for x in position],
            childFramePosition=[0, 0, 0],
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
            for link in self.gripper_links:
                pb.setCollisionFilterPair(
                    self.robot, self.ids[released], link, -1, 1, physicsClientId=self.client
                )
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
            for link in self.gripper_links:
                pb.setCollisionFilterPair(
                    self.robot, self.ids[self.attached], link, -1, 1, physicsClientId=self.client
                )
        self.attached = attached
        self.grasp_in_tcp = None if grasp_in_tcp is None else grasp_in_tcp.copy()
        if attached is not None:
            for link in self.gripper_links:
                pb.setCollisionFilterPair(
                    self.robot, self.ids[attached], link, -1, 0, physicsClientId=self.client
                )
            if physical:
                self._make_constraint()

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

    def _contact_name(self, body: int, link: int) -> str:
        if body == self.robot:
            return f"robot:{self.link_names.get(link, str(link))}"
        return self.names.get(body, str(body))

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
    ) -> None:
        """Servo the TCP through the waypoints with physics (IK per waypoint, ``substeps`` steps each).

        ``check(index)`` runs after every step and may raise to abort the motion (the twin's validation gate).
        Raises ``KinematicsError`` when a waypoint has no IK solution within ``max_joint_step`` of the last one.
        """
        q = self.q.copy()
        for index in range(1, len(waypoints)):
            solution = self.kin.ik(waypoints[index], orientations[index], q, max_joint_step)
            if solution is None:
                raise KinematicsError(f"ik@{index}")
            q = solution
            self.hold(q)
            for _ in range(substeps):
                self.step()
                if check is not None:
                    check(index)
        for _ in range(converge_steps):  # let the servo settle on the last waypoint
            if float(np.max(np.abs(self.q - q))) < 1e-3:
                break
            self.step()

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
        )

    def apply(self, state: TwinState) -> None:
        """Mirror a published state exactly (render workers, oracle): poses, joints, jaw; no physics."""
        self.attached = state.attached
        self.grasp_in_tcp = (
            None if state.grasp is None else pose_matrix(state.grasp.position, state.grasp.orientation)
        )
        self.gripper_closed = state.gripper_closed
        for body in state.bodies:
            if body.name in self.ids:
                self.set_pose(body.name, np.array(body.position), np.array(body.orientation))
        self.q = np.asarray(state.joints, dtype=np.float64)
        for k, j in enumerate(self.arm_joints):
            pb.resetJointState(self.robot, j, float(self.q[k]), 0.0, physicsClientId=self.client)
        self.set_fingers(state.opening)

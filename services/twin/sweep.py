"""A collision-only copy of a world for kinematic sweeps: the twin's feasibility filter (paper §III-A).

The filter must not change the planning state at all, and it must be fast. So it never touches the physics world:
``SweepScene`` is a second PyBullet client holding the robot and a static (mass 0) copy of every body, synced from
the physics world at the start of each filter call and never stepped. Because every copy is static, static-static
pairs (objects resting on the table or on each other) are never tested; only the robot and the held body are.
Particles (a liquid) are not copied: water does not block the arm.

While a body is held, its copy gets a dynamic body's collision filter and rides with the TCP (the grasp transform
of that moment). A held articulated link (a drawer by its knob) instead moves along its joint by the TCP's travel
along the joint axis; where the TCP leaves that line or the joint its range, the grasp would break and the sweep
reports it. Bodies resting on a held link (a screwdriver in the drawer) ride along with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.geometry import invert, matrix_pose, pose_matrix, quat_to_matrix
from shared.messages import BodySpec, SceneSpec
from shared.sim import cell, ur5e
from shared.sim.bodies import (
    GROUP_DYNAMIC,
    GROUP_STATIC,
    MASK_ALL,
    MASK_STATIC,
    ROBOT,
    Contact,
    collision_shape,
    load_robot,
)
from shared.sim.bullet import connect_direct, pb
from shared.sim.world import World

CARRY_DISTANCE = 0.003  # a body this close to a held link at the sweep's start rides along with it


@dataclass
class HeldLink:
    """A held articulated link: where it and the TCP started, its joint axis and range."""

    name: str
    start: np.ndarray  # link pose (4x4) at the sweep's start
    tcp_start: np.ndarray  # TCP pose (4x4) at the sweep's start
    axis: np.ndarray  # world joint axis (unit)
    joint: float  # joint position at the start
    lower: float
    upper: float


class SweepScene:
    """The robot and static copies of a scene's bodies, for contact queries at kinematic configurations."""

    def __init__(self, scene: SceneSpec) -> None:
        self.client = connect_direct()
        c = self.client
        self.kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
        self.specs: dict[str, BodySpec] = {}
        self.ids: dict[str, int] = {}
        self.names: dict[int, str] = {}
        for body in scene.bodies:
            # A static copy of every body; a link is its own body here, placed where its joint puts it.
            static = body.model_copy(update={"mass": 0.0, "joint": None})
            shape = collision_shape(c, static)
            body_id = pb.createMultiBody(
                baseMass=0,
                baseCollisionShapeIndex=shape,
                baseVisualShapeIndex=-1,
                basePosition=body.pose.position,
                baseOrientation=body.pose.orientation,
                physicsClientId=c,
            )
            pb.setCollisionFilterGroupMask(body_id, -1, GROUP_STATIC, MASK_STATIC, physicsClientId=c)
            self.specs[body.name] = body
            self.ids[body.name] = body_id
            self.names[body_id] = body.name
        robot = load_robot(c, self.ids.get("pedestal"))
        self.robot, self.link_names = robot.body, robot.link_names
        self.arm_joints, self.finger_joints, self.gripper_links = (
            robot.arm_joints,
            robot.finger_joints,
            robot.gripper_links,
        )
        self.held: str | None = None
        self.grasp_in_tcp: np.ndarray | None = None
        self.held_link: HeldLink | None = None
        self.carried: dict[str, np.ndarray] = {}  # body -> its pose in the held body's frame
        self._arm_values = [[0.0] for _ in self.arm_joints]

    def close(self) -> None:
        if self.client >= 0:
            try:
                pb.disconnect(physicsClientId=self.client)
            finally:
                self.client = -1

    def place_all(self, scene: SceneSpec) -> None:
        """Move every copy to its pose in ``scene`` (same bodies, new poses: a Real2Sim re-import)."""
        self._release()
        for body in scene.bodies:
            pb.resetBasePositionAndOrientation(
                self.ids[body.name], body.pose.position, body.pose.orientation, physicsClientId=self.client
            )

    # ------------------------------------------------------------------------------------------------ sync
    def sync(self, world: World) -> None:
        """Copy the physics world's configuration: body poses, arm, jaw, and what is held."""
        c = self.client
        for name in world.movable():
            position, orientation = world.pose(name)
            pb.resetBasePositionAndOrientation(
                self.ids[name], position.tolist(), orientation.tolist(), physicsClientId=c
            )
        self.set_arm(world.q)
        for j in self.finger_joints:
            pb.resetJointState(self.robot, j, world.opening / 2, 0.0, physicsClientId=c)
        self._release()
        if world.attached is not None and world.grasp_in_tcp is not None:
            self._hold(world, world.attached, world.grasp_in_tcp)

    def _hold(self, world: World, name: str, grasp_in_tcp: np.ndarray) -> None:
        c = self.client
        self.held, self.grasp_in_tcp = name, grasp_in_tcp.copy()
        copy = self.ids[name]
        pb.setCollisionFilterGroupMask(copy, -1, GROUP_DYNAMIC, MASK_ALL, physicsClientId=c)
        for link in self.gripper_links:
            pb.setCollisionFilterPair(self.robot, copy, link, -1, 0, physicsClientId=c)
        spec = self.specs[name]
        if spec.joint is None:
            return
        parent = self.ids[spec.joint.parent]
        pb.setCollisionFilterPair(copy, parent, -1, -1, 0, physicsClientId=c)
        start = pose_matrix(*world.pose(name))
        parent_rotation = quat_to_matrix(world.pose(spec.joint.parent)[1])
        axis = parent_rotation @ np.asarray(spec.joint.axis, dtype=np.float64)
        self.held_link = HeldLink(
            name=name,
            start=start,
            tcp_start=world.tcp_matrix(),
            axis=axis / np.linalg.norm(axis),
            joint=world.joint(name),
            lower=spec.joint.lower,
            upper=spec.joint.upper,
        )
        pb.performCollisionDetection(physicsClientId=c)
        inverse = invert(start)
        for other in world.movable():
            if other == name:
                continue
            near = pb.getClosestPoints(copy, self.ids[other], CARRY_DISTANCE, physicsClientId=c)
            if near:
                self.carried[other] = inverse @ pose_matrix(*world.pose(other))
                pb.setCollisionFilterPair(copy, self.ids[other], -1, -1, 0, physicsClientId=c)

    def _release(self) -> None:
        c = self.client
        if self.held is not None:
            copy = self.ids[self.held]
            pb.setCollisionFilterGroupMask(copy, -1, GROUP_STATIC, MASK_STATIC, physicsClientId=c)
            for link in self.gripper_links:
                pb.setCollisionFilterPair(self.robot, copy, link, -1, 1, physicsClientId=c)
            spec = self.specs[self.held]
            if spec.joint is not None:
                pb.setCollisionFilterPair(copy, self.ids[spec.joint.parent], -1, -1, 1, physicsClientId=c)
            for other in self.carried:
                pb.setCollisionFilterPair(copy, self.ids[other], -1, -1, 1, physicsClientId=c)
        self.held = None
        self.grasp_in_tcp = None
        self.held_link = None
        self.carried = {}

    # ----------------------------------------------------------------------------------------------- sweep
    def set_arm(self, q: np.ndarray) -> None:
        values = self._arm_values
        for k in range(6):
            values[k][0] = float(q[k])
        pb.resetJointStatesMultiDof(self.robot, self.arm_joints, values, physicsClientId=self.client)

    def place(self, world_tcp: np.ndarray, slack: float, angle_slack: float) -> str | None:
        """Put the held body where the TCP at ``world_tcp`` carries it; the reason it cannot be, or None."""
        if self.held is None or self.grasp_in_tcp is None:
            return None
        link = self.held_link
        if link is None:
            self._move(self.held, world_tcp @ self.grasp_in_tcp)
            return None
        travel = world_tcp[:3, 3] - link.tcp_start[:3, 3]
        along = float(travel @ link.axis)
        off_axis = float(np.linalg.norm(travel - along * link.axis))
        turn = _rotation_angle(link.tcp_start[:3, :3].T @ world_tcp[:3, :3])
        if off_axis > slack or turn > angle_slack:
            return f"detached:{link.name}"
        joint = link.joint + along
        if joint < link.lower - slack or joint > link.upper + slack:
            return f"joint_limit:{link.name}"
        moved = link.start.copy()
        moved[:3, 3] += along * link.axis
        self._move(link.name, moved)
        for other, relative in self.carried.items():
            self._move(other, moved @ relative)
        return None

    def _move(self, name: str, pose: np.ndarray) -> None:
        position, orientation = matrix_pose(pose)
        pb.resetBasePositionAndOrientation(
            self.ids[name], position.tolist(), orientation.tolist(), physicsClientId=self.client
        )

    def contacts(self) -> list[Contact]:
        """Contacts of the robot and the held body at the current configuration."""
        c = self.client
        pb.performCollisionDetection(physicsClientId=c)
        pairs: dict[tuple[str, str], float] = {}
        queried = [self.robot] + ([self.ids[self.held]] if self.held is not None else [])
        for k, body in enumerate(queried):
            for point in pb.getContactPoints(bodyA=body, physicsClientId=c):
                if k == 1 and point[2] == self.robot:
                    continue  # already counted from the robot's side
                a = self._name(point[1], point[3])
                b = self._name(point[2], point[4])
                pair = (a, b) if a <= b else (b, a)
                pairs[pair] = min(pairs.get(pair, math.inf), float(point[8]))
        return [Contact(a, b, depth) for (a, b), depth in pairs.items()]

    def _name(self, body: int, link: int) -> str:
        if body == self.robot:
            return f"{ROBOT}:{self.link_names.get(link, str(link))}"
        return self.names.get(body, str(body))


def _rotation_angle(r: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0)))

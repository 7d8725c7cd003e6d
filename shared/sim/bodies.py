"""What the PyBullet worlds are built from: collision groups, contacts, the bodies' shapes and the UR5e loader.

Shared by the physics world (``shared.sim.world``) and the twin's collision-only sweep scene, which must build
exactly the same collision geometry.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from shared.codec import encode
from shared.geometry import pose_matrix
from shared.messages import BodySpec, PartSpec, SceneSpec
from shared.sim import cell, ur5e
from shared.sim.bullet import pb

ROBOT = "robot"
# Collision groups (Bullet: a pair collides when each one's group is in the other's mask).
GROUP_DYNAMIC, GROUP_STATIC, GROUP_ROBOT, GROUP_PARTICLE = 1, 2, 8, 16
MASK_ALL = -1
MASK_STATIC = MASK_ALL ^ GROUP_STATIC  # static bodies are never tested against each other
MASK_PARTICLE = MASK_ALL ^ GROUP_ROBOT  # water does not push the gripper


def scene_id(scene: SceneSpec) -> str:
    """Content hash of a scene: mirrors rebuild only when it changes, tokens bind to it."""
    return hashlib.sha256(encode(scene)).hexdigest()[:16]


@dataclass(frozen=True)
class Contact:
    a: str  # "robot:<link>" or a body name
    b: str
    distance: float  # negative = penetration depth (the deepest point of the pair)
    force: float = 0.0  # total normal force, newtons (only meaningful after a physics step)


def _primitive_args(shape: str, size: list[float]) -> dict[str, object]:
    if shape == "box":
        return {"shapeType": pb.GEOM_BOX, "halfExtents": [s / 2 for s in size]}
    if shape == "cylinder":
        return {"shapeType": pb.GEOM_CYLINDER, "radius": size[0], "height": size[1]}
    return {"shapeType": pb.GEOM_SPHERE, "radius": size[0]}


def collision_shape(client: int, body: BodySpec) -> int:
    """The PyBullet collision shape of a body (shared by the physics world and the sweep's collision copy)."""
    if body.shape == "compound":
        return _shape_array(client, [p for p in body.parts if p.role != "visual"], None)
    if body.shape == "mesh":
        mesh = body.mesh_spec()
        vertices = [[float(v) for v in row] for row in mesh.vertices]
        if body.mass <= 0 and body.joint is None:  # static: the exact (possibly concave) triangles
            indices = [int(i) for i in mesh.faces.ravel()]
            return pb.createCollisionShape(
                pb.GEOM_MESH,
                vertices=vertices,
                indices=indices,
                flags=pb.GEOM_FORCE_CONCAVE_TRIMESH,
                physicsClientId=client,
            )
        return pb.createCollisionShape(pb.GEOM_MESH, vertices=vertices, physicsClientId=client)
    args = _primitive_args(body.shape, body.size)
    return pb.createCollisionShape(physicsClientId=client, **args)  # type: ignore[arg-type]


def visual_shape(client: int, body: BodySpec) -> int:
    if body.shape == "compound":
        return _shape_array(client, [p for p in body.parts if p.role != "collision"], body.color)
    if body.shape == "mesh":
        mesh = body.mesh_spec()
        return pb.createVisualShape(
            pb.GEOM_MESH,
            vertices=[[float(v) for v in row] for row in mesh.vertices],
            indices=[int(i) for i in mesh.faces.ravel()],
            rgbaColor=body.color,
            physicsClientId=client,
        )
    args = _primitive_args(body.shape, body.size)
    if body.shape == "cylinder":
        args["length"] = args.pop("height")
    return pb.createVisualShape(rgbaColor=body.color, physicsClientId=client, **args)  # type: ignore[arg-type]


def _shape_array(client: int, parts: list[PartSpec], color: tuple[float, ...] | None) -> int:
    types, halves, radii, lengths, positions, orientations, colors = [], [], [], [], [], [], []
    for part in parts:
        args = _primitive_args(part.shape, part.size)
        types.append(args["shapeType"])
        halves.append(args.get("halfExtents", [0.0, 0.0, 0.0]))
        radii.append(args.get("radius", 0.0))
        lengths.append(args.get("height", 0.0))
        positions.append(list(part.pose.position))
        orientations.append(list(part.pose.orientation))
        colors.append(list(part.color or color or (0.6, 0.6, 0.6, 1.0)))
    if color is None:
        return pb.createCollisionShapeArray(
            shapeTypes=types,
            halfExtents=halves,
            radii=radii,
            lengths=lengths,
            collisionFramePositions=positions,
            collisionFrameOrientations=orientations,
            physicsClientId=client,
        )
    return pb.createVisualShapeArray(
        shapeTypes=types,
        halfExtents=halves,
        radii=radii,
        lengths=lengths,
        visualFramePositions=positions,
        visualFrameOrientations=orientations,
        rgbaColors=colors,
        physicsClientId=client,
    )


def joint_frame(parent_pose: tuple[np.ndarray, np.ndarray], body: BodySpec, position: float) -> np.ndarray:
    """World pose (4x4) of an articulated link at joint ``position``, its parent at ``parent_pose``."""
    joint = body.joint_spec()
    axis = np.asarray(joint.axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    local = pose_matrix(joint.origin.position, joint.origin.orientation)
    local[:3, 3] += axis * position
    return pose_matrix(*parent_pose) @ local


@dataclass(frozen=True)
class RobotBody:
    """The UR5e as loaded into one PyBullet client: its body id and the links and joints the code addresses."""

    body: int
    link_names: dict[int, str]
    arm_joints: list[int]
    finger_joints: list[int]
    tcp_link: int
    gripper_links: set[int]


def load_robot(client: int, pedestal: int | None) -> RobotBody:
    """Load the generated UR5e URDF at the cell's base pose, with self-collision and the robot's collision group.

    Its base stands on the pedestal: that contact is the mount, not a collision, so the pair is filtered out.
    """
    flags = pb.URDF_USE_SELF_COLLISION | pb.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
    robot = pb.loadURDF(
        str(ur5e.urdf_path()),
        cell.ROBOT_BASE,
        pb.getQuaternionFromEuler((0, 0, cell.ROBOT_BASE_YAW)),
        useFixedBase=True,
        flags=flags,
        physicsClientId=client,
    )
    link_names: dict[int, str] = {-1: "base_link"}
    index_of: dict[str, int] = {}
    for j in range(pb.getNumJoints(robot, physicsClientId=client)):
        info = pb.getJointInfo(robot, j, physicsClientId=client)
        link_names[j] = info[12].decode()
        index_of[info[1].decode()] = j
    arm_joints = [index_of[name] for name in ur5e.JOINT_NAMES]
    finger_joints = [index_of["finger_left_joint"], index_of["finger_right_joint"]]
    tcp_link = index_of["tcp_joint"]
    for j in range(-1, pb.getNumJoints(robot, physicsClientId=client)):
        pb.setCollisionFilterGroupMask(robot, j, GROUP_ROBOT, MASK_ALL, physicsClientId=client)
    if pedestal is not None:
        for link in (-1, arm_joints[0]):
            pb.setCollisionFilterPair(robot, pedestal, link, -1, 0, physicsClientId=client)
    return RobotBody(
        robot,
        link_names,
        arm_joints,
        finger_joints,
        tcp_link,
        {index_of["flange_joint"], *finger_joints, tcp_link},
    )

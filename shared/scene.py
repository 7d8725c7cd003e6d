"""The scene model every service rebuilds a world from: bodies (primitives, compounds, meshes, joints, markers),
particles, the scene, and the twin's committed state of it. Wire messages (``shared.messages``) carry these; they
are re-exported there, so ``from shared.messages import SceneSpec`` keeps working.

Conventions as in ``shared.messages``: metres in the world frame, quaternions ``(x, y, z, w)`` as PyBullet's.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from shared.codec import Message, NDArray, shaped
from shared.errors import MessageError

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class Pose(Message):
    position: Vec3
    orientation: Quat = (0.0, 0.0, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------------- scene
Shape = Literal["box", "cylinder", "sphere"]
SIZE_COUNT = {"box": 3, "cylinder": 2, "sphere": 1}
MAX_PARTS = 16  # PyBullet builds at most 16 primitives into one compound shape (more crash the client)


def _positive_sizes(value: list[float]) -> list[float]:
    if not value or any(not (v > 0) for v in value):
        raise ValueError("every size component must be > 0")
    return value


def _check_size(shape: str, size: list[float]) -> None:
    if len(size) != SIZE_COUNT[shape]:
        raise ValueError(f"a {shape} needs {SIZE_COUNT[shape]} size values, got {len(size)}")


class PartSpec(Message):
    """One primitive of a compound body, posed in the body's frame."""

    shape: Shape
    size: list[float]  # as BodySpec.size for the same shape
    pose: Pose = Field(default_factory=lambda: Pose(position=(0.0, 0.0, 0.0)))
    color: tuple[float, float, float, float] | None = None  # None: the body's colour
    grip: bool = True  # whether a closing jaw catches this part (a drawer's handle, not its walls)
    # "visual": drawn only (a smooth outline over a coarser collision polygon); "collision": collides only
    role: Literal["both", "visual", "collision"] = "both"

    _positive = field_validator("size")(_positive_sizes)

    @model_validator(mode="after")
    def _size_matches_shape(self) -> PartSpec:
        _check_size(self.shape, self.size)
        return self


class MeshSpec(Message):
    """A triangle mesh in the body's frame (metres), carried inline so that every host can rebuild the body."""

    vertices: NDArray  # (n, 3)
    faces: NDArray  # (m, 3) vertex indices
    source: str = ""  # where it came from (a file name), for people

    @field_validator("vertices")
    @classmethod
    def _vertices(cls, value: np.ndarray) -> np.ndarray:
        array = shaped(value, 3, "vertices")
        if len(array) < 4:
            raise ValueError("a mesh needs at least 4 vertices")
        return array

    @field_validator("faces")
    @classmethod
    def _faces(cls, value: np.ndarray) -> np.ndarray:
        if value.ndim != 2 or value.shape[1] != 3 or len(value) < 4:
            raise ValueError(f"faces: expected shape (m >= 4, 3), got {value.shape}")
        if value.dtype.kind == "f" and not np.array_equal(value, np.round(value)):
            raise ValueError("faces: vertex indices must be integers")
        return value.astype(np.int64, copy=False)

    @model_validator(mode="after")
    def _indices_in_range(self) -> MeshSpec:
        if int(self.faces.min()) < 0 or int(self.faces.max()) >= len(self.vertices):
            raise ValueError(f"faces: vertex index out of range 0..{len(self.vertices) - 1}")
        return self


class JointSpec(Message):
    """An articulated body is a link of its ``parent`` body (a drawer of its cabinet), moving on one joint."""

    parent: str
    kind: Literal["prismatic"] = "prismatic"
    axis: Vec3 = (1.0, 0.0, 0.0)  # unit, in the parent's frame
    origin: Pose  # the link frame in the parent's frame at joint position 0
    lower: float = 0.0
    upper: float
    position: float = 0.0  # the initial joint position
    friction: float = Field(1.0, ge=0, description="force (N) that resists sliding")

    @model_validator(mode="after")
    def _range(self) -> JointSpec:
        if not self.lower < self.upper:
            raise ValueError("joint lower must be < upper")
        if not self.lower <= self.position <= self.upper:
            raise ValueError("joint position must lie within lower..upper")
        if not np.linalg.norm(self.axis) > 1e-9:
            raise ValueError("joint axis must not be zero")
        return self


class MarkerSpec(Message):
    """A square fiducial (ArUco) fixed on a body: its id, its black square's side and its pose in the body frame.

    The marker frame is OpenCV's: origin at the square's centre, z out of the printed face, x to the right, y up as
    the marker is printed (``cv2.aruco.generateImageMarker``). The default pose is the centre of a body's top face.
    """

    id: int = Field(ge=0, le=999)
    size: float = Field(gt=0.005, le=0.5, description="side of the black square, metres")
    pose: Pose | None = None  # None: centred on the top face, facing up


class BodySpec(Message):
    """One rigid body of a scene, enough for any service to rebuild it (twin, render mirrors, oracle, sim world).

    ``compound`` bodies are a union of primitive ``parts`` (rings, cups, bins, a slotted board, a maze, a drawer);
    their ``size`` is the solid ``envelope`` around the parts (box extents, or cylinder radius and height), which
    stacking heights, footprints and, for ``grip == "envelope"``, the grasp rule use. ``mesh`` bodies carry their
    triangles inline; their ``size`` is the mesh's bounding box, centred on the body frame. A body with a ``joint``
    is a link of another body (a drawer in its cabinet); its ``pose`` is then derived from the joint position.
    """

    name: str
    shape: Literal["box", "cylinder", "sphere", "compound", "mesh"]
    # box: full extents (x, y, z); cylinder: (radius, height); sphere: (radius,); compound: the envelope's size;
    # mesh: bounding-box extents
    size: list[float]
    color: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)
    mass: float = 0.0  # 0 = static fixture
    friction: float = 0.8
    pose: Pose
    graspable: bool = False
    label: str = ""  # human name used in prompts and Set-of-Mark labels
    parts: list[PartSpec] = Field(default_factory=list)
    envelope: Shape = "box"  # compound: the solid shape ``size`` describes
    grip: Literal["shape", "envelope"] = (
        "shape"  # what a closing jaw catches: the parts, or the solid envelope
    )
    mesh: MeshSpec | None = None
    joint: JointSpec | None = None
    com: Vec3 | None = None  # centre of mass in the body frame (default: the frame origin)
    inertia: Vec3 | None = (
        None  # principal moments about the centre of mass, kg m^2 (default: from the shape)
    )
    marker: MarkerSpec | None = None  # a fiducial printed on it, for the aruco perception source

    _positive = field_validator("size")(_positive_sizes)

    @model_validator(mode="after")
    def _size_matches_shape(self) -> BodySpec:
        if self.shape == "compound":
            _check_size(self.envelope, self.size)
            if not self.parts:
                raise ValueError("a compound body needs at least one part")
            for role in ("visual", "collision"):
                count = sum(
                    1 for p in self.parts if p.role != ("collision" if role == "visual" else "visual")
                )
                if count > MAX_PARTS:
                    raise ValueError(f"parts: {count} {role} parts, at most {MAX_PARTS}")
                if count == 0:
                    raise ValueError(f"parts: a compound needs at least one {role} part")
        elif self.shape == "mesh":
            _check_size("box", self.size)
            if self.mesh is None:
                raise ValueError("a mesh body needs its mesh")
        else:
            _check_size(self.shape, self.size)
        if self.joint is not None and self.mass <= 0:
            raise ValueError("an articulated link needs a mass > 0")
        return self

    def mesh_spec(self) -> MeshSpec:
        """The triangles of a ``mesh`` body (validation guarantees them)."""
        if self.mesh is None:
            raise MessageError(f"body {self.name!r} is a {self.shape}, not a mesh with triangles")
        return self.mesh

    def joint_spec(self) -> JointSpec:
        """The joint of an articulated link."""
        if self.joint is None:
            raise MessageError(f"body {self.name!r} is not an articulated link (it has no joint)")
        return self.joint


class ParticleSpec(Message):
    """Small spheres standing in for a liquid (water pouring): they collide with the scene but not the robot."""

    name: str
    label: str = ""
    radius: float = Field(gt=0)
    mass: float = Field(gt=0)
    friction: float = 0.1
    color: tuple[float, float, float, float] = (0.3, 0.55, 0.95, 1.0)
    positions: list[Vec3] = Field(min_length=1)


class SceneSpec(Message):
    task: str
    seed: int
    bodies: list[BodySpec]
    robot_joints: list[float]  # initial joint state (6)
    particles: ParticleSpec | None = None

    @property
    def movable(self) -> list[BodySpec]:
        return [b for b in self.bodies if b.mass > 0]

    def marks(self) -> list[tuple[int, str, str]]:
        """Set-of-Mark numbering: (number, body name, label) for every movable (task-relevant) body, from 1.

        The one numbering: the render farm draws it, prompts name it (``TaskContext.marks``)."""
        return [(k, b.name, b.label or b.name) for k, b in enumerate(self.movable, start=1)]


class BodyState(Message):
    name: str
    position: Vec3
    orientation: Quat
    joint: float | None = None  # articulated links: the joint position (the pose follows from it)


class TwinState(Message):
    """A committed planning state, published on every change and mirrored by render workers and the oracle."""

    episode_id: str
    scene_id: str
    version: int
    joints: list[float]
    tcp: Pose
    gripper_closed: bool
    opening: float = 0.085  # jaw opening in metres (what the mirrors draw)
    attached: str | None = None
    grasp: Pose | None = (
        None  # object pose in the TCP frame while attached: the O_T_E of paper Eq. 4, inverted
    )
    bodies: list[BodyState]
    particles: list[Vec3] = Field(default_factory=list)  # liquid particle centres (water pouring)

    def body(self, name: str) -> BodyState:
        for body in self.bodies:
            if body.name == name:
                return body
        raise KeyError(name)

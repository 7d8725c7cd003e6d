"""The objects of a task file: geometry, mass, friction, colour, reset ranges, grasp conventions.

Shapes: ``box``, ``cylinder``, ``sphere`` (primitives); ``ring`` (a tape roll), ``cup`` (cups and bowls), ``bin``,
``board`` (a plate with rectangular slots), ``maze`` (walls on the table), ``drawer`` (a cabinet and its drawer on a
prismatic joint: two bodies), ``compound`` (explicit parts) and ``mesh`` (an OBJ/STL file). Round and hollow things
are compounds of boxes (``shared.sim.assets``). Each object knows its own envelope, symmetry, floor and cavity.
"""

from __future__ import annotations

import abc
import functools
import math
from pathlib import Path
from typing import Annotated, Literal, Protocol

import numpy as np
from pydantic import Field, PrivateAttr, model_validator

from shared.config import PROJECT_ROOT, ConfigModel
from shared.errors import TaskError
from shared.geometry import matrix_pose, pose_matrix, quat_from_yaw
from shared.messages import MAX_PARTS, BodySpec, JointSpec, MarkerSpec, MeshSpec, PartSpec, Pose
from shared.sim import assets, ur5e
from shared.sim.shapes import grip_distance, half_height

TASKS_DIR = PROJECT_ROOT / "configs" / "tasks"  # the task files, and the folder their mesh paths start from
# A closing jaw catches a graspable body whose surface is this close to the TCP (or that surrounds it).
GRASP_REACH = 0.008
PLACE_CLEARANCE = 0.006  # a placed body is released this far above its support
GRIP_ABOVE_BOTTOM = ur5e.FINGERTIP_BELOW_TCP + 0.003  # fingertips stay 3 mm above what the object stands on
Color = tuple[float, float, float, float]
Range = tuple[float, float]


def below_rim(body: BodySpec, local: np.ndarray) -> bool:
    """A point (the body's frame) between the body's bottom and a centimetre above its top."""
    return bool(-half_height(body) < local[2] < half_height(body) + 0.01)


def inside_envelope(body: BodySpec, local: np.ndarray) -> bool:
    """A point (the body's frame) inside the body's envelope: what a solid body, or a link, "holds"."""
    envelope = body.model_copy(update={"grip": "envelope"})
    return grip_distance(envelope, np.zeros(3), np.array([0, 0, 0, 1.0]), local) < 0


class ObjectBase(ConfigModel):
    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    label: str
    color: Color = (0.6, 0.6, 0.6, 1.0)
    mass: float = Field(0.1, ge=0, description="kg; 0 = a static fixture")
    friction: float = Field(0.8, gt=0)
    graspable: bool = False
    x: Range = Field(
        description="reset range of the x position, metres (world, or the relative_to body's frame)"
    )
    y: Range
    yaw_deg: Range = (0.0, 0.0)
    relative_to: str | None = Field(
        None, description="sample x/y/yaw in this body's frame, resting on its floor"
    )
    grasp_point: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="where the TCP grips, in the object's frame"
    )
    grasp_axis_deg: float | None = Field(
        None,
        description="jaw closing direction in the object's frame (deg from its x axis); default: short side",
    )
    yaw_symmetry_deg: float | None = Field(None, gt=0, le=360, description="yaw period of the object's shape")
    marker: MarkerSpec | None = Field(
        None,
        description="an ArUco marker printed on the object (id, size; pose in the object's frame, default: the "
        "centre of its top face): what the aruco perception source sees",
    )

    @model_validator(mode="after")
    def _ranges(self) -> ObjectBase:
        for field in ("x", "y", "yaw_deg"):
            low, high = getattr(self, field)
            if low > high:
                raise ValueError(f"{field}: the range's low end {low} is above its high end {high}")
        return self

    def parts(self) -> list[PartSpec] | None:
        """The compound's parts (None: a primitive)."""
        return None

    @abc.abstractmethod
    def envelope(self) -> tuple[str, list[float]]:
        """The primitive (shape, size) the object's reset placement and grasp rule measure."""

    def bodies(self, position: tuple[float, float, float], yaw: float) -> list[BodySpec]:
        shape, size = self.envelope()
        parts = self.parts()
        return [
            BodySpec(
                name=self.name,
                shape="compound" if parts is not None else shape,  # type: ignore[arg-type]
                size=size,
                color=self.color,
                mass=self.mass,
                friction=self.friction,
                graspable=self.graspable,
                label=self.label,
                pose=Pose(position=position, orientation=tuple(quat_from_yaw(yaw))),
                parts=parts or [],
                envelope=shape,  # type: ignore[arg-type]
                grip=self.grip(),
                marker=self.marker,
            )
        ]

    def grip(self) -> Literal["shape", "envelope"]:
        return "shape"

    def floor_height(self) -> float:
        """Height of the surface inside the object that contents rest on, above its bottom (containers)."""
        return self.envelope_height()

    def envelope_height(self) -> float:
        shape, size = self.envelope()
        return size[2] if shape == "box" else (size[1] if shape == "cylinder" else 2 * size[0])

    def symmetry(self) -> float | None:
        """Yaw period (radians) under which the object looks the same; None: every yaw (round things)."""
        if self.yaw_symmetry_deg is not None:
            return math.radians(self.yaw_symmetry_deg)
        return 2 * math.pi

    def holds(self, body: BodySpec, local: np.ndarray) -> bool:
        """Whether a point in the object's frame lies within its walls and below its rim (a little above counts).

        ``body`` is the object's body in the scene. A solid object "holds" what lies inside its envelope.
        """
        return below_rim(body, local) and self._holds_horizontally(body, local)

    def _holds_horizontally(self, body: BodySpec, local: np.ndarray) -> bool:
        return inside_envelope(body, local)


class BoxObject(ObjectBase):
    shape: Literal["box"]
    size: tuple[float, float, float] = Field(description="full extents x, y, z, metres")

    def envelope(self) -> tuple[str, list[float]]:
        return "box", list(self.size)

    def symmetry(self) -> float | None:
        if self.yaw_symmetry_deg is not None:
            return math.radians(self.yaw_symmetry_deg)
        return math.pi / 2 if abs(self.size[0] - self.size[1]) < 1e-6 else math.pi


class CylinderObject(ObjectBase):
    shape: Literal["cylinder"]
    size: tuple[float, float] = Field(description="radius, height")

    def envelope(self) -> tuple[str, list[float]]:
        return "cylinder", list(self.size)

    def symmetry(self) -> float | None:
        return math.radians(self.yaw_symmetry_deg) if self.yaw_symmetry_deg else None


class SphereObject(ObjectBase):
    shape: Literal["sphere"]
    size: tuple[float] = Field(description="radius")

    def envelope(self) -> tuple[str, list[float]]:
        return "sphere", list(self.size)


class RingObject(ObjectBase):
    """A tape roll: a round wall; a jaw around it grips its outside."""

    shape: Literal["ring"]
    outer_radius: float = Field(gt=0)
    inner_radius: float = Field(gt=0)
    height: float = Field(gt=0)
    segments: int = Field(16, ge=6, le=16, description="boxes drawn")
    collision_segments: int = Field(
        8, ge=6, le=16, description="boxes that collide (fewer: cheaper contacts)"
    )

    @model_validator(mode="after")
    def _radii(self) -> RingObject:
        if self.inner_radius >= self.outer_radius:
            raise ValueError("inner_radius must be smaller than outer_radius")
        return self

    def parts(self) -> list[PartSpec]:
        return assets.ring(
            self.outer_radius, self.inner_radius, self.height, self.segments, self.collision_segments
        )

    def envelope(self) -> tuple[str, list[float]]:
        return "cylinder", [self.outer_radius, self.height]

    def grip(self) -> Literal["shape", "envelope"]:
        return "envelope"

    def symmetry(self) -> float | None:
        # Round (the polygon's corners do not matter to anyone), unless the task gives it a period: a roll whose
        # jaw's axis matters (tape_stacking's holder) has the jaw's half turn.
        return math.radians(self.yaw_symmetry_deg) if self.yaw_symmetry_deg else None


class CupObject(ObjectBase):
    """A cup or a bowl: a disc bottom and a round wall, open at the top."""

    shape: Literal["cup"]
    outer_radius: float = Field(gt=0)
    height: float = Field(gt=0)
    wall: float = Field(0.004, gt=0)
    bottom: float = Field(0.005, gt=0)
    segments: int = Field(12, ge=6, le=15, description="wall boxes (plus the bottom: at most 16 parts)")

    @model_validator(mode="after")
    def _walls(self) -> CupObject:
        if self.wall >= self.outer_radius or self.bottom >= self.height:
            raise ValueError("wall must be thinner than outer_radius and bottom thinner than height")
        return self

    def parts(self) -> list[PartSpec]:
        return assets.cup(self.outer_radius, self.height, self.wall, self.bottom, self.segments)

    def envelope(self) -> tuple[str, list[float]]:
        return "cylinder", [self.outer_radius, self.height]

    def grip(self) -> Literal["shape", "envelope"]:
        return "envelope"

    def floor_height(self) -> float:
        return self.bottom

    def inner_radius(self) -> float:
        return assets.cup_inner_radius(self.outer_radius, self.wall)

    def _holds_horizontally(self, body: BodySpec, local: np.ndarray) -> bool:
        return math.hypot(local[0], local[1]) < self.inner_radius()

    def symmetry(self) -> float | None:
        return None


class BinObject(ObjectBase):
    shape: Literal["bin"]
    size: tuple[float, float, float]
    wall: float = Field(0.006, gt=0)
    bottom: float = Field(0.006, gt=0)

    def parts(self) -> list[PartSpec]:
        return assets.open_box(self.size, self.wall, self.bottom)

    def envelope(self) -> tuple[str, list[float]]:
        return "box", list(self.size)

    def floor_height(self) -> float:
        return self.bottom

    def _holds_horizontally(self, body: BodySpec, local: np.ndarray) -> bool:
        return abs(local[0]) < self.size[0] / 2 - self.wall and abs(local[1]) < self.size[1] / 2 - self.wall


class SlotSpec(ConfigModel):
    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    x: float
    y: float
    width: float = Field(gt=0, description="along the board's x")
    depth: float = Field(gt=0, description="along the board's y")


class BoardObject(ObjectBase):
    """A plate with rectangular through-slots (shape matching)."""

    shape: Literal["board"]
    size: tuple[float, float, float]
    slots: list[SlotSpec] = Field(min_length=1)

    @model_validator(mode="after")
    def _slots_inside(self) -> BoardObject:
        try:
            assets.slotted_board(self.size, [assets.Slot(s.x, s.y, s.width, s.depth) for s in self.slots])
        except ValueError as exc:
            raise ValueError(f"slots: {exc}") from None
        return self

    def parts(self) -> list[PartSpec]:
        return assets.slotted_board(self.size, [assets.Slot(s.x, s.y, s.width, s.depth) for s in self.slots])

    def envelope(self) -> tuple[str, list[float]]:
        return "box", list(self.size)

    def slot(self, name: str) -> SlotSpec:
        for slot in self.slots:
            if slot.name == name:
                return slot
        raise KeyError(name)


class MazeObject(ObjectBase):
    """Walls standing on the table; ``walls`` are segments [x0, y0, x1, y1] in the maze frame."""

    shape: Literal["maze"]
    walls: list[tuple[float, float, float, float]] = Field(min_length=1)
    wall_thickness: float = Field(0.012, gt=0)
    wall_height: float = Field(0.05, gt=0)

    def parts(self) -> list[PartSpec]:
        return assets.walls(self.walls, self.wall_thickness, self.wall_height)

    def floor_height(self) -> float:
        return 0.0  # no floor: what is in the maze stands on the table

    def envelope(self) -> tuple[str, list[float]]:
        xs = [v for w in self.walls for v in (w[0], w[2])]
        ys = [v for w in self.walls for v in (w[1], w[3])]
        # The frame is the maze's own: walls are centred on it only if the layout is; the envelope bounds them all.
        half_x = max(abs(min(xs)), abs(max(xs))) + self.wall_thickness
        half_y = max(abs(min(ys)), abs(max(ys))) + self.wall_thickness
        return "box", [2 * half_x, 2 * half_y, self.wall_height]


class DrawerObject(ObjectBase):
    """A cabinet (this object, static) with a drawer (``drawer_name``) sliding out of its front (local -x)."""

    shape: Literal["drawer"]
    size: tuple[float, float, float] = Field(description="the cabinet's outer extents")
    wall: float = Field(0.01, gt=0)
    drawer_height: float = Field(gt=0)
    drawer_name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    drawer_label: str
    drawer_color: Color = (0.8, 0.7, 0.55, 1.0)
    drawer_mass: float = Field(0.4, gt=0)
    travel: float = Field(gt=0, description="how far the drawer can be pulled out, metres")
    opening: float = Field(0.0, ge=0, description="how far it is out at reset")
    slide_friction: float = Field(1.0, ge=0, description="force (N) that resists sliding")

    @model_validator(mode="after")
    def _fits(self) -> DrawerObject:
        if self.drawer_height + 2 * self.wall >= self.size[2]:
            raise ValueError("drawer_height must leave room for the cabinet's floor and top")
        if self.opening > self.travel:
            raise ValueError("opening must not exceed travel")
        return self

    @property
    def geometry(self) -> assets.DrawerGeometry:
        return assets.DrawerGeometry(cabinet=self.size, wall=self.wall, drawer_height=self.drawer_height)

    def envelope(self) -> tuple[str, list[float]]:
        return "box", list(self.size)

    def bodies(self, position: tuple[float, float, float], yaw: float) -> list[BodySpec]:
        geometry = self.geometry
        orientation = tuple(quat_from_yaw(yaw))
        origin = geometry.drawer_origin()
        cabinet = BodySpec(
            name=self.name,
            shape="compound",
            size=list(self.size),
            color=self.color,
            mass=0.0,
            friction=self.friction,
            label=self.label,
            pose=Pose(position=position, orientation=orientation),
            parts=geometry.cabinet_parts(),
        )
        joint = JointSpec(
            parent=self.name,
            axis=(-1.0, 0.0, 0.0),
            origin=Pose(position=origin),
            lower=0.0,
            upper=self.travel,
            position=self.opening,
            friction=self.slide_friction,
        )
        link_pose = pose_matrix(position, orientation) @ pose_matrix(
            (origin[0] - self.opening, origin[1], origin[2]), (0, 0, 0, 1)
        )
        link_position, link_orientation = matrix_pose(link_pose)
        drawer = BodySpec(
            name=self.drawer_name,
            shape="compound",
            size=list(geometry.drawer),
            color=self.drawer_color,
            mass=self.drawer_mass,
            friction=self.friction,
            graspable=True,
            label=self.drawer_label,
            pose=Pose(position=tuple(link_position), orientation=tuple(link_orientation)),
            parts=geometry.drawer_parts(),
            joint=joint,
        )
        return [cabinet, drawer]


class CompoundPart(ConfigModel):
    shape: Literal["box", "cylinder", "sphere"]
    size: list[float]
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    color: Color | None = None
    grip: bool = True


class CompoundObject(ObjectBase):
    """Explicit parts in the object's frame (e.g. a screwdriver: handle and shaft); the envelope bounds them."""

    shape: Literal["compound"]
    parts_: list[CompoundPart] = Field(alias="parts", min_length=1)
    envelope_size: tuple[float, float, float] = Field(description="box extents bounding the parts, centred")

    @model_validator(mode="after")
    def _few_parts(self) -> CompoundObject:
        if len(self.parts_) > MAX_PARTS:
            raise ValueError(
                f"parts: {len(self.parts_)} parts, at most {MAX_PARTS} (PyBullet's compound limit)"
            )
        return self

    def parts(self) -> list[PartSpec]:
        try:
            return [
                PartSpec(
                    shape=p.shape,
                    size=p.size,
                    pose=Pose(position=p.position, orientation=tuple(quat_from_yaw(math.radians(p.yaw_deg)))),
                    color=p.color,
                    grip=p.grip,
                )
                for p in self.parts_
            ]
        except ValueError as exc:
            raise TaskError(f"object {self.name}: parts: {exc}") from None

    def envelope(self) -> tuple[str, list[float]]:
        return "box", list(self.envelope_size)


class MeshObject(ObjectBase):
    """A mesh from an OBJ or STL file (relative to the task file's folder), recentred on its bounding box."""

    shape: Literal["mesh"]
    mesh: str
    scale: float = Field(1.0, gt=0)
    _base: Path = PrivateAttr(default=TASKS_DIR)

    def path(self) -> Path:
        candidate = Path(self.mesh)
        return candidate if candidate.is_absolute() else self._base / candidate

    @functools.cached_property
    def _loaded(self) -> MeshSpec:
        from shared.sim.meshes import load_mesh

        return load_mesh(self.path(), self.scale).centred()[0]

    def _mesh(self) -> MeshSpec:
        return self._loaded

    def envelope(self) -> tuple[str, list[float]]:
        spec = self._mesh()
        extent = spec.vertices.max(axis=0) - spec.vertices.min(axis=0)
        return "box", [float(max(e, 1e-4)) for e in extent]

    def bodies(self, position: tuple[float, float, float], yaw: float) -> list[BodySpec]:
        body = super().bodies(position, yaw)[0]
        return [body.model_copy(update={"shape": "mesh", "mesh": self._mesh()})]


ObjectSpec = Annotated[
    BoxObject
    | CylinderObject
    | SphereObject
    | RingObject
    | CupObject
    | BinObject
    | BoardObject
    | MazeObject
    | DrawerObject
    | CompoundObject
    | MeshObject,
    Field(discriminator="shape"),
]


class ParticlesSpec(ConfigModel):
    """A liquid as small spheres filling a cup at reset."""

    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    label: str
    container: str = Field(description="the cup the particles start in")
    count: int = Field(ge=1, le=400)
    radius: float = Field(gt=0.001, le=0.02)
    mass: float = Field(0.001, gt=0)
    friction: float = Field(0.05, ge=0)
    color: Color = (0.3, 0.55, 0.95, 1.0)


class TaskObjects(Protocol):
    """A task's objects by name, as the pose look-ups and the success predicates need them (``TaskSpec`` is one):
    they depend on this, not on the task module, so the imports of ``shared.tasks`` run one way (spec -> success
    -> poses -> objects)."""

    def object(self, name: str) -> ObjectBase | None: ...

"""Task definitions: scene files in ``configs/tasks/<name>.toml``, seeded resets, semantic stages, success predicates.

A task file declares its objects (geometry, mass, friction, colour, reset ranges), optional particles (a liquid),
its instruction, its semantic stages (what each stage must achieve, which body is the intended contact, which
orientation relation is active) and the success predicates judged on a world state. The twin, the oracle
evaluator, the control loop and the simulated world all read the same file through this module; the file format is
documented in ``configs/tasks/README.md``.

Object shapes: ``box``, ``cylinder``, ``sphere`` (primitives); ``ring`` (a tape roll), ``cup`` (cups and bowls),
``bin``, ``board`` (a plate with rectangular slots), ``maze`` (walls on the table), ``drawer`` (a cabinet and its
drawer on a prismatic joint: two bodies), ``compound`` (explicit parts) and ``mesh`` (an OBJ/STL file). Round and
hollow things are compounds of boxes (``shared.sim.assets``).

Stage kinds: ``grasp`` (close the jaw on the object), ``place`` (onto a support, optionally beside a reference body
at an offset and relative yaw), ``place_into`` (drop into a container or a board's slot), ``pull`` (draw an
articulated link along its joint, then let go), ``navigate`` (carry the object along a route, kept low), ``carry``
(bring the held object to a hover pose beside a destination) and ``pour`` (tilt the held container toward the
destination: an orientation target by rigid transfer, paper Eq. 6).
"""

from __future__ import annotations

import abc
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, PrivateAttr, model_validator

from shared.config import PROJECT_ROOT, ConfigModel, read_toml, validate
from shared.errors import ConfigError, KinematicsError, TaskError
from shared.geometry import (
    invert,
    matrix_pose,
    pose_matrix,
    quat_angle,
    quat_from_axis_angle,
    quat_from_yaw,
    quat_multiply,
    quat_to_matrix,
    rigid_transfer,
    wrap_angle,
    yaw_of,
)
from shared.messages import (
    MAX_PARTS,
    BodySpec,
    Gripper,
    JointSpec,
    MeshSpec,
    ParticleSpec,
    PartSpec,
    Pose,
    SceneSpec,
    StageInfo,
    TaskContext,
    TwinState,
)
from shared.sim import assets, cell, ur5e
from shared.sim.shapes import envelope_shape, footprint_radius, grip_distance, half_height

TASKS_DIR = PROJECT_ROOT / "configs" / "tasks"
# A closing jaw catches a graspable body whose surface is this close to the TCP (or that surrounds it).
GRASP_REACH = 0.008
PLACE_CLEARANCE = 0.006  # a placed body is released this far above its support
GRIP_ABOVE_BOTTOM = ur5e.FINGERTIP_BELOW_TCP + 0.003  # fingertips stay 3 mm above what the object stands on
Color = tuple[float, float, float, float]
Range = tuple[float, float]


# ------------------------------------------------------------------------------------------------ objects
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
        return None  # round (the polygon's corners do not matter to anyone)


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


# ------------------------------------------------------------------------------------------------- stages
StageKind = Literal["grasp", "place", "place_into", "pull", "navigate", "carry", "pour"]


class StageSpec(ConfigModel):
    name: str
    description: str
    kind: StageKind
    object: (
        str  # the body grasped (grasp), carried (place, place_into, navigate, carry, pour) or pulled (pull)
    )
    target: str | None = (
        None  # place: reference; place_into: container; navigate: the route's frame; carry/pour: destination
    )
    support: str | None = Field(None, description="place: what the object rests on (default: the target)")
    slot: str | None = Field(None, description="place_into a board: the slot's name")
    orientation: Literal["none", "grasp_align", "match_yaw", "tilt"] = "none"
    approach_height: float = Field(0.04, ge=0, description="stay this high above the goal until close to it")
    offset: tuple[float, float] = Field((0.0, 0.0), description="place: position in the target's frame")
    yaw_offset_deg: float = Field(0.0, description="match_yaw: object yaw relative to the target's")
    clearance: float = Field(PLACE_CLEARANCE, ge=0, description="release this far above the support / rim")
    release_tolerance: float = Field(0.015, gt=0, description="release when the object is this close (xy)")
    distance: float | None = Field(None, gt=0, description="pull: the joint position to reach, metres")
    max_lift: float | None = Field(
        None, gt=0, description="the carried object stays this close to its resting height"
    )
    route: list[tuple[float, float]] = Field(
        default_factory=list, description="navigate: via points (target frame)"
    )
    hover: float = Field(0.07, description="carry/pour: object centre above the destination's top")
    standoff: float = Field(
        0.06, ge=0, description="carry/pour: horizontal distance short of the destination centre"
    )
    tilt_deg: float = Field(110.0, gt=0, lt=180, description="pour: how far the container is tilted")

    @model_validator(mode="after")
    def _kind_fields(self) -> StageSpec:
        needs_target = {"place", "place_into", "navigate", "carry", "pour"}
        if self.kind in needs_target and not self.target:
            raise ValueError(f"a {self.kind} stage needs a target")
        if self.kind == "pull" and self.distance is None:
            raise ValueError("a pull stage needs a distance")
        if self.kind == "navigate" and len(self.route) < 1:
            raise ValueError("a navigate stage needs a route of at least one point")
        if self.orientation == "tilt" and self.kind != "pour":
            raise ValueError("orientation 'tilt' belongs to pour stages")
        if self.kind == "pour" and self.orientation != "tilt":
            raise ValueError("a pour stage needs orientation = 'tilt'")
        return self

    @property
    def contact(self) -> str:
        """The body intended contact is allowed with during this stage."""
        if self.kind in ("grasp", "pull"):
            return self.object
        if self.kind == "place":
            return self.support or self.target or self.object
        if self.kind == "navigate":
            return self.support or "table"
        return self.target or self.object


# ---------------------------------------------------------------------------------------------- success
class _Predicate(ConfigModel):
    def references(self) -> list[tuple[str, str]]:
        """(field, body name) pairs to check against the task's bodies."""
        return [
            (field, value)
            for field, value in self.model_dump().items()
            if field
            in ("top", "bottom", "object", "container", "reference", "support", "board", "frame", "body")
            and isinstance(value, str)
        ]


class Stacked(_Predicate):
    kind: Literal["stacked"]
    top: str
    bottom: str
    xy_tolerance: float = Field(0.02, gt=0)
    yaw_tolerance_deg: float | None = Field(
        10.0, gt=0, description="yaw alignment (modulo the top's symmetry; round objects always pass)"
    )


class Inside(_Predicate):
    """``object`` lies inside ``container`` (a bin or a bowl): within its walls, below its rim."""

    kind: Literal["inside"]
    object: str
    container: str


class InSlot(_Predicate):
    kind: Literal["in_slot"]
    object: str
    board: str
    slot: str
    xy_tolerance: float = Field(0.006, gt=0)
    yaw_tolerance_deg: float = Field(8.0, gt=0)


class InRegion(_Predicate):
    """``object`` rests on the table inside an x/y box of ``frame``'s frame."""

    kind: Literal["in_region"]
    object: str
    frame: str
    x: Range
    y: Range


class OnSupport(_Predicate):
    kind: Literal["on_support"]
    object: str
    support: str
    margin: float = Field(
        0.0, description="the object's centre stays at least this far inside the support's edge"
    )


class RelativePose(_Predicate):
    """``object`` stands at ``offset`` in ``reference``'s frame with yaw ``yaw_offset_deg`` (a pair of slippers)."""

    kind: Literal["relative_pose"]
    object: str
    reference: str
    offset: tuple[float, float]
    tolerance: tuple[float, float] = Field(
        (0.02, 0.02), description="allowed error along the reference's x, y"
    )
    yaw_offset_deg: float = 0.0
    yaw_tolerance_deg: float = Field(10.0, gt=0)


class JointOpen(_Predicate):
    kind: Literal["joint_open"]
    body: str
    min_position: float


class ParticlesInside(_Predicate):
    kind: Literal["particles_inside"]
    container: str
    fraction: float = Field(0.8, gt=0, le=1)


Predicate = Annotated[
    Stacked | Inside | InSlot | InRegion | OnSupport | RelativePose | JointOpen | ParticlesInside,
    Field(discriminator="kind"),
]


class RobotResetSpec(ConfigModel):
    home_jitter: float = Field(0.03, ge=0, description="random offset of the start TCP in x and y, metres")


class TaskSpec(ConfigModel):
    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    instruction: str
    max_steps: int = Field(40, ge=1)
    robot: RobotResetSpec = Field(default_factory=RobotResetSpec)
    objects: list[ObjectSpec] = Field(min_length=1)
    particles: ParticlesSpec | None = None
    stages: list[StageSpec] = Field(min_length=1)
    success: list[Predicate] = Field(min_length=1)

    @model_validator(mode="after")
    def _references(self) -> TaskSpec:
        objects = {o.name: o for o in self.objects}
        names = set(objects) | {"table"}
        for o in self.objects:
            if isinstance(o, DrawerObject):
                names.add(o.drawer_name)
        for i, obj in enumerate(self.objects):
            if obj.relative_to is not None:
                if obj.relative_to not in names:
                    raise ValueError(f"objects.{i}.relative_to: no object named {obj.relative_to!r}")
                if [o.name for o in self.objects].index(obj.name) < self._order(obj.relative_to):
                    raise ValueError(
                        f"objects.{i}.relative_to: {obj.relative_to!r} must be declared before it"
                    )
        for i, stage in enumerate(self.stages):
            for field in ("object", "target", "support"):
                ref = getattr(stage, field)
                if ref is not None and ref not in names:
                    raise ValueError(f"stages.{i}.{field}: no object named {ref!r}")
            if stage.kind == "place_into" and stage.slot is not None:
                board = objects.get(stage.target or "")
                if not isinstance(board, BoardObject) or stage.slot not in {s.name for s in board.slots}:
                    raise ValueError(f"stages.{i}.slot: {stage.target!r} has no slot {stage.slot!r}")
        for i, rule in enumerate(self.success):
            for field, ref in rule.references():
                if ref not in names:
                    raise ValueError(f"success.{i}.{field}: no object named {ref!r}")
            if isinstance(rule, InSlot):
                board = objects.get(rule.board)
                if not isinstance(board, BoardObject) or rule.slot not in {s.name for s in board.slots}:
                    raise ValueError(f"success.{i}.slot: {rule.board!r} has no slot {rule.slot!r}")
        links = {o.drawer_name for o in self.objects if isinstance(o, DrawerObject)}
        for i, rule in enumerate(self.success):
            if isinstance(rule, JointOpen) and rule.body not in links:
                raise ValueError(f"success.{i}.body: {rule.body!r} is not an articulated link (a drawer)")
        for i, stage in enumerate(self.stages):
            if stage.kind == "pull" and stage.object not in links:
                raise ValueError(
                    f"stages.{i}.object: a pull stage pulls an articulated link, not {stage.object!r}"
                )
        if self.particles is not None and not isinstance(objects.get(self.particles.container), CupObject):
            raise ValueError(f"particles.container: {self.particles.container!r} is not a cup in this task")
        return self

    def _order(self, name: str) -> int:
        for k, o in enumerate(self.objects):
            if o.name == name or (isinstance(o, DrawerObject) and o.drawer_name == name):
                return k
        return -1

    def object(self, name: str) -> ObjectBase | None:
        for o in self.objects:
            if o.name == name:
                return o
        return None

    # ---------------------------------------------------------------------------------------------- reset
    def reset(self, seed: int) -> SceneSpec:
        """Seeded initial scene: objects sampled in their ranges without overlap, the robot near home."""
        rng = np.random.default_rng(seed)
        placed: list[Footprint] = []
        bodies = cell.fixtures()
        by_name = {b.name: b for b in bodies}
        table_top = cell.TABLE_HEIGHT
        for obj in self.objects:
            shape, size = obj.envelope()
            probe = BodySpec(name=obj.name, shape=shape, size=size, pose=Pose(position=(0, 0, 0)))  # type: ignore[arg-type]
            parent = by_name.get(obj.relative_to) if obj.relative_to else None
            for _ in range(200):
                x = float(rng.uniform(*obj.x))
                y = float(rng.uniform(*obj.y))
                yaw = math.radians(float(rng.uniform(*obj.yaw_deg)))
                footprint = Footprint.of(probe, x, y, yaw)
                if parent is not None or not any(footprint.overlaps(other, 0.02) for other in placed):
                    break
            else:
                raise TaskError(
                    f"task {self.name}: cannot place {obj.name} without overlap in its reset range"
                )
            if parent is not None:
                parent_spec = self.object(obj.relative_to or "") or self.link_owner(obj.relative_to or "")
                floor = _floor_in_frame(parent, parent_spec)
                local = pose_matrix((x, y, floor + half_height(probe) + 1e-4), quat_from_yaw(yaw))
                world = pose_matrix(parent.pose.position, parent.pose.orientation) @ local
                position, orientation = matrix_pose(world)
                new = obj.bodies(tuple(float(v) for v in position), yaw_of(orientation))
            else:
                placed.append(footprint)
                new = obj.bodies((x, y, table_top + half_height(probe) + 1e-4), yaw)
            for body in new:
                bodies.append(body)
                by_name[body.name] = body
        jitter = self.robot.home_jitter
        home = np.array(cell.HOME_TCP) + np.array(
            [rng.uniform(-jitter, jitter), rng.uniform(-jitter, jitter), 0.0]
        )
        particles = self._particles(by_name) if self.particles is not None else None
        return SceneSpec(
            task=self.name,
            seed=seed,
            bodies=bodies,
            robot_joints=[float(v) for v in home_joints(home)],
            particles=particles,
        )

    def link_owner(self, name: str) -> ObjectBase | None:
        """The object that builds the articulated link ``name`` (a drawer's cabinet), if any."""
        for o in self.objects:
            if isinstance(o, DrawerObject) and o.drawer_name == name:
                return o
        return None

    def _particles(self, bodies: dict[str, BodySpec]) -> ParticleSpec:
        """Particles on a square lattice inside the container's cavity, layer on layer from its floor."""
        spec = self.particles
        assert spec is not None
        container = self.object(spec.container)
        assert isinstance(container, CupObject)
        body = bodies[spec.container]
        pitch = 2 * spec.radius + 0.0005
        # The cavity of a polygonal wall: its inner faces are at the inner radius (the apothem).
        reach = container.inner_radius() - spec.radius - 0.001
        ring = [
            (i * pitch, j * pitch)
            for i in range(-20, 21)
            for j in range(-20, 21)
            if math.hypot(i * pitch, j * pitch) <= reach
        ]
        if not ring:
            raise TaskError(
                f"task {self.name}: particles of radius {spec.radius} do not fit in {spec.container}"
            )
        floor = -container.height / 2 + container.bottom + spec.radius + 0.0005
        world = pose_matrix(body.pose.position, body.pose.orientation)
        positions: list[tuple[float, float, float]] = []
        layer = 0
        while len(positions) < spec.count:
            z = floor + layer * pitch
            if z > container.height / 2 - spec.radius:
                raise TaskError(f"task {self.name}: {spec.count} particles do not fit in {spec.container}")
            for x, y in ring:
                if len(positions) == spec.count:
                    break
                point = world @ np.array([x, y, z, 1.0])
                positions.append((float(point[0]), float(point[1]), float(point[2])))
            layer += 1
        return ParticleSpec(
            name=spec.name,
            label=spec.label,
            radius=spec.radius,
            mass=spec.mass,
            friction=spec.friction,
            color=spec.color,
            positions=positions,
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


@dataclass(frozen=True)
class Footprint:
    """A body's outline on the table: an oriented rectangle (half extents) or a circle (radius)."""

    x: float
    y: float
    yaw: float
    half: tuple[float, float] | None
    radius: float

    @classmethod
    def of(cls, body: BodySpec, x: float, y: float, yaw: float) -> Footprint:
        if envelope_shape(body) == "box":
            return cls(x, y, yaw, (body.size[0] / 2, body.size[1] / 2), footprint_radius(body))
        return cls(x, y, yaw, None, body.size[0])

    def _axes(self) -> list[np.ndarray]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return [np.array([c, s]), np.array([-s, c])]

    def _extent(self, axis: np.ndarray) -> float:
        if self.half is None:
            return self.radius
        u, v = self._axes()
        return self.half[0] * abs(float(axis @ u)) + self.half[1] * abs(float(axis @ v))

    def overlaps(self, other: Footprint, margin: float) -> bool:
        """Separating-axis test, with ``margin`` of free space required between the two."""
        delta = np.array([other.x - self.x, other.y - self.y])
        distance = float(np.linalg.norm(delta))
        if distance > self.radius + other.radius + margin:
            return False
        axes = [a for f in (self, other) if f.half is not None for a in f._axes()]
        if self.half is None or other.half is None:
            if distance > 1e-9:
                axes.append(delta / distance)
            if self.half is None and other.half is None:
                return distance <= self.radius + other.radius + margin
            box, circle = (other, self) if self.half is None else (self, other)
            local = np.array([circle.x - box.x, circle.y - box.y])
            u, v = box._axes()
            assert box.half is not None
            nearest = np.clip(
                [local @ u, local @ v], [-box.half[0], -box.half[1]], [box.half[0], box.half[1]]
            )
            return float(np.linalg.norm(np.array([local @ u, local @ v]) - nearest)) <= circle.radius + margin
        return all(
            abs(float(delta @ axis)) <= self._extent(axis) + other._extent(axis) + margin for axis in axes
        )


def _floor_in_frame(parent: BodySpec, spec: ObjectBase | None) -> float:
    """Height (in the parent's frame) of the surface a body placed relative to ``parent`` rests on."""
    if isinstance(spec, DrawerObject):  # the parent is the drawer link
        return spec.geometry.floor_top()
    if spec is not None and spec.floor_height() < spec.envelope_height():
        return -half_height(parent) + spec.floor_height()
    return half_height(parent)


def home_joints(tcp_position: np.ndarray) -> np.ndarray:
    kin = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    q = kin.ik(np.asarray(tcp_position), np.array(cell.TOOL_DOWN), np.array(cell.HOME_REFERENCE))
    if q is None:
        raise KinematicsError(f"home TCP {tcp_position} is out of reach")
    return q


def load_task_file(path: Path) -> TaskSpec:
    """Load and validate a task file: errors name the file and the field."""
    task = validate(TaskSpec, read_toml(path), str(path))
    for i, obj in enumerate(task.objects):
        if isinstance(obj, MeshObject):
            obj._base = path.parent
            try:
                obj._mesh()
            except (ConfigError, OSError, ValueError) as exc:
                raise ConfigError(f"{path}: objects.{i}.mesh: {exc}") from None
    return task


@functools.cache
def _load(path: Path) -> TaskSpec:
    return load_task_file(path)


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
    object_position: np.ndarray | None = None  # where the carried body should end up
    object_orientation: np.ndarray | None = None
    max_lift: float | None = None  # the held body may not rise more than this above its resting height
    rest_height: float | None = None  # the held body's resting centre height on the table


def body_spec(scene: SceneSpec, name: str) -> BodySpec:
    for body in scene.bodies:
        if body.name == name:
            return body
    raise TaskError(f"scene has no body {name!r}")


def body_pose(scene: SceneSpec, state: TwinState, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A body's pose: from the state where it moves, from the scene where it is a fixture."""
    for body in state.bodies:
        if body.name == name:
            return np.array(body.position), np.array(body.orientation)
    spec = body_spec(scene, name)
    return np.array(spec.pose.position), np.array(spec.pose.orientation)


def _symmetric(desired: float, current: float, period: float | None) -> float:
    """The yaw equivalent to ``desired`` under ``period`` that is nearest ``current`` (None: any yaw is)."""
    if period is None:
        return current
    k = round((current - desired) / period)
    return desired + k * period


def _period(task: TaskSpec, spec: BodySpec) -> float | None:
    obj = task.object(spec.name)
    if obj is not None:
        return obj.symmetry()
    if spec.shape == "box" and abs(spec.size[0] - spec.size[1]) < 1e-6:
        return math.pi / 2
    return math.pi if spec.shape in ("box", "mesh", "compound") else None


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
    """The TCP pose that puts the held object at the goal (rigid transfer, paper Eq. 6), and its orientation target.

    Without a goal orientation the TCP keeps its orientation: the object keeps its orientation as grasped.
    """
    assert state.grasp is not None
    object_in_tcp = pose_matrix(state.grasp.position, state.grasp.orientation)
    tcp_orientation = np.array(state.tcp.orientation)
    if goal_orientation is None:
        object_orientation = matrix_pose(pose_matrix((0, 0, 0), tcp_orientation) @ object_in_tcp)[1]
        world_object = pose_matrix(goal_position, object_orientation)
        target = None
    else:
        world_object = pose_matrix(goal_position, goal_orientation)
        target = rigid_transfer(goal_orientation, np.array(state.grasp.orientation))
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
    assert stage.target is not None
    obj_position, obj_orientation = body_pose(scene, state, stage.object)
    ref_position, ref_orientation = body_pose(scene, state, stage.target)
    period = _period(task, spec)
    if stage.kind in ("place", "place_into"):
        ref = pose_matrix(ref_position, ref_orientation)
        offset = stage.offset
        if stage.kind == "place_into" and stage.slot is not None:
            board = task.object(stage.target)
            assert isinstance(board, BoardObject)
            slot = board.slot(stage.slot)
            offset = (slot.x, slot.y)
        point = ref @ np.array([offset[0], offset[1], 0.0, 1.0])
        if stage.kind == "place":
            base = support_top(scene, state, stage.support or stage.target)
        else:  # over the rim of the container (or the board's top)
            base = support_top(scene, state, stage.target)
        goal = np.array([point[0], point[1], base + half_height(spec) + stage.clearance])
        orientation = None
        if stage.orientation == "match_yaw":
            desired = yaw_of(ref_orientation) + math.radians(stage.yaw_offset_deg)
            orientation = quat_from_yaw(_symmetric(desired, yaw_of(obj_orientation), period))
        return goal, orientation, "open"
    if stage.kind == "navigate":
        return _route_goal(stage, scene, state, spec, obj_position)
    # carry and pour: beside the destination, short of its centre along the way the object came
    towards = ref_position[:2] - obj_position[:2]
    distance = float(np.linalg.norm(towards))
    u = towards / distance if distance > 1e-6 else np.array([1.0, 0.0])
    top = support_top(scene, state, stage.target)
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


def _route_goal(
    stage: StageSpec, scene: SceneSpec, state: TwinState, spec: BodySpec, obj_position: np.ndarray
) -> tuple[np.ndarray, np.ndarray | None, Gripper]:
    """The next via point of the route ahead of the object (release at the last one), kept low."""
    assert stage.target is not None
    frame_position, frame_orientation = body_pose(scene, state, stage.target)
    frame = pose_matrix(frame_position, frame_orientation)
    points = np.array([(frame @ np.array([x, y, 0.0, 1.0]))[:2] for x, y in stage.route])
    index = route_progress(points, obj_position[:2], stage.release_tolerance)
    lift = min(0.008, (stage.max_lift or 0.02) / 2)
    z = cell.TABLE_HEIGHT + half_height(spec) + lift
    last = index == len(points) - 1
    return np.array([points[index][0], points[index][1], z]), None, "open" if last else "none"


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
    assert spec.joint is not None and stage.distance is not None
    current = _joint_position(state, stage.object)
    _, parent_orientation = body_pose(scene, state, spec.joint.parent)
    axis = quat_to_matrix(parent_orientation) @ np.asarray(spec.joint.axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    travel = (stage.distance - current) * axis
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


def _joint_position(state: TwinState, name: str) -> float:
    for body in state.bodies:
        if body.name == name and body.joint is not None:
            return body.joint
    raise TaskError(f"state has no joint position for {name!r}")


def joint_axis(scene: SceneSpec, poses: dict[str, tuple[np.ndarray, np.ndarray]], name: str) -> np.ndarray:
    spec = body_spec(scene, name)
    assert spec.joint is not None
    parent = poses.get(spec.joint.parent)
    orientation = (
        parent[1] if parent is not None else np.array(body_spec(scene, spec.joint.parent).pose.orientation)
    )
    axis = quat_to_matrix(orientation) @ np.asarray(spec.joint.axis, dtype=np.float64)
    return axis / np.linalg.norm(axis)


def joint_from_pose(scene: SceneSpec, poses: dict[str, tuple[np.ndarray, np.ndarray]], name: str) -> float:
    """An articulated link's joint position from its world pose (the executor's world reports poses only)."""
    spec = body_spec(scene, name)
    assert spec.joint is not None
    parent = body_spec(scene, spec.joint.parent)
    parent_pose = poses.get(
        spec.joint.parent, (np.array(parent.pose.position), np.array(parent.pose.orientation))
    )
    closed = pose_matrix(*parent_pose) @ pose_matrix(
        spec.joint.origin.position, spec.joint.origin.orientation
    )
    return float((poses[name][0] - closed[:3, 3]) @ joint_axis(scene, poses, name))


# ---------------------------------------------------------------------------------------------- success
RESTING = 0.012  # metres: a body this close to its resting height counts as resting


def succeeded(
    task: TaskSpec,
    scene: SceneSpec,
    poses: dict[str, tuple[np.ndarray, np.ndarray]],
    attached: str | None,
    particles: np.ndarray | None = None,
) -> tuple[bool, str]:
    """The task's success predicates on a world state: body poses, what the gripper holds, particle centres."""
    results = [_judge(task, scene, rule, poses, attached, particles) for rule in task.success]
    ok = all(r[0] for r in results)
    return ok, "; ".join(r[1] for r in results)


def succeeded_in_state(task: TaskSpec, scene: SceneSpec, state: TwinState) -> tuple[bool, str]:
    poses = {b.name: (np.array(b.position), np.array(b.orientation)) for b in state.bodies}
    particles = np.array(state.particles) if state.particles else None
    return succeeded(task, scene, poses, state.attached, particles)


def _pose(
    scene: SceneSpec, poses: dict[str, tuple[np.ndarray, np.ndarray]], name: str
) -> tuple[np.ndarray, np.ndarray]:
    if name in poses:
        return poses[name]
    spec = body_spec(scene, name)
    return np.array(spec.pose.position), np.array(spec.pose.orientation)


def _yaw_error(task: TaskSpec, spec: BodySpec, actual: float, desired: float) -> float:
    nearest = _symmetric(desired, actual, _period(task, spec))
    return abs(math.degrees(wrap_angle(actual - nearest)))


def _held(attached: str | None, name: str) -> str:
    return f", {name} still held" if attached == name else ""


def _judge(
    task: TaskSpec,
    scene: SceneSpec,
    rule: Predicate,
    poses: dict[str, tuple[np.ndarray, np.ndarray]],
    attached: str | None,
    particles: np.ndarray | None,
) -> tuple[bool, str]:
    if isinstance(rule, Stacked):
        top_position, top_orientation = _pose(scene, poses, rule.top)
        bottom_position, bottom_orientation = _pose(scene, poses, rule.bottom)
        top_spec, bottom_spec = body_spec(scene, rule.top), body_spec(scene, rule.bottom)
        offset = float(np.hypot(*(top_position[:2] - bottom_position[:2])))
        expected_z = bottom_position[2] + half_height(bottom_spec) + half_height(top_spec)
        resting = abs(top_position[2] - expected_z) < RESTING
        ok = attached != rule.top and resting and offset <= rule.xy_tolerance
        detail = f"{rule.top} offset {offset * 1000:.1f} mm (<= {rule.xy_tolerance * 1000:.0f})"
        if rule.yaw_tolerance_deg is not None:
            error = _yaw_error(task, top_spec, yaw_of(top_orientation), yaw_of(bottom_orientation))
            ok = ok and error <= rule.yaw_tolerance_deg
            detail += f", yaw error {error:.1f} deg (<= {rule.yaw_tolerance_deg:.0f})"
        return ok, detail + f", {'resting on' if resting else 'not resting on'} {rule.bottom}" + _held(
            attached, rule.top
        )
    if isinstance(rule, Inside):
        position, _ = _pose(scene, poses, rule.object)
        container = body_spec(scene, rule.container)
        c_position, c_orientation = _pose(scene, poses, rule.container)
        local = quat_to_matrix(c_orientation).T @ (position - c_position)
        inside = _in_cavity(task, container, local)
        ok = inside and attached != rule.object
        return ok, f"{rule.object} {'inside' if inside else 'not inside'} {rule.container}" + _held(
            attached, rule.object
        )
    if isinstance(rule, InSlot):
        board = task.object(rule.board)
        assert isinstance(board, BoardObject)
        slot = board.slot(rule.slot)
        position, orientation = _pose(scene, poses, rule.object)
        b_position, b_orientation = _pose(scene, poses, rule.board)
        local = quat_to_matrix(b_orientation).T @ (position - b_position)
        offset = float(math.hypot(local[0] - slot.x, local[1] - slot.y))
        spec = body_spec(scene, rule.object)
        error = _yaw_error(task, spec, yaw_of(orientation), yaw_of(b_orientation))
        down = (
            position[2] - half_height(spec)
            < b_position[2] + half_height(body_spec(scene, rule.board)) - 0.005
        )
        ok = (
            offset <= rule.xy_tolerance
            and error <= rule.yaw_tolerance_deg
            and down
            and attached != rule.object
        )
        return ok, (
            f"{rule.object} {offset * 1000:.1f} mm from slot {rule.slot} (<= {rule.xy_tolerance * 1000:.0f}), "
            f"yaw error {error:.1f} deg (<= {rule.yaw_tolerance_deg:.0f}), {'down in' if down else 'not down in'} the slot"
            + _held(attached, rule.object)
        )
    if isinstance(rule, InRegion):
        position, _ = _pose(scene, poses, rule.object)
        f_position, f_orientation = _pose(scene, poses, rule.frame)
        local = quat_to_matrix(f_orientation).T @ (position - f_position)
        within = rule.x[0] <= local[0] <= rule.x[1] and rule.y[0] <= local[1] <= rule.y[1]
        resting = abs(position[2] - cell.TABLE_HEIGHT - half_height(body_spec(scene, rule.object))) < RESTING
        ok = within and resting and attached != rule.object
        return ok, (
            f"{rule.object} {'inside' if within else 'outside'} the region of {rule.frame}, "
            f"{'resting' if resting else 'not resting'} on the table" + _held(attached, rule.object)
        )
    if isinstance(rule, OnSupport):
        position, _ = _pose(scene, poses, rule.object)
        support = body_spec(scene, rule.support)
        s_position, s_orientation = _pose(scene, poses, rule.support)
        local = quat_to_matrix(s_orientation).T @ (position - s_position)
        half = np.asarray(support.size[:2]) / 2 if support.shape == "box" else np.array([support.size[0]] * 2)
        within = bool(np.all(np.abs(local[:2]) <= half - rule.margin))
        expected = s_position[2] + half_height(support) + half_height(body_spec(scene, rule.object))
        resting = abs(position[2] - expected) < RESTING
        ok = within and resting and attached != rule.object
        return ok, (
            f"{rule.object} {'on' if within and resting else 'not on'} {rule.support}"
            + _held(attached, rule.object)
        )
    if isinstance(rule, RelativePose):
        position, orientation = _pose(scene, poses, rule.object)
        r_position, r_orientation = _pose(scene, poses, rule.reference)
        local = quat_to_matrix(r_orientation).T @ (position - r_position)
        dx, dy = float(local[0] - rule.offset[0]), float(local[1] - rule.offset[1])
        spec = body_spec(scene, rule.object)
        desired = yaw_of(r_orientation) + math.radians(rule.yaw_offset_deg)
        error = _yaw_error(task, spec, yaw_of(orientation), desired)
        resting = abs(position[2] - cell.TABLE_HEIGHT - half_height(spec)) < RESTING
        ok = (
            abs(dx) <= rule.tolerance[0]
            and abs(dy) <= rule.tolerance[1]
            and error <= rule.yaw_tolerance_deg
            and resting
            and attached != rule.object
        )
        return ok, (
            f"{rule.object} off by {dx * 1000:.0f}/{dy * 1000:.0f} mm along {rule.reference}'s x/y "
            f"(<= {rule.tolerance[0] * 1000:.0f}/{rule.tolerance[1] * 1000:.0f}), yaw error {error:.1f} deg "
            f"(<= {rule.yaw_tolerance_deg:.0f})" + _held(attached, rule.object)
        )
    if isinstance(rule, JointOpen):
        position = joint_from_pose(scene, poses, rule.body)
        ok = position >= rule.min_position
        return ok, f"{rule.body} open {position * 1000:.0f} mm (>= {rule.min_position * 1000:.0f})"
    assert isinstance(rule, ParticlesInside)
    if particles is None or len(particles) == 0:
        return False, "particle positions were not observed"
    container = body_spec(scene, rule.container)
    c_position, c_orientation = _pose(scene, poses, rule.container)
    local = (np.asarray(particles) - c_position) @ quat_to_matrix(c_orientation)
    inside = sum(_in_cavity(task, container, p) for p in local)
    fraction = inside / len(particles)
    return (
        fraction >= rule.fraction,
        f"{inside}/{len(particles)} {scene.particles.name if scene.particles else 'particles'} in {rule.container} ({fraction:.0%}, >= {rule.fraction:.0%})",
    )


def _in_cavity(task: TaskSpec, container: BodySpec, local: np.ndarray) -> bool:
    """Whether a point (the container's frame) lies within its walls and below its rim (a little above counts)."""
    obj = task.object(container.name)
    height = half_height(container)
    if not (-height < local[2] < height + 0.01):
        return False
    if isinstance(obj, CupObject):
        return math.hypot(local[0], local[1]) < obj.inner_radius()
    if isinstance(obj, BinObject):
        return abs(local[0]) < obj.size[0] / 2 - obj.wall and abs(local[1]) < obj.size[1] / 2 - obj.wall
    return (
        grip_distance(
            container.model_copy(update={"grip": "envelope"}), np.zeros(3), np.array([0, 0, 0, 1.0]), local
        )
        < 0
    )


# --------------------------------------------------------------------------------------- stage semantics
GRASP_MARGIN = 0.004  # metres inside the jaw's reach before a careful evaluator calls "close"
RELEASE_DROP = 0.03  # metres above its goal a carried body may be released from (it drops onto its support)
POUR_ANGLE_TOLERANCE = math.radians(8.0)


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
    reopen a jaw that closed on nothing; place-like stages open when the carried body would be released where the
    task counts as done (a short drop onto the support is fine); pull opens once the link is drawn far enough;
    carry moves on at the hover pose and pour once the tilt is reached. The last stage's transition is the
    completion signal.
    """
    spec = task.stages[stage_index]
    last = stage_index == len(task.stages) - 1
    done = PredictedSignals(gripper="none", stage_transition=not last, task_complete=last)
    nothing = PredictedSignals(gripper="none", stage_transition=False, task_complete=False)
    if spec.kind == "grasp":
        if state.attached is None and state.gripper_closed:
            return PredictedSignals(gripper="open", stage_transition=False, task_complete=False)
        position, orientation = body_pose(scene, state, spec.object)
        distance = grip_distance(body_spec(scene, spec.object), position, orientation, end_position)
        if state.attached is None and distance <= GRASP_REACH - GRASP_MARGIN:
            return PredictedSignals("close", done.stage_transition, done.task_complete)
        return nothing
    if state.attached != spec.object or state.grasp is None or goal.object_position is None:
        return nothing
    world_tcp = pose_matrix(end_position, end_orientation)
    object_at = world_tcp @ pose_matrix(state.grasp.position, state.grasp.orientation)
    offset = object_at[:3, 3] - goal.object_position
    if spec.kind == "pull":
        if float(np.linalg.norm(offset)) <= 0.01:
            return PredictedSignals("open", done.stage_transition, done.task_complete)
        return nothing
    if spec.kind in ("carry", "pour"):
        close = float(np.linalg.norm(offset)) <= 0.02
        if spec.kind == "pour":
            assert goal.object_orientation is not None
            close = (
                close
                and quat_angle(matrix_pose(object_at)[1], goal.object_orientation) <= POUR_ANGLE_TOLERANCE
            )
        return done if close else nothing
    if goal.gripper != "open":  # a route's intermediate via point
        return nothing
    tolerance = spec.release_tolerance
    if float(np.linalg.norm(offset[:2])) <= tolerance and -0.01 <= float(offset[2]) <= RELEASE_DROP:
        if goal.object_orientation is not None:
            error = quat_angle(matrix_pose(object_at)[1], goal.object_orientation)
            if error > math.radians(6.0):
                return nothing
        return PredictedSignals("open", done.stage_transition, done.task_complete)
    return nothing

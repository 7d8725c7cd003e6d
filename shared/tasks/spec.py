"""A task: its objects, stages and success predicates (``TaskSpec``), and its seeded reset into a scene."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import Field, model_validator

from shared.config import ConfigModel
from shared.errors import KinematicsError, TaskError
from shared.geometry import matrix_pose, pose_matrix, quat_from_yaw, yaw_of
from shared.messages import BodySpec, Mark, ParticleSpec, Pose, SceneSpec, StageInfo, TaskContext
from shared.sim import cell, ur5e
from shared.sim.shapes import envelope_shape, footprint_radius, half_height
from shared.tasks.liquid import cavity_lattice
from shared.tasks.objects import BoardObject, CupObject, DrawerObject, ObjectBase, ObjectSpec, ParticlesSpec
from shared.tasks.stages import StageSpec
from shared.tasks.success import Predicate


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
        links = {o.drawer_name for o in self.objects if isinstance(o, DrawerObject)}
        for i, rule in enumerate(self.success):
            for field, ref in rule.references():
                if ref not in names:
                    raise ValueError(f"success.{i}.{field}: no object named {ref!r}")
            try:
                rule.check(objects, links)
            except ValueError as exc:
                raise ValueError(f"success.{i}.{exc}") from None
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
        particles = self._particles(self.particles, by_name) if self.particles is not None else None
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

    def _particles(self, spec: ParticlesSpec, bodies: dict[str, BodySpec]) -> ParticleSpec:
        """Particles on a square lattice inside the container's cavity, layer on layer from its floor."""
        container = self.object(spec.container)
        if not isinstance(container, CupObject):  # the task's validation requires a cup
            raise TaskError(f"task {self.name}: particles.container {spec.container!r} is not a cup")
        body = bodies[spec.container]
        lattice = cavity_lattice(
            container, spec.radius, pose_matrix(body.pose.position, body.pose.orientation)
        )
        if not len(lattice):
            raise TaskError(
                f"task {self.name}: particles of radius {spec.radius} do not fit in {spec.container}"
            )
        if len(lattice) < spec.count:
            raise TaskError(f"task {self.name}: {spec.count} particles do not fit in {spec.container}")
        positions = [(float(x), float(y), float(z)) for x, y, z in lattice[: spec.count]]
        return ParticleSpec(
            name=spec.name,
            label=spec.label,
            radius=spec.radius,
            mass=spec.mass,
            friction=spec.friction,
            color=spec.color,
            positions=positions,
        )

    def label(self, name: str) -> str:
        """What prompts call a body: its label (a drawer's link its own), else its name."""
        for o in self.objects:
            if o.name == name:
                return o.label
            if isinstance(o, DrawerObject) and o.drawer_name == name:
                return o.drawer_label
        return name

    def grasp_stage(self, body: str) -> int | None:
        """The first stage that grasps ``body`` (None: no stage does)."""
        return next((i for i, s in enumerate(self.stages) if s.kind == "grasp" and s.object == body), None)

    def context(
        self, stage_index: int, scene: SceneSpec | None = None, with_stages: bool = False
    ) -> TaskContext:
        """What the evaluator is told about the stage: its words, the orientation relation it asks to judge (and
        between which bodies), and, given the scene, which object each Set-of-Mark number marks; ``with_stages``:
        every stage's name and description too (a completion check names an unfinished one from them)."""
        stage = self.stages[stage_index]
        relation = stage.relation
        return TaskContext(
            task=self.name,
            instruction=self.instruction,
            stage=StageInfo(
                index=stage_index,
                count=len(self.stages),
                name=stage.name,
                description=stage.description,
                relation=relation,
                object_label=self.label(stage.object) if relation else "",
                reference_label=self.label(stage.target or "") if relation and stage.target else "",
            ),
            marks=[] if scene is None else [Mark(number=n, label=label) for n, _, label in scene.marks()],
            stages=[(s.name, s.description) for s in self.stages] if with_stages else [],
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
            half = box.half or (0.0, 0.0)  # set: of a circle and a rectangle, ``box`` is the rectangle
            nearest = np.clip([local @ u, local @ v], [-half[0], -half[1]], [half[0], half[1]])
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

"""Real2Sim import: externally estimated scenes (meshes + 6-DoF poses in the camera frame) into a twin scene.

Real2Sim models are not run here (docs/architecture.md, "Stated limits"): this module imports their outputs, e.g.
SPAR3D meshes and SAM-6D pose estimates, with the camera's extrinsics. The file format is documented in
``configs/scenes/README.md``; in short, a TOML file names the task whose stages and success predicates apply, the
camera pose in the world frame, and one entry per object: a mesh (OBJ/STL) or the task's own model of it (a drawer,
a maze, a bin...), its pose in the camera frame (``rotation`` 3x3 or ``quaternion``, ``translation`` in ``units``),
and optionally mass, centre of mass, inertia and friction. The world pose is
``T_world_object = T_world_camera · T_camera_object``; a mesh is recentred on its bounding box (the body frame every
simulator user shares) and the pose composed accordingly.

Every check happens before anything is built: a missing mesh, a rotation that is not orthonormal, NaN or infinite
numbers, an unknown task object, a mesh that does not parse: one ``ConfigError`` naming the file, the object and the
field; the running twin is not touched. Meshes are cached by file content: re-importing a scene whose meshes did not
change re-reads no mesh, and the twin then only moves its bodies (``DigitalTwin.import_scene``).
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import AfterValidator, Field, ValidationError, model_validator

from shared import tasks
from shared.config import ConfigModel, describe_validation_error, read_toml
from shared.errors import ConfigError, TaskError
from shared.geometry import matrix_pose, quat_to_matrix, yaw_of
from shared.messages import BodySpec, MeshSpec, Pose, SceneSpec
from shared.sim import cell
from shared.sim.meshes import load_mesh
from shared.sim.shapes import envelope_shape

ORTHONORMAL_TOLERANCE = 1e-3
UPRIGHT_TOLERANCE_DEG = 10.0  # a task-model object (a drawer, a bin) must stand upright within this
SNAP_DISTANCE = 0.01  # an object whose bottom is this close to the table top is set down exactly on it


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError("must be a finite number (not NaN or infinity)")
    return value


Finite = Annotated[float, AfterValidator(_finite)]
Vec3 = tuple[Finite, Finite, Finite]
Matrix3 = tuple[Vec3, Vec3, Vec3]


def _rotation(rows: Matrix3 | None, quaternion: tuple[Finite, Finite, Finite, Finite] | None) -> np.ndarray:
    if (rows is None) == (quaternion is None):
        raise ValueError("give exactly one of rotation (3x3) or quaternion (x, y, z, w)")
    if quaternion is not None:
        norm = float(np.linalg.norm(quaternion))
        if abs(norm - 1.0) > ORTHONORMAL_TOLERANCE:
            raise ValueError(f"quaternion: not a unit quaternion (norm {norm:.4f})")
        return quat_to_matrix(quaternion)
    r = np.array(rows, dtype=np.float64)
    deviation = float(np.abs(r @ r.T - np.eye(3)).max())
    if deviation > ORTHONORMAL_TOLERANCE:
        raise ValueError(f"rotation: not orthonormal (R·Rᵀ differs from I by up to {deviation:.4f})")
    if float(np.linalg.det(r)) < 0:
        raise ValueError("rotation: a reflection (determinant -1), not a rotation")
    return r


class CameraSpec(ConfigModel):
    """The camera's pose in the world frame (T_world_camera): where the pose estimates were made from."""

    position: Vec3
    rotation: Matrix3 | None = None
    quaternion: tuple[Finite, Finite, Finite, Finite] | None = None

    @model_validator(mode="after")
    def _valid(self) -> CameraSpec:
        _rotation(self.rotation, self.quaternion)
        return self

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = _rotation(self.rotation, self.quaternion)
        m[:3, 3] = self.position
        return m


class ImportedObject(ConfigModel):
    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    mesh: str | None = Field(
        None, description="OBJ/STL file, relative to the scene file; omit to use the task's model"
    )
    scale: Finite = Field(1.0, gt=0, description="mesh units to metres (0.001 for millimetres)")
    rotation: Matrix3 | None = Field(None, description="R_camera_object, rows")
    quaternion: tuple[Finite, Finite, Finite, Finite] | None = None
    translation: Vec3 = Field(description="t_camera_object, in the file's units")
    label: str | None = None
    color: tuple[Finite, Finite, Finite, Finite] | None = None
    mass: Finite | None = Field(None, ge=0)
    com: Vec3 | None = Field(None, description="centre of mass in the mesh's frame, metres")
    inertia: Vec3 | None = Field(None, description="principal moments about the centre of mass, kg m^2")
    friction: Finite | None = Field(None, gt=0)
    graspable: bool | None = None

    @model_validator(mode="after")
    def _valid(self) -> ImportedObject:
        _rotation(self.rotation, self.quaternion)
        if self.inertia is not None and any(v <= 0 for v in self.inertia):
            raise ValueError("inertia: every principal moment must be > 0")
        return self

    def matrix(self, units: float) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = _rotation(self.rotation, self.quaternion)
        m[:3, 3] = np.array(self.translation) * units
        return m


class SceneFile(ConfigModel):
    task: str
    seed: int = 0
    units: Literal["m", "mm"] = "m"
    camera: CameraSpec
    objects: list[ImportedObject] = Field(min_length=1)


@dataclass(frozen=True)
class ImportedScene:
    task: tasks.TaskSpec
    scene: SceneSpec
    reused_meshes: int  # meshes taken from the cache (not read again)


class Real2SimImporter:
    """Reads scene files; keeps parsed meshes by file content so a re-import only changes poses."""

    def __init__(self) -> None:
        self._meshes: dict[tuple[str, float], tuple[MeshSpec, np.ndarray]] = {}

    def load(self, path: str | Path) -> ImportedScene:
        path = Path(path)
        raw = read_toml(path)
        names = (
            [o.get("name", "?") if isinstance(o, dict) else "?" for o in raw.get("objects", [])]
            if isinstance(raw.get("objects"), list)
            else []
        )
        try:
            spec = SceneFile.model_validate(raw)
        except ValidationError as exc:
            raise ConfigError(_name_objects(describe_validation_error(str(path), exc), names)) from None
        try:
            task = tasks.load_task(spec.task)
        except TaskError as exc:
            raise ConfigError(f"{path}: task: {exc}") from None
        seen: set[str] = set()
        for i, obj in enumerate(spec.objects):
            if obj.name in seen:
                raise ConfigError(f"{path}: objects.{i} ({obj.name}).name: appears twice")
            seen.add(obj.name)
        missing = [o.name for o in task.objects if o.name not in seen]
        if missing:
            raise ConfigError(
                f"{path}: objects: task {task.name} needs {', '.join(missing)}, which the scene file does not place"
            )
        units = 0.001 if spec.units == "mm" else 1.0
        world_camera = spec.camera.matrix()
        bodies = cell.fixtures()
        reused = 0
        for i, obj in enumerate(spec.objects):
            where = f"{path}: objects.{i} ({obj.name})"
            world_object = world_camera @ obj.matrix(units)
            task_object = task.object(obj.name)
            if obj.mesh is not None:
                mesh, offset, cached = self._mesh(path.parent / obj.mesh, obj.scale, where)
                reused += cached
                body = self._mesh_body(obj, task_object, mesh, offset, world_object, where)
                bodies.append(body)
            elif task_object is not None:
                bodies.extend(self._model_bodies(obj, task_object, world_object, where))
            else:
                raise ConfigError(f"{where}.mesh: not an object of task {task.name}, so it needs a mesh")
        try:
            scene = SceneSpec(
                task=task.name,
                seed=spec.seed,
                bodies=[_snap(b) for b in bodies],
                robot_joints=[float(v) for v in tasks.home_joints(np.array(cell.HOME_TCP))],
                particles=task.reset(spec.seed).particles if task.particles is not None else None,
            )
        except ValueError as exc:
            raise ConfigError(f"{path}: {exc}") from None
        return ImportedScene(task=task, scene=scene, reused_meshes=reused)

    def _mesh(self, file: Path, scale: float, where: str) -> tuple[MeshSpec, np.ndarray, bool]:
        if not file.is_file():
            raise ConfigError(f"{where}.mesh: file not found: {file}")
        key = (hashlib.sha256(file.read_bytes()).hexdigest(), scale)
        if key in self._meshes:
            mesh, offset = self._meshes[key]
            return mesh, offset, True
        try:
            mesh, offset = load_mesh(file, scale).centred()
        except ConfigError as exc:
            raise ConfigError(f"{where}.mesh: {exc}") from None
        self._meshes[key] = (mesh, offset)
        return mesh, offset, False

    @staticmethod
    def _mesh_body(
        obj: ImportedObject,
        task_object: tasks.ObjectBase | None,
        mesh: MeshSpec,
        offset: np.ndarray,
        world_object: np.ndarray,
        where: str,
    ) -> BodySpec:
        # The body frame is the mesh's bounding-box centre: the file's frame moved by the removed offset.
        centre = np.eye(4)
        centre[:3, 3] = offset
        position, orientation = matrix_pose(world_object @ centre)
        extent = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
        com = None if obj.com is None else tuple(float(v) for v in np.array(obj.com) - offset)
        default_mass = task_object.mass if task_object is not None else 0.0
        try:
            return BodySpec(
                name=obj.name,
                shape="mesh",
                size=[float(max(e, 1e-4)) for e in extent],
                color=obj.color or (task_object.color if task_object is not None else (0.6, 0.6, 0.6, 1.0)),
                mass=obj.mass if obj.mass is not None else default_mass,
                friction=obj.friction or (task_object.friction if task_object is not None else 0.8),
                pose=Pose(position=tuple(position), orientation=tuple(orientation)),
                graspable=obj.graspable
                if obj.graspable is not None
                else bool(task_object and task_object.graspable),
                label=obj.label
                or (task_object.label if task_object is not None else obj.name.replace("_", " ")),
                mesh=mesh,
                com=com,  # type: ignore[arg-type]
                inertia=obj.inertia,
            )
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from None

    @staticmethod
    def _model_bodies(
        obj: ImportedObject, task_object: tasks.ObjectBase, world_object: np.ndarray, where: str
    ) -> list[BodySpec]:
        """The task's own model (a drawer, a bin, a board) at the estimated pose: upright, so position and yaw."""
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(world_object[2, 2])))))
        if tilt > UPRIGHT_TOLERANCE_DEG:
            raise ConfigError(
                f"{where}.rotation: tilted {tilt:.0f} deg from upright; the task's model of {obj.name} stands "
                f"upright (within {UPRIGHT_TOLERANCE_DEG:.0f} deg): give a mesh for anything else"
            )
        position, orientation = matrix_pose(world_object)
        bodies = task_object.bodies(tuple(float(v) for v in position), yaw_of(orientation))
        updates: dict[str, Any] = {}
        for field in ("mass", "friction", "label", "color", "graspable"):
            if getattr(obj, field) is not None:
                updates[field] = getattr(obj, field)
        if obj.com is not None:
            updates["com"] = obj.com
        if obj.inertia is not None:
            updates["inertia"] = obj.inertia
        first = bodies[0].model_copy(update=updates)
        return [first, *bodies[1:]]


def _snap(body: BodySpec) -> BodySpec:
    """Set a body that the estimate puts just above or into the table down on it (pose noise, not physics)."""
    if body.name in ("table", "pedestal") or body.joint is not None:
        return body
    rotation = quat_to_matrix(body.pose.orientation)
    if body.shape == "mesh" and body.mesh is not None:
        lowest = float((body.mesh.vertices @ rotation.T)[:, 2].min())
    else:
        shape = envelope_shape(body)
        if shape == "box":
            half = np.asarray(body.size) / 2
        elif shape == "cylinder":
            half = np.array([body.size[0], body.size[0], body.size[1] / 2])
        else:
            half = np.full(3, body.size[0])
        lowest = -float(np.abs(rotation[2, :]) @ half)
    bottom = body.pose.position[2] + lowest
    gap = bottom - cell.TABLE_HEIGHT
    if abs(gap) > SNAP_DISTANCE or abs(gap) < 1e-5:
        return body
    x, y, z = body.pose.position
    return body.model_copy(
        update={"pose": Pose(position=(x, y, z - gap + 1e-4), orientation=body.pose.orientation)}
    )


def _name_objects(message: str, names: list[str]) -> str:
    """Put the object's name beside its index in validation messages ("objects.2 (mug).rotation: ...")."""

    def named(match: re.Match[str]) -> str:
        index = int(match.group(1))
        name = names[index] if index < len(names) else "?"
        return f": objects.{index} ({name}){match.group(2)}"

    return re.sub(r": objects\.(\d+)([.:])", named, message).replace("Value error, ", "")


def same_geometry(a: SceneSpec, b: SceneSpec) -> bool:
    """Whether two scenes differ only in body poses (and the robot's start): then a twin just moves its bodies."""
    if [x.name for x in a.bodies] != [x.name for x in b.bodies] or (a.particles is None) != (
        b.particles is None
    ):
        return False
    for x, y in zip(a.bodies, b.bodies, strict=True):
        if (x.mesh is None) != (y.mesh is None):
            return False
        if x.mesh is not None and y.mesh is not None and x.mesh is not y.mesh:
            same = np.array_equal(x.mesh.vertices, y.mesh.vertices) and np.array_equal(
                x.mesh.faces, y.mesh.faces
            )
            if not same:
                return False
        fields = set(BodySpec.model_fields) - {"pose", "mesh"}
        if any(getattr(x, f) != getattr(y, f) for f in fields):
            return False
    return True

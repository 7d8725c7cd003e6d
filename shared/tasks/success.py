"""Success predicates: what a task file says must hold at the end, each predicate judging itself on a world state.

A world state is what a world reports (``Observed``): body poses, what the gripper holds, particle centres. The
twin judges its own state with them, the simulated world its perturbed one; both call ``succeeded``.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Literal, Protocol

import numpy as np
from pydantic import Field

from shared.config import ConfigModel
from shared.geometry import quat_to_matrix, wrap_angle, yaw_of
from shared.messages import BodySpec, SceneSpec, TwinState
from shared.sim import cell
from shared.sim.shapes import envelope_shape, half_height
from shared.tasks.objects import BoardObject, ObjectBase, Range, TaskObjects, below_rim, inside_envelope
from shared.tasks.poses import Poses, body_spec, joint_from_pose, nearest_equivalent_yaw, pose_in, yaw_period

RESTING = 0.012  # metres: a body this close to its resting height counts as resting
# The fields of a predicate that name a body of the task.
_BODY_FIELDS = ("top", "bottom", "object", "container", "reference", "support", "board", "frame", "body")


@dataclass(frozen=True)
class Observed:
    """A world state to judge: body poses (fixtures may be left out), the held body, particle centres."""

    task: TaskObjects
    scene: SceneSpec
    poses: Poses
    attached: str | None
    particles: np.ndarray | None = None

    def pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        return pose_in(self.scene, self.poses, name)

    def spec(self, name: str) -> BodySpec:
        return body_spec(self.scene, name)

    def local(self, name: str, frame: str) -> np.ndarray:
        """``name``'s position in ``frame``'s body frame."""
        position, _ = self.pose(name)
        f_position, f_orientation = self.pose(frame)
        return quat_to_matrix(f_orientation).T @ (position - f_position)

    def yaw_error(self, name: str, actual: float, desired: float) -> float:
        """Degrees between two yaws of body ``name``, modulo its shape's symmetry."""
        nearest = nearest_equivalent_yaw(desired, actual, yaw_period(self.task, self.spec(name)))
        return abs(math.degrees(wrap_angle(actual - nearest)))

    def resting_on_table(self, name: str) -> bool:
        position, _ = self.pose(name)
        return abs(position[2] - cell.TABLE_HEIGHT - half_height(self.spec(name))) < RESTING

    def holds(self, container: str, local: np.ndarray) -> bool:
        """Whether ``container`` holds a point of its frame (a link that is no task object: its envelope)."""
        spec, obj = self.spec(container), self.task.object(container)
        if obj is not None:
            return obj.holds(spec, local)
        return below_rim(spec, local) and inside_envelope(spec, local)

    def held(self, name: str) -> str:
        """The detail's suffix when ``name`` is still in the gripper."""
        return f", {name} still held" if self.attached == name else ""


class _Predicate(ConfigModel, abc.ABC):
    def references(self) -> list[tuple[str, str]]:
        """(field, body name) pairs to check against the task's bodies."""
        return [
            (field, value)
            for field, value in self.model_dump().items()
            if field in _BODY_FIELDS and isinstance(value, str)
        ]

    def check(self, objects: dict[str, ObjectBase], links: set[str]) -> None:
        """Raise ``ValueError`` (field: reason) when the predicate does not fit the task's objects."""

    @abc.abstractmethod
    def judge(self, world: Observed) -> tuple[bool, str]:
        """Whether the predicate holds, and a detail a person can read."""


class Stacked(_Predicate):
    kind: Literal["stacked"]
    top: str
    bottom: str
    xy_tolerance: float = Field(0.02, gt=0)
    yaw_tolerance_deg: float | None = Field(
        10.0, gt=0, description="yaw alignment (modulo the top's symmetry; round objects always pass)"
    )

    def judge(self, world: Observed) -> tuple[bool, str]:
        top_position, top_orientation = world.pose(self.top)
        bottom_position, bottom_orientation = world.pose(self.bottom)
        offset = float(np.hypot(*(top_position[:2] - bottom_position[:2])))
        expected_z = (
            bottom_position[2] + half_height(world.spec(self.bottom)) + half_height(world.spec(self.top))
        )
        resting = abs(top_position[2] - expected_z) < RESTING
        ok = world.attached != self.top and resting and offset <= self.xy_tolerance
        detail = f"{self.top} offset {offset * 1000:.1f} mm (<= {self.xy_tolerance * 1000:.0f})"
        if self.yaw_tolerance_deg is not None:
            error = world.yaw_error(self.top, yaw_of(top_orientation), yaw_of(bottom_orientation))
            ok = ok and error <= self.yaw_tolerance_deg
            detail += f", yaw error {error:.1f} deg (<= {self.yaw_tolerance_deg:.0f})"
        where = "resting on" if resting else "not resting on"
        return ok, f"{detail}, {where} {self.bottom}" + world.held(self.top)


class Inside(_Predicate):
    """``object`` lies inside ``container`` (a bin or a bowl): within its walls, below its rim. With ``fit``, its
    whole footprint does: every corner of its envelope's bottom face, so an object longer than the opening is
    wide is in only when it was turned to fit (one that lies across the rim, or tipped in on end, is not)."""

    kind: Literal["inside"]
    object: str
    container: str
    fit: bool = Field(
        False, description="the object's whole footprint, not only its centre, inside the walls"
    )

    def judge(self, world: Observed) -> tuple[bool, str]:
        inside = world.holds(self.container, world.local(self.object, self.container))
        fits = not self.fit or all(world.holds(self.container, corner) for corner in self._corners(world))
        ok = inside and fits and world.attached != self.object
        where = ("inside" if fits else "inside but not fitting") if inside else "not inside"
        return ok, f"{self.object} {where} {self.container}" + world.held(self.object)

    def _corners(self, world: Observed) -> list[np.ndarray]:
        """The corners of the object's footprint (its envelope's bottom face, 5 mm up) in the container's frame."""
        spec = world.spec(self.object)
        position, orientation = world.pose(self.object)
        f_position, f_orientation = world.pose(self.container)
        shape, size = envelope_shape(spec), spec.size
        hx, hy = (size[0] / 2, size[1] / 2) if shape == "box" else (size[0], size[0])
        bottom = -half_height(spec) + 0.005
        rotation, frame = quat_to_matrix(orientation), quat_to_matrix(f_orientation)
        return [
            frame.T @ (position + rotation @ np.array([sx * hx, sy * hy, bottom]) - f_position)
            for sx in (-1, 1)
            for sy in (-1, 1)
        ]


class InSlot(_Predicate):
    kind: Literal["in_slot"]
    object: str
    board: str
    slot: str
    xy_tolerance: float = Field(0.006, gt=0)
    yaw_tolerance_deg: float = Field(8.0, gt=0)

    def check(self, objects: dict[str, ObjectBase], links: set[str]) -> None:
        board = objects.get(self.board)
        if not isinstance(board, BoardObject) or self.slot not in {s.name for s in board.slots}:
            raise ValueError(f"slot: {self.board!r} has no slot {self.slot!r}")

    def judge(self, world: Observed) -> tuple[bool, str]:
        board = world.task.object(self.board)
        if not isinstance(board, BoardObject):  # checked when the task was loaded
            return False, f"{self.board} is not a board"
        slot = board.slot(self.slot)
        position, orientation = world.pose(self.object)
        b_position, b_orientation = world.pose(self.board)
        local = world.local(self.object, self.board)
        offset = float(math.hypot(local[0] - slot.x, local[1] - slot.y))
        error = world.yaw_error(self.object, yaw_of(orientation), yaw_of(b_orientation))
        board_top = b_position[2] + half_height(world.spec(self.board))
        down = position[2] - half_height(world.spec(self.object)) < board_top - 0.005
        ok = (
            offset <= self.xy_tolerance
            and error <= self.yaw_tolerance_deg
            and down
            and world.attached != self.object
        )
        return ok, (
            f"{self.object} {offset * 1000:.1f} mm from slot {self.slot} (<= {self.xy_tolerance * 1000:.0f}), "
            f"yaw error {error:.1f} deg (<= {self.yaw_tolerance_deg:.0f}), {'down in' if down else 'not down in'} the slot"
            + world.held(self.object)
        )


class InRegion(_Predicate):
    """``object`` rests on the table inside an x/y box of ``frame``'s frame."""

    kind: Literal["in_region"]
    object: str
    frame: str
    x: Range
    y: Range

    def judge(self, world: Observed) -> tuple[bool, str]:
        local = world.local(self.object, self.frame)
        within = self.x[0] <= local[0] <= self.x[1] and self.y[0] <= local[1] <= self.y[1]
        resting = world.resting_on_table(self.object)
        ok = within and resting and world.attached != self.object
        return ok, (
            f"{self.object} {'inside' if within else 'outside'} the region of {self.frame}, "
            f"{'resting' if resting else 'not resting'} on the table" + world.held(self.object)
        )


class OnSupport(_Predicate):
    kind: Literal["on_support"]
    object: str
    support: str
    margin: float = Field(
        0.0, description="the object's centre stays at least this far inside the support's edge"
    )

    def judge(self, world: Observed) -> tuple[bool, str]:
        position, _ = world.pose(self.object)
        support = world.spec(self.support)
        s_position, _ = world.pose(self.support)
        local = world.local(self.object, self.support)
        half = np.asarray(support.size[:2]) / 2 if support.shape == "box" else np.array([support.size[0]] * 2)
        within = bool(np.all(np.abs(local[:2]) <= half - self.margin))
        expected = s_position[2] + half_height(support) + half_height(world.spec(self.object))
        resting = abs(position[2] - expected) < RESTING
        ok = within and resting and world.attached != self.object
        where = "on" if within and resting else "not on"
        return ok, f"{self.object} {where} {self.support}" + world.held(self.object)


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

    def judge(self, world: Observed) -> tuple[bool, str]:
        _, orientation = world.pose(self.object)
        _, r_orientation = world.pose(self.reference)
        local = world.local(self.object, self.reference)
        dx, dy = float(local[0] - self.offset[0]), float(local[1] - self.offset[1])
        desired = yaw_of(r_orientation) + math.radians(self.yaw_offset_deg)
        error = world.yaw_error(self.object, yaw_of(orientation), desired)
        ok = (
            abs(dx) <= self.tolerance[0]
            and abs(dy) <= self.tolerance[1]
            and error <= self.yaw_tolerance_deg
            and world.resting_on_table(self.object)
            and world.attached != self.object
        )
        return ok, (
            f"{self.object} off by {dx * 1000:.0f}/{dy * 1000:.0f} mm along {self.reference}'s x/y "
            f"(<= {self.tolerance[0] * 1000:.0f}/{self.tolerance[1] * 1000:.0f}), yaw error {error:.1f} deg "
            f"(<= {self.yaw_tolerance_deg:.0f})" + world.held(self.object)
        )


class JointOpen(_Predicate):
    kind: Literal["joint_open"]
    body: str
    min_position: float

    def check(self, objects: dict[str, ObjectBase], links: set[str]) -> None:
        if self.body not in links:
            raise ValueError(f"body: {self.body!r} is not an articulated link (a drawer)")

    def judge(self, world: Observed) -> tuple[bool, str]:
        position = joint_from_pose(world.scene, world.poses, self.body)
        ok = position >= self.min_position
        return ok, f"{self.body} open {position * 1000:.0f} mm (>= {self.min_position * 1000:.0f})"


class ParticlesInside(_Predicate):
    kind: Literal["particles_inside"]
    container: str
    fraction: float = Field(0.8, gt=0, le=1)

    def judge(self, world: Observed) -> tuple[bool, str]:
        if world.particles is None or len(world.particles) == 0:
            return False, "particle positions were not observed"
        c_position, c_orientation = world.pose(self.container)
        local = (np.asarray(world.particles) - c_position) @ quat_to_matrix(c_orientation)
        inside = sum(world.holds(self.container, p) for p in local)
        fraction = inside / len(world.particles)
        name = world.scene.particles.name if world.scene.particles else "particles"
        return (
            fraction >= self.fraction,
            f"{inside}/{len(world.particles)} {name} in {self.container} ({fraction:.0%}, >= {self.fraction:.0%})",
        )


Predicate = Annotated[
    Stacked | Inside | InSlot | InRegion | OnSupport | RelativePose | JointOpen | ParticlesInside,
    Field(discriminator="kind"),
]


class JudgedTask(TaskObjects, Protocol):
    """A task as ``succeeded`` judges it: its objects and its success predicates (``TaskSpec`` is one)."""

    @property
    def success(self) -> Sequence[Predicate]: ...


def succeeded(
    task: JudgedTask,
    scene: SceneSpec,
    poses: Poses,
    attached: str | None,
    particles: np.ndarray | None = None,
) -> tuple[bool, str]:
    """The task's success predicates on a world state: body poses, what the gripper holds, particle centres."""
    world = Observed(task, scene, poses, attached, particles)
    results = [rule.judge(world) for rule in task.success]
    return all(ok for ok, _ in results), "; ".join(detail for _, detail in results)


def succeeded_in_state(task: JudgedTask, scene: SceneSpec, state: TwinState) -> tuple[bool, str]:
    poses = {b.name: (np.array(b.position), np.array(b.orientation)) for b in state.bodies}
    particles = np.array(state.particles) if state.particles else None
    return succeeded(task, scene, poses, state.attached, particles)

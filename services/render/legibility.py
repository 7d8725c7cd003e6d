"""What a model can read in a rendered view: the measures ``ag bench legibility`` reports, from real renders.

For one view of one step (``read_view``), drawn exactly as the render farm draws it, with PyBullet's segmentation
mask and depth buffer of that same render:

- label collisions: of every pair of labels in the view (candidate ids and Set-of-Mark numbers), the pairs whose
  boxes intersect or where one covers the other's marker (``services.render.labels.colliding_pairs``); and the labels that
  leave the frame;
- per candidate, legible when: its path is at least ``min_path_px`` long inside the frame (``MIN_PATH_PX`` by
  default); its direction is distinguishable from every other candidate's in this view (their on-screen directions
  at least ``MIN_ANGLE_DEG`` apart, or their endpoints at least ``MIN_END_SEPARATION_PX`` apart); its endpoint is
  inside the frame and not hidden (at most half of the pixels around it show a surface nearer than the endpoint by more
  than the renderer's occlusion margin, not counting a body the endpoint lies in: the object a grasp closes on,
  the cup the TCP dips into); and its label is inside the frame and collides with no other label or marker. A
  hidden endpoint is named by what hides it: ``robot`` (the arm or the gripper) or a body;
- with detail insets (``shared.inset``), the same measures in each inset's own render: a candidate is legible in
  the view when it is legible in the view itself or in one of its insets (``CandidateReading.insets``,
  ``by_inset``);
- whether the stage's target body is visible in the view (at least ``TARGET_MIN_PIXELS`` of it in the
  segmentation mask): a candidate's direction is judged against what it approaches;
- workspace fill: the share of the image covered by a given workspace box, and the share of that box's silhouette
  that is inside the frame (``shared.framing.box_coverage``).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np

from services.render.labels import Placement, colliding_pairs
from services.render.overlay import OCCLUSION_MARGIN, Drawn, DrawnCandidate
from services.render.renderer import SceneMirror, View
from shared import framing
from shared.cameras import Camera, ViewSpec
from shared.inset import READABLE_PATH_PX, InsetSpec
from shared.messages import Segment
from shared.sim.shapes import grip_distance, signed_distance

# A label is about 20 px tall at 640x480; a direction is read against the objects around it, which takes a line of a
# few label heights. 48 px (about two and a half) is the default; 12 px, the earlier threshold, is a line shorter than
# its own label (``ag bench legibility --min-path-px``).
MIN_PATH_PX = READABLE_PATH_PX
# Two candidates can be told apart when their drawn directions differ by this much, or their endpoints lie apart by
# more than a marker's diameter (two lines that point the same way but end in different places).
MIN_ANGLE_DEG = 10.0
MIN_END_SEPARATION_PX = 12.0
TARGET_MIN_PIXELS = 25  # a 5x5 patch: less of the target than this is not something a model can judge against
HIDDEN_SHARE = 0.5  # an endpoint is hidden when more than this share of the pixels around it is occluded
PATCH = 2  # pixels: the endpoint's neighbourhood is (2·PATCH + 1)² pixels
INSIDE = 0.01  # metres: an endpoint this close to a body's surface lies in it (that body does not hide it)


@dataclass(frozen=True)
class CandidateReading:
    id: int
    path_px: float
    in_frame: bool
    hidden_by: str | None  # "robot", a body name, or None
    label_clear: bool
    min_path_px: float = MIN_PATH_PX  # the threshold this reading was judged with
    direction_deg: float | None = (
        None  # the drawn direction, start to end, in image coordinates; None: behind
    )
    nearest_angle_deg: float | None = (
        None  # to the nearest other candidate's direction (None: alone in the view)
    )
    nearest_end_px: float | None = None  # to the nearest other candidate's endpoint (None: alone in the view)
    distinct: bool = True  # told apart from every other candidate (MIN_ANGLE_DEG or MIN_END_SEPARATION_PX)
    insets: tuple[CandidateReading, ...] = ()  # the same candidate read in each of the view's detail insets

    @property
    def legible_here(self) -> bool:
        """Legible in this image alone (the view, or the inset for an inset's reading)."""
        return (
            self.path_px >= self.min_path_px
            and self.distinct
            and self.in_frame
            and self.hidden_by is None
            and self.label_clear
        )

    @property
    def legible(self) -> bool:
        """Legible in the view as sent: in the view itself or in one of its detail insets."""
        return self.legible_here or any(inset.legible_here for inset in self.insets)

    @property
    def by_inset(self) -> bool:
        """Legible only thanks to an inset."""
        return self.legible and not self.legible_here


@dataclass(frozen=True)
class ViewReading:
    view: int
    candidates: list[CandidateReading]
    label_pairs: int
    colliding_pairs: int
    labels_outside: int
    workspace_fill: float
    workspace_shown: float  # share of the workspace's silhouette inside the frame (a close-up shows a part)
    target_visible: bool | None = None  # the stage's target in view; None: no target named
    inset_zooms: tuple[
        float, ...
    ] = ()  # each detail inset's magnification, in the order planned; none: no inset

    @property
    def legible(self) -> int:
        return sum(c.legible for c in self.candidates)


def _label_clear(label: Placement | None, drawn: Drawn, width: int, height: int) -> bool:
    if label is None or not label.box.inside(width, height):
        return False
    for other in drawn.labels:
        if other.key == label.key:
            continue
        if other.box.intersects(label.box) or label.box.touches_circle(
            other.anchor.x, other.anchor.y, other.anchor.radius
        ):
            return False
    if label.box.touches_circle(label.anchor.x, label.anchor.y, label.anchor.radius):
        return False
    return not any(label.box.touches_circle(m.x, m.y, m.radius) for m in drawn.markers)


def _contains(mirror: SceneMirror, name: str, point: np.ndarray) -> bool:
    """The endpoint lies in (or on) this body: a grasp inside its object, a TCP dipping into a cup."""
    world = mirror.world
    if world is None or name not in world.specs:
        return False
    spec = world.specs[name]
    position, orientation = world.pose(name)
    surface = signed_distance(spec, position, orientation, point)
    envelope = grip_distance(spec, position, orientation, point)  # a cup's or a ring's solid envelope
    return min(surface, envelope) <= INSIDE


def occluder(mirror: SceneMirror, view: View, candidate: DrawnCandidate, endpoint: np.ndarray) -> str | None:
    """What hides a candidate's endpoint in this render (``robot`` or a body's name), or None."""
    if candidate.endpoint is None or not candidate.endpoint_in_frame or view.segmentation is None:
        return None
    world = mirror.world
    if world is None:
        return None
    height, width = view.depth.shape
    u, v = (round(c) for c in candidate.endpoint)
    rows = slice(max(0, v - PATCH), min(height, v + PATCH + 1))
    cols = slice(max(0, u - PATCH), min(width, u + PATCH + 1))
    nearer = view.depth[rows, cols] < candidate.distance - OCCLUSION_MARGIN
    ids = view.segmentation[rows, cols]
    names: list[str] = []
    for value in ids[nearer]:
        body, link = int(value) & ((1 << 24) - 1), (int(value) >> 24) - 1
        names.append("robot" if body == world.robot else world.names.get((body, link), f"body {body}"))
    counts = Counter(n for n in names if n == "robot" or not _contains(mirror, n, endpoint))
    if sum(counts.values()) <= HIDDEN_SHARE * nearer.size:
        return None
    return sorted(counts.items(), key=lambda item: (-item[1], item[0]))[0][0]


def _angle_between(a: float, b: float) -> float:
    """The smaller angle between two directions given in degrees."""
    difference = abs(a - b) % 360.0
    return min(difference, 360.0 - difference)


def screen_geometry(
    camera: Camera, segments: list[Segment]
) -> dict[int, tuple[float | None, np.ndarray | None, float | None, float | None, bool]]:
    """Per candidate: its drawn direction (degrees), its endpoint pixel, and how far it is from its nearest other
    candidate (direction angle, endpoint separation) and whether it is told apart from every other one."""
    drawn: dict[int, tuple[float | None, np.ndarray | None]] = {}
    for segment in segments:
        pixels, depth = camera.project(np.array([segment.waypoints[0], segment.waypoints[-1]]))
        if np.any(depth <= 0):
            drawn[segment.id] = (None, None)  # behind the camera: no direction on screen
            continue
        dx, dy = pixels[1] - pixels[0]
        drawn[segment.id] = (math.degrees(math.atan2(dy, dx)) % 360.0, pixels[1])
    geometry = {}
    for key, (direction, end) in drawn.items():
        angles, separations, distinct = [], [], True
        for other, (other_direction, other_end) in drawn.items():
            if (
                other == key
                or direction is None
                or other_direction is None
                or end is None
                or other_end is None
            ):
                continue
            angle = _angle_between(direction, other_direction)
            separation = float(np.linalg.norm(end - other_end))
            angles.append(angle)
            separations.append(separation)
            distinct &= angle >= MIN_ANGLE_DEG or separation >= MIN_END_SEPARATION_PX
        geometry[key] = (
            direction,
            end,
            round(min(angles), 2) if angles else None,
            round(min(separations), 2) if separations else None,
            distinct,
        )
    return geometry


def target_visible(mirror: SceneMirror, view: View, target: str) -> bool:
    """At least ``TARGET_MIN_PIXELS`` of the body ``target`` show in this render's segmentation mask."""
    world = mirror.world
    if world is None or view.segmentation is None:
        return False
    bodies = [body for (body, _link), name in world.names.items() if name == target]
    if not bodies:
        return False
    ids = view.segmentation.astype(np.int64) & ((1 << 24) - 1)
    return int(np.isin(ids, bodies).sum()) >= TARGET_MIN_PIXELS


def read_view(
    mirror: SceneMirror,
    spec: ViewSpec,
    width: int,
    height: int,
    segments: list[Segment],
    marks: bool,
    workspace: tuple[np.ndarray, np.ndarray],
    axes: list[str] | None = None,
    min_path_px: float = MIN_PATH_PX,
    target: str | None = None,
    inset: InsetSpec | None = None,
) -> tuple[View, ViewReading]:
    """Draw one view as the render farm does (plus the segmentation mask) and measure what a model can read:
    candidates judged legible from ``min_path_px`` of path, in the view or in one of the detail insets ``inset``
    plans; ``target``: the stage's body whose visibility counts."""
    view = mirror.draw(spec, width, height, segments, marks, axes or [], segmentation=True, inset=inset)
    readings = _read_candidates(mirror, view, segments, min_path_px)
    bad, pairs = colliding_pairs(view.drawn.labels)
    outside = sum(not p.box.inside(width, height) for p in view.drawn.labels)
    for _planned, detail in view.insets:
        in_detail = {r.id: r for r in _read_candidates(mirror, detail, segments, min_path_px)}
        readings = [
            replace(r, insets=(*r.insets, in_detail[r.id])) if r.id in in_detail else r for r in readings
        ]
        detail_bad, detail_pairs = colliding_pairs(detail.drawn.labels)
        bad, pairs = bad + detail_bad, pairs + detail_pairs
        outside += sum(
            not p.box.inside(detail.drawn.camera.width, detail.drawn.camera.height)
            for p in detail.drawn.labels
        )
    fill, shown = framing.box_coverage(view.drawn.camera, *workspace)
    visible = None if target is None else target_visible(mirror, view, target)
    zooms = tuple(planned.zoom for planned, _ in view.insets)
    return view, ViewReading(spec.id, readings, pairs, bad, outside, fill, shown, visible, zooms)


def _read_candidates(
    mirror: SceneMirror, view: View, segments: list[Segment], min_path_px: float
) -> list[CandidateReading]:
    """Every candidate as one image (a view, or its inset) shows it."""
    drawn = view.drawn
    width, height = drawn.camera.width, drawn.camera.height
    ends = {s.id: np.asarray(s.waypoints[-1]) for s in segments}
    geometry = screen_geometry(drawn.camera, segments)
    readings = []
    for c in drawn.candidates:
        direction, _end, nearest_angle, nearest_end, distinct = geometry[c.id]
        readings.append(
            CandidateReading(
                id=c.id,
                path_px=round(c.path_px, 2),
                in_frame=c.endpoint_in_frame,
                hidden_by=occluder(mirror, view, c, ends[c.id]),
                label_clear=_label_clear(c.label, drawn, width, height),
                min_path_px=min_path_px,
                direction_deg=None if direction is None else round(direction, 2),
                nearest_angle_deg=nearest_angle,
                nearest_end_px=nearest_end,
                distinct=distinct,
            )
        )
    return readings

"""What a model can read in a rendered view: the measures ``ag bench legibility`` reports, from real renders.

For one view of one step (``read_view``), drawn exactly as the render farm draws it, with PyBullet's segmentation
mask and depth buffer of that same render:

- label collisions: of every pair of labels in the view (candidate ids and Set-of-Mark numbers), the pairs whose
  boxes intersect or where one covers the other's marker (``services.render.labels.colliding_pairs``); and the labels that
  leave the frame;
- per candidate, legible when: its path is at least ``MIN_PATH_PX`` long inside the frame; its endpoint is inside
  the frame and not hidden (at most half of the pixels around it show a surface nearer than the endpoint by more
  than the renderer's occlusion margin, not counting a body the endpoint lies in: the object a grasp closes on,
  the cup the TCP dips into); and its label is inside the frame and collides with no other label or marker. A
  hidden endpoint is named by what hides it: ``robot`` (the arm or the gripper) or a body;
- workspace fill: the share of the image covered by a given workspace box, and the share of that box's silhouette
  that is inside the frame (``shared.framing.box_coverage``).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from services.render.labels import Placement, colliding_pairs
from services.render.overlay import OCCLUSION_MARGIN, Drawn, DrawnCandidate
from services.render.renderer import SceneMirror, View
from shared import framing
from shared.cameras import ViewSpec
from shared.messages import Segment
from shared.sim.shapes import grip_distance, signed_distance

MIN_PATH_PX = 12.0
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

    @property
    def legible(self) -> bool:
        return self.path_px >= MIN_PATH_PX and self.in_frame and self.hidden_by is None and self.label_clear


@dataclass(frozen=True)
class ViewReading:
    view: int
    candidates: list[CandidateReading]
    label_pairs: int
    colliding_pairs: int
    labels_outside: int
    workspace_fill: float
    workspace_shown: float  # share of the workspace's silhouette inside the frame (a close-up shows a part)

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


def read_view(
    mirror: SceneMirror,
    spec: ViewSpec,
    width: int,
    height: int,
    segments: list[Segment],
    marks: bool,
    workspace: tuple[np.ndarray, np.ndarray],
    axes: list[str] | None = None,
) -> tuple[View, ViewReading]:
    """Draw one view as the render farm does (plus the segmentation mask) and measure what a model can read."""
    view = mirror.draw(spec, width, height, segments, marks, axes or [], segmentation=True)
    drawn = view.drawn
    ends = {s.id: np.asarray(s.waypoints[-1]) for s in segments}
    readings = [
        CandidateReading(
            id=c.id,
            path_px=round(c.path_px, 2),
            in_frame=c.endpoint_in_frame,
            hidden_by=occluder(mirror, view, c, ends[c.id]),
            label_clear=_label_clear(c.label, drawn, width, height),
        )
        for c in drawn.candidates
    ]
    bad, pairs = colliding_pairs(drawn.labels)
    outside = sum(not p.box.inside(width, height) for p in drawn.labels)
    fill, shown = framing.box_coverage(drawn.camera, *workspace)
    return view, ViewReading(spec.id, readings, pairs, bad, outside, fill, shown)

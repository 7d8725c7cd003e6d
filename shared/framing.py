"""Framing the virtual views on the work: a task's workspace box, views aimed and zoomed onto it, and how much of
an image a box covers.

A view in ``configs/views.toml`` names its framing (``ViewSpec.framing``):

- ``fixed``: the camera exactly as written (eye, target, fov): the paper's fixed viewpoints (``views-paper.toml``);
- ``workspace``: the eye as written, re-aimed and zoomed (target and vertical fov) so that the episode's workspace
  fills the frame. The workspace is taken from the scene as reset (the task's bodies and the start TCP), so the
  framing is fixed for a whole episode: every step of an episode is seen through the same eight cameras;
- ``tcp``: the eye as written, looking at the current TCP, zoomed to a sphere of ``follow_radius`` around it: a
  close-up that follows the gripper from state to state, where the short candidates of a grasp or a placement
  (a centimetre or two: 6-10 px in a view of the whole workspace) are long enough to read.

Keeping the eye keeps what hides what: occlusion by the arm or a body depends only on where the camera stands. The
workspace is computed from the scene alone (``scene_workspace``: the bodies' envelopes as reset and the TCP of the
start joints), so the render farm and the oracle evaluator (``oracle.py``) frame every view alike.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable

import cv2
import numpy as np

from shared.cameras import Camera, ViewSpec
from shared.errors import ConfigError
from shared.geometry import quat_to_matrix
from shared.scene import BodySpec, SceneSpec
from shared.sim import cell, ur5e
from shared.sim.shapes import envelope_shape

FIXTURES = ("table", "pedestal")  # what every scene has: the cell, not the task
WORKSPACE_MARGIN = 0.03  # metres around the task's bodies and the TCP
FRAME_MARGIN = 0.04  # share of the frame left free around the workspace on its limiting side
FOV_LIMITS = (8.0, 75.0)


def workspace_box(
    boxes: list[tuple[np.ndarray, np.ndarray]], tcp: np.ndarray, table_top: float
) -> tuple[np.ndarray, np.ndarray]:
    """The axis-aligned box around the task's bodies (their AABBs) and the TCP, from the table top up."""
    lo = np.array(tcp, dtype=np.float64)
    hi = lo.copy()
    for a, b in boxes:
        lo = np.minimum(lo, a)
        hi = np.maximum(hi, b)
    lo = lo - WORKSPACE_MARGIN
    hi = hi + WORKSPACE_MARGIN
    lo[2] = max(lo[2], table_top)  # the table itself is not work
    return lo, hi


def body_box(body: BodySpec, position: np.ndarray, orientation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The axis-aligned box around a body's solid envelope at a pose (a compound's or a mesh's ``size``): what the
    workspace is made of, computed from the scene alone so that the render farm and the oracle frame alike."""
    rotation = quat_to_matrix(orientation)
    shape = envelope_shape(body)
    if shape == "box":
        half = np.abs(rotation) @ (np.asarray(body.size[:3], dtype=np.float64) / 2)
    elif shape == "cylinder":
        radius, axis = body.size[0], rotation[:, 2]
        half = np.abs(axis) * body.size[1] / 2 + radius * np.sqrt(np.clip(1.0 - axis**2, 0.0, 1.0))
    else:
        half = np.full(3, float(body.size[0]))
    centre = np.asarray(position, dtype=np.float64)
    return centre - half, centre + half


def scene_workspace(scene: SceneSpec) -> tuple[np.ndarray, np.ndarray]:
    """The episode's workspace: the task's bodies as the scene was reset and the TCP of its start joints
    (``workspace_box``); a scene with no task bodies makes the whole table the work."""
    kinematics = ur5e.UR5eKinematics(cell.ROBOT_BASE, cell.ROBOT_BASE_YAW)
    tcp = kinematics.tcp_pose(np.asarray(scene.robot_joints, dtype=np.float64))[0]
    boxes = [
        body_box(b, np.array(b.pose.position), np.array(b.pose.orientation))
        for b in scene.bodies
        if b.name not in FIXTURES
    ]
    if not boxes:
        boxes = [
            body_box(b, np.array(b.pose.position), np.array(b.pose.orientation))
            for b in scene.bodies
            if b.name == "table"
        ]
    return workspace_box(boxes, tcp, cell.TABLE_HEIGHT)


def corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def _basis(forward: np.ndarray, up: np.ndarray, view: int) -> tuple[np.ndarray, np.ndarray]:
    side = np.cross(forward, up)
    # Nearly parallel is as bad as parallel: the image would turn half round as the aim crosses the up vector
    # (a view straight down needs a horizontal ``up``).
    if float(np.linalg.norm(side)) < 0.1:
        raise ConfigError(f"view {view}: its up vector {tuple(up)} is (nearly) along its line of sight")
    side /= np.linalg.norm(side)
    return side, np.cross(side, forward)


def aim(
    spec: ViewSpec, points: np.ndarray, width: int, height: int, margin: float = FRAME_MARGIN
) -> ViewSpec:
    """``spec`` from the same eye, turned and zoomed so that ``points`` fill the frame (centred, ``margin`` free).

    Turning changes the tangent-plane coordinates of the points, so the centring is iterated; it converges in a
    few rounds for any box well in front of the eye.
    """
    eye = np.asarray(spec.eye, dtype=np.float64)
    up = np.asarray(spec.up, dtype=np.float64)
    rel = np.asarray(points, dtype=np.float64) - eye
    forward = rel.mean(axis=0)
    forward /= np.linalg.norm(forward)
    aspect = width / height
    for _ in range(6):
        side, true_up = _basis(forward, up, spec.id)
        depth = rel @ forward
        if np.any(depth <= 0.05):
            raise ConfigError(f"view {spec.id}: the workspace is not in front of its eye {spec.eye}")
        x, y = (rel @ side) / depth, (rel @ true_up) / depth
        cx, cy = (x.max() + x.min()) / 2, (y.max() + y.min()) / 2
        forward = forward + cx * side + cy * true_up
        forward /= np.linalg.norm(forward)
    side, true_up = _basis(forward, up, spec.id)
    depth = rel @ forward
    x, y = (rel @ side) / depth, (rel @ true_up) / depth
    half = max((y.max() - y.min()) / 2, (x.max() - x.min()) / 2 / aspect) / (1 - 2 * margin)
    fov = float(np.clip(math.degrees(2 * math.atan(half)), *FOV_LIMITS))
    target = eye + forward * float(np.linalg.norm(rel.mean(axis=0)))
    return spec.model_copy(update={"target": tuple(float(v) for v in target), "fov_deg": fov})


def sphere_points(centre: np.ndarray, radius: float) -> np.ndarray:
    """26 points on a sphere (the directions to a cube's corners, edges and faces): its silhouette, closely."""
    dirs = np.array(
        [(x, y, z) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1) if (x, y, z) != (0, 0, 0)],
        dtype=np.float64,
    )
    return np.asarray(centre, dtype=np.float64) + radius * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


def frame(
    spec: ViewSpec,
    workspace: tuple[np.ndarray, np.ndarray] | None,
    tcp: np.ndarray | None,
    width: int,
    height: int,
) -> ViewSpec:
    """The camera a view renders through this step, by its ``framing`` (see the module doc)."""
    if spec.framing == "workspace" and workspace is not None:
        return aim(spec, corners(*workspace), width, height)
    if spec.framing == "tcp" and tcp is not None:
        return aim(spec, sphere_points(tcp, spec.follow_radius), width, height, margin=0.0)
    return spec


class FramedCameras:
    """The cameras views are drawn through, framed (``frame``) and kept: the render mirror's and the oracle
    evaluator's, so both frame alike. A workspace view is one camera per episode, a following view one per TCP
    position; the newest ``KEEP`` are kept. Thread-safe (the oracle scores in worker threads)."""

    KEEP = 64

    def __init__(self) -> None:
        self._cameras: OrderedDict[tuple[object, ...], Camera] = OrderedDict()
        self._lock = threading.Lock()

    def clear(self) -> None:
        with self._lock:
            self._cameras.clear()

    def get(
        self,
        spec: ViewSpec,
        width: int,
        height: int,
        episode: Hashable,
        workspace: Callable[[], tuple[np.ndarray, np.ndarray] | None],
        tcp: np.ndarray | None,
    ) -> Camera:
        """The camera of ``spec`` now: ``episode`` names whose workspace it is (``workspace`` computes it, only for
        a camera not kept yet), ``tcp`` is where a following view looks."""
        follow = tuple(float(c) for c in tcp) if spec.framing == "tcp" and tcp is not None else None
        key = (
            spec.eye,
            spec.target,
            spec.up,
            spec.fov_deg,
            spec.framing,
            spec.follow_radius,
            width,
            height,
            episode if spec.framing == "workspace" else None,
            follow,
        )
        with self._lock:
            camera = self._cameras.get(key)
        if camera is None:
            box = workspace() if spec.framing == "workspace" else None
            camera = Camera(
                frame(spec, box, None if follow is None else np.array(follow), width, height), width, height
            )
            with self._lock:
                self._cameras[key] = camera
                while len(self._cameras) > self.KEEP:
                    self._cameras.popitem(last=False)
        return camera


def box_coverage(camera: Camera, lo: np.ndarray, hi: np.ndarray) -> tuple[float, float]:
    """(share of the image the box's silhouette covers, share of the silhouette inside the image).

    The silhouette is the hull of the projected corners, rasterised at the camera's resolution for the first share
    (a box larger than the frame covers 1.0, one behind the camera 0.0); the second says how much of the box a
    close-up leaves out.
    """
    pixels, depth = camera.project(corners(lo, hi))
    if np.any(depth <= 0.05):
        return 0.0, 0.0
    points = np.clip(pixels, -1e6, 1e6)
    hull = cv2.convexHull(np.round(points * 16).astype(np.int32))
    mask = np.zeros((camera.height, camera.width), dtype=np.uint8)
    cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    inside = float(mask.sum())
    area = float(cv2.contourArea(cv2.convexHull(points.astype(np.float32))))
    return inside / mask.size, min(1.0, inside / area) if area > 0 else 0.0


def box_fill(camera: Camera, lo: np.ndarray, hi: np.ndarray) -> float:
    """Share of the image covered by the box's silhouette (``box_coverage``'s first share)."""
    return box_coverage(camera, lo, hi)[0]

"""One marker seen by several calibrated cameras: its pose from all their corners at once.

A single small marker far from one camera is poorly posed: its distance comes from its apparent size alone (a tenth
of a pixel on the corners of a 19 px square at 1.5 m is 5-10 mm of depth), and seen nearly face on it has two poses
that fit its corners almost equally (IPPE's mirror ambiguity). Two cameras that look at it from different directions
see each other's depth as a sideways offset, which their corners pin down to a fraction of a millimetre, and only
one of the mirrored poses fits both. So the marker's pose in the world is the one that minimises the reprojection
error of its four corners in every camera that sees it (Levenberg-Marquardt on the 6-DoF pose, started from the
single-view IPPE solution, of all the cameras' candidates, that fits every camera best). A camera whose corners
still miss the joint pose by more than ``max_error_px`` (a wrong detection, a corner on an occluding edge) is left
out and the rest refitted, as long as two remain. With three or more cameras, a corner off by more than ``HUBER_PX``
is then weighted down (Huber's loss, iteratively reweighted): an edge fit that caught a neighbouring edge on one
camera's 12 px marker pulls the pose less.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from shared.geometry import invert

ITERATIONS = 30
STEP = 1e-6  # finite-difference step: radians and metres
# With three or more cameras, Huber's weights per corner (IRLS, REWEIGHTINGS rounds): measured on frames of seeds
# 7-8 of every task (not the bench's), eight cameras: rotation p95 1.30 -> 0.93 deg, three: 1.97 -> 1.54 deg. With
# two they are not used: a camera's corners weighted down leave the other's depth error (one case 1.3 -> 7.8 mm).
HUBER_PX = 0.3
REWEIGHTINGS = 3


@dataclass(frozen=True)
class View:
    """A marker's four corners (pixels, cv2.aruco's order) in one calibrated camera."""

    camera: int  # the camera's index in the source
    world_camera: np.ndarray  # 4x4, the camera (OpenCV axes) in the world
    camera_matrix: np.ndarray
    distortion: np.ndarray
    corners: np.ndarray  # 4x2


@dataclass(frozen=True)
class Fused:
    """The joint pose of a marker and how well it fits the cameras used."""

    world_marker: np.ndarray  # 4x4
    cameras: tuple[int, ...]  # the cameras whose corners it fits
    rms_px: float
    max_px: float


def marker_points(side: float) -> np.ndarray:
    """The black square's corners in the marker's frame, in cv2.aruco's order (marker frame: y up)."""
    half = side / 2
    return np.array([[-half, half, 0.0], [half, half, 0.0], [half, -half, 0.0], [-half, -half, 0.0]])


def residuals(world_marker: np.ndarray, side: float, views: Sequence[View]) -> np.ndarray:
    """Projected minus detected corners, every view's four stacked (pixels, 8 per view)."""
    return residuals_of([world_marker], side, views)[0]


def residuals_of(world_markers: Sequence[np.ndarray], side: float, views: Sequence[View]) -> np.ndarray:
    """``residuals`` of several poses, one row each: one ``cv2.projectPoints`` call per view for all of them (the
    finite-difference Jacobian's seven poses cost what one did)."""
    points = np.vstack([marker_points(side).T, np.ones(4)])  # 4x4, homogeneous columns
    world = np.concatenate([pose @ points for pose in world_markers], axis=1)  # 4 x 4n
    out = np.empty((len(world_markers), len(views), 8))
    zero = np.zeros(3)
    for j, view in enumerate(views):
        in_camera = (invert(view.world_camera) @ world)[:3].T
        projected, _ = cv2.projectPoints(in_camera, zero, zero, view.camera_matrix, view.distortion)
        out[:, j] = (projected.reshape(len(world_markers), 4, 2) - view.corners).reshape(-1, 8)
    return out.reshape(len(world_markers), -1)


def _perturbed(world_marker: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """The pose turned by ``delta[:3]`` (axis-angle, world frame, about its origin) and moved by ``delta[3:]``."""
    moved = world_marker.copy()
    moved[:3, :3] = cv2.Rodrigues(delta[:3])[0] @ world_marker[:3, :3]
    moved[:3, 3] = world_marker[:3, 3] + delta[3:]
    return moved


def refine(
    world_marker: np.ndarray, side: float, views: Sequence[View], weights: np.ndarray | None = None
) -> np.ndarray:
    """Levenberg-Marquardt on the pose's six degrees of freedom, from ``world_marker``; ``weights``: one per
    residual (the squared residuals are weighted)."""
    scale = np.ones(8 * len(views)) if weights is None else np.sqrt(weights)

    def weighted(pose: np.ndarray) -> np.ndarray:
        return scale * residuals(pose, side, views)

    def jacobian_at(pose: np.ndarray, error: np.ndarray) -> np.ndarray:
        moved = [_perturbed(pose, STEP * np.eye(6)[k]) for k in range(6)]
        return ((scale * residuals_of(moved, side, views) - error) / STEP).T

    pose = world_marker
    error = weighted(pose)
    cost = float(error @ error)
    damping = 1e-3
    for _ in range(ITERATIONS):
        jacobian = jacobian_at(pose, error)
        normal = jacobian.T @ jacobian
        gradient = jacobian.T @ error
        improved = False
        while damping < 1e8:
            step = -np.linalg.solve(normal + damping * np.diag(np.diag(normal) + 1e-12), gradient)
            candidate = _perturbed(pose, step)
            candidate_error = weighted(candidate)
            candidate_cost = float(candidate_error @ candidate_error)
            if candidate_cost < cost:
                improved = True
                converged = cost - candidate_cost < 1e-10 * max(cost, 1e-12) or np.abs(step).max() < 1e-9
                pose, error, cost = candidate, candidate_error, candidate_cost
                damping = max(damping / 10, 1e-9)
                break
            damping *= 10
        if not improved or converged:
            break
    return pose


def fuse(
    side: float, views: Sequence[View], starts: Sequence[np.ndarray], max_error_px: float
) -> Fused | None:
    """The marker's pose that fits every view's corners (two or more views), or None if fewer than two agree.

    ``starts``: candidate world poses (each view's IPPE solutions); the one that fits all views best is refined.
    """
    kept = list(views)
    while len(kept) >= 2:
        start = min(starts, key=lambda pose: float(np.square(residuals(pose, side, kept)).sum()))
        pose = refine(start, side, kept)
        for _ in range(REWEIGHTINGS if len(kept) >= 3 else 0):
            # Huber's weights per corner: a corner off by more than HUBER_PX counts in proportion to its error,
            # not its square (a corner whose edge fit caught a neighbouring edge pulls the pose less).
            corner = np.linalg.norm(residuals(pose, side, kept).reshape(-1, 2), axis=1)
            weights = np.repeat(np.minimum(1.0, HUBER_PX / np.maximum(corner, 1e-9)), 2)
            pose = refine(pose, side, kept, weights)
        per_view = np.linalg.norm(residuals(pose, side, kept).reshape(len(kept), 4, 2), axis=2).max(axis=1)
        worst = int(np.argmax(per_view))
        if per_view[worst] <= max_error_px:
            error = residuals(pose, side, kept)
            return Fused(
                world_marker=pose,
                cameras=tuple(v.camera for v in kept),
                rms_px=float(np.sqrt(np.mean(np.square(error.reshape(-1, 2)).sum(axis=1)))),
                max_px=float(per_view.max()),
            )
        kept.pop(worst)
    return None

"""One marker seen by several calibrated cameras: its pose from all their corners at once.

A single small marker far from one camera is poorly posed: its distance comes from its apparent size alone (a tenth
of a pixel on the corners of a 19 px square at 1.5 m is 5-10 mm of depth), and seen nearly face on it has two poses
that fit its corners almost equally (IPPE's mirror ambiguity). Two cameras that look at it from different directions
see each other's depth as a sideways offset, which their corners pin down to a fraction of a millimetre, and only
one of the mirrored poses fits both. So the marker's pose in the world is the one that minimises the reprojection
error of its four corners in every camera that sees it (Levenberg-Marquardt on the 6-DoF pose, started from the
single-view IPPE solution, of all the cameras' candidates, that fits every camera best). A camera whose corners
still miss the joint pose by more than ``max_error_px`` (a wrong detection, a corner on an occluding edge) is left
out and the rest refitted, as long as two remain.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from shared.geometry import invert

ITERATIONS = 30
STEP = 1e-6  # finite-difference step: radians and metres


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
    points = marker_points(side)
    out = []
    for view in views:
        camera_marker = invert(view.world_camera) @ world_marker
        rvec, _ = cv2.Rodrigues(camera_marker[:3, :3])
        projected, _ = cv2.projectPoints(
            points, rvec, camera_marker[:3, 3], view.camera_matrix, view.distortion
        )
        out.append((projected.reshape(4, 2) - view.corners).ravel())
    return np.concatenate(out)


def _perturbed(world_marker: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """The pose turned by ``delta[:3]`` (axis-angle, world frame, about its origin) and moved by ``delta[3:]``."""
    moved = world_marker.copy()
    moved[:3, :3] = cv2.Rodrigues(delta[:3])[0] @ world_marker[:3, :3]
    moved[:3, 3] = world_marker[:3, 3] + delta[3:]
    return moved


def refine(world_marker: np.ndarray, side: float, views: Sequence[View]) -> np.ndarray:
    """Levenberg-Marquardt on the pose's six degrees of freedom, from ``world_marker``."""
    pose = world_marker
    error = residuals(pose, side, views)
    cost = float(error @ error)
    damping = 1e-3
    for _ in range(ITERATIONS):
        jacobian = np.empty((error.size, 6))
        for k in range(6):
            delta = np.zeros(6)
            delta[k] = STEP
            jacobian[:, k] = (residuals(_perturbed(pose, delta), side, views) - error) / STEP
        normal = jacobian.T @ jacobian
        gradient = jacobian.T @ error
        improved = False
        while damping < 1e8:
            step = -np.linalg.solve(normal + damping * np.diag(np.diag(normal) + 1e-12), gradient)
            candidate = _perturbed(pose, step)
            candidate_error = residuals(candidate, side, views)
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

"""Analytic signed distances from a point to the primitive bodies of a scene.

Used for the grasp rule (what a closing gripper catches) by the twin, the simulated world and the oracle, so all
three agree on when a grasp succeeds without a simulator call.
"""

from __future__ import annotations

import math

import numpy as np

from shared.geometry import quat_to_matrix
from shared.messages import BodySpec


def signed_distance(
    body: BodySpec, position: np.ndarray, orientation: np.ndarray, point: np.ndarray
) -> float:
    """Distance from ``point`` to the surface of ``body`` at the given pose; negative inside."""
    local = quat_to_matrix(orientation).T @ (np.asarray(point, dtype=np.float64) - np.asarray(position))
    if body.shape == "box":
        half = np.asarray(body.size) / 2
        q = np.abs(local) - half
        outside = np.linalg.norm(np.maximum(q, 0.0))
        inside = min(max(q[0], q[1], q[2]), 0.0)
        return float(outside + inside)
    if body.shape == "cylinder":
        radius, height = body.size
        dr = math.hypot(local[0], local[1]) - radius
        dz = abs(local[2]) - height / 2
        outside = math.hypot(max(dr, 0.0), max(dz, 0.0))
        return float(outside + min(max(dr, dz), 0.0))
    return float(np.linalg.norm(local) - body.size[0])


def half_height(body: BodySpec) -> float:
    if body.shape == "box":
        return body.size[2] / 2
    if body.shape == "cylinder":
        return body.size[1] / 2
    return body.size[0]


def footprint_radius(body: BodySpec) -> float:
    """Radius of the body's horizontal footprint (for keeping reset samples apart)."""
    if body.shape == "box":
        return math.hypot(body.size[0], body.size[1]) / 2
    return body.size[0]

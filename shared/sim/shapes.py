"""Analytic signed distances from a point to the bodies of a scene: primitives, compounds of primitives, meshes.

Used for the grasp rule (what a closing gripper catches) by the twin, the simulated world and the oracle, so all
three agree on when a grasp succeeds without a simulator call, and by the oracle for path clearance.

- ``signed_distance``: to the body's real geometry (a cup's wall, not its inside).
- ``grip_distance``: what the grasp rule measures. For a body with ``grip == "envelope"`` (a cup, a tape ring) the
  solid envelope counts, so a jaw around the cup catches it although the TCP sits in the cavity; for compounds,
  only the parts marked ``grip`` count (a drawer is caught by its handle, not by its walls).
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from shared.geometry import quat_to_matrix
from shared.messages import BodySpec, MeshSpec, PartSpec


def _primitive(shape: str, size: list[float], local: np.ndarray) -> float:
    if shape == "box":
        half = np.asarray(size) / 2
        q = np.abs(local) - half
        outside = np.linalg.norm(np.maximum(q, 0.0))
        inside = min(max(q[0], q[1], q[2]), 0.0)
        return float(outside + inside)
    if shape == "cylinder":
        radius, height = size
        dr = math.hypot(local[0], local[1]) - radius
        dz = abs(local[2]) - height / 2
        outside = math.hypot(max(dr, 0.0), max(dz, 0.0))
        return float(outside + min(max(dr, dz), 0.0))
    return float(np.linalg.norm(local) - size[0])


def _part_distance(part: PartSpec, local: np.ndarray) -> float:
    rotation = quat_to_matrix(part.pose.orientation)
    return _primitive(part.shape, part.size, rotation.T @ (local - np.asarray(part.pose.position)))


def _to_local(position: np.ndarray, orientation: np.ndarray, point: np.ndarray) -> np.ndarray:
    return quat_to_matrix(orientation).T @ (np.asarray(point, dtype=np.float64) - np.asarray(position))


def signed_distance(
    body: BodySpec, position: np.ndarray, orientation: np.ndarray, point: np.ndarray
) -> float:
    """Distance from ``point`` to the surface of ``body`` at the given pose; negative inside."""
    local = _to_local(position, orientation, point)
    if body.shape == "compound":
        return min(_part_distance(part, local) for part in solid_parts(body))
    if body.shape == "mesh":
        return mesh_signed_distance(body.mesh_spec(), local)
    return _primitive(body.shape, body.size, local)


def primitive_distances(shape: str, size: np.ndarray | list[float], local: np.ndarray) -> np.ndarray:
    """``_primitive`` for many points at once: ``local`` (..., 3) in the primitive's frame, ``size`` broadcastable to
    (..., k) (one primitive's size, or one per leading index: a compound's parts)."""
    size = np.asarray(size, dtype=np.float64)
    if shape == "box":
        q = np.abs(local) - size[..., :3] / 2
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
    if shape == "cylinder":
        dr = np.hypot(local[..., 0], local[..., 1]) - size[..., 0]
        dz = np.abs(local[..., 2]) - size[..., 1] / 2
        return np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0)) + np.minimum(np.maximum(dr, dz), 0.0)
    return np.linalg.norm(local, axis=-1) - size[..., 0]


def primitive_inside(shape: str, size: np.ndarray | list[float], local: np.ndarray) -> np.ndarray:
    """Whether each point of ``local`` lies strictly inside the primitive: ``primitive_distances(...) < 0``, without
    the distances. A box's or a cylinder's distance is negative exactly when every term ``a - b`` of it is, and for
    finite doubles ``a - b < 0`` exactly when ``a < b``: the two agree bit for bit, at a third of the cost."""
    size = np.asarray(size, dtype=np.float64)
    if shape == "box":
        return np.all(np.abs(local) < size[..., :3] / 2, axis=-1)
    if shape == "cylinder":
        return (np.hypot(local[..., 0], local[..., 1]) < size[..., 0]) & (
            np.abs(local[..., 2]) < size[..., 1] / 2
        )
    return primitive_distances(shape, size, local) < 0.0


class _CompoundParts:
    """A compound's solid parts as stacked arrays, per primitive shape (for many points at once)."""

    _cache: ClassVar[dict[int, tuple[BodySpec, _CompoundParts]]] = {}

    def __init__(self, body: BodySpec) -> None:
        self.groups: list[
            tuple[str, np.ndarray, np.ndarray, np.ndarray]
        ] = []  # shape, positions, rotations, sizes
        parts = solid_parts(body)
        for shape in sorted({p.shape for p in parts}):
            same = [p for p in parts if p.shape == shape]
            self.groups.append(
                (
                    shape,
                    np.array([p.pose.position for p in same], dtype=np.float64),
                    np.array([quat_to_matrix(p.pose.orientation) for p in same]),
                    np.array([p.size for p in same], dtype=np.float64),
                )
            )

    @classmethod
    def of(cls, body: BodySpec) -> _CompoundParts:
        # Keyed by identity, the body kept alive beside its entry so that no other object can take its id.
        entry = cls._cache.get(id(body))
        if entry is None or entry[0] is not body:
            if len(cls._cache) > 256:
                cls._cache.clear()
            entry = cls._cache[id(body)] = (body, cls(body))
        return entry[1]


def _compound_distances(parts: _CompoundParts, local: np.ndarray) -> np.ndarray:
    """(parts, n): each solid part's signed distance at each point (in the body's frame)."""
    out = []
    for shape, positions, rotations, sizes in parts.groups:
        # per part: (local - position) @ rotation, as _part_distance's rotation.T @ (local - position)
        frames = np.einsum("pnj,pjk->pnk", local[None, :, :] - positions[:, None, :], rotations)
        out.append(primitive_distances(shape, sizes[:, None, :], frames))
    return np.concatenate(out, axis=0)


def signed_distances(
    body: BodySpec, position: np.ndarray, orientation: np.ndarray, points: np.ndarray
) -> np.ndarray:
    """``signed_distance`` of many points (n, 3) at once (the same values, to rounding)."""
    local = (np.asarray(points, dtype=np.float64) - np.asarray(position)) @ quat_to_matrix(orientation)
    if body.shape == "compound":
        return np.min(_compound_distances(_CompoundParts.of(body), local), axis=0)
    if body.shape == "mesh":
        mesh = body.mesh_spec()
        return np.array([mesh_signed_distance(mesh, point) for point in local])
    return primitive_distances(body.shape, body.size, local)


def solid_parts(body: BodySpec) -> list[PartSpec]:
    """The parts that collide (not the ones only drawn)."""
    return [p for p in body.parts if p.role != "visual"]


def grip_distance(body: BodySpec, position: np.ndarray, orientation: np.ndarray, point: np.ndarray) -> float:
    """The grasp rule's distance: to the envelope (``grip == "envelope"``) or to the grippable parts."""
    local = _to_local(position, orientation, point)
    if body.grip == "envelope":
        shape = body.envelope if body.shape == "compound" else ("box" if body.shape == "mesh" else body.shape)
        return _primitive(shape, body.size, local)
    if body.shape == "compound":
        parts = [p for p in solid_parts(body) if p.grip] or solid_parts(body)
        return min(_part_distance(part, local) for part in parts)
    if body.shape == "mesh":
        return mesh_signed_distance(body.mesh_spec(), local)
    return _primitive(body.shape, body.size, local)


def grip_part(
    body: BodySpec, position: np.ndarray, orientation: np.ndarray, point: np.ndarray
) -> PartSpec | None:
    """The grippable part nearest ``point`` (compounds gripped by their parts), else None."""
    if body.shape != "compound" or body.grip == "envelope":
        return None
    local = _to_local(position, orientation, point)
    parts = [p for p in solid_parts(body) if p.grip] or solid_parts(body)
    return min(parts, key=lambda part: _part_distance(part, local))


def envelope_shape(body: BodySpec) -> str:
    if body.shape == "compound":
        return body.envelope
    if body.shape == "mesh":
        return "box"
    return body.shape


def half_height(body: BodySpec) -> float:
    """Half the body's vertical extent in its own frame (its resting height above a support when upright)."""
    shape = envelope_shape(body)
    if shape == "box":
        return body.size[2] / 2
    if shape == "cylinder":
        return body.size[1] / 2
    return body.size[0]


def footprint_radius(body: BodySpec) -> float:
    """Radius of the body's horizontal footprint (for keeping reset samples apart)."""
    if envelope_shape(body) == "box":
        return math.hypot(body.size[0], body.size[1]) / 2
    return body.size[0]


# ------------------------------------------------------------------------------------------------- meshes
def _closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points on every triangle (a[i], b[i], c[i]) to ``p`` (Ericson, Real-Time Collision Detection 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        result = a + ab * v[:, None] + ac * w[:, None]  # inside the face
        # edges
        t_ab = np.where((d1 - d3) != 0, d1 / (d1 - d3), 0.0)
        on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        result = np.where(on_ab[:, None], a + ab * t_ab[:, None], result)
        t_ac = np.where((d2 - d6) != 0, d2 / (d2 - d6), 0.0)
        on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        result = np.where(on_ac[:, None], a + ac * t_ac[:, None], result)
        t_bc = np.where(((d4 - d3) + (d5 - d6)) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0)
        on_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        result = np.where(on_bc[:, None], b + (c - b) * t_bc[:, None], result)
    # vertices
    result = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, result)
    result = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, result)
    result = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, result)
    return result


def winding_number(mesh: MeshSpec, point: np.ndarray) -> float:
    """Generalized winding number of a closed mesh around ``point`` (~1 inside, ~0 outside; Jacobson et al. 2013)."""
    tri = mesh.vertices[mesh.faces] - np.asarray(point)[None, None, :]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    numerator = np.einsum("ij,ij->i", a, np.cross(b, c))
    denominator = (
        la * lb * lc
        + np.einsum("ij,ij->i", a, b) * lc
        + np.einsum("ij,ij->i", b, c) * la
        + np.einsum("ij,ij->i", c, a) * lb
    )
    return float(np.sum(2.0 * np.arctan2(numerator, denominator)) / (4 * math.pi))


def mesh_signed_distance(mesh: MeshSpec, local: np.ndarray) -> float:
    """Distance to the nearest triangle, negative where the mesh winds around the point (closed meshes)."""
    tri = mesh.vertices[mesh.faces]
    closest = _closest_on_triangles(
        np.asarray(local, dtype=np.float64)[None, :], tri[:, 0], tri[:, 1], tri[:, 2]
    )
    distance = float(np.min(np.linalg.norm(closest - local[None, :], axis=1)))
    return -distance if abs(winding_number(mesh, local)) > 0.5 else distance

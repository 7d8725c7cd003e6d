"""Triangle meshes from OBJ and STL files (ASCII or binary STL), for mesh task objects and Real2Sim imports.

Only geometry is read: OBJ ``v`` and ``f`` records (polygons are fanned into triangles; texture and normal indices
are ignored; negative indices count from the end), STL facets. A mesh that does not parse, has NaN coordinates, no
volume or an out-of-range index is refused with a ``ConfigError`` naming the file and what is wrong.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.errors import ConfigError
from shared.messages import MeshSpec

MAX_TRIANGLES = 200_000


@dataclass(frozen=True)
class Mesh:
    vertices: np.ndarray  # (n, 3) metres, in the file's frame
    faces: np.ndarray  # (m, 3) int
    source: str

    def centred(self) -> tuple[MeshSpec, np.ndarray]:
        """The mesh moved so that its bounding box is centred on the origin, and the offset that was removed.

        A body's frame is its bounding-box centre (stacking heights and footprints use it); the pose of the file's
        frame is the body pose composed with ``+offset``.
        """
        low, high = self.vertices.min(axis=0), self.vertices.max(axis=0)
        offset = (low + high) / 2
        return MeshSpec(vertices=self.vertices - offset, faces=self.faces, source=self.source), offset


def load_mesh(path: Path, scale: float = 1.0) -> Mesh:
    """Read an OBJ or STL file, scaled (e.g. 0.001 for millimetres)."""
    if not path.is_file():
        raise ConfigError(f"{path}: mesh file not found")
    suffix = path.suffix.lower()
    try:
        if suffix == ".obj":
            vertices, faces = _read_obj(path)
        elif suffix == ".stl":
            vertices, faces = _read_stl(path)
        else:
            raise ConfigError(f"{path}: unsupported mesh format {suffix!r} (OBJ or STL)")
    except (ValueError, struct.error, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not a valid mesh: {exc}") from None
    vertices = vertices * scale
    if len(faces) == 0 or len(vertices) < 4:
        raise ConfigError(f"{path}: the mesh has no triangles")
    if len(faces) > MAX_TRIANGLES:
        raise ConfigError(f"{path}: {len(faces)} triangles, more than {MAX_TRIANGLES}: decimate it first")
    if not np.all(np.isfinite(vertices)):
        raise ConfigError(f"{path}: the mesh has NaN or infinite coordinates")
    if int(faces.min()) < 0 or int(faces.max()) >= len(vertices):
        raise ConfigError(f"{path}: a face refers to a vertex that does not exist")
    extent = vertices.max(axis=0) - vertices.min(axis=0)
    if float(np.min(extent)) <= 1e-6:
        raise ConfigError(f"{path}: the mesh is flat (no volume)")
    return Mesh(vertices=vertices, faces=faces, source=path.name)


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    vertices: list[tuple[float, float, float]] = []
    faces: list[tuple[int, int, int]] = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if fields[0] == "v":
            if len(fields) < 4:
                raise ValueError(f"line {number}: a vertex needs 3 coordinates")
            vertices.append((float(fields[1]), float(fields[2]), float(fields[3])))
        elif fields[0] == "f":
            if len(fields) < 4:
                raise ValueError(f"line {number}: a face needs at least 3 vertices")
            indices = []
            for item in fields[1:]:
                index = int(item.split("/")[0])
                indices.append(index - 1 if index > 0 else len(vertices) + index)
            for k in range(1, len(indices) - 1):
                faces.append((indices[0], indices[k], indices[k + 1]))
    return np.array(vertices, dtype=np.float64).reshape(-1, 3), np.array(faces, dtype=np.int64).reshape(-1, 3)


def _read_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    data = path.read_bytes()
    if len(data) >= 84:
        count = struct.unpack_from("<I", data, 80)[0]
        if 84 + 50 * count == len(data):
            records = np.frombuffer(data, dtype=np.uint8, count=50 * count, offset=84).reshape(count, 50)
            triangles = records[:, 12:48].copy().view("<f4").reshape(count, 3, 3).astype(np.float64)
            return _index(triangles)
    text = data.decode("ascii")
    points = [
        tuple(float(v) for v in line.split()[1:4])
        for line in text.splitlines()
        if line.strip().startswith("vertex")
    ]
    if not points or len(points) % 3:
        raise ValueError("an ASCII STL needs facets of three vertices")
    return _index(np.array(points, dtype=np.float64).reshape(-1, 3, 3))


def _index(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shared vertices for a triangle soup (STL repeats every vertex per facet)."""
    flat = triangles.reshape(-1, 3)
    vertices, inverse = np.unique(np.round(flat, 9), axis=0, return_inverse=True)
    return vertices, inverse.reshape(-1, 3).astype(np.int64)

"""The virtual viewpoints and their pinhole model: one projection for rendering, overlays and the oracle's clarity.

View and projection matrices are built here (OpenGL conventions, as ``pybullet.computeViewMatrix`` /
``computeProjectionMatrixFOV``) and handed to PyBullet as they are, so a 3D point projected by ``View.project``
lands on the pixel where the renderer drew it.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from shared.config import PROJECT_ROOT, ConfigModel, read_toml, validate

VIEWS_FILE = PROJECT_ROOT / "configs" / "views.toml"
NEAR, FAR = 0.05, 6.0


class ViewSpec(ConfigModel):
    id: int = Field(ge=1)
    name: str
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_deg: float = Field(50.0, gt=5, lt=150)
    # How the render farm frames this view (``shared.framing``): exactly as written, re-aimed and zoomed on the
    # episode's workspace from the same eye, or following the TCP from the same eye. The oracle evaluator reads the
    # view as written: the eye (what hides what) is the same in every framing.
    framing: Literal["fixed", "workspace", "tcp"] = "fixed"
    # ``tcp`` framing: the radius around the TCP the view shows (a close-up of the gripper's neighbourhood).
    follow_radius: float = Field(0.12, gt=0.01, le=1.0)

    @model_validator(mode="after")
    def _distinct(self) -> ViewSpec:
        if np.allclose(self.eye, self.target):
            raise ValueError("eye and target must differ")
        return self


class ViewsFile(ConfigModel):
    views: list[ViewSpec] = Field(min_length=1)

    @model_validator(mode="after")
    def _unique(self) -> ViewsFile:
        ids = [v.id for v in self.views]
        if len(set(ids)) != len(ids):
            raise ValueError(f"view ids must be unique, got {ids}")
        return self


class Camera:
    """A view at a resolution: matrices for PyBullet and projection of world points to pixels."""

    def __init__(self, spec: ViewSpec, width: int, height: int) -> None:
        self.spec = spec
        self.width = width
        self.height = height
        eye, target, up = (np.asarray(v, dtype=np.float64) for v in (spec.eye, spec.target, spec.up))
        forward = target - eye
        forward /= np.linalg.norm(forward)
        side = np.cross(forward, up)
        side /= np.linalg.norm(side)
        true_up = np.cross(side, forward)
        view = np.eye(4)
        view[0, :3], view[1, :3], view[2, :3] = side, true_up, -forward
        view[:3, 3] = -view[:3, :3] @ eye
        aspect = width / height
        f = 1.0 / math.tan(math.radians(spec.fov_deg) / 2)
        projection = np.zeros((4, 4))
        projection[0, 0] = f / aspect
        projection[1, 1] = f
        projection[2, 2] = (FAR + NEAR) / (NEAR - FAR)
        projection[2, 3] = 2 * FAR * NEAR / (NEAR - FAR)
        projection[3, 2] = -1.0
        self.view = view
        self.projection = projection
        # PyBullet takes column-major 16-tuples.
        self.view_list = [float(x) for x in view.T.reshape(-1)]
        self.projection_list = [float(x) for x in projection.T.reshape(-1)]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (n, 2) of world points (n, 3), and their camera depth (n,) (positive in front)."""
        points = np.atleast_2d(np.asarray(points, dtype=np.float64))
        homogeneous = np.hstack([points, np.ones((len(points), 1))])
        camera = homogeneous @ self.view.T
        clip = camera @ self.projection.T
        w = clip[:, 3:4]
        safe_w = np.where(np.abs(w) < 1e-9, 1e-9, w)
        ndc = clip[:, :2] / safe_w
        pixels = np.empty((len(points), 2))
        pixels[:, 0] = (ndc[:, 0] + 1) * 0.5 * self.width
        pixels[:, 1] = (1 - ndc[:, 1]) * 0.5 * self.height
        return pixels, -camera[:, 2]

    def depth_from_buffer(self, buffer: np.ndarray) -> np.ndarray:
        """Metric camera depth from PyBullet's non-linear depth buffer."""
        return FAR * NEAR / (FAR - (FAR - NEAR) * buffer)


@functools.cache
def _load_views(path: Path) -> tuple[ViewSpec, ...]:
    return tuple(validate(ViewsFile, read_toml(path), str(path)).views)


def load_views(path: Path | None = None) -> dict[int, ViewSpec]:
    return {v.id: v for v in _load_views(path or VIEWS_FILE)}

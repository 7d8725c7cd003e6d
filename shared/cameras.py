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
    # episode's workspace from the same eye, or following the TCP from the same eye; the oracle evaluator frames it
    # the same way. The eye (what hides what) is the same in every framing.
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
        self.focal_px = height / (2 * math.tan(math.radians(spec.fov_deg) / 2))  # pixels per unit of x/depth
        # PyBullet takes column-major 16-tuples.
        self.view_list = [float(x) for x in view.T.reshape(-1)]
        self.projection_list = [float(x) for x in projection.T.reshape(-1)]

    def crop(self, x0: float, y0: float, crop_width: float, width: int, height: int) -> Camera:
        """The same camera looking at a part of its image: the pixel rectangle from (``x0``, ``y0``),
        ``crop_width`` wide and as tall as the aspect of ``width`` x ``height`` makes it, drawn at that size.

        The eye and the line of sight stay; only the projection changes (an off-centre frustum), so every point
        lands where it lands in this camera's image, magnified by ``width / crop_width`` and shifted: a crop of a
        sharper render of the same view (what ``shared.inset`` draws as a detail).
        """
        crop_height = crop_width * height / width
        scale_x, scale_y = crop_width / self.width, crop_height / self.height
        centre_x = (2 * x0 + crop_width) / self.width - 1.0
        centre_y = 1.0 - (2 * y0 + crop_height) / self.height
        cropped = Camera.__new__(Camera)
        cropped.spec, cropped.width, cropped.height, cropped.view = self.spec, width, height, self.view
        projection = self.projection.copy()
        projection[0, 0] = self.projection[0, 0] / scale_x
        projection[0, 2] = (self.projection[0, 2] + centre_x) / scale_x
        projection[1, 1] = self.projection[1, 1] / scale_y
        projection[1, 2] = (self.projection[1, 2] + centre_y) / scale_y
        cropped.projection = projection
        cropped.focal_px = self.focal_px * width / crop_width
        cropped.view_list = self.view_list
        cropped.projection_list = [float(x) for x in projection.T.reshape(-1)]
        return cropped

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


WRIST_VIEW = 0  # the view id of the wrist camera in a RenderRequest: not one of the views file's (1-8)


class WristCamera(ConfigModel):
    """A camera on the tool flange (``[render.wrist]``): where it sits and where it looks, in the flange frame (z
    along the tool's approach, the TCP at z = 0.12 m between the finger pads), and its pinhole intrinsics.

    The default is a RealSense D405 on a bracket above the gripper: 8 cm off the tool axis on the flange's -y side, 3
    cm forward, aimed at a point 6 cm beyond the TCP so the fingertips and what they close on are in view; the D405's
    colour stream at its 1280x720 is 87 x 58 deg, ``fov_deg`` is the vertical angle (fx = fy = (height / 2) /
    tan(fov_deg / 2) at the rendered size, the principal point at the centre). It is not one of the paper's eight
    evaluation views and no decision reads it: policies and datasets ask for it (``view = "wrist"``).
    """

    position: tuple[float, float, float] = (0.0, -0.08, 0.03)
    target: tuple[float, float, float] = (0.0, 0.0, 0.18)
    up: tuple[float, float, float] = (0.0, -1.0, 0.0)
    fov_deg: float = Field(58.0, gt=5, lt=150)

    @model_validator(mode="after")
    def _aimed(self) -> WristCamera:
        if np.allclose(self.position, self.target):
            raise ValueError("position and target must differ")
        return self

    def spec(self, flange: np.ndarray) -> ViewSpec:
        """The camera at a flange pose (4x4 world matrix) as a fixed view: eye, target and up in the world."""
        rotation, origin = flange[:3, :3], flange[:3, 3]
        eye = origin + rotation @ np.asarray(self.position)
        target = origin + rotation @ np.asarray(self.target)
        up = rotation @ np.asarray(self.up)
        return ViewSpec(
            id=WRIST_VIEW + 1,  # ViewSpec ids start at 1; the request names the wrist camera by WRIST_VIEW
            name="wrist",
            eye=tuple(float(x) for x in eye),
            target=tuple(float(x) for x in target),
            up=tuple(float(x) for x in up),
            fov_deg=self.fov_deg,
            framing="fixed",
        )


@functools.cache
def _load_views(path: Path) -> tuple[ViewSpec, ...]:
    return tuple(validate(ViewsFile, read_toml(path), str(path)).views)


def load_views(path: Path | None = None) -> dict[int, ViewSpec]:
    return {v.id: v for v in _load_views(path or VIEWS_FILE)}

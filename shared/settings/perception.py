"""``[[perception]]``: the perception sources, one service instance each (its ``name`` is the instance)."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from shared.config import ConfigModel, unique_names
from shared.sim import cell

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class Intrinsics(ConfigModel):
    """The pinhole camera of a calibration (OpenCV's camera matrix and distortion, in pixels)."""

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    distortion: list[float] = Field(
        default_factory=lambda: [0.0, 0.0, 0.0, 0.0, 0.0],
        description="OpenCV's k1, k2, p1, p2[, k3[, k4, k5, k6]] as cv2.calibrateCamera returns them",
    )
    width: int | None = Field(None, ge=16, description="the image size calibrated (frames must match it)")
    height: int | None = Field(None, ge=16)

    @model_validator(mode="after")
    def _distortion(self) -> Intrinsics:
        if len(self.distortion) not in (4, 5, 8, 12, 14):
            raise ValueError(f"distortion: OpenCV takes 4, 5, 8, 12 or 14 values, got {len(self.distortion)}")
        return self


class Extrinsic(ConfigModel):
    """The camera's pose in the robot's Base frame (hand-eye calibration), OpenCV camera axes (z forward, y down)."""

    position: Vec3
    orientation: Quat = Field(description="quaternion (x, y, z, w) of the camera frame in the Base frame")

    @model_validator(mode="after")
    def _unit(self) -> Extrinsic:
        norm = math.sqrt(sum(v * v for v in self.orientation))
        if not 0.99 < norm < 1.01:
            raise ValueError(f"orientation: a unit quaternion (x, y, z, w) is needed, its norm is {norm:.3f}")
        return self


class CameraConfig(ConfigModel):
    """One calibrated camera of an aruco source: what to open, its intrinsics, its pose in the robot's Base frame."""

    name: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]*$", description="the camera's name (in logs and health)")
    capture: str | int = Field(
        description="what cv2.VideoCapture opens: a device index (0), a file, an image sequence "
        "(frames/%03d.png) or a stream URL",
    )
    intrinsics: Intrinsics = Field(description="the camera's calibration")
    extrinsic: Extrinsic = Field(description="the camera's pose in the robot's Base frame")


class PerceptionConfig(ConfigModel):
    name: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]*$", description="the source's name: its instance and key")
    source: Literal["sim", "aruco"] = Field(
        description="sim: the simulated world's truth with noise; aruco: markers seen by a camera"
    )
    rate_hz: float = Field(30.0, gt=0, le=240, description="captures per second")
    latency_s: float = Field(0.02, ge=0, le=5, description="sim: delay from capture to publication, s")
    position_noise: float = Field(0.001, ge=0, description="sim: std of the position error per axis, m")
    rotation_noise_deg: float = Field(0.5, ge=0, description="sim: std of the rotation error, degrees")
    dropout: float = Field(
        0.05, ge=0, le=1, description="sim: chance that a visible body is missed in a frame"
    )
    camera_position: Vec3 = Field(
        (0.0, 1.2, 1.55),
        description="sim: the camera's eye in the world frame; a body whose centre it cannot see is not observed",
    )
    confidence: float = Field(0.9, ge=0, le=1, description="sim: the confidence every observation carries")
    weigh_liquid: bool = Field(
        True,
        description="sim: a scale under every container: each frame reports the share of the scene's liquid each "
        "holds (false: the liquid is not perceived, as before issue 30)",
    )
    liquid_noise: float = Field(
        0.004,
        ge=0,
        le=0.2,
        description="sim: std of a weighed share (0.004 of 120 g of water is half a gram: a kitchen scale)",
    )
    seed: int = Field(0, description="sim: noise seed (mixed with the episode)")
    # aruco
    capture: str | int | None = Field(
        None,
        description="aruco: what cv2.VideoCapture opens: a device index (0), a file, an image sequence "
        "(frames/%03d.png) or a stream URL",
    )
    dictionary: str = Field("DICT_4X4_50", description="aruco: the cv2.aruco predefined dictionary")
    intrinsics: Intrinsics | None = Field(None, description="aruco: the camera's calibration")
    extrinsic: Extrinsic | None = Field(
        None, description="aruco: the camera's pose in the robot's Base frame"
    )
    cameras: list[CameraConfig] = Field(
        default_factory=list,
        description="aruco: several calibrated cameras, instead of capture/intrinsics/extrinsic: a marker that two "
        "or more see is posed from all their corners at once (services/perception/fusion.py)",
    )
    upsample: int = Field(
        2,
        ge=1,
        le=4,
        description="aruco: markers are searched for in the frame enlarged this many times (bicubic; 1: off): "
        "the detector's thresholding and bit sampling find markers of 9-15 px a side that it misses at 1x",
    )
    single_view_confidence: float = Field(
        0.4,
        ge=0,
        le=1,
        description="aruco with several cameras: the confidence of a marker only one camera sees (below the "
        "twin's resync_min_confidence by default: one small marker's depth is centimetres off at 1.5 m)",
    )
    fusion_max_error_px: float = Field(
        2.0,
        gt=0,
        description="aruco with several cameras: a camera whose corners miss the joint pose by more than this "
        "(pixels) is left out of it (a wrong detection, a corner on an occluding edge)",
    )
    base_position: Vec3 = Field(cell.ROBOT_BASE, description="the robot's Base frame origin in the world, m")
    base_yaw_deg: float = Field(
        math.degrees(cell.ROBOT_BASE_YAW), description="the Base frame's rotation about world z, degrees"
    )
    upright: bool = Field(
        True,
        description="aruco: markers face up (printed on top faces): of a small marker's two near-equal poses, "
        "take the one facing up",
    )
    min_side_px: float = Field(
        12.0,
        gt=0,
        description="aruco: a marker smaller than this (pixels a side) is reported at low confidence",
    )

    @model_validator(mode="after")
    def _aruco(self) -> PerceptionConfig:
        if self.source != "aruco":
            if self.cameras:
                raise ValueError(f"cameras: only an aruco source takes cameras (source {self.name!r})")
            return self
        single = [f for f in ("capture", "intrinsics", "extrinsic") if getattr(self, f) is not None]
        if self.cameras:
            if single:
                raise ValueError(
                    f"cameras: give either cameras or {', '.join(single)}, not both (source {self.name!r})"
                )
            unique_names(self.cameras, f"cameras: source {self.name!r}'s camera")
            return self
        missing = [f for f in ("capture", "intrinsics", "extrinsic") if getattr(self, f) is None]
        if missing:
            raise ValueError(
                f"an aruco source needs {', '.join(missing)} (or a cameras list) (source {self.name!r})"
            )
        return self

    def camera_list(self) -> list[CameraConfig]:
        """The aruco source's cameras: the ``cameras`` list, or the one camera of capture/intrinsics/extrinsic."""
        if self.cameras:
            return list(self.cameras)
        assert self.capture is not None and self.intrinsics is not None and self.extrinsic is not None
        return [
            CameraConfig(
                name="camera", capture=self.capture, intrinsics=self.intrinsics, extrinsic=self.extrinsic
            )
        ]

"""``[executor]``: backends, the workspace box, motion limits and the divergence monitor."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from shared.config import ConfigModel

Backend = Literal["sim", "dry-run"]


class WorkspaceBox(ConfigModel):
    """Every waypoint must lie inside this box (world frame, metres)."""

    min: tuple[float, float, float] = (-0.55, -0.32, 0.705)
    max: tuple[float, float, float] = (0.55, 0.30, 1.30)

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceBox:
        if any(lo >= hi for lo, hi in zip(self.min, self.max, strict=True)):
            raise ValueError(f"workspace min {self.min} must be below max {self.max} on every axis")
        return self


class SimWorldConfig(ConfigModel):
    """The simulated world standing in for the real cell: the twin's scene with a reality gap (paper §V-D)."""

    position_noise: float = Field(0.002, ge=0, description="std of object position errors, metres")
    yaw_noise_deg: float = Field(1.0, ge=0, description="std of object yaw errors, degrees")
    friction_scale: tuple[float, float] = Field((0.9, 1.1), description="friction multiplied by U(lo, hi)")
    mass_scale: tuple[float, float] = Field((0.9, 1.1), description="mass multiplied by U(lo, hi)")
    calibration_offset: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="robot base offset, metres"
    )
    settle_steps: int = Field(60, ge=0)


class ExecutorConfig(ConfigModel):
    instance: str = Field("main", description="instance name in the executor keys")
    backend: Backend = Field(
        "sim", description="default backend: sim (simulated world) or dry-run (moves nothing)"
    )
    backends: list[Backend] = Field(
        default_factory=lambda: ["sim", "dry-run"], description="backends an episode may pick"
    )
    workspace: WorkspaceBox = Field(default_factory=WorkspaceBox)
    max_tool_speed: float = Field(0.25, gt=0, le=3.0, description="m/s along a segment")
    max_segment_length: float = Field(0.40, gt=0, description="longest path one segment may travel, metres")
    max_waypoint_gap: float = Field(
        0.03, gt=0, description="largest distance between consecutive waypoints, metres"
    )
    divergence_tcp: float = Field(
        0.02, gt=0, description="TCP divergence from the twin that stops the episode, m"
    )
    divergence_objects: float = Field(
        0.05, gt=0, description="object divergence from the twin that stops the episode, m"
    )
    sim: SimWorldConfig = Field(default_factory=SimWorldConfig)

    @model_validator(mode="after")
    def _default_allowed(self) -> ExecutorConfig:
        if self.backend not in self.backends:
            raise ValueError(f"backend {self.backend!r} must be one of backends {self.backends}")
        return self

"""``[render]``: render workers and the virtual views."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from shared.cameras import WristCamera
from shared.config import ConfigModel
from shared.inset import InsetSpec


class RenderConfig(ConfigModel):
    workers: int = Field(0, ge=0, le=64, description="worker processes `ag up` starts (0: one per CPU core)")
    renderer: Literal["auto", "egl", "tiny"] = Field(
        "tiny",
        description="tiny: TinyRenderer (deterministic bytes); egl: pybullet's EGL plugin; auto: EGL when it loads",
    )
    width: int = Field(640, ge=64, le=4096)
    height: int = Field(480, ge=48, le=4096)
    views_file: str = Field(
        "configs/views.toml", description="the virtual viewpoints, relative to the project root"
    )
    marks: bool = Field(True, description="draw Set-of-Mark labels on task-relevant objects")
    state_wait_s: float = Field(
        2.0, ge=0, description="how long a request for a newer state waits for it to arrive"
    )
    timeout_s: float = Field(10.0, gt=0, description="deadline of one render request (fusion side)")
    inset: InsetSpec = Field(
        default_factory=InsetSpec,
        description="the detail inset around the gripper in every view (shared/inset.py); the paper draws none",
    )
    wrist: WristCamera = Field(
        default_factory=WristCamera,
        description="the camera on the tool flange, view 0 of a RenderRequest (shared/cameras.py, WristCamera)",
    )

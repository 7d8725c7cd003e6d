"""The gripper behind a small interface: activate, open, close, and what the fingers found.

``robotiq.RobotiqGripper`` drives a Robotiq 2F gripper through the URCap's socket on the robot controller. A driver
blocks until the fingers stop; ``poll`` is called while it waits (the RTDE driver kicks the controller's watchdog
there, and raises to abort when a stop was requested).
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class GripResult:
    command: str  # "open" or "close"
    holding: bool  # the fingers stopped on an object while closing
    position: int  # device units, 0 (open) .. 255 (closed)
    detail: str


class GripperDriver(abc.ABC):
    @abc.abstractmethod
    def activate(self, poll: Callable[[], None]) -> None: ...

    @abc.abstractmethod
    def open(self, poll: Callable[[], None]) -> GripResult: ...

    @abc.abstractmethod
    def close(self, poll: Callable[[], None]) -> GripResult: ...

    def disconnect(self) -> None:
        """Release the connection."""

"""A Robotiq 2F gripper through the Robotiq URCap's ASCII socket on the robot controller (port 63352).

The URCap answers ``GET <VAR>\\n`` with ``<VAR> <value>\\n`` and ``SET <VAR> <value> [<VAR> <value> ...]\\n`` with
``ack``. Variables: ACT (activate 0/1), GTO (go to the requested position 0/1), POS (requested/actual position
0 = open .. 255 = closed), PRE (the position the gripper acknowledged), SPE / FOR (speed, force 0..255),
STA (0 reset, 1 activating, 3 active), OBJ (0 moving, 1 stopped on an object while opening, 2 while closing,
3 at the requested position), FLT (fault code). A ``?`` value means the gripper cannot be read in its current
state (an emergency stop).
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

from services.executor.gripper import GripperDriver, GripResult
from shared.errors import SafetyError

OBJ_MOVING, OBJ_STOPPED_OPENING, OBJ_STOPPED_CLOSING, OBJ_AT_POSITION = 0, 1, 2, 3
STA_ACTIVE = 3


def _ack_end(buffer: bytes) -> int:
    """Bytes that make a SET answer: ``ack`` (no newline), else whatever the URCap sent (``?`` or a message)."""
    if buffer.startswith(b"ack"):
        return 3
    if buffer[:1] == b"?" or b"\n" in buffer or len(buffer) >= 3:
        return len(buffer)
    return -1


class RobotiqGripper(GripperDriver):
    def __init__(
        self,
        host: str,
        port: int = 63352,
        *,
        speed: float = 0.5,
        force: float = 0.5,
        timeout_s: float = 5.0,
    ) -> None:
        self.host = host
        self.port = port
        self.speed = round(255 * speed)
        self.force = round(255 * force)
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._buffer = b""

    # ------------------------------------------------------------------------------------------ protocol
    def _connection(self) -> socket.socket:
        if self._sock is None:
            try:
                self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
            except OSError as exc:
                raise SafetyError(
                    f"cannot reach the Robotiq gripper at {self.host}:{self.port}: {exc}"
                ) from None
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._buffer = b""
        return self._sock

    def _exchange(self, command: str, until: Callable[[bytes], int]) -> str:
        """Send one command, read until ``until(buffer)`` says how many bytes make the whole answer."""
        sock = self._connection()
        try:
            sock.sendall(command.encode())
            while (end := until(self._buffer)) <= 0:
                chunk = sock.recv(1024)
                if not chunk:
                    raise ConnectionError("the gripper closed the connection")
                self._buffer += chunk
        except (OSError, ConnectionError) as exc:
            self.disconnect()
            raise SafetyError(f"the Robotiq gripper connection failed: {exc}") from None
        answer, self._buffer = self._buffer[:end], self._buffer[end:]
        return answer.decode(errors="replace").strip()

    def get(self, name: str) -> int:
        answer = self._exchange(f"GET {name}\n", lambda b: b.find(b"\n") + 1)
        parts = answer.split()
        if len(parts) != 2 or parts[0] != name:
            raise SafetyError(f"the Robotiq gripper answered {answer!r} to GET {name}")
        if parts[1].startswith("?"):
            raise SafetyError(
                f"the Robotiq gripper cannot report {name} in its current state (emergency stop?)"
            )
        return int(parts[1])

    def set(self, **values: int) -> None:
        command = "SET" + "".join(f" {name} {int(value)}" for name, value in values.items()) + "\n"
        answer = self._exchange(command, _ack_end)
        if answer != "ack":
            raise SafetyError(f"the Robotiq gripper refused {command.strip()!r}: {answer!r}")

    # ----------------------------------------------------------------------------------------- behaviour
    def _wait(self, what: str, done: Callable[[], bool], poll: Callable[[], None]) -> None:
        deadline = time.monotonic() + self.timeout_s
        while not done():
            poll()
            if time.monotonic() > deadline:
                raise SafetyError(f"the Robotiq gripper did not {what} within {self.timeout_s} s")
            time.sleep(0.01)

    def activate(self, poll: Callable[[], None]) -> None:
        if self.get("STA") == STA_ACTIVE:
            return
        self.set(ACT=0)
        self._wait("reset", lambda: self.get("STA") == 0, poll)
        self.set(ACT=1)
        self._wait("activate", lambda: self.get("STA") == STA_ACTIVE, poll)

    def _move(self, command: str, position: int, poll: Callable[[], None]) -> GripResult:
        self.set(POS=position, SPE=self.speed, FOR=self.force, GTO=1)
        self._wait("acknowledge the position", lambda: self.get("PRE") == position, poll)
        status = [OBJ_MOVING]

        def stopped() -> bool:
            status[0] = self.get("OBJ")
            return status[0] != OBJ_MOVING

        self._wait(command, stopped, poll)
        fault = self.get("FLT")
        if fault:
            raise SafetyError(f"the Robotiq gripper reports fault {fault:02d} after {command}")
        actual = self.get("POS")
        holding = command == "close" and status[0] == OBJ_STOPPED_CLOSING
        detail = {
            OBJ_STOPPED_OPENING: "stopped on an object while opening",
            OBJ_STOPPED_CLOSING: "stopped on an object while closing",
            OBJ_AT_POSITION: "reached the requested position",
        }[status[0]]
        return GripResult(command=command, holding=holding, position=actual, detail=detail)

    def open(self, poll: Callable[[], None]) -> GripResult:
        return self._move("open", 0, poll)

    def close(self, poll: Callable[[], None]) -> GripResult:
        return self._move("close", 255, poll)

    def disconnect(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

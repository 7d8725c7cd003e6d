"""The real UR5e: ur_rtde's RTDEControlInterface(host, 125.0) + RTDEReceiveInterface, in a driver process.

The backend converts the executor's timed samples (world frame, quaternions) into the controller's base frame
(rotation vectors, ``frames.BaseFrame``) and has the driver (``rtde_driver.py``) servo through them with servoL, one
per period, paced by ur_rtde's ``initPeriod``/``waitPeriod``. Protective and emergency stops, a stopped control
script or a lost connection end the segment early: ``execute`` returns an ``Observation`` with ``aborted`` set to
the reason (the executor halts the episode). An abort sends ``stop`` to the driver, which stops within one period
(servoStop, then stopL). The driver feeds the controller's RTDE watchdog whenever it is idle, so the robot stops when
the executor dies.

Reconnect: when the driver reports a lost connection (or dies, or stops answering), the next call starts a new
driver, which connects again (``reconnect_attempts`` times, ``reconnect_interval_s`` apart). The driver also gives
the robot back after ``release_after_s`` without a request (a person may need the controller: the pendant, the
``home`` tool); the next call connects again the same way. A lost connection
between segments is thus invisible to the episode (the next segment starts from where the robot is, which the start
checks verify); one during a segment aborts that segment.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from itertools import count
from typing import Any

import numpy as np

from services.executor.backends import Observation, RobotBackend
from services.executor.frames import BaseFrame
from services.executor.motion import Trajectory
from services.executor.rtde_driver import RELEASED
from shared.errors import ConfigError, MotionRefused, SafetyError, StopFailed
from shared.messages import Gripper, Pose, SceneSpec, Segment
from shared.settings.executor import ExecutorConfig
from shared.sim import ur5e

log = logging.getLogger("ag.executor.rtde")


class DriverProcess:
    """One ``rtde_driver`` child and the socket pair to it."""

    def __init__(self, config: ExecutorConfig, secret_env: str) -> None:
        rtde = config.rtde
        if not rtde.host:
            raise ConfigError("executor.rtde.host is not set: which robot?")
        parent, child = socket.socketpair()
        command = [
            sys.executable,
            "-m",
            "services.executor.rtde_driver",
            f"--fd={child.fileno()}",
            f"--host={rtde.host}",
            f"--frequency={rtde.frequency_hz}",
            f"--gripper={rtde.gripper}",
            f"--gripper-port={rtde.gripper_port}",
            f"--gripper-speed={rtde.gripper_speed}",
            f"--gripper-force={rtde.gripper_force}",
            f"--gripper-timeout={rtde.gripper_timeout_s}",
            f"--watchdog={rtde.watchdog_hz}",
            f"--stale-after={rtde.stale_after_s}",
            f"--connect-timeout={rtde.connect_timeout_s}",
            f"--deceleration={config.stop_deceleration}",
            f"--release-after={rtde.release_after_s}",
            f"--realtime-priority={rtde.realtime_priority}",
            *([f"--cpu={rtde.cpu}"] if rtde.cpu is not None else []),
            f"--log-level={logging.getLevelName(log.getEffectiveLevel()).lower()}",
        ]
        env = {
            k: v for k, v in os.environ.items() if k != secret_env
        }  # the driver never needs the token secret
        self.process = subprocess.Popen(
            command, pass_fds=(child.fileno(),), stdin=subprocess.DEVNULL, env=env
        )
        child.close()
        self.sock = parent
        self._lines = parent.makefile("rb")
        self._send_lock = threading.Lock()
        self._ids = count(1)
        self.lost: str | None = None

    def alive(self) -> bool:
        return self.lost is None and self.process.poll() is None

    def released(self) -> bool:
        """The driver ended itself after being idle: it took no request after deciding to."""
        try:
            return self.process.wait(timeout=2.0) == RELEASED
        except subprocess.TimeoutExpired:
            return False

    def _ending(self) -> str:
        """How the driver process ended, for the reason: its exit status or the signal that ended it."""
        try:
            status = self.process.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            return "its socket closed, the process still runs"
        if status < 0:
            return f"signal {signal.Signals(-status).name}"
        return f"exit status {status}"

    def _send(self, message: dict[str, Any]) -> None:
        with self._send_lock:
            self.sock.sendall((json.dumps(message) + "\n").encode())

    def request(self, op: str, timeout: float, **args: Any) -> dict[str, Any]:
        ident = next(self._ids)
        try:
            self.sock.settimeout(timeout)
            self._send({"id": ident, "op": op, **args})
            while True:
                line = self._lines.readline()
                if not line:
                    self.lost = self.lost or f"the RTDE driver process ended ({self._ending()})"
                    raise SafetyError(f"rtde {op}: {self.lost}")
                message = json.loads(line)
                if message.get("event") == "lost":
                    self.lost = str(message.get("reason", "connection lost"))
                    continue
                if message.get("id") != ident:
                    continue
                if "error" in message:
                    if message.get("kind") == "connection":
                        self.lost = str(message["error"])
                    if message.get("kind") == "safety" and op == "execute":
                        # The driver's Refused: its checks (safety limits, the start) stopped it before a target.
                        raise MotionRefused(f"rtde {op}: {message['error']}")
                    raise SafetyError(f"rtde {op}: {message['error']}")
                result: dict[str, Any] = message["result"]
                return result
        except (TimeoutError, OSError) as exc:
            self.lost = f"the RTDE driver did not answer {op} within {timeout:.1f} s ({exc})"
            self.kill()
            raise SafetyError(f"rtde {op}: {self.lost}") from None

    def stop(self) -> None:
        """From any thread: the driver stops the motion within one period.

        A stop that cannot be sent (the socket to the driver is broken) kills the driver: the controller's watchdog
        (``setWatchdog``) then stops the arm within 1/watchdog_hz. Either way the caller learns it (``StopFailed``).
        """
        try:
            self._send({"op": "stop"})
        except OSError as exc:
            self.kill_now()
            raise StopFailed(
                f"the stop could not be sent to the RTDE driver ({exc}): the driver was killed, the controller's "
                "watchdog stops the arm"
            ) from None

    def kill_now(self) -> None:
        """From any thread: end the driver process at once (its reader sees the socket close)."""
        if self.process.poll() is None:
            self.process.kill()
        self.lost = self.lost or "the RTDE driver was killed"

    def close(self, timeout: float = 5.0) -> None:
        if self.process.poll() is None:
            try:
                self.request("close", timeout)
            except SafetyError as exc:  # kill() below ends it anyway; the controller's watchdog stops the arm
                log.warning("the RTDE driver did not close cleanly: %s", exc.message)
        self.kill()

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        try:
            self.process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            log.error("the RTDE driver process %d does not end", self.process.pid)
        for closing in (self._lines, self.sock):
            try:
                closing.close()
            except OSError:
                pass


def _corners(waypoints: np.ndarray) -> list[int]:
    """Indices where a path starts, turns and ends (safety planes are half-spaces: checking these covers the rest)."""
    deltas = np.diff(waypoints, axis=0)
    lengths = np.linalg.norm(deltas, axis=1)
    keep = [0]
    previous: np.ndarray | None = None
    for i, (delta, length) in enumerate(zip(deltas, lengths, strict=True)):
        if length < 1e-12:
            continue
        direction = delta / length
        if previous is not None and float(np.linalg.norm(direction - previous)) > 1e-6:
            keep.append(i)
        previous = direction
    if keep[-1] != len(waypoints) - 1:
        keep.append(len(waypoints) - 1)
    return keep


class RtdeBackend(RobotBackend):
    name = "rtde"

    def __init__(self, config: ExecutorConfig, secret_env: str = "AG_TOKEN_SECRET") -> None:
        if not config.rtde.host:
            raise SafetyError("the rtde backend needs executor.rtde.host (the robot controller's address)")
        self.config = config
        self.rtde = config.rtde
        self.secret_env = secret_env
        self.frame = BaseFrame(self.rtde.base_position, math.radians(self.rtde.base_yaw_deg))
        self.kin = ur5e.UR5eKinematics(self.rtde.base_position, math.radians(self.rtde.base_yaw_deg))
        self.driver: DriverProcess | None = None
        self.connections = 0
        self.last_status: dict[str, Any] | None = None
        self._prepared = False  # an episode has begun: a reconnect prepares the new connection the same way

    @property
    def period(self) -> float:
        return 1.0 / self.rtde.frequency_hz

    def kinematics(self) -> ur5e.UR5eKinematics:
        return self.kin

    # -------------------------------------------------------------------------------------- connection
    def _prepare(self, driver: DriverProcess | None = None) -> dict[str, Any]:
        """At an episode's start (no ``driver``: connect as needed) or on a new connection during one (the gripper
        may then hold what the episode grasped)."""
        timeout = self.rtde.connect_timeout_s + self.rtde.gripper_timeout_s * 2 + 5.0
        settings = {"tcp_offset": list(self.rtde.tcp_offset), "watchdog_hz": self.rtde.watchdog_hz}
        if driver is None:
            return self._request("prepare", timeout, prepare=False, episode_start=True, **settings)
        status = driver.request("prepare", timeout, episode_start=False, **settings)
        self.last_status = status
        return status

    def _connected(self, prepare: bool = True) -> DriverProcess:
        """The live driver, started (and connected) when there is none: this is the reconnect.

        A new connection during an episode is prepared like the first one (safety state, script, TCP, watchdog):
        the robot stood still meanwhile (the controller's watchdog stopped the script), and the start checks of the
        next segment verify that it is where the twin believes it is.
        """
        if self.driver is not None and self.driver.alive():
            return self.driver
        if self.driver is not None:
            log.warning(
                "reconnecting to the robot at %s: %s",
                self.rtde.host,
                self.driver.lost or "the driver process ended",
            )
            self.driver.kill()
            self.driver = None
        last = ""
        for attempt in range(1, self.rtde.reconnect_attempts + 1):
            driver = DriverProcess(self.config, self.secret_env)
            try:
                self.last_status = driver.request("connect", self.rtde.connect_timeout_s + 10.0)
            except SafetyError as exc:
                last = exc.message
                driver.kill()
                log.warning(
                    "connection %d/%d to %s failed: %s",
                    attempt,
                    self.rtde.reconnect_attempts,
                    self.rtde.host,
                    last,
                )
                if attempt < self.rtde.reconnect_attempts:
                    time.sleep(self.rtde.reconnect_interval_s)
                continue
            self.driver = driver
            self.connections += 1
            log.info(
                "connected to the robot controller at %s (connection %d)", self.rtde.host, self.connections
            )
            if prepare and self._prepared:
                self._prepare(driver)
            return driver
        raise SafetyError(
            f"cannot connect to the robot at {self.rtde.host} ({self.rtde.reconnect_attempts} attempts): {last}"
        )

    def _request(self, op: str, timeout: float, prepare: bool = True, **args: Any) -> dict[str, Any]:
        """A request to a live driver; when the driver had just released the robot (idle), connect again and
        send it once more (the released driver took no request, so nothing ran twice)."""
        driver = self._connected(prepare)
        try:
            return driver.request(op, timeout, **args)
        except SafetyError:
            if driver.alive() or not driver.released():  # a refusal, or a real loss: the caller decides
                raise
        log.info("the robot was released while idle: connecting again for %s", op)
        return self._connected(prepare).request(op, timeout, **args)

    def _observation(self, status: dict[str, Any], **extra: Any) -> Observation:
        position, orientation = self.frame.to_world(status["tcp"])
        return Observation(
            tcp=Pose(position=tuple(position), orientation=tuple(orientation)),
            bodies=None,
            joints=np.array(status["q"], dtype=np.float64),
            **extra,
        )

    # ----------------------------------------------------------------------------------------- backend
    def begin(self, scene: SceneSpec) -> Observation:
        self._prepared = False
        status = self._prepare()
        self.last_status = status
        self._prepared = True
        start = np.array(scene.robot_joints, dtype=np.float64)
        error = np.abs(np.array(status["q"]) - start)
        if float(error.max()) > self.rtde.start_joint_tolerance:
            worst = int(error.argmax())
            raise SafetyError(
                f"the robot is not at the scene's start pose: joint {worst + 1} is {math.degrees(float(error[worst])):.1f} deg "
                f"away (limit {math.degrees(self.rtde.start_joint_tolerance):.1f} deg): move it there first"
            )
        return self._observation(status)

    def execute(self, segment: Segment, gripper: Gripper, trajectory: Trajectory) -> Observation:
        if gripper != "none" and self.rtde.gripper == "none":
            raise SafetyError(
                f'the segment commands the gripper to {gripper} but executor.rtde.gripper is "none"'
            )
        poses = self.frame.to_ur_path(trajectory.positions, trajectory.orientations)
        checks = (
            [
                self.frame.to_ur(segment.waypoints[i], segment.orientations[i]).tolist()
                for i in _corners(segment.waypoints)
            ]
            if self.rtde.safety_limit_check
            else []
        )
        timeout = trajectory.duration * 2 + self.rtde.settle_timeout_s + self.rtde.gripper_timeout_s + 10.0
        reply = self._request(
            "execute",
            timeout,
            poses=poses.tolist(),
            dt=trajectory.dt,
            lookahead=self.rtde.servo_lookahead_s,
            gain=self.rtde.servo_gain,
            deceleration=self.config.stop_deceleration,
            check_poses=checks,
            start_tolerance=self.rtde.start_tolerance,
            settle_tolerance=self.rtde.settle_tolerance,
            settle_timeout_s=self.rtde.settle_timeout_s,
            gripper=gripper,
        )
        completed, total = int(reply["completed"]), int(reply["total"])
        detail = f"{completed}/{total} servo targets at {1 / trajectory.dt:.0f} Hz"
        if reply.get("late_cycles"):
            detail += f", {reply['late_cycles']} late cycles (longest period {reply['period_max_ms']:.1f} ms)"
        grip = reply.get("gripper")
        holding = None if grip is None else bool(grip["holding"])
        aborted = reply.get("aborted")
        if aborted:
            progress = float(trajectory.progress[max(completed - 1, 0)])
            aborted = (
                f"{aborted}: segment aborted after {completed}/{total} servo targets "
                f"(waypoint {progress:.1f} of {len(segment.waypoints) - 1})"
            )
        status = reply.get("status")
        if status is None:  # the connection is gone: where the robot stopped is unknown here
            self.last_status = None
            last = self.frame.to_world(poses[max(completed - 1, 0)])
            return Observation(
                tcp=Pose(position=tuple(last[0]), orientation=tuple(last[1])),
                bodies=None,
                joints=None,
                aborted=aborted or "the connection to the robot was lost",
                detail=detail + " (TCP: the last commanded target; the connection was lost)",
            )
        self.last_status = status
        return self._observation(status, holding=holding, aborted=aborted, detail=detail)

    def observe(self) -> Observation:
        status = self._request("status", 5.0)
        self.last_status = status
        return self._observation(status)

    def stop(self) -> None:
        driver = self.driver
        if driver is not None and driver.process.poll() is None:
            driver.stop()

    def kill(self) -> None:
        driver = self.driver
        if driver is not None:
            driver.kill_now()

    def close(self) -> None:
        if self.driver is not None:
            self.driver.close()
            self.driver = None

    def health(self) -> dict[str, str | int | float | bool | None]:
        connected = self.driver is not None and self.driver.alive()
        status = (self.last_status or {}) if connected else {}  # nothing stale while released or lost
        return {
            "rtde_connected": connected,
            "rtde_connections": self.connections,
            "rtde_safety_mode": status.get("safety_mode"),
            "rtde_program_running": status.get("program_running"),
            "rtde_scheduling": status.get("scheduling"),
        }

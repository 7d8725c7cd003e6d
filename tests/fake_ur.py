"""A socket-level fake Universal Robots e-series controller: enough of the real peer for the real ur_rtde library.

It listens on one loopback address (``127.x.y.z``: the whole 127.0.0.0/8 is loopback on Linux, and ur_rtde has no
port arguments, so every test gets its own address) on the controller's ports:

- **30004 RTDE**: protocol version 2 negotiation, controller version, output and input recipe setup (types per
  variable, ``NOT_FOUND`` for unknown outputs, ``IN_USE`` when another connection owns an input), start/pause,
  output data packages streamed at the recipe's frequency, input data packages written into the input registers.
- **29999 dashboard**: the welcome line, ``PolyscopeVersion``, ``get serial number``, ``is in remote control``,
  ``stop``, ``unlock protective stop`` (refused for ``unlock_delay_s`` after the stop, as PolyScope does),
  ``power on``/``brake release``, ``robotmode``/``safetystatus``/``programState`` and a few more.
- **30003 script**: a URScript program (``def ...: ... end``) replaces the running one and starts playing; the
  fake then behaves like ur_rtde's ``rtde_control`` script: every cycle it reads ``input_int_register_0`` (the
  command), answers ``output_int_register_0`` = 1 (ready) / 2 (done), treats servo commands as real-time (processed
  every cycle, no done), and executes ``movel`` lines injected into ``exec_move_path`` for ``moveL(path)``.
- **63352 Robotiq URCap**: the ASCII ``SET``/``GET`` protocol (ACT, GTO, POS, SPE, FOR, STA, PRE, OBJ, FLT) with a
  jaw that travels at a speed and stops on an object placed at a configurable position.

The robot is a kinematic UR5e (the DH table, analytic IK nearest the current joints): a servo target moves the
joints at once, ``actual_TCP_pose`` is forward kinematics with the TCP the client set, plus an optional reported
error (a calibration gap for divergence tests). Safety: a protective stop (injected after the N-th servo target,
on demand, or when a servo step exceeds the tool speed limit) halts the program and sets safety mode 3 and status
bit 2; an emergency stop sets bits 6/7 and needs a release and ``power on`` + ``brake release``. The RTDE watchdog
(``rtde_set_watchdog``) stops the program when ``input_int_register_0`` goes silent. Nothing unlocks by itself.

Everything a client did is recorded with the fake's monotonic time: servo targets, moves, stops, watchdog
settings, gripper commands, protocol errors. Tests drive it through a JSON-lines control port (``CONTROL_PORT``) with
``FakeUR`` below; it runs in its own process because ur_rtde's constructors hold the GIL while they wait for the
controller.

    with FakeUR.start(joints=q0) as ur:
        control = rtde_control.RTDEControlInterface(ur.host, 125.0)
        ...
        servo = [r for r in ur.records() if r["kind"] == "servoL"]

Run it by hand (e.g. to point the executor's rtde backend at it): ``python -m tests.fake_ur --host 127.0.0.2``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import random
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003
GRIPPER_PORT = 63352
CONTROL_PORT = 30199  # the fake's own port for tests; not a UR port

VERSION = (5, 11, 1, 108318)
CYCLE_S = 0.002  # the e-series controller runs at 500 Hz

# RTDE message types (ascii)
RTDE_REQUEST_PROTOCOL_VERSION = 86
RTDE_GET_URCONTROL_VERSION = 118
RTDE_TEXT_MESSAGE = 77
RTDE_DATA_PACKAGE = 85
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS = 79
RTDE_CONTROL_PACKAGE_SETUP_INPUTS = 73
RTDE_CONTROL_PACKAGE_START = 83
RTDE_CONTROL_PACKAGE_PAUSE = 80

# runtime_state, robot_mode, safety_mode values and safety_status_bits (RTDE guide)
STOPPED, PLAYING = 1, 2
POWER_OFF, IDLE, RUNNING = 3, 5, 7
NORMAL, PROTECTIVE_STOP, ROBOT_EMERGENCY_STOP = 1, 3, 7
BIT_NORMAL, BIT_PROTECTIVE, BIT_ROBOT_EMERGENCY, BIT_EMERGENCY, BIT_STOPPED_BY_SAFETY = 0, 2, 6, 7, 10

TYPE_FORMATS = {
    "DOUBLE": "d",
    "INT32": "i",
    "UINT32": "I",
    "UINT64": "Q",
    "UINT8": "B",
    "BOOL": "?",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}
_VECTOR6D = [
    "target_q",
    "target_qd",
    "target_qdd",
    "target_current",
    "target_moment",
    "actual_q",
    "actual_qd",
    "actual_current",
    "actual_current_as_torque",
    "joint_control_output",
    "actual_TCP_pose",
    "actual_TCP_speed",
    "actual_TCP_force",
    "target_TCP_pose",
    "target_TCP_speed",
    "joint_temperatures",
    "actual_joint_voltage",
    "ft_raw_wrench",
    "payload_inertia",
]
_DOUBLE = [
    "timestamp",
    "actual_execution_time",
    "speed_scaling",
    "target_speed_fraction",
    "actual_momentum",
    "actual_main_voltage",
    "actual_robot_voltage",
    "actual_robot_current",
    "standard_analog_input0",
    "standard_analog_input1",
    "standard_analog_output0",
    "standard_analog_output1",
    "payload",
    "tool_output_voltage",
    "tool_output_current",
]
OUTPUT_TYPES: dict[str, str] = {name: "VECTOR6D" for name in _VECTOR6D}
OUTPUT_TYPES.update({name: "DOUBLE" for name in _DOUBLE})
OUTPUT_TYPES.update(
    {
        "actual_tool_accelerometer": "VECTOR3D",
        "payload_cog": "VECTOR3D",
        "elbow_position": "VECTOR3D",
        "elbow_velocity": "VECTOR3D",
        "robot_mode": "INT32",
        "safety_mode": "INT32",
        "safety_status": "INT32",
        "joint_mode": "VECTOR6INT32",
        "runtime_state": "UINT32",
        "robot_status_bits": "UINT32",
        "safety_status_bits": "UINT32",
        "output_bit_registers0_to_31": "UINT32",
        "output_bit_registers32_to_63": "UINT32",
        "actual_digital_input_bits": "UINT64",
        "actual_digital_output_bits": "UINT64",
    }
)
OUTPUT_TYPES.update({f"output_int_register_{i}": "INT32" for i in range(48)})
OUTPUT_TYPES.update({f"output_double_register_{i}": "DOUBLE" for i in range(48)})
INPUT_TYPES: dict[str, str] = {f"input_int_register_{i}": "INT32" for i in range(48)}
INPUT_TYPES.update({f"input_double_register_{i}": "DOUBLE" for i in range(48)})
INPUT_TYPES.update(
    {
        "external_force_torque": "VECTOR6D",
        "speed_slider_mask": "UINT32",
        "speed_slider_fraction": "DOUBLE",
        "standard_digital_output_mask": "UINT8",
        "standard_digital_output": "UINT8",
        "configurable_digital_output_mask": "UINT8",
        "configurable_digital_output": "UINT8",
        "tool_digital_output_mask": "UINT8",
        "tool_digital_output": "UINT8",
        "standard_analog_output_mask": "UINT8",
        "standard_analog_output_type": "UINT8",
        "standard_analog_output_0": "DOUBLE",
        "standard_analog_output_1": "DOUBLE",
        "input_bit_registers0_to_31": "UINT32",
        "input_bit_registers32_to_63": "UINT32",
    }
)

# rtde_control.script: commands processed every cycle and answered "ready" at once (no "done")
REALTIME_COMMANDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}
CMD_NAMES = {
    1: "moveJ",
    3: "moveL",
    9: "speedJ",
    10: "speedL",
    11: "servoJ",
    15: "speedStop",
    16: "servoStop",
    17: "setPayload",
    24: "servoL",
    29: "setTcp",
    31: "triggerProtectiveStop",
    33: "stopL",
    34: "stopJ",
    35: "setWatchdog",
    36: "isPoseWithinSafetyLimits",
    37: "isJointsWithinSafetyLimits",
    45: "movePath",
    255: "stopScript",
}
_MOVEL = re.compile(r"movel\(p\[([^\]]*)\],a=([^,]*),v=([^,]*),r=([^)]*)\)")


# ------------------------------------------------------------------------------------------------ kinematics
DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)


def fk_flange(q: np.ndarray) -> np.ndarray:
    """UR5e base -> flange from Universal Robots' DH table (the controller's own model)."""
    t = np.eye(4)
    for a, d, alpha, theta in zip(DH_A, DH_D, DH_ALPHA, q, strict=True):
        ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
        t = t @ np.array(
            [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1.0]]
        )
    return t


def rotvec_to_matrix(r: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = np.asarray(r) / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx


def matrix_to_rotvec(m: np.ndarray) -> np.ndarray:
    """Rotation matrix -> UR rotation vector, through the quaternion (stable at angles near pi)."""
    trace = float(np.trace(m))
    candidates = [trace, m[0, 0], m[1, 1], m[2, 2]]
    case = int(np.argmax(candidates))
    if case == 0:
        w = math.sqrt(max(trace + 1.0, 0.0)) / 2
        v = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]) / (4 * w)
    else:
        i = case - 1
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(max(1.0 + m[i, i] - m[j, j] - m[k, k], 0.0)) * 2
        v = np.zeros(3)
        v[i] = s / 4
        v[j] = (m[j, i] + m[i, j]) / s
        v[k] = (m[k, i] + m[i, k]) / s
        w = (m[k, j] - m[j, k]) / s
    if w < 0:
        v, w = -v, -w
    norm = float(np.linalg.norm(v))
    if norm < 1e-12:
        return np.zeros(3)
    return v / norm * 2 * math.atan2(norm, w)


def pose_to_matrix(pose: np.ndarray | list[float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rotvec_to_matrix(np.asarray(pose[3:6], dtype=float))
    t[:3, 3] = pose[:3]
    return t


def matrix_to_pose(t: np.ndarray) -> list[float]:
    return [*map(float, t[:3, 3]), *map(float, matrix_to_rotvec(t[:3, :3]))]


def inverse_kinematics(flange: np.ndarray, near: np.ndarray) -> np.ndarray | None:
    import ur_analytic_ik  # the controller's IK: the solution nearest the current joints

    best, best_cost = None, math.inf
    for solution in ur_analytic_ik.ur5e.inverse_kinematics(np.ascontiguousarray(flange)):
        s = np.asarray(solution, dtype=float)
        if not np.all(np.isfinite(s)):
            continue
        s = near + (s - near + math.pi) % (2 * math.pi) - math.pi
        cost = float(np.abs(s - near).sum())
        if cost < best_cost:
            best, best_cost = s, cost
    return best


def _move_time(distance: float, v: float, a: float) -> float:
    """Duration of a rest-to-rest trapezoid (or triangle) over ``distance`` at speed ``v``, acceleration ``a``."""
    return 2 * math.sqrt(distance / a) if distance < v * v / a else distance / v + v / a


# ------------------------------------------------------------------------------------------------ the robot
class Controller:
    """The controller's state and the emulated rtde_control script; every method runs under ``self.lock``."""

    def __init__(self, joints: list[float], unlock_delay_s: float, tool_speed_limit: float) -> None:
        self.lock = threading.RLock()
        self.boot = time.monotonic()
        self.q = np.array(joints, dtype=float)
        self.tcp_offset = np.eye(4)
        self.reported_error = np.zeros(6)  # added to actual_TCP_pose (a calibration gap)
        self.runtime_state = STOPPED
        self.robot_mode = RUNNING
        self.safety_mode = NORMAL
        self.safety_bits = 1 << BIT_NORMAL
        self.stopped_at = 0.0
        self.unlock_delay_s = unlock_delay_s
        self.tool_speed_limit = tool_speed_limit
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.program: str | None = None
        self.path: list[tuple[list[float], float, float]] = []
        self.program_ready_at = math.inf
        self.reg_offset = 0
        self.executing_cmd = False
        self.servoing = False
        self.motion: list[tuple[float, float, np.ndarray, np.ndarray]] | None = (
            None  # (start, end, q from, q to)
        )
        self.motion_started = 0.0
        self.motion_done_cmd = False
        self.watchdog_hz = 0.0
        self.last_int0 = time.monotonic()
        self.watchdog_max_gap = 0.0
        self.protective_after: int | None = None
        self.servo_count = 0
        self.records: list[dict[str, Any]] = []
        self.input_owner: dict[str, int] = {}
        # The RTDE sockets of the sessions with input recipes: a real controller reads its inputs in real time,
        # this process may fall behind on a loaded machine; input still unread is not the client's silence.
        self.input_sockets: set[socket.socket] = set()
        self.drop_sockets: Callable[[], None] = lambda: None

    # ---- clock and records
    def now(self) -> float:
        return time.monotonic() - self.boot

    def record(self, kind: str, **data: Any) -> None:
        self.records.append({"t": self.now(), "kind": kind, **data})

    # ---- kinematics
    def tcp_matrix(self, q: np.ndarray | None = None) -> np.ndarray:
        return fk_flange(self.q if q is None else q) @ self.tcp_offset

    def actual_pose(self) -> list[float]:
        pose = np.array(matrix_to_pose(self.tcp_matrix())) + self.reported_error
        return [float(v) for v in pose]

    def ik(self, pose: list[float]) -> np.ndarray | None:
        flange = pose_to_matrix(pose) @ np.linalg.inv(self.tcp_offset)
        return inverse_kinematics(flange, self.q)

    # ---- outputs
    def output(self, name: str) -> Any:
        if name == "timestamp":
            return self.now()
        if name == "actual_TCP_pose" or name == "target_TCP_pose":
            return self.actual_pose()
        if name in ("actual_q", "target_q"):
            return [float(v) for v in self.q]
        if name == "runtime_state":
            return self.runtime_state
        if name == "robot_mode":
            return self.robot_mode
        if name in ("safety_mode", "safety_status"):
            return self.safety_mode
        if name == "safety_status_bits":
            return self.safety_bits
        if name == "robot_status_bits":
            power = self.robot_mode in (IDLE, RUNNING)
            return int(power) | (int(self.runtime_state == PLAYING) << 1)
        if name == "joint_mode":
            return [253 if self.robot_mode == RUNNING else 255] * 6
        if name == "speed_scaling" or name == "target_speed_fraction":
            return 1.0
        if name.startswith("output_int_register_"):
            return self.out_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("output_double_register_"):
            return self.out_double[int(name.rsplit("_", 1)[1])]
        kind = OUTPUT_TYPES[name]
        return {"VECTOR6D": [0.0] * 6, "VECTOR3D": [0.0] * 3, "VECTOR6INT32": [0] * 6, "DOUBLE": 0.0}.get(
            kind, 0
        )

    # ---- inputs
    def write_inputs(self, names: list[str], values: tuple[Any, ...]) -> None:
        for name, value in zip(names, values, strict=True):
            if name.startswith("input_int_register_"):
                index = int(name.rsplit("_", 1)[1])
                self.in_int[index] = int(value)
                if index == self.reg_offset:
                    now = time.monotonic()
                    if self.watchdog_hz > 0 and self.runtime_state == PLAYING:
                        self.watchdog_max_gap = max(self.watchdog_max_gap, now - self.last_int0)
                    self.last_int0 = now
            elif name.startswith("input_double_register_"):
                self.in_double[int(name.rsplit("_", 1)[1])] = float(value)
        self.step(arrival=True)

    def inputs_waiting(self) -> bool:
        for sock in list(self.input_sockets):
            try:
                if sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT):
                    return True
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                self.input_sockets.discard(sock)
        return False

    def reg_pose(self, first: int = 0) -> list[float]:
        return [self.in_double[self.reg_offset + first + i] for i in range(6)]

    # ---- programs
    def load_program(self, text: str) -> None:
        name = text.split("(", 1)[0].replace("def", "").strip()
        if self.safety_mode != NORMAL or self.robot_mode != RUNNING:
            # PolyScope refuses to start a program while stopped by safety or not running.
            self.record(
                "program_refused", name=name, safety_mode=self.safety_mode, robot_mode=self.robot_mode
            )
            return
        offset = re.search(r"global reg_offset_int = (\d+)", text)
        self.reg_offset = int(offset.group(1)) if offset else 0
        self.program = text
        self.out_int[self.reg_offset] = 0
        self.path = [
            ([float(v) for v in m.group(1).split(",")], float(m.group(2)), float(m.group(3)))
            for m in _MOVEL.finditer(text.split("def exec_move_path():", 1)[-1].split("\n    end", 1)[0])
        ]
        self.runtime_state = PLAYING
        self.program_ready_at = time.monotonic() + 5 * CYCLE_S  # the script's preamble before signal_ready
        self.executing_cmd = False
        self.servoing = False
        self.motion = None
        self.last_int0 = time.monotonic()
        self.watchdog_hz = 0.0
        self.record("program", name=name, bytes=len(text), path=len(self.path))

    def stop_program(self, why: str) -> None:
        if self.runtime_state == PLAYING:
            self.record("program_stopped", why=why)
        self.runtime_state = STOPPED
        self.program_ready_at = math.inf
        self.servoing = False
        self.motion = None

    def protective_stop(self, reason: str) -> None:
        self.safety_mode = PROTECTIVE_STOP
        self.safety_bits = (1 << BIT_PROTECTIVE) | (1 << BIT_STOPPED_BY_SAFETY)
        self.stopped_at = time.monotonic()
        self.record("protective_stop", reason=reason, servo_count=self.servo_count)
        self.stop_program("protective stop")

    def emergency_stop(self) -> None:
        self.safety_mode = ROBOT_EMERGENCY_STOP
        self.safety_bits = (1 << BIT_ROBOT_EMERGENCY) | (1 << BIT_EMERGENCY) | (1 << BIT_STOPPED_BY_SAFETY)
        self.record("emergency_stop")
        self.stop_program("emergency stop")

    def release_emergency_stop(self) -> None:
        if self.safety_mode == ROBOT_EMERGENCY_STOP:
            self.safety_mode = NORMAL
            self.safety_bits = 1 << BIT_NORMAL
            self.robot_mode = POWER_OFF  # a person powers the arm on and releases the brakes again
            self.record("emergency_stop_released")

    def unlock_protective_stop(self) -> str:
        if self.safety_mode != PROTECTIVE_STOP:
            return "Protective stop releasing"
        if time.monotonic() - self.stopped_at < self.unlock_delay_s:
            return (
                "Cannot unlock protective stop until 5s after occurrence. "
                "Always inspect cause of protective stop before unlocking"
            )
        self.safety_mode = NORMAL
        self.safety_bits = 1 << BIT_NORMAL
        self.record("protective_stop_unlocked")
        return "Protective stop releasing"

    # ---- the rtde_control script, one cycle
    def step(self, arrival: bool = False) -> None:
        """One pass of the script's main loop; ``arrival``: an input package just came in.

        Real-time commands (servoL ...) are processed when their package arrives; the controller re-applies the
        same register every cycle, which changes nothing, so the 500 Hz tick does not record them again.
        """
        now = time.monotonic()
        if self.runtime_state != PLAYING or now < self.program_ready_at:
            return
        if (
            self.watchdog_hz > 0
            and now - self.last_int0 > 1.0 / self.watchdog_hz
            and not self.inputs_waiting()
        ):
            self.record("watchdog", gap=now - self.last_int0, min_frequency=self.watchdog_hz)
            self.stop_program("rtde watchdog: input_int_register_0 not updated")
            return
        if self.motion is not None:  # the script is blocked inside a movel / move path
            self.advance_motion(now)
            if self.motion is not None:
                return
            self.out_int[self.reg_offset] = 2
        if self.out_int[self.reg_offset] == 0:
            self.out_int[self.reg_offset] = 1  # signal_ready() after the preamble
        cmd = self.in_int[self.reg_offset]
        if cmd in REALTIME_COMMANDS:
            if arrival:
                self.process(cmd)
            if self.runtime_state == PLAYING:
                self.out_int[self.reg_offset] = 1
        elif cmd == 0:
            self.executing_cmd = False
            self.out_int[self.reg_offset] = 1
        elif not self.executing_cmd:
            self.executing_cmd = True
            keep = self.process(cmd)
            if not keep:
                self.stop_program("stopScript")
            elif self.motion is None and self.runtime_state == PLAYING:
                self.out_int[self.reg_offset] = 2

    def process(self, cmd: int) -> bool:
        name = CMD_NAMES.get(cmd, f"cmd{cmd}")
        if cmd == 24:  # servoL: get_inverse_kin(pose), then the servo thread tracks it
            pose = self.reg_pose()
            servo_time = self.in_double[self.reg_offset + 8]
            self.servo_count += 1
            self.record(
                "servoL",
                pose=pose,
                time=servo_time,
                lookahead=self.in_double[self.reg_offset + 9],
                gain=self.in_double[self.reg_offset + 10],
                n=self.servo_count,
            )
            q = self.ik(pose)
            if q is None:
                self.record("script_error", error="get_inverse_kin: no solution", pose=pose)
                self.stop_program("script error")
                return True
            step = float(np.linalg.norm(self.tcp_matrix(q)[:3, 3] - self.tcp_matrix()[:3, 3]))
            if step / max(servo_time, CYCLE_S) > self.tool_speed_limit:
                self.protective_stop(f"tool speed limit {self.tool_speed_limit} m/s exceeded")
                return True
            self.q = q
            self.servoing = True
            if self.protective_after is not None and self.servo_count >= self.protective_after:
                self.protective_after = None
                self.protective_stop("injected")
            return True
        if cmd == 1:  # moveJ to joint positions
            target = np.array(self.reg_pose(), dtype=float)
            v, a = (
                max(self.in_double[self.reg_offset + 6], 1e-3),
                max(self.in_double[self.reg_offset + 7], 1e-3),
            )
            self.record(name, q=target.tolist(), v=v, a=a)
            self.start_motion([(target, _move_time(float(np.abs(target - self.q).max()), v, a))])
            return True
        if cmd in (3, 45):  # moveL to a pose, or the injected movel path
            moves = (
                [(self.reg_pose(), self.in_double[self.reg_offset + 7], self.in_double[self.reg_offset + 6])]
                if cmd == 3
                else self.path
            )
            self.record(name, moves=[{"pose": p, "a": a, "v": v} for p, a, v in moves])
            plan: list[tuple[np.ndarray, float]] = []
            q = self.q
            for pose, a, v in moves:
                target = self.ik(pose)
                if target is None:
                    self.record("script_error", error="movel: no IK solution", pose=pose)
                    self.stop_program("script error")
                    return True
                distance = float(np.linalg.norm(self.tcp_matrix(target)[:3, 3] - self.tcp_matrix(q)[:3, 3]))
                plan.append((target, _move_time(distance, max(v, 1e-3), max(a, 1e-3))))
                q = target
            self.start_motion(plan)
            return True
        if cmd in (16, 33, 34, 15):  # servoStop / stopL / stopJ / speedStop: a controlled stop
            self.record(name, deceleration=self.in_double[self.reg_offset], servoing=self.servoing)
            self.servoing = False
            self.motion = None
            return True
        if cmd == 29:
            self.tcp_offset = pose_to_matrix(self.reg_pose())
            self.record(name, tcp=self.reg_pose())
            return True
        if cmd == 35:
            self.watchdog_hz = self.in_double[self.reg_offset]
            self.last_int0 = time.monotonic()
            self.watchdog_max_gap = 0.0
            self.record(name, min_frequency=self.watchdog_hz)
            return True
        if cmd == 36:
            pose = self.reg_pose()
            ok = self.ik(pose) is not None
            self.out_int[self.reg_offset + 1] = int(ok)
            self.record(name, pose=pose, within=ok)
            return True
        if cmd == 31:
            self.record(name)
            self.protective_stop("triggerProtectiveStop()")
            return True
        if cmd == 255:
            self.record(name)
            return False
        self.record(name)
        return True

    def start_motion(self, moves: list[tuple[np.ndarray, float]]) -> None:
        """A blocking move: joints interpolated towards each target over the time the move takes."""
        plan: list[tuple[float, float, np.ndarray, np.ndarray]] = []
        t = time.monotonic()
        q = self.q
        for target, duration in moves:
            plan.append((t, t + max(duration, CYCLE_S), q, target))
            t += max(duration, CYCLE_S)
            q = target
        self.motion = plan

    def advance_motion(self, now: float) -> None:
        assert self.motion is not None
        while self.motion and now >= self.motion[0][1]:
            self.q = self.motion.pop(0)[3]
        if not self.motion:
            self.motion = None
            return
        start, end, start_q, target = self.motion[0]
        f = min(1.0, max(0.0, (now - start) / max(end - start, 1e-6)))
        self.q = start_q + f * (target - start_q)


# ------------------------------------------------------------------------------------------------ sessions
def _recv_exact(sock: socket.socket, count: int) -> bytes:
    data = b""
    while len(data) < count:
        chunk = sock.recv(count - len(data))
        if not chunk:
            raise ConnectionError("peer closed")
        data += chunk
    return data


class RtdeSession:
    def __init__(self, robot: Controller, sock: socket.socket, ident: int) -> None:
        self.robot = robot
        self.sock = sock
        self.ident = ident
        self.send_lock = threading.Lock()
        self.outputs: list[str] = []
        self.output_struct: struct.Struct | None = None
        self.frequency = 125.0
        self.inputs: dict[int, tuple[list[str], struct.Struct]] = {}
        self.streaming = threading.Event()
        self.closed = threading.Event()

    def send(self, kind: int, payload: bytes) -> None:
        with self.send_lock:
            self.sock.sendall(struct.pack(">HB", len(payload) + 3, kind) + payload)

    def run(self) -> None:
        threading.Thread(target=self.stream, daemon=True).start()
        try:
            while True:
                size, kind = struct.unpack(">HB", _recv_exact(self.sock, 3))
                self.handle(kind, _recv_exact(self.sock, size - 3))
        except (ConnectionError, OSError):
            pass
        finally:
            self.closed.set()
            self.streaming.clear()
            with self.robot.lock:
                self.robot.input_sockets.discard(self.sock)
                for name in [n for n, owner in self.robot.input_owner.items() if owner == self.ident]:
                    del self.robot.input_owner[name]
            with contextlib.suppress(OSError):
                self.sock.close()

    def handle(self, kind: int, body: bytes) -> None:
        robot = self.robot
        if kind == RTDE_REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", body)
            self.send(kind, struct.pack(">B", int(version in (1, 2))))
        elif kind == RTDE_GET_URCONTROL_VERSION:
            self.send(kind, struct.pack(">IIII", *VERSION))
        elif kind == RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS:
            (self.frequency,) = struct.unpack(">d", body[:8])
            names = [n for n in body[8:].decode().split(",") if n]
            types = [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            ok = "NOT_FOUND" not in types and 0 < self.frequency <= 500
            if ok:
                self.outputs = names
                self.output_struct = struct.Struct(">B" + "".join(TYPE_FORMATS[t] for t in types))
            self.send(kind, struct.pack(">B", 1 if ok else 0) + ",".join(types).encode())
        elif kind == RTDE_CONTROL_PACKAGE_SETUP_INPUTS:
            names = [n for n in body.decode().split(",") if n]
            with robot.lock:
                types = []
                for name in names:
                    owner = robot.input_owner.get(name)
                    if name not in INPUT_TYPES:
                        types.append("NOT_FOUND")
                    elif owner is not None and owner != self.ident:
                        types.append("IN_USE")
                    else:
                        types.append(INPUT_TYPES[name])
                ok = all(t in TYPE_FORMATS for t in types)
                recipe = len(self.inputs) + 1 if ok else 0
                if ok:
                    robot.input_sockets.add(self.sock)
                    for name in names:
                        robot.input_owner[name] = self.ident
                    self.inputs[recipe] = (
                        names,
                        struct.Struct(">" + "".join(TYPE_FORMATS[t] for t in types)),
                    )
            self.send(kind, struct.pack(">B", recipe) + ",".join(types).encode())
        elif kind == RTDE_CONTROL_PACKAGE_START:
            self.send(kind, struct.pack(">B", int(self.output_struct is not None or bool(self.inputs))))
            self.streaming.set()
        elif kind == RTDE_CONTROL_PACKAGE_PAUSE:
            self.streaming.clear()
            self.send(kind, struct.pack(">B", 1))
        elif kind == RTDE_DATA_PACKAGE:
            recipe = body[0]
            names, layout = self.inputs.get(recipe, ([], None))  # type: ignore[assignment]
            with robot.lock:
                if layout is None or len(body) - 1 != layout.size:
                    robot.record("protocol_error", recipe=recipe, size=len(body) - 1)
                    return
                robot.write_inputs(names, layout.unpack(body[1:]))
        else:
            with robot.lock:
                robot.record("protocol_error", message_type=kind)

    def stream(self) -> None:
        next_at = time.monotonic()
        while not self.closed.is_set():
            if not self.streaming.wait(0.05) or self.output_struct is None:
                next_at = time.monotonic()
                continue
            next_at += 1.0 / self.frequency
            delay = next_at - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_at = time.monotonic()  # overloaded: skip rather than burst
            with self.robot.lock:
                values: list[Any] = [1]
                for name in self.outputs:
                    value = self.robot.output(name)
                    values.extend(value if isinstance(value, list) else [value])
            try:
                self.send(RTDE_DATA_PACKAGE, self.output_struct.pack(*values))
            except OSError:
                return


class LineSession:
    """A newline-terminated ASCII command session (dashboard, Robotiq URCap, the test control port)."""

    def __init__(self, sock: socket.socket, answer: Callable[[str], str | None], welcome: str = "") -> None:
        self.sock = sock
        self.answer = answer
        self.welcome = welcome

    def run(self) -> None:
        buffer = b""
        try:
            if self.welcome:
                self.sock.sendall(self.welcome.encode())
            while True:
                chunk = self.sock.recv(65536)
                if not chunk:
                    return
                buffer += chunk
                while b"\n" in buffer:
                    line, buffer = buffer.split(b"\n", 1)
                    reply = self.answer(line.decode(errors="replace").strip())
                    if reply is None:
                        return
                    if reply:
                        self.sock.sendall(reply.encode())
        except OSError:
            pass
        finally:
            with contextlib.suppress(OSError):
                self.sock.close()


class Gripper:
    """A Robotiq 2F gripper behind the URCap's socket: 0 = open, 255 = closed."""

    def __init__(self, robot: Controller) -> None:
        self.robot = robot
        self.vars = {
            "ACT": 0,
            "GTO": 0,
            "STA": 0,
            "POS": 0,
            "PRE": 0,
            "OBJ": 0,
            "FLT": 0,
            "SPE": 255,
            "FOR": 255,
        }
        self.position = 0.0
        self.activated_at = math.inf
        self.moving = False
        self.object_at: float | None = None  # jaw position where an object stops the fingers
        self.last = time.monotonic()

    def update(self) -> None:
        now = time.monotonic()
        dt, self.last = now - self.last, now
        if self.vars["ACT"] == 1 and self.vars["STA"] == 1 and now >= self.activated_at:
            self.vars["STA"] = 3
        if not (self.moving and self.vars["STA"] == 3 and self.vars["GTO"] == 1):
            return
        target = float(self.vars["PRE"])
        rate = 255.0 / 0.6 * max(self.vars["SPE"], 1) / 255.0  # full stroke in ~0.6 s at full speed
        step = math.copysign(min(abs(target - self.position), rate * dt), target - self.position)
        # An object between the fingers stops them while closing (OBJ 2); opening releases it.
        blocked = (
            self.object_at is not None and step > 0 and self.position < self.object_at <= self.position + step
        )
        if blocked:
            assert self.object_at is not None
            self.position = self.object_at
            self.moving = False
            self.vars["OBJ"] = 2
        else:
            self.position += step
            if abs(self.position - target) < 1e-6:
                self.moving = False
                self.vars["OBJ"] = 3
        self.vars["POS"] = round(self.position)

    def answer(self, line: str) -> str:
        with self.robot.lock:
            self.update()
            parts = line.split()
            if not parts:
                return ""
            if parts[0] == "GET":
                out = []
                for index in range(1, len(parts)):
                    name = parts[index]
                    out.append(f"{name} {self.vars[name]}" if name in self.vars else f"{name} ?")
                return "\n".join(out) + "\n"
            if parts[0] == "SET" and len(parts) % 2 == 1:
                values = dict(zip(parts[1::2], parts[2::2], strict=True))
                for name, text in values.items():
                    if name not in self.vars or not text.isdigit():
                        return "?"
                self.robot.record("gripper", command=line)
                for name, text in values.items():
                    value = max(0, min(255, int(text)))
                    if name == "ACT":
                        self.vars["ACT"] = value
                        self.vars["STA"] = 1 if value else 0
                        self.activated_at = time.monotonic() + 0.3
                        if not value:
                            self.vars["GTO"] = 0
                    elif name == "POS":
                        self.vars["PRE"] = value
                    else:
                        self.vars[name] = value
                if self.vars["GTO"] == 1 and ("POS" in values or "GTO" in values):
                    self.moving = True
                    self.vars["OBJ"] = 0
                return "ack"
            return "?"


class FakeController:
    """Listens on the controller's ports of one address and serves every connection on its own thread."""

    def __init__(
        self, host: str, joints: list[float], unlock_delay_s: float, tool_speed_limit: float
    ) -> None:
        self.host = host
        self.robot = Controller(joints, unlock_delay_s, tool_speed_limit)
        self.gripper = Gripper(self.robot)
        self.clients: list[socket.socket] = []
        self.listeners: list[socket.socket] = []
        self.stopping = threading.Event()
        self.ids = iter(range(1, 1 << 30))
        self.robot.drop_sockets = self.drop_connections

    def listen(self) -> None:
        for port in (RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT, GRIPPER_PORT, CONTROL_PORT):
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind((self.host, port))
            except OSError:
                sock.close()
                for other in self.listeners:
                    other.close()
                raise
            sock.listen(8)
            self.listeners.append(sock)

    def serve(self) -> None:
        handlers = {
            RTDE_PORT: lambda s: RtdeSession(self.robot, s, next(self.ids)).run(),
            DASHBOARD_PORT: lambda s: LineSession(
                s, self.dashboard, "Connected: Universal Robots Dashboard Server\n"
            ).run(),
            SCRIPT_PORT: self.script_session,
            GRIPPER_PORT: lambda s: LineSession(s, self.gripper.answer).run(),
            CONTROL_PORT: lambda s: LineSession(s, self.control).run(),
        }
        for sock in self.listeners:
            port = sock.getsockname()[1]
            threading.Thread(target=self.accept, args=(sock, handlers[port], port), daemon=True).start()
        threading.Thread(target=self.tick, daemon=True).start()

    def accept(self, listener: socket.socket, handler: Callable[[socket.socket], None], port: int) -> None:
        while not self.stopping.is_set():
            try:
                sock, _ = listener.accept()
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if port != CONTROL_PORT:
                self.clients.append(sock)
            threading.Thread(target=handler, args=(sock,), daemon=True).start()

    def tick(self) -> None:
        """The controller's 500 Hz loop: watchdog, blocking moves, gripper travel."""
        while not self.stopping.is_set():
            time.sleep(CYCLE_S)
            with self.robot.lock:
                self.robot.step()
                self.gripper.update()

    def drop_connections(self) -> None:
        """Cut every client connection (a network drop); the listeners stay, so clients can reconnect."""
        clients, self.clients = self.clients, []
        for sock in clients:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                sock.close()
        with self.robot.lock:
            self.robot.record("connections_dropped", count=len(clients))

    def script_session(self, sock: socket.socket) -> None:
        buffer = ""
        try:
            while True:
                chunk = sock.recv(65536)
                if not chunk:
                    return
                buffer += chunk.decode(errors="replace")
                # A program is complete at an unindented "end" line.
                while (match := re.search(r"^end[ \t]*$\n?", buffer, re.MULTILINE)) is not None:
                    program, buffer = buffer[: match.end()], buffer[match.end() :]
                    if program.lstrip().startswith("def "):
                        with self.robot.lock:
                            self.robot.stop_program("a new program was sent")
                            self.robot.load_program(program.lstrip())
        except OSError:
            pass
        finally:
            with contextlib.suppress(OSError):
                sock.close()

    def dashboard(self, line: str) -> str | None:
        robot = self.robot
        command = line.strip()
        with robot.lock:
            robot.record("dashboard", command=command)
            lower = command.lower()
            if lower == "polyscopeversion":
                return "URSoftware {}.{}.{}.{} (Mar 22 2021)\n".format(*VERSION)
            if lower == "get serial number":
                return "20205500001\n"
            if lower == "is in remote control":
                return "true\n"
            if lower == "get robot model":
                return "UR5\n"
            if lower == "stop":
                robot.stop_program("dashboard stop")
                return "Stopped\n"
            if lower == "play":
                return "Failed to execute: play\n"
            if lower == "unlock protective stop":
                return robot.unlock_protective_stop() + "\n"
            if lower == "close safety popup":
                return "closing safety popup\n"
            if lower == "power on":
                if robot.robot_mode == POWER_OFF and robot.safety_mode == NORMAL:
                    robot.robot_mode = IDLE
                return "Powering on\n"
            if lower == "brake release":
                if robot.robot_mode == IDLE:
                    robot.robot_mode = RUNNING
                return "Brake releasing\n"
            if lower == "power off":
                robot.stop_program("power off")
                robot.robot_mode = POWER_OFF
                return "Powering off\n"
            if lower == "robotmode":
                names = {POWER_OFF: "POWER_OFF", IDLE: "IDLE", RUNNING: "RUNNING"}
                return f"Robotmode: {names.get(robot.robot_mode, robot.robot_mode)}\n"
            if lower in ("safetystatus", "safetymode"):
                names = {
                    NORMAL: "NORMAL",
                    PROTECTIVE_STOP: "PROTECTIVE_STOP",
                    ROBOT_EMERGENCY_STOP: "ROBOT_EMERGENCY_STOP",
                }
                label = "Safetystatus" if lower == "safetystatus" else "Safetymode"
                return f"{label}: {names.get(robot.safety_mode, robot.safety_mode)}\n"
            if lower == "programstate":
                return "PLAYING rtde_control\n" if robot.runtime_state == PLAYING else "STOPPED <unnamed>\n"
            if lower == "running":
                return f"Program running: {str(robot.runtime_state == PLAYING).lower()}\n"
            if lower == "quit":
                return None
            if lower.startswith(("popup", "close popup", "addtolog")):
                return "ok\n"
            return f"could not understand: '{command}'\n"

    def control(self, line: str) -> str | None:
        """The tests' side door: JSON in, JSON out, one line each."""
        try:
            request = json.loads(line)
            reply = self.control_op(request.pop("op"), **request)
        except Exception as exc:  # the control port reports, never dies
            reply = {"error": f"{type(exc).__name__}: {exc}"}
        return json.dumps(reply) + "\n"

    def control_op(self, op: str, **args: Any) -> dict[str, Any]:
        robot = self.robot
        if op == "drop_connections":
            self.drop_connections()
            return {"ok": True}
        with robot.lock:
            if op == "state":
                return {
                    "runtime_state": robot.runtime_state,
                    "robot_mode": robot.robot_mode,
                    "safety_mode": robot.safety_mode,
                    "safety_status_bits": robot.safety_bits,
                    "q": robot.q.tolist(),
                    "tcp": robot.actual_pose(),
                    "tcp_offset": matrix_to_pose(robot.tcp_offset),
                    "watchdog_hz": robot.watchdog_hz,
                    "watchdog_max_gap": robot.watchdog_max_gap,
                    "program": robot.program is not None,
                    "boot": robot.boot,  # time.monotonic() of the fake at t = 0 of its records
                    "gripper_position": self.gripper.position,
                    # RTDE input registers some client holds (another client's setup gets IN_USE for them)
                    "rtde_inputs_owned": len(robot.input_owner),
                }
            if op == "records":
                return {"records": robot.records[int(args.get("since", 0)) :]}
            if op == "clear_records":
                robot.records.clear()
                return {"ok": True}
            if op == "protective_stop_after":
                robot.servo_count = 0
                robot.protective_after = int(args["servo_targets"])
                return {"ok": True}
            if op == "protective_stop":
                robot.protective_stop(str(args.get("reason", "test")))
                return {"ok": True}
            if op == "emergency_stop":
                robot.emergency_stop()
                return {"ok": True}
            if op == "release_emergency_stop":
                robot.release_emergency_stop()
                return {"ok": True}
            if op == "set":
                if "reported_error" in args:
                    robot.reported_error = np.array(args["reported_error"], dtype=float)
                if "joints" in args:
                    robot.q = np.array(args["joints"], dtype=float)
                if "unlock_delay_s" in args:
                    robot.unlock_delay_s = float(args["unlock_delay_s"])
                if "gripper_object_at" in args:
                    value = args["gripper_object_at"]
                    self.gripper.object_at = None if value is None else float(value)
                return {"ok": True}
        raise ValueError(f"unknown op {op!r}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], prog="python -m tests.fake_ur")
    parser.add_argument("--host", default="127.0.0.2")
    parser.add_argument("--joints", default="", help="initial joints, comma-separated radians")
    parser.add_argument(
        "--unlock-delay", type=float, default=5.0, help="seconds before a stop can be unlocked"
    )
    parser.add_argument("--tool-speed-limit", type=float, default=1.5, help="safety limit, m/s")
    args = parser.parse_args(argv)
    joints = (
        [float(v) for v in args.joints.split(",")] if args.joints else [1.5708, -1.9, 1.9, -1.57, -1.57, 0.0]
    )
    fake = FakeController(args.host, joints, args.unlock_delay, args.tool_speed_limit)
    try:
        fake.listen()
    except OSError as exc:
        print(f"busy {args.host}: {exc}", flush=True)
        return 3
    fake.serve()
    print(f"ready {args.host}", flush=True)
    try:
        sys.stdin.read()  # runs until the parent closes our stdin (or dies)
    except KeyboardInterrupt:
        pass
    fake.stopping.set()
    return 0


# ------------------------------------------------------------------------------------------ the tests' handle
class FakeUR:
    """A fake controller in a child process, on a loopback address of its own; ``close()`` (or ``with``) ends it."""

    def __init__(self, process: subprocess.Popen[str], host: str) -> None:
        self.process = process
        self.host = host
        self._control = socket.create_connection((host, CONTROL_PORT), timeout=10)
        self._reader = self._control.makefile("r")

    @classmethod
    def start(cls, joints: list[float] | None = None, unlock_delay_s: float = 5.0, **kwargs: Any) -> FakeUR:
        root = Path(__file__).resolve().parents[1]
        for _ in range(20):
            host = f"127.{random.randint(1, 254)}.{random.randint(1, 254)}.{random.randint(2, 254)}"
            command = [
                sys.executable,
                "-m",
                "tests.fake_ur",
                "--host",
                host,
                f"--unlock-delay={unlock_delay_s}",
            ]
            if joints is not None:
                command.append("--joints=" + ",".join(repr(float(v)) for v in joints))
            for key, value in kwargs.items():
                command.append(f"--{key.replace('_', '-')}={value}")
            process = subprocess.Popen(
                command, cwd=root, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
            )
            assert process.stdout is not None
            line = process.stdout.readline()
            if line.startswith("ready"):
                return cls(process, host)
            process.wait(timeout=10)
        raise RuntimeError("no free loopback address for the fake UR controller")

    def call(self, op: str, **args: Any) -> dict[str, Any]:
        self._control.sendall((json.dumps({"op": op, **args}) + "\n").encode())
        reply = json.loads(self._reader.readline())
        if "error" in reply:
            raise RuntimeError(f"fake UR {op}: {reply['error']}")
        return reply

    def state(self) -> dict[str, Any]:
        return self.call("state")

    def records(self, kind: str | None = None) -> list[dict[str, Any]]:
        records = self.call("records")["records"]
        return [r for r in records if kind is None or r["kind"] == kind]

    def wait_for(self, predicate: Callable[[dict[str, Any]], bool], timeout: float = 10.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            state = self.state()
            if predicate(state) or time.monotonic() > deadline:
                return state
            time.sleep(0.02)

    def dashboard(self, command: str) -> str:
        """Send one dashboard command the way a person at a terminal would (``nc <robot> 29999``)."""
        with socket.create_connection((self.host, DASHBOARD_PORT), timeout=5) as sock:
            reader = sock.makefile("r")
            reader.readline()  # the welcome line
            sock.sendall((command + "\n").encode())
            return reader.readline().strip()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._control.close()
        if self.process.stdin is not None:
            with contextlib.suppress(OSError):
                self.process.stdin.close()
        try:
            self.process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        if self.process.stdout is not None:
            self.process.stdout.close()

    def __enter__(self) -> FakeUR:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def running(**kwargs: Any) -> Iterator[FakeUR]:
    fake = FakeUR.start(**kwargs)
    try:
        yield fake
    finally:
        fake.close()


if __name__ == "__main__":
    raise SystemExit(main())

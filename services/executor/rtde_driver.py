"""The process that owns the connection to the UR controller: ur_rtde's interfaces, the gripper, the 125 Hz loop.

``RtdeBackend`` (``rtde_backend.py``) starts it as ``python -m services.executor.rtde_driver --fd N ...`` and talks
to it over a socket pair, one JSON object per line (never pickle). Why a process of its own:

- ur_rtde's constructors hold the GIL while they connect and wait for the controller (seconds on a real robot):
  in the executor's process that would freeze its asyncio loop, abort handling included;
- ur_rtde 1.6.5's control interface reconnects on its own after a receive error, and its reconnect re-arms a flag it
  never clears: it reconnects again and again and re-uploads its script each time. The only clean way out of that
  state is to end the process; the backend then starts a fresh one (the reconnect);
- the controller's RTDE watchdog (``setWatchdog``) needs ``input_int_register_0`` refreshed at least every 100 ms,
  between segments too: this process kicks it whenever it is idle, and the robot stops when it goes silent.

The servo loop is what a robot control loop should be where the OS allows it: the process runs under
``SCHED_FIFO`` (``--realtime-priority``; without the right it falls back to ``nice -10``, then to normal scheduling,
and says which in every status), optionally pinned to a core (``--cpu``); inside the cycle nothing is allocated or
logged and the garbage collector is paused. Every execute reply carries the cycle statistics: the period between
servo targets (p50, p99, max) and the cycles later than 1.25 periods.

Requests (``{"id", "op", ...}``): ``connect``, ``prepare`` (safety state, script re-upload after a person cleared a
stop, TCP, watchdog, gripper activation), ``status``, ``execute`` (servoL through the given base-frame poses, one per
period, then hold, servoStop, gripper), ``close``. ``{"op": "stop"}`` needs no id and gets no answer: it is read on
its own thread and stops the running motion within one period (servoStop, then stopL). Answers carry the request's
``id`` and either the result or ``{"error", "kind"}``. When the connection is lost the process answers what it was
doing, says ``{"event": "lost"}`` and exits.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import os
import queue
import socket
import sys
import threading
import time
from typing import Any

import numpy as np

from shared.errors import SafetyError

log = logging.getLogger("ag.executor.rtde-driver")

RECEIVE_VARIABLES = [
    "timestamp",
    "actual_TCP_pose",
    "actual_q",
    "robot_mode",
    "safety_mode",
    "safety_status_bits",
    "runtime_state",
    "robot_status_bits",
]
ROBOT_MODES = {
    -1: "NO_CONTROLLER",
    0: "DISCONNECTED",
    1: "CONFIRM_SAFETY",
    2: "BOOTING",
    3: "POWER_OFF",
    4: "POWER_ON",
    5: "IDLE",
    6: "BACKDRIVE",
    7: "RUNNING",
    8: "UPDATING_FIRMWARE",
}
SAFETY_MODES = {
    1: "NORMAL",
    2: "REDUCED",
    3: "PROTECTIVE_STOP",
    4: "RECOVERY",
    5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP",
    7: "ROBOT_EMERGENCY_STOP",
    8: "VIOLATION",
    9: "FAULT",
    10: "VALIDATE_JOINT_ID",
    11: "UNDEFINED_SAFETY_MODE",
    12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
    13: "SYSTEM_THREE_POSITION_ENABLING_STOP",
}
RUNNING = 7
PLAYING = 2  # runtime_state
SAFE_MODES = (1, 2)  # NORMAL, REDUCED
OPEN_TOLERANCE = 10  # Robotiq position units (0 open .. 255 closed) that still count as open
RELEASED = 4  # exit status: the driver gave the robot back after being idle (no request was taken)
LATE = 1.25  # a cycle whose period exceeds this many control periods is late


def cycle_statistics(stamps: np.ndarray, dt: float) -> dict[str, float | int]:
    """The periods between consecutive servo targets: p50, p99, max (ms) and how many were late."""
    periods = np.diff(stamps) * 1000
    if len(periods) == 0:
        return {
            "period_p50_ms": 0.0,
            "period_p99_ms": 0.0,
            "period_max_ms": 0.0,
            "late_cycles": 0,
            "cycles": 0,
        }
    return {
        "period_p50_ms": round(float(np.percentile(periods, 50)), 3),
        "period_p99_ms": round(float(np.percentile(periods, 99)), 3),
        "period_max_ms": round(float(periods.max()), 3),
        "late_cycles": int(np.sum(periods > LATE * dt * 1000)),
        "cycles": len(periods),
    }


def realtime(priority: int, cpu: int | None) -> str:
    """Schedule this process for a control loop as far as the OS allows; say what it got.

    Call before any thread starts: threads inherit the policy of the thread that creates them (ur_rtde's receive
    thread among them).
    """
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    pinned = f", CPU {cpu}" if cpu is not None else ""
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            return f"SCHED_FIFO {priority}{pinned}"
        except PermissionError:
            log.warning("no right to real-time scheduling (CAP_SYS_NICE): trying nice -10")
        try:
            os.nice(-10)
            return f"nice -10{pinned}"
        except PermissionError:
            log.warning("no right to raise the priority either: normal scheduling (late cycles are likelier)")
    return f"normal{pinned}"


class Refused(Exception):
    """Nothing moved: the request is refused (answered with kind "safety")."""


class Lost(Exception):
    """The connection to the controller is gone (answered with kind "connection"; the process then exits)."""


class Abort(Exception):
    def __init__(self, reason: str, lost: bool = False) -> None:
        super().__init__(reason)
        self.reason = reason
        self.lost = lost


class Driver:
    def __init__(self, args: argparse.Namespace, send: Any) -> None:
        self.args = args
        self.send = send
        self.control: Any = None
        self.receive: Any = None
        self.gripper: Any = None
        self.stop_requested = threading.Event()
        self.watchdog_armed = False
        self._stamp = (-1.0, time.monotonic())  # (controller timestamp, when it last changed)
        self.scheduling = "normal"

    # ------------------------------------------------------------------------------------------- state
    def _fresh(self) -> bool:
        stamp = float(self.receive.getTimestamp())
        now = time.monotonic()
        if stamp != self._stamp[0]:
            self._stamp = (stamp, now)
        return now - self._stamp[1] <= self.args.stale_after

    def connected(self) -> bool:
        if self.receive is None or not self.receive.isConnected():
            return False
        return self.control is None or bool(self.control.isConnected())

    def program_running(self) -> bool:
        return int(self.receive.getRuntimeState()) == PLAYING

    def status(self) -> dict[str, Any]:
        r = self.receive
        return {
            "connected": self.connected(),
            "program_running": self.program_running(),
            "robot_mode": int(r.getRobotMode()),
            "safety_mode": int(r.getSafetyMode()),
            "safety_status_bits": int(r.getSafetyStatusBits()),
            "protective_stop": bool(r.isProtectiveStopped()),
            "emergency_stop": bool(r.isEmergencyStopped()),
            "tcp": [float(v) for v in r.getActualTCPPose()],
            "q": [float(v) for v in r.getActualQ()],
            "timestamp": float(r.getTimestamp()),
            "scheduling": self.scheduling,
        }

    def fault(self) -> Abort | None:
        """Why the robot cannot (or can no longer) follow commands, or None."""
        r = self.receive
        if not self.connected() or not self._fresh():
            return Abort("the connection to the robot controller was lost", lost=True)
        if r.isEmergencyStopped():
            return Abort("emergency stop (a person must release it, then power on and release the brakes)")
        if r.isProtectiveStopped():
            return Abort("protective stop (a person must inspect the cell and unlock it on the pendant)")
        mode = int(r.getSafetyMode())
        if mode not in SAFE_MODES:
            return Abort(f"the controller is in safety mode {SAFETY_MODES.get(mode, mode)}")
        if self.control is None or not self.program_running():
            return Abort(
                "the control script stopped on the controller (watchdog, a program stop or an error)"
            )
        return None

    def refusal_reason(self) -> Abort:
        """Why the controller refused a servo target: its state reaches us a few packets after the refusal (a
        protective stop), so look for a fault for a few periods before giving the generic reason."""
        deadline = time.monotonic() + min(self.args.stale_after, 10.0 / self.args.frequency)
        while True:
            fault = self.fault()
            if fault is not None or time.monotonic() > deadline:
                return fault or Abort("the controller did not accept a servo target")
            time.sleep(1.0 / self.args.frequency)

    # ----------------------------------------------------------------------------------------- requests
    def connect(self) -> dict[str, Any]:
        """The receive interface and the gripper; the control interface waits for ``prepare``.

        ur_rtde's control interface uploads its script when it connects and gives up after 5 s when the controller
        does not start it, which is what a controller in a protective or emergency stop does: so the robot's state
        is read first, and the control interface only connects once the robot can run a program.
        """
        import rtde_receive

        host, frequency = self.args.host, self.args.frequency
        try:
            self.receive = rtde_receive.RTDEReceiveInterface(host, frequency, RECEIVE_VARIABLES)
        except RuntimeError as exc:
            raise Lost(f"cannot connect to the robot controller at {host}: {exc}") from None
        if self.args.gripper == "robotiq":
            from services.executor.robotiq import RobotiqGripper

            self.gripper = RobotiqGripper(
                host,
                self.args.gripper_port,
                speed=self.args.gripper_speed,
                force=self.args.gripper_force,
                timeout_s=self.args.gripper_timeout,
            )
        self._stamp = (-1.0, time.monotonic())
        time.sleep(2 * self.args.stale_after / 3)  # a few state packets, so that freshness can be judged
        return self.status()

    def _connect_control(self) -> None:
        import rtde_control

        try:
            self.control = rtde_control.RTDEControlInterface(self.args.host, self.args.frequency)
        except RuntimeError as exc:
            raise Lost(f"ur_rtde's control interface could not start at {self.args.host}: {exc}") from None

    def prepare(self, request: dict[str, Any]) -> dict[str, Any]:
        """Everything an episode needs before the first segment; refuses while the robot is stopped by safety."""
        self.stop_requested.clear()
        r = self.receive
        if not self.connected() or not self._fresh():
            raise Lost("the connection to the robot controller was lost")
        if r.isEmergencyStopped():
            raise Refused(
                "the robot is emergency-stopped: a person must release it, power on and release the brakes"
            )
        if r.isProtectiveStopped():
            raise Refused(
                "the robot is protective-stopped: a person must inspect the cell and unlock it (never done automatically)"
            )
        mode = int(r.getSafetyMode())
        if mode not in SAFE_MODES:
            raise Refused(f"the controller is in safety mode {SAFETY_MODES.get(mode, mode)}")
        robot_mode = int(r.getRobotMode())
        if robot_mode != RUNNING:
            raise Refused(
                f"the robot is in mode {ROBOT_MODES.get(robot_mode, robot_mode)}: power it on and release the brakes"
            )
        if self.control is None:
            self._connect_control()
        elif not self.program_running():
            # After a stop a person cleared, the controller runs no program: upload ur_rtde's control script again.
            self.control.reuploadScript()
            deadline = time.monotonic() + self.args.connect_timeout
            while not self.program_running():
                if time.monotonic() > deadline:
                    raise Refused("the controller did not start ur_rtde's control script")
                time.sleep(0.01)
        if not self.control.setTcp(list(request["tcp_offset"])):
            raise Refused("the controller refused setTcp")
        if not self.control.setWatchdog(float(request["watchdog_hz"])):
            raise Refused("the controller refused setWatchdog")
        self.watchdog_armed = True
        if self.gripper is not None:
            self.gripper.activate(self.poll)
            position = self.gripper.get("POS")
            if request.get("episode_start", True) and position > OPEN_TOLERANCE:
                # The twin begins every episode with the jaw open; opening it here could drop what it holds.
                raise Refused(
                    f"the gripper is closed ({position}/255): an episode starts with it open "
                    "(take out what it holds and open it; ag home does)"
                )
        time.sleep(3.0 / self.args.frequency)  # the new TCP shows in the next state packets
        return self.status()

    def poll(self) -> None:
        """Between commands inside a request: keep the watchdog fed, notice stops and faults."""
        self.kick()
        if self.stop_requested.is_set():
            raise Abort("abort requested")
        fault = self.fault()
        if fault is not None:
            raise fault

    def kick(self) -> None:
        if self.watchdog_armed and self.control is not None and self.program_running():
            self.control.kickWatchdog()

    def within_limits(self, poses: list[list[float]]) -> None:
        for k, pose in enumerate(poses):
            if not self.control.isPoseWithinSafetyLimits(list(pose)):
                raise Refused(
                    f"check pose {k} {[round(v, 4) for v in pose]} is outside the controller's safety limits"
                )

    def execute(self, request: dict[str, Any]) -> dict[str, Any]:
        poses: list[list[float]] = request["poses"]
        dt = float(request["dt"])
        deceleration = float(request["deceleration"])
        fault = self.fault()
        if fault is not None:
            if fault.lost:
                raise Lost(fault.reason)
            raise Refused(f"the robot cannot move: {fault.reason}")
        if self.stop_requested.is_set():
            raise Refused("a stop was requested: begin a new episode first")
        command = request.get("gripper", "none")
        if command != "none" and self.gripper is None:  # checked before moving: every Refused moves nothing
            raise Refused(f"the segment commands the gripper to {command}, no gripper is configured")
        self.within_limits(request.get("check_poses", []))
        actual = self.receive.getActualTCPPose()
        offset = sum((a - b) ** 2 for a, b in zip(actual[:3], poses[0][:3], strict=True)) ** 0.5
        if offset > float(request["start_tolerance"]):
            raise Refused(
                f"the TCP is {offset * 1000:.1f} mm from the segment's first waypoint "
                f"(limit {float(request['start_tolerance']) * 1000:.1f} mm)"
            )
        completed = 0
        aborted: Abort | None = None
        servo = (
            0.5,
            0.5,
            dt,
            float(request["lookahead"]),
            float(request["gain"]),
        )  # speed/acc: unused by servoL
        targets = [
            [float(v) for v in pose] for pose in poses
        ]  # built before the loop: nothing allocated in it
        stamps = np.zeros(len(targets))  # when each target was sent
        stale_after = self.args.stale_after
        gc.disable()  # a collection inside the loop is a late cycle
        try:
            for index, target in enumerate(targets):
                start = self.control.initPeriod()
                if self.stop_requested.is_set():
                    raise Abort("abort requested")
                fault = self.fault()
                if fault is not None:
                    raise fault
                sent = time.perf_counter()
                stamps[index] = sent
                if not self.control.servoL(target, *servo):
                    raise self.refusal_reason()
                if time.perf_counter() - sent > stale_after:
                    # ur_rtde reconnects inside a command when its socket broke (and re-uploads its script):
                    # the motion is no longer the one that was started.
                    raise Abort(
                        "the connection to the robot controller was interrupted during the segment", lost=True
                    )
                completed += 1
                self.control.waitPeriod(start)
            # Hold the last target until the arm is there (servoj's lookahead lags), then stop servoing.
            deadline = time.monotonic() + float(request["settle_timeout_s"])
            while time.monotonic() < deadline:
                start = self.control.initPeriod()
                actual = self.receive.getActualTCPPose()
                gap = sum((a - b) ** 2 for a, b in zip(actual[:3], poses[-1][:3], strict=True)) ** 0.5
                if gap <= float(request["settle_tolerance"]):
                    break
                self.poll()
                if not self.control.servoL(targets[-1], *servo):
                    raise self.refusal_reason()
                self.control.waitPeriod(start)
            self.control.servoStop(deceleration)
        except Abort as exc:
            aborted = exc
            if not exc.lost and self.program_running():
                # A controlled stop now: end the servo thread, then stopL (the robot-side script does both).
                self.control.servoStop(deceleration)
                self.control.stopL(deceleration)
        finally:
            gc.enable()
        gripper: dict[str, Any] | None = None
        if aborted is None and command != "none" and self.gripper is not None:
            try:
                result = self.gripper.close(self.poll) if command == "close" else self.gripper.open(self.poll)
                gripper = {"holding": result.holding, "position": result.position, "detail": result.detail}
            except Abort as exc:
                aborted = exc
                if not exc.lost and self.program_running():
                    self.control.stopL(deceleration)
            except (
                SafetyError
            ) as exc:  # the gripper failed (connection, fault, timeout): the segment is not done
                aborted = Abort(f"gripper: {exc.message}")
        reply: dict[str, Any] = {
            "completed": completed,
            "total": len(poses),
            "aborted": None if aborted is None else aborted.reason,
            "lost": bool(aborted is not None and aborted.lost),
            "gripper": gripper,
            **cycle_statistics(stamps[:completed], dt),
        }
        if aborted is None or not aborted.lost:
            reply["status"] = self.status()
        return reply

    def idle(self, quiet_for: float) -> bool:
        """Between requests: feed the watchdog, notice a lost connection; True: time to release the robot."""
        if self.receive is not None and quiet_for > self.args.release_after:
            return True
        if self.control is None:
            return False
        if not self.connected() or not self._fresh():
            raise Lost("the connection to the robot controller was lost")
        # Every idle pass (~20 ms): the controller stops the script after 1/watchdog_hz of silence, and a loaded
        # machine can hold this process off the CPU for tens of milliseconds.
        self.kick()
        return False

    def close(self) -> None:
        try:
            if self.control is not None and self.connected() and self.program_running():
                self.control.stopL(self.args.deceleration)
                self.control.stopScript()
        finally:
            # ur_rtde's disconnect() sleeps 500 ms after closing its socket ("until everything has disconnected"),
            # and releases the GIL: the two interfaces disconnect side by side, a release costs 0.5 s, not 1 s.
            closing = [
                threading.Thread(target=interface.disconnect, name=f"disconnect-{name}")
                for name, interface in (("control", self.control), ("receive", self.receive))
                if interface is not None
            ]
            for thread in closing:
                thread.start()
            for thread in closing:
                thread.join()
            if self.gripper is not None:
                self.gripper.disconnect()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.executor.rtde_driver", description=__doc__)
    parser.add_argument("--fd", type=int, required=True, help="the socket to the executor")
    parser.add_argument("--host", required=True)
    parser.add_argument("--frequency", type=float, default=125.0)
    parser.add_argument("--gripper", choices=("robotiq", "none"), default="none")
    parser.add_argument("--gripper-port", type=int, default=63352)
    parser.add_argument("--gripper-speed", type=float, default=0.5)
    parser.add_argument("--gripper-force", type=float, default=0.5)
    parser.add_argument("--gripper-timeout", type=float, default=5.0)
    parser.add_argument("--watchdog", type=float, default=10.0)
    parser.add_argument("--stale-after", type=float, default=0.1)
    parser.add_argument("--connect-timeout", type=float, default=20.0)
    parser.add_argument("--deceleration", type=float, default=4.0)
    parser.add_argument(
        "--release-after", type=float, default=30.0, help="idle seconds before releasing the robot"
    )
    parser.add_argument("--realtime-priority", type=int, default=80, help="SCHED_FIFO priority (0: normal)")
    parser.add_argument("--cpu", type=int, help="pin the process to this core")
    parser.add_argument("--log-level", default="info")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s executor/rtde-driver %(message)s"
    )
    scheduling = realtime(args.realtime_priority, args.cpu)  # before any thread starts
    sock = socket.socket(fileno=args.fd)
    send_lock = threading.Lock()

    def send(message: dict[str, Any]) -> None:
        with send_lock:
            sock.sendall((json.dumps(message) + "\n").encode())

    driver = Driver(args, send)
    driver.scheduling = scheduling
    requests: queue.Queue[dict[str, Any]] = queue.Queue()

    def read() -> None:
        """Requests go to the driver's thread; a stop is acted on here, at once."""
        for line in sock.makefile("rb"):
            try:
                message = json.loads(line)
            except ValueError:
                log.warning("ignored a line that is not JSON")
                continue
            if message.get("op") == "stop":
                driver.stop_requested.set()
            else:
                requests.put(message)
        driver.stop_requested.set()  # the executor is gone: stop whatever moves, then leave
        requests.put({"op": "close"})

    threading.Thread(target=read, name="rtde-driver-reader", daemon=True).start()
    handlers = {
        "connect": lambda r: driver.connect(),
        "prepare": driver.prepare,
        "status": lambda r: driver.status(),
    }
    handlers["execute"] = driver.execute
    last_request = time.monotonic()
    while True:
        try:
            request = requests.get(timeout=0.02)
        except queue.Empty:
            try:
                release = driver.idle(time.monotonic() - last_request)
            except Lost as exc:
                log.warning("%s", exc)
                _leave(send, str(exc))
            if release and requests.empty():
                # Idle long enough: give the robot back (the pendant, the home tool, another RTDE client may
                # need its inputs); the executor connects again on its next request. Nothing queued is lost:
                # a request that arrives now finds the process gone and is sent again to the new connection.
                log.info("idle for %.0f s: releasing the robot", args.release_after)
                driver.close()
                os._exit(RELEASED)
            continue
        last_request = time.monotonic()
        op, ident = request.get("op"), request.get("id")
        if op == "close":
            try:
                driver.close()
            finally:
                if ident is not None:
                    send({"id": ident, "result": {"closed": True}})
                os._exit(0)
        handler = handlers.get(op)  # type: ignore[arg-type]
        try:
            if handler is None:
                raise Refused(f"unknown request {op!r}")
            result = handler(request)
            send({"id": ident, "result": result})
            if op == "execute" and result.get("lost"):
                _leave(send, str(result["aborted"]))
        except Refused as exc:
            send({"id": ident, "error": str(exc), "kind": "safety"})
        except Lost as exc:
            send({"id": ident, "error": str(exc), "kind": "connection"})
            _leave(send, str(exc))
        except SafetyError as exc:  # the gripper refused or failed while preparing
            send({"id": ident, "error": exc.message, "kind": "safety"})
        except Abort as exc:  # a stop or a fault while preparing (gripper activation)
            send({"id": ident, "error": exc.reason, "kind": "connection" if exc.lost else "safety"})
            if exc.lost:
                _leave(send, exc.reason)
        except Exception as exc:  # a driver bug must still answer and end cleanly
            log.exception("request %s failed", op)
            send({"id": ident, "error": f"{type(exc).__name__}: {exc}", "kind": "internal"})
        # Idle time counts from the end of a request: a long segment is not idleness.
        last_request = time.monotonic()


def _leave(send: Any, reason: str) -> None:
    """Say why and end the process: its ur_rtde objects cannot be trusted after a lost connection."""
    try:
        send({"event": "lost", "reason": reason})
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(3)


if __name__ == "__main__":
    raise SystemExit(main())

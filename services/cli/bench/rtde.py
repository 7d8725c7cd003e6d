"""``ag bench rtde``: the 125 Hz servo loop of the RTDE driver under CPU load, against the fake UR controller.

    ag bench rtde [--load 2] [--seconds 30] [--priority 80] [--cpu N] [--json]

The executor's own driver process (``services.executor.rtde_driver``, started by ``RtdeBackend``'s
``DriverProcess`` exactly as the executor starts it) connects through the real ur_rtde library to the socket-level
fake controller (``services/cli/fake_ur``, ``ag fake-ur``, which stands in for the UR5e's controller, a computer of
its own: it runs at real-time priority here so that the load does not slow the "robot"), prepares the robot
(TCP, RTDE watchdog at 10 Hz) and streams one long path: the TCP swings 6 cm back and forth along the base's x on a
cosine profile (at most 3 cm/s), one servoL target per 8 ms period, for ``--seconds``. Meanwhile ``--load`` busy
processes keep every core working. Printed: the periods between consecutive servo targets as the driver sent them
(p50, p99, max, in ms), the late cycles (a period over 1.25 × 8 ms), the watchdog trips and protective stops the
controller recorded, and the scheduling the driver got (SCHED_FIFO, nice, or normal). The target on a 2-core machine
with ``--load 2``: p99 ≤ 10 ms, no watchdog trip, no protective stop. A benchmark: run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import time
from typing import Any

from services.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    add_config_args,
    load_config,
    print_result,
    provenance,
    run,
    tool_parser,
)
from services.cli.fake_ur import FakeUR
from services.executor.rtde_backend import DriverProcess
from shared import tasks
from shared.errors import SafetyError
from shared.settings.executor import ExecutorConfig

PERIOD_P99_TARGET_MS = 10.0
FAKE_PRIORITY = 70  # the stand-in controller: below the driver's loop, above the load


def _busy(stop: Any) -> None:
    """One core's worth of load."""
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


def _path(start: list[float], seconds: float, frequency: float) -> list[list[float]]:
    """Base-frame servo targets: the start pose, its x swinging 6 cm on a cosine (peak speed 3 cm/s)."""
    amplitude, period = 0.06, 2 * math.pi * 0.03 / 0.06  # A(1 - cos ωt)/2 peaks at Aω/2 = 3 cm/s
    count = int(seconds * frequency)
    targets = []
    for k in range(count):
        t = k / frequency
        offset = amplitude * (1 - math.cos(2 * math.pi * t / period)) / 2
        targets.append([start[0] + offset, *start[1:]])
    return targets


def measure(args: argparse.Namespace, executor: ExecutorConfig) -> dict[str, Any]:
    scene = tasks.load_task("sponge_stacking").reset(0)
    fake = FakeUR.start(joints=list(scene.robot_joints))
    stop = multiprocessing.Event()
    loaders = [multiprocessing.Process(target=_busy, args=(stop,), daemon=True) for _ in range(args.load)]
    driver: DriverProcess | None = None
    try:
        fake_scheduling = fake.raise_priority(FAKE_PRIORITY)
        rtde = executor.rtde.model_copy(
            update={"host": fake.host, "gripper": "none", "realtime_priority": args.priority, "cpu": args.cpu}
        )
        config = executor.model_copy(update={"rtde": rtde})
        driver = DriverProcess(config, "AG_TOKEN_SECRET")
        driver.request("connect", rtde.connect_timeout_s + 10.0)
        status = driver.request(
            "prepare",
            rtde.connect_timeout_s + 10.0,
            tcp_offset=list(rtde.tcp_offset),
            watchdog_hz=rtde.watchdog_hz,
            episode_start=True,
        )
        targets = _path(status["tcp"], args.seconds, rtde.frequency_hz)
        for loader in loaders:
            loader.start()
        time.sleep(0.5)  # the load is running before the first target goes out
        reply = driver.request(
            "execute",
            args.seconds * 3 + 30.0,
            poses=targets,
            dt=1.0 / rtde.frequency_hz,
            lookahead=rtde.servo_lookahead_s,
            gain=rtde.servo_gain,
            deceleration=config.stop_deceleration,
            check_poses=[targets[0], targets[len(targets) // 2]],
            start_tolerance=rtde.start_tolerance,
            settle_tolerance=rtde.settle_tolerance,
            settle_timeout_s=rtde.settle_timeout_s,
            gripper="none",
        )
        stop.set()
        records = fake.records()
        kinds = [r["kind"] for r in records]
        return {
            "period_p50_ms": reply["period_p50_ms"],
            "period_p99_ms": reply["period_p99_ms"],
            "period_max_ms": reply["period_max_ms"],
            "late_cycles": reply["late_cycles"],
            "watchdog_trips": kinds.count("watchdog"),
            "protective_stops": kinds.count("protective_stop"),
            "completed": reply["completed"],
            "targets": reply["total"],
            "aborted": reply["aborted"],
            "cycles": reply["cycles"],
            "load_processes": args.load,
            "seconds": args.seconds,
            "scheduling": (reply.get("status") or status).get("scheduling"),
            "controller_scheduling": fake_scheduling,
            "machine": f"{os.cpu_count()} cores",
        }
    finally:
        stop.set()
        for loader in loaders:
            loader.join(timeout=5)
        if driver is not None:
            driver.close()
        fake.close()


def main(argv: list[str], prog: str = "ag bench rtde") -> int:
    parser = tool_parser(prog, __doc__)
    add_config_args(parser)
    parser.add_argument("--load", type=int, default=2, help="busy processes loading the cores")
    parser.add_argument("--seconds", type=float, default=30.0, help="how long the path streams")
    parser.add_argument(
        "--priority", type=int, default=None, help="the driver's SCHED_FIFO priority (default: the config's)"
    )
    parser.add_argument("--cpu", type=int, default=None, help="pin the driver to this core")
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    args = parser.parse_args(argv)
    if args.load < 0 or not 1 <= args.seconds <= 600:
        parser.error("--load >= 0, --seconds 1..600")

    def body() -> int:
        executor = load_config(args)[0].executor
        if args.priority is None:
            args.priority = executor.rtde.realtime_priority
        try:
            result = measure(args, executor)
        except SafetyError as exc:
            raise SafetyError(f"the driver failed against the fake controller: {exc.message}") from None
        result.update(provenance("ag bench rtde", argv))
        print_result(result, args.json)
        met = (
            result["period_p99_ms"] <= PERIOD_P99_TARGET_MS
            and result["watchdog_trips"] == 0
            and result["protective_stops"] == 0
            and not result["aborted"]
        )
        return EXIT_OK if met else EXIT_FAILED

    return run(prog, body)

"""``ag fake-ur``: a socket-level fake UR5e e-series controller on a loopback address, to try a setup without a robot.

    ag fake-ur [--host 127.0.0.2] [--task T --seed S | --joints Q1,...,Q6] [--unlock-delay 5]
               [--tool-speed-limit 1.5] [--config FILE] [--set KEY=VALUE]

It listens on the controller's ports of one address (RTDE 30004, dashboard 29999, script 30003, the Robotiq URCap
63352) and speaks enough of each for the real ur_rtde library: the executor's ``rtde`` backend, ``ag home`` and
``ag bench rtde`` drive it exactly as they drive a UR5e. The robot is kinematic (the DH table, the IK nearest the
current joints); protective stops, the RTDE watchdog and the dashboard's unlock rules behave as PolyScope's do, and a
JSON-lines control port (30199) injects faults and reads what the client did (``{"op": "records"}``,
``{"op": "protective_stop"}``, ``{"op": "set", "gripper_object_at": 200}``: an object between the fingers).

The host defaults to ``[executor.rtde] host`` where that is a loopback address (all of 127.0.0.0/8 is loopback on
Linux, and ur_rtde takes no port arguments: one fake per address), else 127.0.0.2. ``--task``/``--seed`` start the
arm at that scene's start joints (an episode on the ``rtde`` backend begins only there; ``ag home`` moves it there
too). It runs until Ctrl+C (or SIGTERM); ``--until-stdin-closes`` (how the tests' ``FakeUR`` runs it) until its
standard input closes. Exit 1: the address's ports are taken.

Against it, in another terminal:

    ag home --task sponge_stacking --seed 0 --yes --set 'executor.rtde.host="127.0.0.2"'
    AG_API_TOKEN=$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))') ag up \\
        --set 'executor.backends=["sim", "dry-run", "rtde"]' --set 'executor.rtde.host="127.0.0.2"'

and an episode with ``"backend": "rtde"`` (the bearer token is required once the rtde backend is enabled).
"""

from __future__ import annotations

import argparse
import ipaddress
import signal
import sys
import threading
from types import FrameType

from services.cli.common import EXIT_FAILED, EXIT_OK, add_config_args, load_config, run, tool_parser
from services.cli.fake_ur.server import FakeController
from shared.errors import ConfigError

DEFAULT_HOST = "127.0.0.2"
DEFAULT_JOINTS = (1.5708, -1.9, 1.9, -1.57, -1.57, 0.0)


def _loopback(host: str | None) -> bool:
    try:
        return host is not None and ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _joints(args: argparse.Namespace) -> list[float]:
    if args.joints and args.task:
        raise ConfigError("give either --joints or --task/--seed, not both")
    if args.task:
        from shared import tasks  # only here: the fake otherwise starts without the task models

        return [float(q) for q in tasks.load_task(args.task).reset(args.seed).robot_joints]
    if not args.joints:
        return list(DEFAULT_JOINTS)
    try:
        joints = [float(v) for v in args.joints.split(",")]
    except ValueError:
        raise ConfigError(f"--joints: six comma-separated radians, not {args.joints!r}") from None
    if len(joints) != 6:
        raise ConfigError(f"--joints: six comma-separated radians, got {len(joints)}")
    return joints


def main(argv: list[str], prog: str = "ag fake-ur") -> int:
    parser = tool_parser(prog, __doc__)
    parser.add_argument(
        "--host", help=f"loopback address to listen on (default: see above, else {DEFAULT_HOST})"
    )
    parser.add_argument("--task", help="start the arm at this task's start joints (with --seed)")
    parser.add_argument("--seed", type=int, default=0, help="the reset seed of --task")
    parser.add_argument("--joints", default="", help="start joints, six comma-separated radians")
    parser.add_argument(
        "--unlock-delay", type=float, default=5.0, help="seconds before a protective stop can be unlocked"
    )
    parser.add_argument(
        "--tool-speed-limit", type=float, default=1.5, help="the safety limit on tool speed, m/s"
    )
    parser.add_argument(
        "--until-stdin-closes",
        action="store_true",
        help="run until standard input closes (a parent's handle)",
    )
    add_config_args(parser)
    args = parser.parse_args(argv)
    return run(prog, lambda: _serve(args))


def _serve(args: argparse.Namespace) -> int:
    host = args.host
    # Without --host: the config's robot, where that is a loopback address (the config is read only for this).
    if host is None:
        configured = load_config(args)[0].executor.rtde.host
        host = configured if _loopback(configured) else DEFAULT_HOST
    if not _loopback(host):
        raise ConfigError(
            f"--host must be a loopback address (127.x.y.z), not {host!r}: the fake is no robot"
        )
    fake = FakeController(host, _joints(args), args.unlock_delay, args.tool_speed_limit)
    try:
        fake.listen()
    except OSError as exc:
        # The first line is what FakeUR.start reads: it tries another address.
        print(f"busy {host}: {exc}", flush=True)
        return EXIT_FAILED
    fake.serve()
    print(f"ready {host}", flush=True)
    if not args.until_stdin_closes:
        print(
            f"fake UR5e controller on {host} (RTDE 30004, dashboard 29999, control port 30199); "
            f"point the executor at it with --set 'executor.rtde.host=\"{host}\"'; Ctrl+C stops it",
            file=sys.stderr,
            flush=True,
        )
    stop = threading.Event()
    if args.until_stdin_closes:
        threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)
    while not stop.wait(0.5):  # a timed wait: the signal handler runs between waits
        pass
    fake.stop()
    return EXIT_OK

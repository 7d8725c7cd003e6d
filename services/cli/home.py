"""``ag home --task T --seed S --yes``: the UR5e to a scene's start (moveJ, jaw open).

    ag home --task T --seed S [--speed 0.3] [--yes] [--config FILE] [--set KEY=VALUE]

The rtde backend begins an episode only with the arm at the scene's start joints (the twin plans from them), and
every seed has its own start. This is the operator's way to get there without the teach pendant: one moveJ at a
low joint speed from wherever the arm is, then the gripper opened (with ``gripper = "robotiq"``). It is not a twin-validated motion: the path between the current and the
start pose is not collision-checked, so run it only with the cell clear, watching the robot, hand on the e-stop.
``--yes`` says so; without it the tool prints the move and exits 2. It refuses (exit 1) while the robot is stopped by
safety (a person clears that on the pendant first) and never unlocks anything.
"""

from __future__ import annotations

import argparse
import math

import rtde_control
import rtde_receive

from services.cli.common import EXIT_OK, add_config_args, load_config, run, tool_parser
from services.executor.robotiq import RobotiqGripper
from shared import tasks
from shared.errors import AGError, ConfigError, SafetyError


def main(argv: list[str], prog: str = "ag home") -> int:
    parser = tool_parser(prog, __doc__)
    parser.add_argument("--task", required=True, help="the task whose start pose to reach")
    parser.add_argument(
        "--seed", type=int, required=True, help="the reset seed (every seed has its own start)"
    )
    parser.add_argument("--speed", type=float, default=0.3, help="joint speed, rad/s (at most 1.0)")
    parser.add_argument("--yes", action="store_true", help="the cell is clear and someone watches the robot")
    add_config_args(parser)
    args = parser.parse_args(argv)
    return run(prog, lambda: _home(args))


def _home(args: argparse.Namespace) -> int:
    config, _ = load_config(args)
    rtde = config.executor.rtde
    if not rtde.host:
        raise ConfigError("executor.rtde.host is not set: which robot?")
    if not 0 < args.speed <= 1.0:
        raise ConfigError("--speed must be in (0, 1] rad/s")
    target = [float(v) for v in tasks.load_task(args.task).reset(args.seed).robot_joints]
    shown = ", ".join(f"{math.degrees(v):.1f}" for v in target)
    print(f"move {rtde.host} with moveJ to the start of {args.task} seed {args.seed}: [{shown}] deg")
    if not args.yes:
        raise ConfigError("not moving: pass --yes once the cell is clear and someone watches the robot")
    try:
        receive = rtde_receive.RTDEReceiveInterface(rtde.host, rtde.frequency_hz)
    except RuntimeError as exc:  # ur_rtde raises RuntimeError for a controller it cannot reach
        raise AGError(f"cannot connect to the robot at {rtde.host}: {exc}") from None
    try:
        if receive.isProtectiveStopped() or receive.isEmergencyStopped() or receive.getRobotMode() != 7:
            raise SafetyError("the robot is stopped by safety or not running: clear it on the pendant first")
        try:
            control = rtde_control.RTDEControlInterface(rtde.host, rtde.frequency_hz)
        except RuntimeError as exc:
            if "in use" in str(exc).lower():
                raise AGError(
                    "another RTDE client holds the robot's inputs (the executor, during an episode: it "
                    f"lets go after executor.rtde.release_after_s = {rtde.release_after_s:.0f} s idle)"
                ) from None
            raise
        try:
            control.setTcp(list(rtde.tcp_offset))
            if not control.moveJ(target, args.speed, 0.5):
                raise AGError("the controller did not complete the move (stopped?)")
            reached = receive.getActualQ()
            worst = max(abs(a - b) for a, b in zip(reached, target, strict=True))
            if worst > rtde.start_joint_tolerance:
                raise AGError(f"the arm stopped {math.degrees(worst):.1f} deg from the start pose")
            if rtde.gripper == "robotiq":  # every episode starts with the jaw open
                gripper = RobotiqGripper(
                    rtde.host, rtde.gripper_port, speed=rtde.gripper_speed, force=rtde.gripper_force
                )
                try:
                    gripper.activate(control.kickWatchdog)
                    gripper.open(control.kickWatchdog)
                finally:
                    gripper.disconnect()
        finally:
            control.stopScript()
            control.disconnect()
    finally:
        receive.disconnect()
    print("at the start pose" + (", gripper open" if rtde.gripper == "robotiq" else ""))
    return EXIT_OK

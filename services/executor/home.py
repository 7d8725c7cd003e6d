"""``python -m services.executor.home --task T --seed S --yes``: the UR5e to a scene's start (moveJ, jaw open).

The rtde backend begins an episode only with the arm at the scene's start joints (the twin plans from them), and
every seed has its own start. This is the operator's way to get there without the teach pendant: one moveJ at a
low joint speed from wherever the arm is, then the gripper opened (with ``gripper = "robotiq"``). It is not a twin-validated motion: the path between the current and the
start pose is not collision-checked, so run it only with the cell clear, watching the robot, hand on the e-stop.
``--yes`` says so; without it the tool prints the move and exits. It refuses while the robot is stopped by safety
(a person clears that on the pendant first) and never unlocks anything.
"""

from __future__ import annotations

import argparse
import math
import sys

from services.config import load_project_config
from services.executor.robotiq import RobotiqGripper
from shared import tasks
from shared.errors import AGError, ConfigError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m services.executor.home", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--config", help="TOML config file (default: $AG_CONFIG, else configs/default.toml)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key"
    )
    parser.add_argument("--task", required=True)
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--speed", type=float, default=0.3, help="joint speed, rad/s (at most 1.0)")
    parser.add_argument("--yes", action="store_true", help="the cell is clear and someone watches the robot")
    args = parser.parse_args(argv)
    try:
        config, _ = load_project_config(args.config, args.set)
        rtde = config.executor.rtde
        if not rtde.host:
            raise ConfigError("executor.rtde.host is not set: which robot?")
        if not 0 < args.speed <= 1.0:
            raise ConfigError("--speed must be in (0, 1] rad/s")
        target = [float(v) for v in tasks.load_task(args.task).reset(args.seed).robot_joints]
    except AGError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    shown = ", ".join(f"{math.degrees(v):.1f}" for v in target)
    print(f"move {rtde.host} with moveJ to the start of {args.task} seed {args.seed}: [{shown}] deg")
    if not args.yes:
        print("not moving: pass --yes once the cell is clear and someone watches the robot", file=sys.stderr)
        return 1
    import rtde_control
    import rtde_receive

    receive = rtde_receive.RTDEReceiveInterface(rtde.host, rtde.frequency_hz)
    try:
        if receive.isProtectiveStopped() or receive.isEmergencyStopped() or receive.getRobotMode() != 7:
            print(
                "error: the robot is stopped by safety or not running: clear it on the pendant first",
                file=sys.stderr,
            )
            return 3
        try:
            control = rtde_control.RTDEControlInterface(rtde.host, rtde.frequency_hz)
        except RuntimeError as exc:
            if "in use" in str(exc).lower():
                print(
                    "error: another RTDE client holds the robot's inputs (the executor, during an episode: it "
                    f"lets go after executor.rtde.release_after_s = {rtde.release_after_s:.0f} s idle)",
                    file=sys.stderr,
                )
                return 4
            raise
        try:
            control.setTcp(list(rtde.tcp_offset))
            if not control.moveJ(target, args.speed, 0.5):
                print("error: the controller did not complete the move (stopped?)", file=sys.stderr)
                return 3
            reached = receive.getActualQ()
            worst = max(abs(a - b) for a, b in zip(reached, target, strict=True))
            if worst > rtde.start_joint_tolerance:
                print(
                    f"error: the arm stopped {math.degrees(worst):.1f} deg from the start pose",
                    file=sys.stderr,
                )
                return 3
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

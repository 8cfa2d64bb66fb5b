"""`python -m robot.preflight --robot-ip IP`: check a UR before anything moves: reachable, firmware, Remote Control,
robot and safety mode, model, free input registers, TCP and payload, camera; each problem with its fix.

Exit 0 when every check passes, 1 when one fails, 2 on bad input. Nothing is moved and no script is uploaded.
"""
from __future__ import annotations

import argparse
import sys

from robot.io.preflight import format_check, run_checks
from robot.errors import RobotError


def main(argv: list[str] | None = None) -> int:
    """Print one line per check; 0 when all pass, 1 when one fails, 2 on bad input."""
    from robot.arms.ur_models import add_robot_model_arg, resolve_robot_model

    p = argparse.ArgumentParser(prog="python -m robot.preflight", description=__doc__.splitlines()[0])
    p.add_argument("--robot-ip", required=True)
    add_robot_model_arg(p)
    p.add_argument("--robot-config", help="robot config YAML (tcp_offset, robot_model, upper_registers)")
    p.add_argument("--rtde-upper-registers", action="store_true", help="check input registers 24-47 instead")
    p.add_argument("--camera", help="camera source to read one frame from")
    p.add_argument("--camera-file", help="camera intrinsics to check the frame size against")
    args = p.parse_args(argv)
    from anyokp.cli_io import error_line

    try:
        from pathlib import Path

        from robot.backends.rtde import RTDEConfig
        from robot.io.cards import read_mapping

        cfg = read_mapping(Path(args.robot_config), "robot config") if args.robot_config else {}
        config = RTDEConfig.from_dict(cfg, robot_ip=args.robot_ip)
        model = config.apply_robot_model(resolve_robot_model(args.robot_model) if args.robot_model else None)
        checks = run_checks(args.robot_ip, model, args.rtde_upper_registers or config.upper_registers, args.camera,
                            args.camera_file, config.T_tool0_tcp,
                            report=lambda c: print(format_check(c), flush=True))
    except RobotError as e:
        print(error_line(e), file=sys.stderr)
        return 2
    failed = [c for c in checks if not c[1]]
    print(f"preflight: {len(checks) - len(failed)}/{len(checks)} checks passed" +
          ("" if not failed else f"; fix {', '.join(c[0] for c in failed)} first"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

"""`python -m robot.virtual_ur --host 127.0.0.1 --object drill`: serve a virtual UR controller until Ctrl-C/SIGTERM.

Prints one JSON line on stdout once every port listens (address, ports, camera URL, the files it wrote); exit 0 on
a clean stop, 2 on bad input.
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import tempfile
from pathlib import Path


class StopFlag:
    """Set from a signal handler: a plain flag, since a threading.Event's lock is not reentrant (a second signal
    arriving inside the first handler's Event.set deadlocked the process)."""

    def __init__(self) -> None:
        self._set = False

    def set(self) -> None:
        self._set = True

    def is_set(self) -> bool:
        return self._set


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    from robot.arms.ur_models import add_robot_model_arg
    from .faults import STANDING, TIMED

    p = argparse.ArgumentParser(prog="python -m robot.virtual_ur", description=__doc__.splitlines()[0])
    p.add_argument("--host", default="127.0.0.1", help="loopback address to serve on (127.0.0.X; ur_rtde skips its "
                   "remote-control check for 127.0.0.1 only)")
    add_robot_model_arg(p)
    p.add_argument("--object", default="drill", help="sim object on the table (as robot.pick's sim)")
    p.add_argument("--instances", type=int, default=3, help="instances of the object")
    p.add_argument("--seed", type=int, default=0, help="scene seed")
    p.add_argument("--distractors", type=int, default=0, help="other objects on the table")
    p.add_argument("--clutter", action="store_true", help="the instances stand in a row, touching")
    p.add_argument("--firmware", default="5.12", help="controller software: 5.x e-Series (500 Hz, default 5.12) or "
                   "3.x CB3 (125 Hz, e.g. 3.15)")
    p.add_argument("--fault", action="append", default=[], metavar="NAME[@MOVE]",
                   help=f"arm a fault: {', '.join(TIMED)} (fired 0.3 s into the MOVE-th motion, default 1st); "
                        f"{', '.join(STANDING)}")
    p.add_argument("--out", help="folder for the files it writes (default: a new temporary folder)")
    p.add_argument("--board", metavar="SPEC", help="a calibration board on the table instead of the objects, for "
                   "calib.handeye --backend rtde (e.g. charuco:9x7:0.025:0.018:DICT_5X5_100, the sim's default)")
    p.add_argument("--onboard", action="store_true", help="the object alone on the table, turned to show the arm's "
                   "first view its keypoints, for robot.onboard --backend rtde (as robot.onboard's sim lays it out)")
    p.add_argument("--card", action="store_true", help="also learn (cached) and write the object's card with its "
                   "prototypes, for robot.pick --card")
    p.add_argument("--backbone", default="effnet_lite0", help="AnyOKP backbone of the card's prototypes")
    p.add_argument("--unlock-delay", type=float, default=5.0, help="seconds after a protective stop before "
                   "`unlock protective stop` is accepted (5 on a real UR)")
    p.add_argument("--control-port", type=int, default=0, help="port of the control endpoint (0: any free)")
    p.add_argument("--camera-quality", default="lossless", metavar="Q",
                   help="the wrist camera's MJPEG: 'lossless' (default: the exact rendered pixels, as the sim backend "
                        "sees them; FFmpeg/OpenCV decode it, browsers do not) or a JPEG quality 1-100 (a browser can "
                        "watch it; a real IP camera's loss)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Serve until stopped; 0 on a clean stop, 2 on bad input."""
    args = build_parser().parse_args(argv)
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    logging.basicConfig(level=logging.WARNING, format="virtual_ur: %(message)s", stream=sys.stderr)
    from anyokp.cli_io import error_line
    from anyokp.errors import AnyOKPError
    from anyokp.mjpeg import parse_quality

    from robot.errors import RobotError
    from robot.arms.ur_models import resolve_robot_model
    from .controller import Firmware, Options, VirtualController, ready_line
    from .faults import Faults

    stop = StopFlag()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    vc = None
    try:
        if args.instances < 1:
            raise RobotError("--instances must be at least 1")
        if args.board and (args.onboard or args.card):
            raise RobotError("--board puts a calibration board on the table instead of the objects: leave out "
                             "--onboard and --card")
        if args.unlock_delay < 0:
            raise RobotError("--unlock-delay must not be negative")
        out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="virtual_ur_"))
        opts = Options(host=args.host, robot_model=resolve_robot_model(args.robot_model), object=args.object,
                       instances=args.instances, seed=args.seed, distractors=args.distractors, clutter=args.clutter,
                       firmware=Firmware.parse(args.firmware), faults=Faults.parse(args.fault), out=out,
                       card=args.card, backbone=args.backbone, unlock_delay_s=args.unlock_delay,
                       control_port=args.control_port, board=args.board,
                       onboard=args.onboard, jpeg_quality=parse_quality(args.camera_quality))
        vc = VirtualController(opts)
        print(ready_line(vc.ready_info()), flush=True)
        vc.run(stop)
    except (RobotError, AnyOKPError) as e:
        print(error_line(e), file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: {e.strerror or e}", file=sys.stderr)
        return 2
    finally:
        if vc is not None:
            vc.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

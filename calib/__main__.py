"""`python -m calib intrinsics|handeye ...`: the two calibration commands under one name."""
from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    """Dispatch to `calib.intrinsics` or `calib.handeye` (same arguments as `python -m calib.<command>`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("intrinsics", "handeye"):
        print("usage: python -m calib intrinsics|handeye [--help]", file=sys.stderr)
        return 2
    if argv[0] == "intrinsics":
        from .intrinsics import main as run
    else:
        from .handeye import main as run
    return run(argv[1:])


if __name__ == "__main__":
    sys.exit(main())

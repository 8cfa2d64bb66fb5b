"""How every command talks: human progress on stderr, its machine-readable result alone on stdout (`| jq .`),
the same result in `--json FILE` (written atomically), tqdm bars on stderr, and bad input as one line + exit 2.

Progress bars show when stderr is a terminal; `ANYOKP_PROGRESS=1` forces them on (e.g. in a log file), `=0` off.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from .errors import AnyOKPError
from .fileio import atomic_write_json, check_output_path

EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def log(message: str) -> None:
    """One line of human progress on stderr (drawn above any live progress bar)."""
    from tqdm import tqdm

    tqdm.write(str(message), file=sys.stderr)
    sys.stderr.flush()


def progress_enabled() -> bool:
    """Whether progress bars are drawn: `ANYOKP_PROGRESS` 1/0, else only when stderr is a terminal."""
    env = os.environ.get("ANYOKP_PROGRESS", "").strip().lower()
    if env in ("1", "true", "yes", "on"):
        return True
    if env in ("0", "false", "no", "off"):
        return False
    return bool(getattr(sys.stderr, "isatty", lambda: False)())


def progress(iterable: Iterable | None = None, total: int | None = None, desc: str | None = None,
             unit: str = "it", **kwargs: Any):
    """A tqdm bar on stderr for a loop a person waits through (a no-op bar when progress is off)."""
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, unit=unit, file=sys.stderr, disable=not progress_enabled(),
                dynamic_ncols=True, **kwargs)


def add_json_argument(parser: argparse.ArgumentParser, what: str = "the result") -> None:
    """`--json FILE`: also write the stdout result to FILE (atomically)."""
    parser.add_argument("--json", metavar="FILE", default=None,
                        help=f"also write {what} (the JSON printed on stdout) to FILE, atomically")


def check_json_argument(args: argparse.Namespace) -> None:
    """Refuse a `--json` path whose folder does not exist, before any work is done."""
    path = getattr(args, "json", None)
    if path:
        check_output_path(path)


def to_jsonable(obj: Any) -> Any:
    """numpy scalars and arrays, paths and tuples as plain JSON values (NaN/inf become null)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return obj


def emit_result(result: dict, json_path: str | os.PathLike | None = None) -> None:
    """Write the result to `json_path` (atomically) if given, then print it alone on stdout as one JSON line."""
    doc = to_jsonable(result)
    if json_path:
        atomic_write_json(json_path, doc)
    try:
        sys.stdout.write(json.dumps(doc) + "\n")
        sys.stdout.flush()
    except BrokenPipeError:  # the reader went away (`| head`): nothing more to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def error_line(e: BaseException) -> str:
    """The one stderr line for a user error: its first line only."""
    text = str(e).strip().splitlines()
    return f"error: {text[0] if text else type(e).__name__}"


def run_cli(body: Callable[[], int | None], user_errors: tuple[type[BaseException], ...] = (),
            on_interrupt: Callable[[], None] | None = None,
            cell_errors: tuple[type[BaseException], ...] = ()) -> int:
    """Run a command body: AnyOKPError, `user_errors` and OS errors on files (permission, a folder given for a
    file) are one line on stderr and exit 2; `cell_errors` (a robot that refuses or faults: no bad input) one line
    and exit 1; Ctrl-C calls `on_interrupt` and exits 130."""
    try:
        return int(body() or 0)
    except cell_errors as e:
        print(error_line(e), file=sys.stderr, flush=True)
        return EXIT_FAILED
    except (AnyOKPError, *user_errors) as e:
        print(error_line(e), file=sys.stderr, flush=True)
        return EXIT_BAD_INPUT
    except OSError as e:
        if isinstance(e, BrokenPipeError) or e.filename is None:
            raise
        print(f"error: cannot use '{e.filename}': {e.strerror or e}", file=sys.stderr, flush=True)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        if on_interrupt is not None:
            on_interrupt()
        print("error: interrupted", file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED

"""What eval's command-line tools share: typed argparse values, an output-file check and the error
boundary (one ``error:`` line, exit 2, no traceback; ``DEFEAT_DEBUG=1`` shows it).

The twin of ``defeat/cli.py`` for the package that imports nothing from ``defeat``
(docs/architecture.md); keep the two alike.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Callable

DEBUG_ENV = "DEFEAT_DEBUG"


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = _float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}")
    return value


def nonneg_float(text: str) -> float:
    """A finite number >= 0."""
    value = _float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}")
    return value


def check_out_file(path: str | Path, what: str) -> Path:
    """Refuse an output file that is a folder, or whose folder is a file or cannot be written
    (a probe file: permission bits do not bind root, and a read-only mount shows only on writing)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path} is a folder; give a file name")
    base = path.parent
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise ValueError(f"{what} {path}: {base} is a file, so the folder cannot be made there")
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-probe-", dir=base)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"{what} {path}: cannot write in {base} ({exc.strerror or exc})") from None
    return path


def guarded(run: Callable[[], int]) -> int:
    """``run()``, any exception turned into one ``error:`` line: exit 2 for bad input (ValueError,
    which EvalInputError is, and OSError), 1 for anything unforeseen; ``DEFEAT_DEBUG=1`` re-raises."""
    try:
        return run()
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the one place a tool's errors become messages
        if os.environ.get(DEBUG_ENV, "") not in ("", "0"):
            raise
        if isinstance(exc, (ValueError, OSError)):
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"error: unexpected {type(exc).__name__}: {exc}\n  (rerun with {DEBUG_ENV}=1 for the traceback)",
              file=sys.stderr)
        return 1

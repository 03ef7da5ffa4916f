"""What the command-line tools share: typed argparse values, output checks, whole-or-nothing writes
and one error boundary.

Every tool checks its arguments where argparse parses them (the types below) and its output
paths before any work, so a bad value costs nothing and is named with what is allowed. Outputs
are written into a temporary sibling and renamed into place: an interrupted or failed run leaves
the previous state, and no tool removes or overwrites anything it did not create. A user-facing
error is one ``error: ...`` line and exit 2, never a traceback (``DEFEAT_DEBUG=1`` shows it).

``defeat``, ``slam`` and ``eval`` all use this module; it imports nothing of theirs (the standard
library only), so ``eval`` can stay apart from the packages whose outputs it scores.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterable, Iterator

DEBUG_ENV = "DEFEAT_DEBUG"


class UsageError(ValueError):
    """A bad argument, config value or output path, found before any work."""


# -- argparse types -------------------------------------------------------------------------------
def _parse(text: str, kind: type, what: str) -> int | float:
    try:
        value = kind(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite {what}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1 (counts: frames, steps, batch sizes)."""
    value = _parse(text, int, "an integer")
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return int(value)


def nonneg_int(text: str) -> int:
    """An integer >= 0 (seeds)."""
    value = _parse(text, int, "an integer")
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}")
    return int(value)


def finite_float(text: str) -> float:
    """Any finite number (offsets)."""
    return float(_parse(text, float, "number"))


def nonneg_float(text: str) -> float:
    """A finite number >= 0 (tolerances, offsets that cannot be negative)."""
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0 (scales, thresholds)."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}")
    return value


def size_hw(text: str) -> tuple[int, int]:
    """``HxW`` with both sides >= 1, e.g. ``192x640``."""
    try:
        h, w = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 192x640 (HxW), got {text!r}") from None
    if h < 1 or w < 1:
        raise argparse.ArgumentTypeError(f"size needs a height and width >= 1, got {text!r}")
    return h, w


def existing_file(text: str) -> Path:
    """A path that is an existing file."""
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text!r} is a folder, not a file" if path.is_dir()
                                         else f"file not found: {text!r}")
    return path


def existing_dir(text: str) -> Path:
    """A path that is an existing folder."""
    path = Path(text)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a file, not a folder" if path.exists()
                                         else f"folder not found: {text!r}")
    return path


# -- output checks --------------------------------------------------------------------------------
def check_writable_dir(path: str | Path, what: str = "--out") -> Path:
    """Refuse ``path`` unless it is a folder, or can be made one, in which a file can be written, and
    beside which the temporary sibling of :func:`staged_dir` can be made.

    Why a probe file: permission bits do not bind root, and a read-only mount shows only on writing.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{what} {path} is a file, not a folder")
    base = path
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise UsageError(f"{what} {path}: {base} is a file, so the folder cannot be made there")
    for where in dict.fromkeys([base, path.absolute().parent if base == path else base]):
        _probe(where, f"{what} {path}")
    return path


def _probe(folder: Path, what: str) -> None:
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-probe-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise UsageError(f"{what}: cannot write in {folder} ({exc.strerror or exc})") from None


def check_out_file(path: str | Path, what: str = "--out") -> Path:
    """Refuse an output file path that is a folder or whose folder cannot be written."""
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{what} {path} is a folder; give a file name")
    check_writable_dir(path.parent if str(path.parent) else Path("."), what)
    return path


def foreign_entries(folder: Path, marker: str, own: Iterable[str], generator: str | None = None) -> list[str]:
    """What in ``folder`` is not an earlier output of a tool: [] for a missing or empty folder, or one
    whose ``marker`` file exists (naming ``generator`` when given) and which holds only ``own`` names;
    otherwise the entries that would be lost (all of them when the marker is missing)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    entries = sorted(p.name for p in folder.iterdir())
    if not entries:
        return []
    if marker not in entries or (generator is not None and _generator(folder / marker) != generator):
        return entries
    allowed = set(own) | {marker}
    return [e for e in entries if e not in allowed]


def _generator(path: Path) -> str | None:
    try:
        return json.loads(path.read_text()).get("generator")
    except (OSError, ValueError, AttributeError):
        return None


def refuse_foreign(folder: Path, foreign: list[str], tool: str, what: str = "--out") -> None:
    """UsageError naming the entries of ``folder`` a replacement would lose."""
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise UsageError(f"{what} {folder} holds files that are not an earlier {tool} output ({shown}); "
                         f"{tool} replaces only its own outputs: choose an empty or new folder")


# -- whole-or-nothing writes ----------------------------------------------------------------------
def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` through a temporary sibling and a rename: a kill never leaves half a file."""
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def atomic_write(path: str | Path, write: Callable[[Path], object]) -> Path:
    """``write(tmp)`` a temporary sibling of ``path``, then rename it into place."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


@contextmanager
def staged_dir(out: str | Path) -> Iterator[Path]:
    """A fresh temporary folder beside ``out`` (same file system, so renames are atomic), removed
    afterwards unless the caller moved it into place with :func:`replace_dir`."""
    out = Path(out).absolute()  # "." has no name to make a sibling of
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        yield tmp
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def replace_dir(staged: Path, out: Path, foreign: Callable[[], list[str]], tool: str) -> None:
    """Rename ``staged`` to ``out``. An ``out`` already there goes only if ``foreign()`` finds nothing
    in it that the tool did not make (checked again here: the folder may have changed during the run)."""
    out = Path(out).absolute()
    if out.exists():
        refuse_foreign(out, foreign(), tool)
        old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
        os.replace(out, old)
        os.replace(staged, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(staged, out)


def publish_files(staged: Path, out: Path) -> list[Path]:
    """Move every file of ``staged`` into ``out`` (created), one atomic rename each; other files of
    ``out`` stay as they are. Returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    done = []
    for src in sorted(staged.iterdir()):
        dst = out / src.name
        if dst.is_dir():
            raise UsageError(f"{dst} is a folder; cannot put the output file {src.name} there")
        os.replace(src, dst)
        done.append(dst)
    return done


# -- the error boundary ---------------------------------------------------------------------------
def guarded(run: Callable[[], int]) -> int:
    """``run()``, with any exception turned into one ``error:`` line on stderr: exit 2 for bad input
    (ValueError, OSError, the project's Dataset/Checkpoint errors), 1 for anything unforeseen.
    With ``DEFEAT_DEBUG=1`` the exception propagates with its traceback."""
    try:
        return run()
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the one place a tool's errors become messages
        if os.environ.get(DEBUG_ENV, "") not in ("", "0"):
            raise
        return report(exc)


def report(exc: BaseException) -> int:
    """Print ``exc`` as a user-facing error; returns the exit code (2: bad input, 1: unforeseen)."""
    if _is_user_error(exc):
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"error: unexpected {type(exc).__name__}: {exc}\n  (rerun with {DEBUG_ENV}=1 for the traceback)",
          file=sys.stderr)
    return 1


def _is_user_error(exc: BaseException) -> bool:
    # Dataset/Checkpoint/Config errors are RuntimeError or ValueError subclasses; matched by name so
    # this module needs no imports from the packages whose errors it reports.
    if isinstance(exc, (ValueError, OSError)):
        return True
    names = {c.__name__ for c in type(exc).__mro__}
    return bool(names & {"DatasetError", "CheckpointError", "ConfigError", "YAMLError", "EvalInputError"})

"""Reading and writing trajectory files: KITTI, TUM and EuRoC.

All readers return poses as `(N, 4, 4)` float64 `T_world_cam` matrices.

- KITTI: one pose a row, the top 3x4 of the matrix row-major (12 numbers), or 13
  numbers where the first is the frame index (the kitti-odom-eval convention for
  estimates that skip frames).
- TUM: `timestamp tx ty tz qx qy qz qw`, `#` comments allowed.
- EuRoC ground truth csv: `timestamp[ns], px, py, pz, qw, qx, qy, qz, ...`.

Every reader refuses what is not a trajectory, naming the file and line: non-finite values;
rotations that are not rotations (KITTI matrices orthonormal and with determinant +1 within
`ROTATION_TOL`, TUM / EuRoC quaternions of unit norm within `QUATERNION_TOL`); timestamps (or
KITTI frame indices) that repeat or go back. Repeated timestamps are accepted on request
(`allow_duplicate_stamps`, as evo does: each row is matched on its own); going back never is.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import EvalInputError

ROTATION_TOL = 1e-3    # max |R^T R - I| entry and |det R - 1|; KITTI files are orthonormal to ~1e-7
QUATERNION_TOL = 1e-2  # | ||q|| - 1 |; files round to ~1e-4; a column mix-up is far off


def _read_rows(path: str | Path, delimiter: str | None, allowed: tuple[int, ...] | None,
               min_cols: int | None = None, what: str = "") -> tuple[np.ndarray, list[int]]:
    """Parse a numeric text table, skipping blank and `#` lines.

    Returns the `(R, C)` float64 table and the 1-based file line of each row, so
    later checks can name the line at fault.
    """
    path = Path(path)
    if not path.is_file():
        raise EvalInputError(path, "trajectory file not found", "check the path")
    rows: list[list[float]] = []
    lines: list[int] = []
    try:
        text_lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise EvalInputError(path, "not a text file (undecodable bytes)", what) from None
    for lineno, line in enumerate(text_lines, start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = [p for p in text.split(delimiter)] if delimiter else text.split()
        parts = [p.strip() for p in parts]
        n = len(parts)
        if allowed is not None and n not in allowed:
            raise EvalInputError(
                path, f"line {lineno} has {n} columns, expected {' or '.join(map(str, allowed))}",
                what)
        if min_cols is not None and n < min_cols:
            raise EvalInputError(path, f"line {lineno} has {n} columns, expected at least {min_cols}",
                                 what)
        if rows and n != len(rows[0]):
            raise EvalInputError(
                path, f"line {lineno} has {n} columns but line {lines[0]} has {len(rows[0])}", what)
        try:
            row = [float(p) for p in parts]
        except ValueError:
            raise EvalInputError(path, f"line {lineno} holds a value that is not a number: {text[:80]!r}",
                                 what) from None
        rows.append(row)
        lines.append(lineno)
    if not rows:
        raise EvalInputError(path, "no poses in file", what)
    table = np.asarray(rows, dtype=np.float64)
    finite = np.isfinite(table).all(axis=1)
    if not finite.all():
        raise EvalInputError(path, f"line {lines[int(np.argmin(finite))]} holds a NaN or infinite value", what)
    return table, lines


def _poses_from_quat(xyz: np.ndarray, quat_xyzw: np.ndarray, lines: list[int] | None = None) -> np.ndarray:
    """`(N, 3)` positions and `(N, 4)` quaternions (x, y, z, w; of unit norm within `QUATERNION_TOL`,
    normalised here) -> `(N, 4, 4)`."""
    norms = np.linalg.norm(quat_xyzw, axis=1, keepdims=True)
    off = np.abs(norms[:, 0] - 1.0) > QUATERNION_TOL
    if np.any(off):
        bad = int(np.argmax(off))
        where = f"line {lines[bad]}" if lines else f"pose {bad}"
        what = "a zero quaternion" if norms[bad, 0] < 1e-12 else f"a quaternion of norm {norms[bad, 0]:.6g}"
        raise ValueError(f"{where} has {what}, not a rotation (unit norm within {QUATERNION_TOL}: "
                         "are the columns in the right order?)")
    q = quat_xyzw / norms
    poses = np.tile(np.eye(4), (len(xyz), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(q).as_matrix()
    poses[:, :3, 3] = xyz
    return poses


def check_rotations(path: str | Path, poses: np.ndarray, lines: list[int], hint: str) -> None:
    """Refuse a pose whose 3x3 block is not a rotation: orthonormal and det +1 within `ROTATION_TOL`
    (a shear, a scaled matrix or a reflection would otherwise be scored as a rotation)."""
    R = poses[:, :3, :3]
    orth = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = (orth > ROTATION_TOL) | (np.abs(det - 1.0) > ROTATION_TOL)
    if np.any(bad):
        i = int(np.argmax(bad))
        kind = "a reflection (determinant " if det[i] < 0 else "not a rotation (determinant "
        raise EvalInputError(path, f"line {lines[i]}: the 3x3 block is {kind}{det[i]:.6g}, max |R^T R - I| "
                             f"{orth[i]:.3g}; tolerance {ROTATION_TOL})", hint)


def check_stamps(path: str | Path, stamps: np.ndarray, lines: list[int], allow_duplicates: bool = False) -> None:
    """Refuse timestamps that go back, or repeat unless ``allow_duplicates``: association would pair
    either with an arbitrary pose."""
    steps = np.diff(stamps)
    bad = steps < 0 if allow_duplicates else steps <= 0
    if np.any(bad):
        i = int(np.argmax(bad)) + 1
        what = "repeats" if steps[i - 1] == 0 else "goes back from"
        raise EvalInputError(path, f"line {lines[i]}: timestamp {float(stamps[i])!r} {what} {float(stamps[i - 1])!r} "
                             f"(line {lines[i - 1]})",
                             "timestamps must increase strictly" + ("" if allow_duplicates else
                                                                    " (--allow-duplicate-stamps keeps repeats)"))


def _check_poses(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4), got {poses.shape}")
    return poses


KITTI_HINT = "KITTI rows are the 3x4 T_world_cam row-major (12 numbers), optionally after a frame index (13)"
TUM_HINT = "TUM rows are 'timestamp tx ty tz qx qy qz qw' separated by spaces"
EUROC_HINT = "EuRoC ground truth rows are 'timestamp_ns,px,py,pz,qw,qx,qy,qz,...'"


def read_kitti(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a KITTI pose file.

    Returns poses `(N, 4, 4)` and the frame indices `(N,)` int64 when the rows
    carry them (13 columns), else None.
    """
    table, lines = _read_rows(path, None, (12, 13), what=KITTI_HINT)
    frame_ids = None
    if table.shape[1] == 13:
        ids = table[:, 0]
        if np.any(ids != np.round(ids)) or np.any(ids < 0):
            bad = int(np.argmax((ids != np.round(ids)) | (ids < 0)))
            raise EvalInputError(path, f"line {lines[bad]}: frame index {ids[bad]} is not a "
                                 "non-negative integer", KITTI_HINT)
        frame_ids = ids.astype(np.int64)
        steps = np.diff(frame_ids)
        if np.any(steps <= 0):
            bad = int(np.argmax(steps <= 0)) + 1
            raise EvalInputError(path, f"line {lines[bad]}: frame index {frame_ids[bad]} does not "
                                 "increase", "frame indices must be strictly increasing")
        table = table[:, 1:]
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    poses[:, :3, :] = table.reshape(-1, 3, 4)
    check_rotations(path, poses, lines, KITTI_HINT)
    return poses, frame_ids


def write_kitti(path: str | Path, poses: np.ndarray, frame_ids: np.ndarray | None = None) -> None:
    """Write `(N, 4, 4)` poses as KITTI rows (with a leading frame index when given)."""
    poses = _check_poses(poses)
    flat = poses[:, :3, :].reshape(len(poses), 12)
    if frame_ids is not None:
        frame_ids = np.asarray(frame_ids)
        if frame_ids.shape != (len(poses),):
            raise ValueError(f"frame_ids must be ({len(poses)},), got {frame_ids.shape}")
        lines = [f"{int(i)} " + " ".join(f"{v:.12e}" for v in row) for i, row in zip(frame_ids, flat)]
        Path(path).write_text("\n".join(lines) + "\n")
    else:
        np.savetxt(path, flat, fmt="%.12e")


def read_tum(path: str | Path, allow_duplicate_stamps: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: stamps `(N,)` seconds and poses `(N, 4, 4)`."""
    table, lines = _read_rows(path, None, (8,), what=TUM_HINT)
    try:
        poses = _poses_from_quat(table[:, 1:4], table[:, 4:8], lines)
    except ValueError as err:
        raise EvalInputError(path, str(err), TUM_HINT) from None
    check_stamps(path, table[:, 0], lines, allow_duplicate_stamps)
    return table[:, 0].copy(), poses


def write_tum(path: str | Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """Write stamps `(N,)` and poses `(N, 4, 4)` as TUM rows."""
    poses = _check_poses(poses)
    stamps = np.asarray(stamps, dtype=np.float64)
    if stamps.shape != (len(poses),):
        raise ValueError(f"stamps must be ({len(poses)},), got {stamps.shape}")
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    table = np.column_stack([stamps, poses[:, :3, 3], quat])
    np.savetxt(path, table, fmt=["%.9f"] + ["%.12e"] * 7)


def read_euroc(path: str | Path, allow_duplicate_stamps: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Read an EuRoC ground-truth csv: stamps `(N,)` in seconds and poses `(N, 4, 4)`."""
    table, lines = _read_rows(path, ",", None, min_cols=8, what=EUROC_HINT)
    quat_wxyz = table[:, 4:8]
    try:
        poses = _poses_from_quat(table[:, 1:4], np.roll(quat_wxyz, -1, axis=1), lines)
    except ValueError as err:
        raise EvalInputError(path, str(err), EUROC_HINT) from None
    check_stamps(path, table[:, 0], lines, allow_duplicate_stamps)
    return table[:, 0] / 1e9, poses

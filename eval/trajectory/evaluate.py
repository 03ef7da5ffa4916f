"""One call from trajectories (arrays or files) to the metrics dictionary."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import EvalInputError
from .align import Sim3, align_poses
from .associate import associate
from .drift import kitti_drift
from .io import read_euroc, read_kitti, read_tum
from .metrics import ate_errors, rpe_errors, stats

METRIC_KEYS = ("ate_rmse", "ate_mean", "ate_median", "ate_max", "rpe_trans_rmse", "rpe_rot_deg_rmse",
               "kitti_t_err_pct", "kitti_r_err_deg_per_100m", "scale", "n_poses")
FORMATS = ("auto", "kitti", "tum", "euroc")


@dataclass
class TrajectoryResult:
    """Metrics plus what a plot needs: the matched ground truth `(M, 4, 4)`,
    the aligned estimate `(M, 4, 4)` and the per-pose ATE `(M,)`."""

    metrics: dict
    gt: np.ndarray
    est_aligned: np.ndarray
    ate: np.ndarray
    alignment: Sim3


def _as_poses(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be (N, 4, 4) poses, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = int(np.argmax(~np.isfinite(a).all(axis=(1, 2))))
        raise ValueError(f"{name} pose {bad} is not finite")
    return a


def evaluate_detailed(gt: np.ndarray, est: np.ndarray, align: str = "sim3", delta: float = 1,
                      delta_unit: str = "frames", frame_ids: np.ndarray | None = None) -> TrajectoryResult:
    """Score `est` (M, 4, 4) against `gt` (N, 4, 4).

    Without `frame_ids`, M must equal N and pose k of each belongs together.
    With `frame_ids` (M,), est[k] is the estimate of gt[frame_ids[k]]; frames
    with no estimate are left out of every metric (KITTI drift skips the
    sub-sequences that start or end on one).
    """
    gt = _as_poses(gt, "ground truth")
    est = _as_poses(est, "estimate")
    if frame_ids is None:
        if len(gt) != len(est):
            raise ValueError(f"ground truth has {len(gt)} poses but the estimate has {len(est)}; "
                             "pass frame_ids to say which frames the estimate covers")
        frame_ids = np.arange(len(gt))
    frame_ids = np.asarray(frame_ids, dtype=np.int64)
    if frame_ids.shape != (len(est),):
        raise ValueError(f"frame_ids must be ({len(est)},), got {frame_ids.shape}")
    if np.any(frame_ids < 0) or np.any(frame_ids >= len(gt)) or np.any(np.diff(frame_ids) <= 0):
        raise ValueError(f"frame_ids must increase strictly within 0..{len(gt) - 1}")
    if len(est) < 3 and align != "none":
        raise ValueError(f"alignment {align!r} needs at least 3 poses, got {len(est)}")

    gt_m = gt[frame_ids]
    est_a, sim = align_poses(gt_m, est, align)
    ate = ate_errors(gt_m, est_a)
    a = stats(ate)
    rpe_t, rpe_r = rpe_errors(gt_m, est_a, delta, delta_unit)
    # Drift runs over the whole ground truth, with the estimate placed at its frames.
    full = np.tile(np.eye(4), (len(gt), 1, 1))
    full[frame_ids] = est_a
    valid = np.zeros(len(gt), bool)
    valid[frame_ids] = True
    t_err, r_err = kitti_drift(gt, full, valid)
    metrics = dict(ate_rmse=a["rmse"], ate_mean=a["mean"], ate_median=a["median"], ate_max=a["max"],
                   rpe_trans_rmse=stats(rpe_t)["rmse"], rpe_rot_deg_rmse=stats(rpe_r)["rmse"],
                   kitti_t_err_pct=t_err, kitti_r_err_deg_per_100m=r_err,
                   scale=float(sim.scale), n_poses=int(len(est)))
    return TrajectoryResult(metrics, gt_m, est_a, ate, sim)


def evaluate(gt: np.ndarray, est: np.ndarray, align: str = "sim3", delta: float = 1,
             delta_unit: str = "frames", frame_ids: np.ndarray | None = None) -> dict:
    """Metrics dict (keys `METRIC_KEYS`, plain floats or None) of `est` (M, 4, 4) against `gt` (N, 4, 4).

    align: "none" | "se3" | "sim3" | "scale". delta / delta_unit ("frames" | "m"): RPE step.
    """
    return evaluate_detailed(gt, est, align, delta, delta_unit, frame_ids).metrics


def detect_format(path: str | Path) -> str:
    """"euroc" for .csv, else "tum" (8 columns) or "kitti" (12 or 13), from the first data line."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        return "euroc"
    if not path.is_file():
        raise EvalInputError(path, "trajectory file not found", "check the path")
    try:
        with open(path, encoding="utf-8") as fh:
            for lineno, line in enumerate(fh, start=1):
                if line.strip() and not line.lstrip().startswith("#"):
                    n = len(line.split())
                    if n == 8:
                        return "tum"
                    if n in (12, 13):
                        return "kitti"
                    raise EvalInputError(path, f"line {lineno} has {n} columns, expected 8 (TUM) or 12/13 "
                                         "(KITTI)", "pass --format to say which format it is")
    except UnicodeDecodeError:
        raise EvalInputError(path, "not a text file (undecodable bytes)") from None
    raise EvalInputError(path, "no poses in file")


def load_pair(gt_path: str | Path, est_path: str | Path, fmt: str = "auto", max_diff: float = 0.01,
              allow_duplicate_stamps: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read ground truth and estimate files into `(gt, est, frame_ids)` for `evaluate`.

    KITTI: the full ground truth, the estimate and its frame indices (None when
    the file has none, in which case the lengths must agree). TUM / EuRoC (the
    EuRoC ground truth is csv, the estimate TUM or csv): associated by
    timestamp, both cut to the matched pairs, frame_ids None. Repeated timestamps are refused
    unless ``allow_duplicate_stamps`` (eval.trajectory.io).
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")
    gt_fmt = detect_format(gt_path) if fmt == "auto" else fmt
    if gt_fmt == "kitti":
        gt, gt_ids = read_kitti(gt_path)
        est, est_ids = read_kitti(est_path)
        if est_ids is None:
            if len(gt) != len(est):
                raise EvalInputError(
                    est_path, f"{len(est)} poses, but the ground truth {gt_path} has {len(gt)}",
                    "KITTI rows carry no timestamps, so both files need one row per frame; or write the "
                    "estimate with a leading frame index (13 columns) to leave frames out")
            return gt, est, None
        gt_ids = np.arange(len(gt)) if gt_ids is None else gt_ids
        pos = np.searchsorted(gt_ids, est_ids)
        missing = (pos >= len(gt_ids)) | (gt_ids[np.minimum(pos, len(gt_ids) - 1)] != est_ids)
        if np.any(missing):
            raise EvalInputError(est_path, f"frame {est_ids[np.argmax(missing)]} has no ground truth "
                                 f"in {gt_path} ({len(gt)} frames)")
        return gt, est, pos
    dup = allow_duplicate_stamps
    gt_stamps, gt = read_euroc(gt_path, dup) if gt_fmt == "euroc" else read_tum(gt_path, dup)
    est_stamps, est = read_euroc(est_path, dup) if Path(est_path).suffix.lower() == ".csv" else read_tum(est_path, dup)
    try:
        i_gt, i_est = associate(gt_stamps, est_stamps, max_diff)
    except EvalInputError as err:
        raise EvalInputError(est_path, f"{err.problem} ({gt_path})", err.hint) from None
    return gt[i_gt], est[i_est], None


def evaluate_files(gt_path: str | Path, est_path: str | Path, fmt: str = "auto", align: str = "sim3",
                   delta: float = 1, delta_unit: str = "frames", max_diff: float = 0.01,
                   allow_duplicate_stamps: bool = False) -> TrajectoryResult:
    """Read, associate and score two trajectory files."""
    gt, est, ids = load_pair(gt_path, est_path, fmt, max_diff, allow_duplicate_stamps)
    return evaluate_detailed(gt, est, align, delta, delta_unit, ids)

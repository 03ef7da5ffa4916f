"""Trajectory figures (matplotlib, Agg backend): top view and error along the path."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def _top_axes(positions: np.ndarray) -> tuple[int, int]:
    # The ground plane is the pair of axes the ground truth spreads over most
    # (x-z for KITTI's camera frame, x-y for TUM / EuRoC worlds).
    spread = np.ptp(positions, axis=0)
    a, b = sorted(np.argsort(spread)[-2:])
    return int(a), int(b)


def plot_trajectories(gt: np.ndarray, est: np.ndarray, path: str | Path, title: str = "",
                      errors: np.ndarray | None = None) -> Path:
    """Save a PNG: top view of `gt` vs `est` (both (N, 4, 4), est already aligned)
    and, beside it, the position error along the ground-truth path.

    `errors` (N,) defaults to ||p_est - p_gt||.
    """
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    gt = np.asarray(gt, dtype=np.float64)
    est = np.asarray(est, dtype=np.float64)
    if gt.shape != est.shape or gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise ValueError(f"gt and est must both be (N, 4, 4), got {gt.shape} and {est.shape}")
    pg, pe = gt[:, :3, 3], est[:, :3, 3]
    err = np.linalg.norm(pe - pg, axis=1) if errors is None else np.asarray(errors)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pg, axis=0), axis=1))])
    a, b = _top_axes(pg)
    names = "xyz"

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 5))
    ax0.plot(pg[:, a], pg[:, b], "k-", lw=1.5, label="ground truth")
    ax0.plot(pe[:, a], pe[:, b], "-", color="tab:blue", lw=1.0, label="estimate")
    ax0.plot(pg[0, a], pg[0, b], "ko", ms=5, label="start")
    ax0.set_xlabel(f"{names[a]} [m]")
    ax0.set_ylabel(f"{names[b]} [m]")
    ax0.set_aspect("equal", adjustable="datalim")
    ax0.legend(loc="best")
    ax0.set_title("top view")
    ax1.plot(along, err, color="tab:red", lw=1.0)
    ax1.set_xlabel("distance along ground truth [m]")
    ax1.set_ylabel("position error [m]")
    ax1.set_title(f"ATE along the path (RMSE {np.sqrt(np.mean(err ** 2)):.3f} m)")
    ax1.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # through a temporary sibling and a rename: an interrupted save leaves no half-written picture
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=120, format=path.suffix.lstrip(".").lower() or "png")
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path

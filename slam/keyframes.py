"""Keyframe selection: when the current frame should become the new reference."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class KeyframeCriteria:
    """Thresholds; a new keyframe is made when any one is crossed.

    Attributes:
        max_parallax_px: median image motion of the inlier matches since the keyframe.
        min_inlier_ratio: inliers over the keyframe's usable keypoints (the overlap left).
        min_inliers: fewer inliers than this -> renew while tracking still works.
        max_distance_ratio: translation since the keyframe over the median scene depth.
        max_frames: at most this many frames between keyframes.
    """

    max_parallax_px: float = 80.0
    min_inlier_ratio: float = 0.1
    min_inliers: int = 35
    max_distance_ratio: float = 0.25
    max_frames: int = 20


def median_parallax(kp_ref: np.ndarray, kp_cur: np.ndarray) -> float:
    """Median pixel displacement of (N, 2) matched keypoints (0 for no matches)."""
    if len(kp_ref) == 0:
        return 0.0
    return float(np.median(np.linalg.norm(np.asarray(kp_cur, np.float64) - kp_ref, axis=1)))


def need_keyframe(c: KeyframeCriteria, n_inliers: int, n_ref_usable: int, parallax_px: float,
                  translation: float, median_depth: float, frames_since: int) -> tuple[bool, str]:
    """Decide whether the tracked frame becomes a keyframe.

    Returns:
        (decision, reason) with the first criterion that fired ("" when none).
    """
    if parallax_px > c.max_parallax_px:
        return True, f"parallax {parallax_px:.1f}px"
    if n_inliers < c.min_inliers:
        return True, f"inliers {n_inliers}"
    if n_ref_usable > 0 and n_inliers / n_ref_usable < c.min_inlier_ratio:
        return True, f"inlier ratio {n_inliers / n_ref_usable:.2f}"
    if median_depth > 0 and np.isfinite(median_depth) and translation / median_depth > c.max_distance_ratio:
        return True, f"distance {translation / median_depth:.2f} x depth"
    if frames_since >= c.max_frames:
        return True, f"{frames_since} frames"
    return False, ""

"""Keyframe selection: when the current frame should become the new reference."""
from __future__ import annotations

import numpy as np

from ..schema import KeyframeCriteria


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

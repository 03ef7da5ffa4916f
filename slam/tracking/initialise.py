"""Monocular initialisation: the first baseline from the essential matrix, once the parallax allows.

A front end without depth starts with a keyframe that has none. Each following frame is matched to it;
when the median image motion reaches ``init_min_parallax_px``, the essential matrix gives the relative
pose, its translation is given length ``scale`` (1 unit, or the step the prior had on
re-initialisation), and the inliers triangulate the keyframe's first depths.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from ..frontend.matching import match
from ..geometry_est import inv_pose, scaled_pose
from ..types import FrameFeatures, Keyframe
from .depth import triangulated_depth
from .estimate import PoseEstimator
from .keyframes import median_parallax


class Initialisation(NamedTuple):
    T: np.ndarray        # (4, 4) T_cur_ref at the given scale
    depth: np.ndarray    # (len(ref.feats),) float32 keypoint depths of the reference (NaN where unknown)


def try_initialise(est: PoseEstimator, ref: Keyframe, feats: FrameFeatures, scale: float) -> Optional[Initialisation]:
    """The first baseline between the depth-less ``ref`` and ``feats``, or None while there is too
    little parallax, too few matches or too few points triangulate."""
    c = est.cfg
    if len(feats) < c.min_keypoints:
        return None
    m = match(ref.feats.descriptors, feats.descriptors, ref.feats.kind, c.ratio, c.mutual)
    if len(m) < c.init_min_points:
        return None
    kp_r = ref.feats.keypoints[m[:, 0]].astype(np.float64)
    kp_c = feats.keypoints[m[:, 1]].astype(np.float64)
    if median_parallax(kp_r, kp_c) < c.init_min_parallax_px:
        return None
    ess = est.essential(kp_r, kp_c, None, c.init_min_points)
    if ess is None:
        return None
    T, inl = ess
    T = scaled_pose(T, scale)
    # depths in the reference camera: triangulate with the roles swapped
    z_ref = triangulated_depth(est.K, c, inv_pose(T), kp_c[inl], kp_r[inl])
    good = np.isfinite(z_ref)
    if good.sum() < c.init_min_points:
        return None
    depth = np.full(len(ref.feats), np.nan, np.float32)
    depth[m[inl][good, 0]] = z_ref[good]
    return Initialisation(T, depth)

"""Two-view rotation factors for the final bundle adjustment: the relative rotation of consecutive
keyframes from the essential matrix of all their matches.

Why: the adjustment sees only landmark tracks with depth, and in monocular driving those are the
near, well-triangulated points; the distant ones that pin rotation best never get a depth. A
five-point solve on every descriptor match between two keyframes uses them too. On KITTI 07 (SIFT,
kitti_sift.yaml) they lower the rotation part of the ATE (the estimate with the ground-truth
translations). With the gauge on the first two keyframes the step lengths get worse (the slow first
turn comes out short and the ATE rises); held later in the run (``global_ba.held_at``, as in
kitti_sift.yaml) the factors improve the ATE (docs/experiments.md).

The essential matrix depends on the focal length, so the factors are only added in the passes that
track with the self-calibrated one (``from_pass``): at the calibrated 707 px they hold the focal length
there, and the adjustment loses the smaller one that fits these images better (see slam.pipeline.
run_self_calibrated).

Each factor is a ``BetweenFactorPose3`` whose translation is left free (sigma ``1e3`` m against steps of
about a metre): only the rotation is measured.
"""
from __future__ import annotations

from typing import Optional

import gtsam
import numpy as np

from ..frontend.matching import match
from ..geometry_est import inv_pose, pose_essential
from ..schema import RotationFactorConfig
from ..types import Keyframe

FREE_TRANSLATION_SIGMA = 1e3  # m: the factor's translation part carries no information


def two_view_rotation(a: Keyframe, b: Keyframe, K: np.ndarray, cfg: RotationFactorConfig,
                      hw: Optional[tuple[int, int]] = None, seed: int = 0) -> Optional[tuple[np.ndarray, int]]:
    """``(R_a_b (3, 3), inliers)``: the rotation of b's camera in a's frame from the essential matrix of
    all mutual matches between the two keyframes (pycolmap's LO-RANSAC, refined on its inliers), or
    None when fewer than ``cfg.min_inliers`` matches support it. ``hw``: image (h, w), by default
    from the principal point."""
    m = match(a.feats.descriptors, b.feats.descriptors, a.feats.kind, cfg.ratio, True)
    got = pose_essential(a.feats.keypoints[m[:, 0]], b.feats.keypoints[m[:, 1]], K, max_error_px=cfg.ransac_px,
                         hw=hw, min_inliers=cfg.min_inliers, seed=seed)
    if got is None:  # also when there are fewer matches than min_inliers (or 8)
        return None
    T_b_a, inliers = got
    return T_b_a[:3, :3].T, int(inliers.sum())


def rotation_factors(keyframes: list[Keyframe], K: np.ndarray, cfg: RotationFactorConfig,
                     hw: Optional[tuple[int, int]] = None, seed: int = 0) -> list[tuple]:
    """Pose-graph style factors ``("rotation", id_a, id_b, T_a_b (4, 4), noise)`` between consecutive
    ``keyframes`` (oldest first) of one descriptor kind; the translation of ``T_a_b`` is the current
    one and its noise is :data:`FREE_TRANSLATION_SIGMA`."""
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, np.radians(cfg.sigma_deg)),
                                                   np.full(3, FREE_TRANSLATION_SIGMA)])
    out = []
    for a, b in zip(keyframes[:-1], keyframes[1:]):
        if a.feats.kind != b.feats.kind:
            continue
        got = two_view_rotation(a, b, K, cfg, hw, seed)
        if got is None:
            continue
        T = inv_pose(np.asarray(a.T_world_cam, np.float64)) @ np.asarray(b.T_world_cam, np.float64)
        T[:3, :3] = got[0]
        out.append(("rotation", a.kf_id, b.kf_id, T, noise))
    return out

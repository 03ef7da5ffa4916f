"""A frame's pose against a keyframe: matching, PnP against the essential matrix, the rotation gate.

Pose of a frame: PnP RANSAC on the keyframe's keypoint depths and the essential matrix (scale from the
same depths); the model with more inliers wins (PnP unless the essential matrix explains
``prefer_essential_ratio`` times more of the matches with depth). Scale: with learned depth, the
network's; monocular, the one the keyframe's triangulated depths carry.
"""
from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from ..geometry_est import (backproject, pose_essential, pose_pnp, project, reprojection_errors, rotation_angle_deg,
                            scaled_pose, transform)
from ..frontend.matching import match
from ..schema import TrackerConfig
from ..types import FrameFeatures, Keyframe, PoseEstimate
from .keyframes import median_parallax

log = logging.getLogger(__name__)


def keypoint_depths(kf: Keyframe) -> np.ndarray:
    """(M,) float32 keypoint depths of ``kf`` (NaN where unknown)."""
    kd = kf.feats.kp_depth
    return kd if kd is not None else np.full(len(kf.feats), np.nan, np.float32)


class PoseEstimator:
    """Two-view pose estimation of one camera (``K`` (3, 3) at working size ``hw``) under ``cfg``."""

    def __init__(self, K: np.ndarray, hw: tuple[int, int], cfg: TrackerConfig, seed: int = 0) -> None:
        self.K = np.asarray(K, np.float64)
        self.hw = tuple(hw)
        self.cfg = cfg
        self.seed = int(seed)

    def estimate(self, ref: Keyframe, feats: FrameFeatures, T_prior: Optional[np.ndarray],
                 fallback: bool = True, gate: bool = True, pnp_only: bool = False) -> Optional[PoseEstimate]:
        """Match ``feats`` to ``ref`` and estimate ``T_cur_ref``; None when geometry fails.

        With a prior, matching is guided first; ``fallback`` retries unguided when that gave few inliers.
        ``gate``: reject poses that turn far from the prior (:meth:`plausible`). ``pnp_only``: the caller
        uses only a PnP pose, so where PnP finds none no essential matrix is estimated (None instead).
        """
        c = self.cfg
        if len(feats) < c.min_keypoints or len(ref.feats) < c.min_keypoints:
            return None
        kd = keypoint_depths(ref)
        tries = ([True, False] if fallback else [True]) if (c.guided and T_prior is not None) else [False]
        best = None
        for guided in tries:
            prior_pix = None
            if guided:
                zz = np.where(np.isfinite(kd), kd, np.nan).astype(np.float64)
                prior_pix = project(transform(T_prior, backproject(ref.feats.keypoints, zz, self.K)), self.K)
            m = match(ref.feats.descriptors, feats.descriptors, ref.feats.kind, c.ratio, c.mutual,
                      prior_pix=prior_pix, radius=c.radius if guided else None, kp_b=feats.keypoints)
            est = self.geometry(ref, feats, m, kd, T_prior, gate, pnp_only)
            if est is not None and (best is None or est.n_inliers > best.n_inliers):
                best = est
            if best is not None and best.n_inliers >= 2 * c.min_inliers:
                break
        return best

    def geometry(self, ref: Keyframe, feats: FrameFeatures, m: np.ndarray, kd: np.ndarray,
                 T_prior: Optional[np.ndarray] = None, gate: bool = True, pnp_only: bool = False
                 ) -> Optional[PoseEstimate]:
        """The pose of the matches ``m`` (M, 2), the keyframe's depths ``kd`` (its keypoints' (N,));
        ``pnp_only``: None where PnP finds no pose (:meth:`estimate`)."""
        c = self.cfg
        if len(m) < c.min_inliers:
            return None
        T_gate = T_prior if gate else None
        kp_r = ref.feats.keypoints[m[:, 0]].astype(np.float64)
        kp_c = feats.keypoints[m[:, 1]].astype(np.float64)
        z = kd[m[:, 0]].astype(np.float64)
        z = np.where(z < c.max_depth, z, np.nan)
        pnp = self.plausible(pose_pnp(kp_r, z, kp_c, self.K, c.pnp_max_error, self.hw, c.min_inliers, self.seed,
                                      c.max_depth), T_gate, "pnp")
        n_p = int(pnp[1].sum()) if pnp is not None else 0
        if pnp is None and pnp_only:
            return None
        # the essential matrix wins only with prefer_essential_ratio times PnP's inliers among the
        # matches with depth; when there are not that many such matches it cannot win: skip it
        ess = None
        if pnp is None or c.prefer_essential_ratio * n_p < int(np.isfinite(z).sum()):
            # beside a PnP pose the essential matrix matters only if it wins, i.e. with more than
            # prefer_essential_ratio * n_p inliers: its RANSAC may stop once it would have found such a model
            need = c.prefer_essential_ratio * n_p / len(m)
            ess = self.plausible(self.essential(kp_r, kp_c, z, c.min_inliers, need), T_gate, "essential")
        # compare on the matches PnP could use (those with depth): the essential matrix also
        # explains depth-less matches, which says nothing about which pose is better
        n_e = int((ess[1] & np.isfinite(z)).sum()) if ess is not None else 0
        if pnp is None and ess is None:
            ess = self.plausible(self.essential_prior_scale(kp_r, kp_c, T_prior), T_gate, "essential")
            if ess is None:
                return None
        if pnp is not None and not (ess is not None and n_e > c.prefer_essential_ratio * n_p):
            T, inl, method = pnp[0], pnp[1], "pnp"
        else:
            T, inl, method = ess[0], ess[1], "essential"
        return self._summary(T, inl, method, m, kp_r, kp_c, z)

    def _summary(self, T: np.ndarray, inl: np.ndarray, method: str, m: np.ndarray, kp_r: np.ndarray,
                 kp_c: np.ndarray, z: np.ndarray) -> PoseEstimate:
        c = self.cfg
        zi = z[inl]
        zi = zi[np.isfinite(zi)]
        if method == "pnp" or len(zi):
            good = inl & np.isfinite(z)
            err = reprojection_errors(T, kp_r[good], z[good], kp_c[good], self.K) if good.any() else np.zeros(1)
            err = np.where(np.isfinite(err), err, 10 * c.pnp_max_error)  # behind the camera: capped
            rmse = float(np.sqrt(np.mean(np.minimum(err, 10 * c.pnp_max_error) ** 2)))
        else:
            rmse = c.essential_max_error
        return PoseEstimate(T=T, matches=m, inliers=inl, n_inliers=int(inl.sum()), method=method, rmse=rmse,
                            depth=float(np.median(zi)) if len(zi) else 1.0,
                            parallax=median_parallax(kp_r[inl], kp_c[inl]))

    def essential(self, kp_r: np.ndarray, kp_c: np.ndarray, depth_ref: Optional[np.ndarray], min_inliers: int,
                  min_inlier_ratio: float = 0.0) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """``pose_essential`` with this camera, threshold, seed and RANSAC budget."""
        c = self.cfg
        return pose_essential(kp_r, kp_c, self.K, depth_ref, c.essential_max_error, self.hw, min_inliers, self.seed,
                              max_trials=c.ransac_max_trials, solver=c.essential_solver,
                              min_inlier_ratio=min_inlier_ratio)

    def plausible(self, est: Optional[tuple], T_prior: Optional[np.ndarray], what: str) -> Optional[tuple]:
        """``est`` = (T_cur_ref, inliers, ...) unless its rotation is ``max_rotation_change_deg`` from the prior's.

        A vehicle does not turn 10 degrees more than predicted between two frames; an essential
        matrix on a near-degenerate scene does, and as a keyframe such a pose spoils the map (on
        the synthetic loop). A translation gate was tried and dropped: the monocular step length
        varies too much with the depth it rests on (night SIFT got much worse with it).
        """
        if est is None or T_prior is None:
            return est
        rot = rotation_angle_deg(T_prior[:3, :3].T @ est[0][:3, :3])
        if rot <= self.cfg.max_rotation_change_deg:
            return est
        log.debug("%s pose rejected: rotation %.1f deg away from the prior", what, rot)
        return None

    def essential_prior_scale(self, kp_r: np.ndarray, kp_c: np.ndarray, T_prior: Optional[np.ndarray]
                              ) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """Essential matrix with the prior's step length: when too few matches have depth for PnP or
        for the scale (a turn onto unmapped structure, mostly far points), rotation and direction
        still come from the images, only the length from the motion model."""
        step = float(np.linalg.norm(T_prior[:3, 3])) if T_prior is not None else 0.0
        if not step > 0:
            return None
        ess = self.essential(kp_r, kp_c, None, 2 * self.cfg.min_inliers)
        if ess is None:
            return None
        T, inl = ess
        return scaled_pose(T, step), inl

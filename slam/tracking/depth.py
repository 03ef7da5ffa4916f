"""Keypoint depths of monocular keyframes: triangulated from the tracked pose, conditioned on parallax.

With learned depth a keyframe has its network's depths and none of this runs. Monocular, a new
keyframe's depths carry the scale on to the next keyframe, so which matches get a depth decides
how fast the scale drifts.
"""
from __future__ import annotations

from typing import Optional, Union

import numpy as np

from ..geometry_est import backproject, inv_pose, parallax_deg, project, transform, triangulate
from ..schema import TrackerConfig
from ..types import FrameFeatures, Keyframe, PoseEstimate


def triangulated_depth(K: np.ndarray, cfg: TrackerConfig, T: np.ndarray, kp_r: np.ndarray, kp_c: np.ndarray,
                       min_deg: Optional[float] = None, with_parallax: bool = False
                       ) -> Union[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """(N,) depth in the *current* camera of matches (N, 2) ``kp_r`` / ``kp_c`` triangulated with
    ``T`` = T_cur_ref; NaN where the parallax is below ``min_deg`` (default ``min_triangulation_deg``),
    the point lies beyond ``max_depth`` or behind a camera, or either reprojection exceeds the PnP
    threshold. With ``with_parallax`` also the (N,) parallax in degrees (0 where NaN)."""
    min_deg = cfg.min_triangulation_deg if min_deg is None else float(min_deg)
    X = triangulate(T, kp_r, kp_c, K)
    good = np.isfinite(X).all(1)
    Xs = np.where(good[:, None], X, 1.0)
    Xc = transform(T, Xs)
    good &= (Xs[:, 2] > 0) & (Xc[:, 2] > 0) & (Xc[:, 2] < cfg.max_depth)
    par = parallax_deg(T, Xs)
    good &= par >= min_deg
    e_ref = np.linalg.norm(project(Xs, K) - kp_r, axis=1)
    e_cur = np.linalg.norm(project(Xc, K) - kp_c, axis=1)
    good &= (e_ref < cfg.pnp_max_error) & (e_cur < cfg.pnp_max_error)
    z = np.where(good, Xc[:, 2], np.nan)
    return (z, np.where(good, par, 0.0)) if with_parallax else z


def conditioned_depth(K: np.ndarray, cfg: TrackerConfig, T: np.ndarray, kp_r: np.ndarray, kp_c: np.ndarray,
                      known: np.ndarray) -> np.ndarray:
    """(N,) triangulated depth in the current camera where the parallax reaches
    ``min_triangulation_deg``, plus the top-up below; NaN elsewhere.

    Why: a new keyframe's depths carry the scale on to the next, and a depth triangulated at a small
    angle turns the step's rotation and pixel errors into depth error in proportion to depth over
    baseline. On the slow turns of KITTI 07 the scale drifted that way (SIFT: the higher angle with
    the top-up gave a much lower ATE; docs/experiments.md). Where that leaves fewer than
    ``min_depth_points`` depths (with the ``known`` (N,) ones, transferred from the reference), the
    best-conditioned of the matches down to ``weak_triangulation_deg`` make up the count: PnP on the
    next frames needs points more than it needs them precise.
    """
    floor = min(cfg.weak_triangulation_deg, cfg.min_triangulation_deg)
    z, par = triangulated_depth(K, cfg, T, kp_r, kp_c, floor, with_parallax=True)
    strong = np.isfinite(z) & (par >= cfg.min_triangulation_deg)
    weak = np.flatnonzero(np.isfinite(z) & ~strong & ~known)
    short = cfg.min_depth_points - int((strong | known).sum())
    keep = strong.copy()
    if short > 0 and len(weak):
        keep[weak[np.argsort(-par[weak])[:short]]] = True
    return np.where(keep, z, np.nan)


def new_keyframe_depth(K: np.ndarray, cfg: TrackerConfig, ref: Keyframe, feats: FrameFeatures,
                       est: PoseEstimate) -> np.ndarray:
    """(len(feats),) float32 keypoint depths of a monocular keyframe, in the reference's scale.

    Every match (not only the pose inliers: PnP inliers are by construction points that already had
    depth, so the set would only shrink) is triangulated with the tracked pose; it gets the
    triangulated depth where the parallax allows and the reprojection agrees in both views, else the
    reference's depth moved into the new frame (PnP inliers), else NaN.
    """
    m = est.matches
    kp_r = ref.feats.keypoints[m[:, 0]].astype(np.float64)
    kp_c = feats.keypoints[m[:, 1]].astype(np.float64)
    out = np.full(len(feats), np.nan, np.float32)
    zr = ref.feats.kp_depth[m[:, 0]] if ref.feats.kp_depth is not None else np.full(len(m), np.nan)
    ok_r = np.isfinite(zr) & est.inliers
    z_transfer = np.full(len(m), np.nan)
    if ok_r.any():
        z_transfer[ok_r] = transform(est.T, backproject(kp_r[ok_r], zr[ok_r].astype(np.float64), K))[:, 2]
    z_tri = conditioned_depth(K, cfg, est.T, kp_r, kp_c, np.isfinite(z_transfer))
    z = np.where(np.isfinite(z_tri), z_tri, z_transfer)
    z[~(z > 0)] = np.nan
    out[m[:, 1]] = z
    return out


def densify(K: np.ndarray, cfg: TrackerConfig, ref: Keyframe, feats: FrameFeatures, est: PoseEstimate) -> None:
    """Monocular: give the reference's depth-less matched keypoints the depth the tracked pose
    triangulates (in place, at ``densify_min_deg``). A keyframe starts with depth only where it matched
    its predecessor; without this the frames after it match ever fewer points with depth and PnP runs dry."""
    kd = ref.feats.kp_depth
    m = est.matches
    if ref.feats.depth is not None or kd is None or not len(m):
        return
    need = m[~np.isfinite(kd[m[:, 0]])]
    if not len(need):
        return
    # triangulate with the roles swapped: depths in the reference camera
    z = triangulated_depth(K, cfg, inv_pose(est.T), feats.keypoints[need[:, 1]].astype(np.float64),
                           ref.feats.keypoints[need[:, 0]].astype(np.float64), cfg.densify_min_deg)
    good = np.isfinite(z)
    kd[need[good, 0]] = z[good]

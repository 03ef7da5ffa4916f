"""Robust two-view pose: PnP on the reference's depth and the essential matrix (pycolmap or OpenCV's MAGSAC++).

Conventions: ``T_cur_ref`` maps points of the reference camera into the current camera.
pycolmap 4.2 estimators return dicts (or None) and take ``max_error`` in pixels.
"""
from __future__ import annotations

from typing import Optional, get_args

import cv2
import numpy as np
import pycolmap

from .schema import EssentialSolver, TrackerConfig


def colmap_camera(K: np.ndarray, hw: tuple[int, int]) -> pycolmap.Camera:
    """A PINHOLE pycolmap camera for intrinsics ``K`` (3, 3) of an (h, w) image."""
    return pycolmap.Camera(model="PINHOLE", width=int(hw[1]), height=int(hw[0]),
                           params=[float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])])


def _rigid_to_matrix(rigid: pycolmap.Rigid3d) -> np.ndarray:
    T = np.eye(4)
    T[:3, :] = rigid.matrix()
    return T


def sample_map(values: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an (h, w) map at (N, 2) sub-pixel positions (u, v), pixel centres at integers.

    Positions are clamped to the image (border padding). Returns (N,) float64.
    """
    h, w = values.shape
    u = np.clip(pts[:, 0].astype(np.float64), 0, w - 1)
    v = np.clip(pts[:, 1].astype(np.float64), 0, h - 1)
    u0 = np.minimum(np.floor(u).astype(np.int64), w - 2 if w > 1 else 0)
    v0 = np.minimum(np.floor(v).astype(np.int64), h - 2 if h > 1 else 0)
    u1 = np.minimum(u0 + 1, w - 1)
    v1 = np.minimum(v0 + 1, h - 1)
    a, b = u - u0, v - v0
    vals = values.astype(np.float64)
    return ((1 - a) * (1 - b) * vals[v0, u0] + a * (1 - b) * vals[v0, u1]
            + (1 - a) * b * vals[v1, u0] + a * b * vals[v1, u1])


# pycolmap's default of 100000 samples is for offline reconstruction: per frame, with the low inlier
# ratios of the learned front end at 192x640, the essential matrix took a large share of the run.
# 20000 samples find a 20 %-inlier model with 99.8 % chance, and left the classical runs unchanged;
# 5000 did not (docs/experiments.md).
RANSAC_MAX_TRIALS = TrackerConfig().ransac_max_trials
ESSENTIAL_CONFIDENCE = 0.9999   # pycolmap's default, so the two solvers aim at the same certainty
PNP_CONFIDENCE = 0.99999        # pycolmap's default for the absolute pose
TRIALS_MULTIPLIER = 3.0         # pycolmap's dyn_num_trials_multiplier: the margin it adds to its own stopping rule


def ransac_trials(inlier_ratio: float, sample_size: int, confidence: float,
                  multiplier: float = TRIALS_MULTIPLIER) -> int:
    """Samples RANSAC needs to draw one all-inlier sample with ``confidence`` when a share ``inlier_ratio``
    of the data are inliers, times ``multiplier``: ``multiplier * log(1 - confidence) / log(1 - ratio^s)``.

    Why: a caller that has no use for a model below some inlier ratio (a place check rejects it, a
    competing model already explains more) can stop RANSAC there; on the night's low-ratio matches the
    solvers otherwise run to their cap (docs/experiments.md). Returns at least 1.
    """
    if not 0.0 < confidence < 1.0 or sample_size < 1:
        raise ValueError(f"need 0 < confidence < 1 and sample_size >= 1, got {confidence} and {sample_size}")
    p = min(max(float(inlier_ratio), 0.0), 1.0) ** sample_size
    if p >= 1.0:
        return 1
    if p <= 0.0:
        return np.iinfo(np.int64).max
    return max(1, int(np.ceil(multiplier * np.log1p(-confidence) / np.log1p(-p))))


def keypoint_depth(depth_ref: np.ndarray, kp: np.ndarray) -> np.ndarray:
    """Depth per keypoint: ``depth_ref`` is an (h, w) map (sampled bilinearly) or already (N,)."""
    d = np.asarray(depth_ref)
    if d.ndim == 1:
        if d.shape[0] != kp.shape[0]:
            raise ValueError(f"{d.shape[0]} keypoint depths for {kp.shape[0]} keypoints")
        return d.astype(np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must be (h, w) or (N,), got shape {d.shape}")
    return sample_map(d, kp)


def inv_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform, exact: rotation transposed, no general matrix inverse."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def scaled_pose(T: np.ndarray, s: float) -> np.ndarray:
    """(4, 4) float64 copy of ``T`` with its translation times ``s`` (a relative pose in a unit 1/s as long)."""
    out = np.array(T, np.float64)
    out[:3, 3] *= s
    return out


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation matrix nearest to (3, 3) ``R`` in the Frobenius norm (SVD, determinant kept +1)."""
    U, _, Vt = np.linalg.svd(R)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def backproject(kp: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 2) pixels with (N,) depths -> (N, 3) camera points (z = depth)."""
    rays = (np.c_[kp.astype(np.float64), np.ones(len(kp))]) @ np.linalg.inv(K).T
    return rays * depth[:, None]


def project(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) camera points -> (N, 2) pixels (NaN behind the camera)."""
    z = X[:, 2:3]
    uv = (X @ K.T)[:, :2] / np.where(z > 1e-9, z, np.nan)
    return uv


def transform(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply (4, 4) ``T`` to (N, 3) points."""
    return X @ T[:3, :3].T + T[:3, 3]


def reprojection_errors(T_cur_ref: np.ndarray, kp_ref: np.ndarray, depth: np.ndarray, kp_cur: np.ndarray,
                        K: np.ndarray) -> np.ndarray:
    """(N,) pixel errors of the reference points (``kp_ref`` at ``depth`` (N,)) seen in the current image."""
    uv = project(transform(T_cur_ref, backproject(kp_ref, depth, K)), K)
    return np.linalg.norm(uv - kp_cur, axis=1)


def pose_pnp(kp_ref: np.ndarray, depth_ref: np.ndarray, kp_cur: np.ndarray, K: np.ndarray,
             max_error_px: float = 2.0, hw: Optional[tuple[int, int]] = None, min_inliers: int = 12,
             seed: int = 0, max_depth: float = 100.0, min_inlier_ratio: float = 0.0
             ) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Current pose relative to the reference from 2D-3D matches (LO-RANSAC P3P + refinement).

    Args:
        kp_ref: (N, 2) reference keypoints of the matches.
        depth_ref: (h, w) reference depth map, or (N,) depths of ``kp_ref`` (NaN = unknown).
        kp_cur: (N, 2) matched current keypoints.
        K: (3, 3) intrinsics (shared by both images).
        max_error_px: RANSAC inlier threshold in pixels.
        hw: image size for the camera model (defaults to the principal point doubled).
        min_inliers: fewer inliers than this -> None.
        seed: RANSAC random seed.
        max_depth: points deeper than this (e.g. sky at the depth cap) are not used.
        min_inlier_ratio: the caller has no use for a pose with fewer inliers than this share of the N
            matches: RANSAC stops once it would have found such a pose (:func:`ransac_trials`).

    Returns:
        (T_cur_ref (4, 4) float64, inlier mask (N,) bool) or None.
    """
    kp_ref = np.asarray(kp_ref, np.float64).reshape(-1, 2)
    kp_cur = np.asarray(kp_cur, np.float64).reshape(-1, 2)
    n = kp_ref.shape[0]
    if n < 4:
        return None
    z = keypoint_depth(depth_ref, kp_ref)
    valid = np.isfinite(z) & (z > 1e-6) & (z < max_depth)
    if valid.sum() < max(4, min_inliers):
        return None
    X = backproject(kp_ref[valid], z[valid], K)
    hw = hw or (int(round(2 * K[1, 2] + 1)), int(round(2 * K[0, 2] + 1)))
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = float(max_error_px)
    opts.ransac.random_seed = int(seed)
    need = max(min_inlier_ratio * n, min_inliers) / int(valid.sum())
    opts.ransac.max_num_trials = int(min(opts.ransac.max_num_trials, ransac_trials(need, 3, PNP_CONFIDENCE)))
    opts.ransac.min_num_trials = min(100, opts.ransac.max_num_trials)
    res = pycolmap.estimate_and_refine_absolute_pose(kp_cur[valid], X, colmap_camera(K, hw), opts)
    if res is None or int(res["num_inliers"]) < min_inliers:
        return None
    inl = np.zeros(n, dtype=bool)
    inl[np.flatnonzero(valid)[np.asarray(res["inlier_mask"], bool)]] = True
    return _rigid_to_matrix(res["cam_from_world"]), inl


def triangulate(T_cur_ref: np.ndarray, kp_ref: np.ndarray, kp_cur: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of matches, all at once.

    Returns:
        (N, 3) points in the reference camera frame (NaN where ill-posed).
    """
    Kinv = np.linalg.inv(K)
    x1 = np.c_[kp_ref, np.ones(len(kp_ref))] @ Kinv.T  # normalised coordinates
    x2 = np.c_[kp_cur, np.ones(len(kp_cur))] @ Kinv.T
    P1 = np.eye(4)[:3]
    P2 = T_cur_ref[:3]
    A = np.stack([x1[:, 0:1] * P1[2] - P1[0], x1[:, 1:2] * P1[2] - P1[1],
                  x2[:, 0:1] * P2[2] - P2[0], x2[:, 1:2] * P2[2] - P2[1]], axis=1)  # (N, 4, 4)
    _, _, vt = np.linalg.svd(A)
    Xh = vt[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[:, :3] / Xh[:, 3:4]
    X[~np.isfinite(X).all(1)] = np.nan
    return X


def sampson_distance(T_cur_ref: np.ndarray, kp_ref: np.ndarray, kp_cur: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,) Sampson distance in pixels of matches ``(N, 2)`` under the relative pose ``T_cur_ref``.

    The first-order distance of a match from the epipolar constraint, in the pixels of both images
    together; it needs no depth, so it also checks matches of points that were never triangulated.
    """
    R, t = T_cur_ref[:3, :3], T_cur_ref[:3, 3]
    t_x = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    K_inv = np.linalg.inv(K)
    F = K_inv.T @ t_x @ R @ K_inv
    x1 = np.c_[np.asarray(kp_ref, np.float64), np.ones(len(kp_ref))]
    x2 = np.c_[np.asarray(kp_cur, np.float64), np.ones(len(kp_cur))]
    Fx1, Ftx2 = x1 @ F.T, x2 @ F
    num = np.einsum("ij,ij->i", x2, Fx1) ** 2
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300))


def parallax_deg(T_cur_ref: np.ndarray, X_ref: np.ndarray) -> np.ndarray:
    """(N,) angle in degrees between the two viewing rays of each reference-frame point."""
    c_cur = -T_cur_ref[:3, :3].T @ T_cur_ref[:3, 3]  # current camera centre in the reference frame
    r1 = X_ref / np.linalg.norm(X_ref, axis=1, keepdims=True)
    r2 = X_ref - c_cur
    r2 = r2 / np.linalg.norm(r2, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip((r1 * r2).sum(1), -1.0, 1.0)))


ESSENTIAL_SOLVERS = get_args(EssentialSolver)


def _essential_colmap(kp_ref: np.ndarray, kp_cur: np.ndarray, K: np.ndarray, max_error_px: float,
                      hw: tuple[int, int], seed: int, max_trials: int) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """pycolmap's LO-RANSAC 5-point solver: (T_cur_ref with a unit translation, inlier mask) or None."""
    cam = colmap_camera(K, hw)
    opts = pycolmap.RANSACOptions()
    opts.max_error = float(max_error_px)
    opts.random_seed = int(seed)
    opts.max_num_trials = int(max_trials)
    opts.min_num_trials = min(100, opts.max_num_trials)
    res = pycolmap.estimate_essential_matrix(kp_ref, kp_cur, cam, cam, opts)
    if res is None:
        return None
    return _rigid_to_matrix(res["cam2_from_cam1"]), np.asarray(res["inlier_mask"], bool).copy()


def _essential_magsac(kp_ref: np.ndarray, kp_cur: np.ndarray, K: np.ndarray, max_error_px: float, seed: int,
                      max_trials: int) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """OpenCV's USAC with the MAGSAC++ score, sigma-consensus local optimisation and polishing.

    Why: at the learned front end's night inlier ratios (0.25-0.45) pycolmap's stopping rule runs thousands
    of samples a frame; MAGSAC++ scores a model by a marginal over noise scales and stops far earlier for
    as good a model (docs/experiments.md). The inliers are the matches within ``max_error_px`` of the
    recovered pose's epipolar geometry (Sampson distance, pixels) that triangulate in front of both cameras:
    colmap's inliers, exactly (checked on its own models), so the two solvers' counts mean the same.
    """
    p = cv2.UsacParams()
    p.randomGeneratorState = int(seed)
    p.threshold, p.confidence, p.maxIterations = float(max_error_px), ESSENTIAL_CONFIDENCE, int(max_trials)
    p.score, p.loMethod, p.final_polisher = cv2.SCORE_METHOD_MAGSAC, cv2.LOCAL_OPTIM_SIGMA, cv2.MAGSAC
    no_dist = np.zeros(5)
    try:
        E, mask = cv2.findEssentialMat(kp_ref, kp_cur, K, K, no_dist, no_dist, p)
    except cv2.error:  # degenerate configurations give no model
        return None
    if E is None or E.shape != (3, 3) or mask is None:
        return None
    _, R, t, _ = cv2.recoverPose(E, kp_ref, kp_cur, K, mask=mask.copy())
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t[:, 0]
    return T, (sampson_distance(T, kp_ref, kp_cur, K) < max_error_px) & in_front(T, kp_ref, kp_cur, K)


def in_front(T_cur_ref: np.ndarray, kp_ref: np.ndarray, kp_cur: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,) bool: the match triangulates in front of both cameras (the cheirality test colmap's inliers pass)."""
    X = triangulate(T_cur_ref, kp_ref, kp_cur, K)
    with np.errstate(invalid="ignore"):
        return np.isfinite(X).all(1) & (X[:, 2] > 0) & (transform(T_cur_ref, X)[:, 2] > 0)


def pose_essential(kp_ref: np.ndarray, kp_cur: np.ndarray, K: np.ndarray, depth_ref: Optional[np.ndarray] = None,
                   max_error_px: float = 1.0, hw: Optional[tuple[int, int]] = None, min_inliers: int = 12,
                   seed: int = 0, min_parallax_deg: float = 0.3, max_trials: int = RANSAC_MAX_TRIALS,
                   solver: EssentialSolver = "colmap", min_inlier_ratio: float = 0.0
                   ) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Relative pose from the essential matrix; translation scaled by the reference depth.

    The essential matrix fixes translation only up to scale. The inliers are triangulated with
    a unit baseline and the scale is the median ratio of the reference depth to the triangulated
    depth (points with too little parallax are left out). Without ``depth_ref`` the translation
    has unit length.

    Args:
        kp_ref, kp_cur: (N, 2) matched keypoints.
        K: (3, 3) intrinsics.
        depth_ref: (h, w) depth map or (N,) keypoint depths of the reference, or None.
        max_error_px: RANSAC threshold (pixels).
        min_parallax_deg: points triangulated with less parallax do not vote on the scale.
        max_trials: RANSAC gives up after this many samples (see ``RANSAC_MAX_TRIALS``).
        solver: "colmap" (pycolmap's LO-RANSAC) or "magsac" (OpenCV's MAGSAC++, :func:`_essential_magsac`).
        min_inlier_ratio: the caller has no use for a model with fewer inliers than this share of the
            matches: RANSAC stops once it would have found such a model (:func:`ransac_trials`).

    Returns:
        (T_cur_ref (4, 4), inlier mask (N,)) or None (too few inliers, or no usable scale).
    """
    if solver not in ESSENTIAL_SOLVERS:
        raise ValueError(f"unknown essential-matrix solver {solver!r}; expected one of {ESSENTIAL_SOLVERS}")
    kp_ref = np.asarray(kp_ref, np.float64).reshape(-1, 2)
    kp_cur = np.asarray(kp_cur, np.float64).reshape(-1, 2)
    if kp_ref.shape[0] < max(8, min_inliers):
        return None
    need = max(min_inlier_ratio, min_inliers / kp_ref.shape[0])
    max_trials = int(min(max_trials, ransac_trials(need, 5, ESSENTIAL_CONFIDENCE)))
    if solver == "magsac":
        res = _essential_magsac(kp_ref, kp_cur, K, max_error_px, seed, max_trials)
    else:
        hw = hw or (int(round(2 * K[1, 2] + 1)), int(round(2 * K[0, 2] + 1)))
        res = _essential_colmap(kp_ref, kp_cur, K, max_error_px, hw, seed, max_trials)
    if res is None or int(res[1].sum()) < min_inliers:
        return None
    T, inl = res
    if depth_ref is None:
        return T, inl
    z = keypoint_depth(depth_ref, kp_ref)
    X = triangulate(T, kp_ref[inl], kp_cur[inl], K)
    ok = np.isfinite(X).all(1) & (X[:, 2] > 0) & np.isfinite(z[inl]) & (z[inl] > 0)
    ok &= parallax_deg(T, np.where(np.isfinite(X), X, 1.0)) > min_parallax_deg
    if ok.sum() < max(5, min_inliers // 2):
        return None
    scale = float(np.median(z[inl][ok] / X[ok, 2]))
    T[:3, 3] *= scale
    return T, inl


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle in degrees of the (3, 3) rotation ``R`` (robust to rounding near 0 and 180 degrees)."""
    R = np.asarray(R, np.float64)
    # atan2 of the axis length and the trace is accurate at small angles, where arccos loses half the digits
    s = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    return float(np.degrees(np.arctan2(s, (np.trace(R) - 1.0) / 2.0)))

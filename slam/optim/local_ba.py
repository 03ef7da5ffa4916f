"""Local bundle adjustment over a sliding window of keyframes (gtsam), and the landmark tracks it needs.

Why: a keyframe's keypoint depths carry the scale from one keyframe to the next. Chained two-view
estimates let every step's scale error compound (the synthetic loop came out far too short with SIFT);
optimising the last few keyframes and the points they share against all their observations pins
the scale of the newest keyframe to several earlier ones instead of one.

Landmarks are integer ids per keypoint (``Keyframe.landmarks``, -1 = none), joined along the
matches the tracker accepted. Points are not stored: each adjustment starts them from the
depth of the first window keyframe that sees them, so they always agree with the current poses.
"""
from __future__ import annotations

from typing import NamedTuple, Optional, Sequence, Union

import gtsam
import numpy as np

from ..geometry_est import backproject, inv_pose, project, transform
from ..schema import LocalBAConfig
from ..types import Keyframe
from .adjustment import Adjustment, compute


def landmarks_of(kf: Keyframe) -> np.ndarray:
    """The keyframe's (M,) int64 landmark ids, a new all -1 array where it has none yet (the keyframe unchanged)."""
    if kf.landmarks is None or len(kf.landmarks) != len(kf.feats):
        return np.full(len(kf.feats), -1, np.int64)
    return kf.landmarks


def ensure_landmarks(kf: Keyframe) -> np.ndarray:
    """The keyframe's (M,) int64 landmark ids, created as all -1 when missing."""
    kf.landmarks = landmarks_of(kf)
    return kf.landmarks


def associate(a: Keyframe, b: Keyframe, pairs: np.ndarray, next_id: int) -> int:
    """Join the tracks of matched keypoints ``pairs`` (K, 2) = (index in a, index in b).

    A match extends a's track into b (or b's into a); a match where neither has one starts a new
    track. Matches that would give a keyframe the same landmark twice, or join two different
    tracks, are left out. Returns the next free landmark id.
    """
    la, lb = ensure_landmarks(a), ensure_landmarks(b)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if not len(pairs):
        return next_id
    ia, ib = pairs[:, 0], pairs[:, 1]
    ta, tb = la[ia], lb[ib]
    new = (ta < 0) & (tb < 0)
    ids = np.arange(next_id, next_id + int(new.sum()))
    la[ia[new]] = ids
    lb[ib[new]] = ids
    to_b = (ta >= 0) & (tb < 0) & ~np.isin(ta, lb)
    lb[ib[to_b]] = ta[to_b]
    to_a = (tb >= 0) & (ta < 0) & ~np.isin(tb, la)
    la[ia[to_a]] = tb[to_a]
    return next_id + int(new.sum())


LAMBDA_UPPER_BOUND = 1e12  # Levenberg-Marquardt damping ceiling (gtsam's default is 1e5), see bundle_adjust


class BAResult(NamedTuple):
    """Output of :func:`bundle_adjust`."""

    poses: list[np.ndarray]   # C adjusted poses T_world_cam (4, 4)
    points: np.ndarray        # (P, 3) adjusted world points
    errors: np.ndarray        # (N,) reprojection error in px afterwards; inf where behind the camera
    K: np.ndarray             # (3, 3) intrinsics the errors were computed with (refined focal length if asked)


def _lm_params(iterations: int) -> "gtsam.LevenbergMarquardtParams":
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(iterations))
    # gtsam damps with lambda * I and gives up once lambda passes 1e5. In scenes whose unit of
    # length is small (network depth units: points ~0.1 away) reprojection Hessians reach 1e8 and
    # more, so that bound is no damping at all: the final adjustment of a synthetic day run took
    # 0 steps and kept every pose. A bound this high lets lambda grow until the step is accepted.
    params.setlambdaUpperBound(LAMBDA_UPPER_BOUND)
    return params


def bundle_adjust(poses: list[np.ndarray], K: np.ndarray, cam: np.ndarray, pt: np.ndarray, uv: np.ndarray,
                  points: np.ndarray, n_fixed: Union[int, np.ndarray], cfg: LocalBAConfig,
                  between: Sequence[tuple] = (), refine_focal: bool = False) -> BAResult:
    """Levenberg-Marquardt over camera poses and points with Huber-robust reprojection factors.

    Args:
        poses: C poses ``T_world_cam`` (4, 4).
        K: (3, 3) intrinsics shared by all cameras.
        cam, pt: (N,) camera and point index of each observation.
        uv: (N, 2) observed pixels.
        points: (P, 3) initial world points.
        n_fixed: the number of leading poses held (>= 1; two fix the scale of a monocular
            window), or a (C,) bool mask of the held poses (at least one).
        between: extra relative-pose factors ``(i, j, T_i_j (4, 4), gtsam noise model)`` between
            cameras i and j, ``T_i_j = inv(T_world_i) @ T_world_j`` (pose-graph edges).
        refine_focal: also estimate one focal length shared by all cameras (square pixels, principal
            point and skew kept). Only rotation makes it observable (a drive with turns), so the
            sliding window never asks for it.
    """
    held = np.arange(len(poses)) < n_fixed if np.ndim(n_fixed) == 0 else np.asarray(n_fixed, bool)
    if held.shape != (len(poses),) or not held.any():
        raise ValueError(f"bundle_adjust: n_fixed must hold at least one of the {len(poses)} poses (the gauge), got {n_fixed}")
    if refine_focal and not (np.isclose(K[0, 0], K[1, 1], rtol=1e-9) and K[0, 1] == 0):
        raise ValueError(f"bundle_adjust: refine_focal needs square pixels without skew, got fx={K[0, 0]}, "
                         f"fy={K[1, 1]}, skew={K[0, 1]}")
    cal = gtsam.Cal3_S2(float(K[0, 0]), float(K[1, 1]), float(K[0, 1]), float(K[0, 2]), float(K[1, 2]))
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_px / cfg.sigma_px),
                                           gtsam.noiseModel.Isotropic.Sigma(2, cfg.sigma_px))
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    X = lambda i: gtsam.symbol("x", i)  # noqa: E731
    L = lambda j: gtsam.symbol("l", j)  # noqa: E731
    for i, T in enumerate(poses):
        values.insert(X(i), gtsam.Pose3(np.asarray(T, np.float64)))
        if held[i]:
            graph.add(gtsam.NonlinearEqualityPose3(X(i), gtsam.Pose3(np.asarray(T, np.float64))))
    for j, p in enumerate(np.asarray(points, np.float64)):
        values.insert(L(j), p)
    F = gtsam.symbol("f", 0)
    if refine_focal:  # the focal length as a variable: Cal3f keeps the principal point fixed
        values.insert(F, gtsam.Cal3f(float(K[0, 0]), float(K[0, 2]), float(K[1, 2])))
        factor = lambda m, c, j: gtsam.GeneralSFMFactor2Cal3f(m, noise, X(c), L(j), F)  # noqa: E731
    else:
        factor = lambda m, c, j: gtsam.GenericProjectionFactorCal3_S2(m, noise, X(c), L(j), cal)  # noqa: E731
    for c, j, m in zip(cam.tolist(), pt.tolist(), np.asarray(uv, np.float64)):
        graph.add(factor(m, c, j))
    for i, j, T_ij, model in between:
        graph.add(gtsam.BetweenFactorPose3(X(i), X(j), gtsam.Pose3(np.asarray(T_ij, np.float64)), model))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, _lm_params(cfg.iterations)).optimize()
    out_poses = [result.atPose3(X(i)).matrix() for i in range(len(poses))]
    out_pts = np.array([result.atPoint3(L(j)) for j in range(len(points))], np.float64).reshape(-1, 3)
    K_out = np.array(K, np.float64)
    if refine_focal:
        K_out[0, 0] = K_out[1, 1] = result.atCal3f(F).f()
    return BAResult(out_poses, out_pts, observation_errors(out_poses, K_out, cam, pt, uv, out_pts), K_out)


def observation_errors(poses: list[np.ndarray], K: np.ndarray, cam: np.ndarray, pt: np.ndarray, uv: np.ndarray,
                        points: np.ndarray) -> np.ndarray:
    """(N,) pixel error of each observation; inf where the point is behind its camera."""
    T_cw = np.stack([inv_pose(np.asarray(T, np.float64)) for T in poses])  # (C, 4, 4)
    Xc = np.einsum("nij,nj->ni", T_cw[cam, :3, :3], points[pt]) + T_cw[cam, :3, 3]
    err = np.full(len(cam), np.inf)
    front = Xc[:, 2] > 1e-9
    err[front] = np.linalg.norm(project(Xc[front], K) - uv[front], axis=1)
    return err


def _observations(window: list[Keyframe]) -> Optional[tuple[np.ndarray, ...]]:
    """(camera, keypoint index, landmark id) of each observation of a track seen by >= 2 window keyframes."""
    cams, kps, lms = [], [], []
    for c, kf in enumerate(window):
        lm = ensure_landmarks(kf)
        idx = np.flatnonzero(lm >= 0)
        cams.append(np.full(len(idx), c, np.int64))
        kps.append(idx)
        lms.append(lm[idx])
    cam, kp, lm = np.concatenate(cams), np.concatenate(kps), np.concatenate(lms)
    _, inverse, counts = np.unique(lm, return_inverse=True, return_counts=True)
    keep = counts[inverse] >= 2
    if not keep.any():
        return None
    return cam[keep], kp[keep], lm[keep]


def _gather(window: list[Keyframe], cam: np.ndarray, kp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixel and (N,) depth (NaN: unknown) of each observation, gathered per camera."""
    uv, z = np.zeros((len(cam), 2)), np.full(len(cam), np.nan)
    for c, kf in enumerate(window):
        sel = cam == c
        uv[sel] = kf.feats.keypoints[kp[sel]]
        if kf.feats.kp_depth is not None:
            z[sel] = kf.feats.kp_depth[kp[sel]]
    return uv, z


def _initial_points(window: list[Keyframe], K: np.ndarray, cam: np.ndarray, lm: np.ndarray, uv: np.ndarray,
                    z: np.ndarray, max_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) world start points of the landmarks that have one (backprojected from the earliest window
    keyframe with a usable depth) and the (N,) point index of each observation (-1: no start)."""
    usable = np.flatnonzero(np.isfinite(z) & (z > 0) & (z < max_depth))
    order = usable[np.lexsort((cam[usable], lm[usable]))]  # by landmark, then earliest camera
    ids, first = np.unique(lm[order], return_index=True)
    o = order[first]
    pts = np.zeros((len(o), 3))
    for c, kf in enumerate(window):
        sel = cam[o] == c
        if sel.any():
            pts[sel] = transform(np.asarray(kf.T_world_cam, np.float64), backproject(uv[o[sel]], z[o[sel]], K))
    pos = np.searchsorted(ids, lm)
    hit = (pos < len(ids)) & (ids[np.minimum(pos, max(len(ids) - 1, 0))] == lm) if len(ids) else np.zeros(len(lm), bool)
    return pts, np.where(hit, pos, -1)


def refine_window(window: list[Keyframe], K: np.ndarray, cfg: LocalBAConfig) -> Optional[Adjustment]:
    """Adjust the newest keyframes of ``window`` (oldest first) and the tracks they share.

    Returns the :class:`~slam.optim.adjustment.Adjustment` for the keyframe store to apply (the adjusted
    ``T_world_cam`` of the free keyframes, the depth of every inlier observation, the outlier observations
    that leave their tracks) with its statistics (``observations``, ``points``, ``rmse_before``,
    ``rmse_after``, ``outliers``), or None when the window is too small or shares no tracks.
    """
    n_fixed = min(cfg.fixed, len(window) - 1)
    if n_fixed < min(cfg.fixed, 2):  # one held pose leaves the scale free: wait for a third keyframe
        return None
    tracks = gather_tracks(window, K, cfg.max_depth)
    if tracks is None:
        return None
    cam, kp, pidx, uv, pts = tracks
    free = cam >= n_fixed
    if len(pts) < 10 or free.sum() < 10:
        return None
    poses0 = [np.asarray(kf.T_world_cam, np.float64) for kf in window]
    before = observation_errors(poses0, K, cam, pidx, uv, pts)
    poses, pts_ba, err, _ = bundle_adjust(poses0, K, cam, pidx, uv, pts, n_fixed, cfg)
    held = np.arange(len(window)) < n_fixed
    return compute(window, held, poses, cam, kp, pidx, pts_ba, err, cfg, summarise(before, err, len(pts), cfg))


def gather_tracks(keyframes: list[Keyframe], K: np.ndarray, max_depth: float) -> Optional[tuple[np.ndarray, ...]]:
    """Observations of the tracks ``keyframes`` share, with start points from the keyframes' depth.

    Returns (cam, kp, point index, uv) per observation and the (P, 3) start points, or None when no
    track is seen twice. Observations of tracks without a usable depth anywhere are left out.
    """
    obs = _observations(keyframes)
    if obs is None:
        return None
    cam, kp, lm = obs
    uv, z = _gather(keyframes, cam, kp)
    pts, pidx = _initial_points(keyframes, K, cam, lm, uv, z, max_depth)
    ok = pidx >= 0
    return cam[ok], kp[ok], pidx[ok], uv[ok], pts


def summarise(before: np.ndarray, err: np.ndarray, n_points: int, cfg: LocalBAConfig) -> dict:
    """Statistics of an adjustment from the (N,) errors before and after it."""
    inlier = err < cfg.max_error_px
    fin = np.isfinite(before)
    return {"observations": int(len(err)), "points": int(n_points), "outliers": int((~inlier).sum()),
            "rmse_before": float(np.sqrt(np.mean(np.minimum(before[fin], 50.0) ** 2))) if fin.any() else float("inf"),
            "rmse_after": float(np.sqrt(np.mean(err[inlier] ** 2))) if inlier.any() else float("inf")}

"""Keyframe tracking: match each frame to the reference keyframe, estimate its pose, renew keyframes.

Pose of a frame: PnP RANSAC on the keyframe's keypoint depths and the essential matrix (scale
from the same depths), the model with more inliers wins (PnP unless the essential matrix explains
``prefer_essential_ratio`` times more matches). When geometry fails the pose comes from the prior
(PoseNet, or a constant-velocity model for classical front ends) and the frame is flagged ``lost``;
after ``lost_after`` such frames a new keyframe starts a new segment, linked to the old one by
the prior, so the run never stops.

Scale: with learned depth, the network's scale. Monocular (no depth): the first baseline has length
``init_scale`` (1 unit, or the length the prior gives on re-initialisation); triangulated keypoint
depths carry that scale from keyframe to keyframe, so it drifts slowly.

At each new keyframe the last ``local_ba.window`` keyframes of the segment and the landmark tracks
they share are bundle-adjusted (slam.local_ba), the oldest ``local_ba.fixed`` held; the adjusted
depths are what the next frames are tracked on, and the odometry edges the back end gets are the
adjusted relative poses.
"""
from __future__ import annotations

import logging
from typing import Optional, Union

import numpy as np

from .geometry_est import (backproject, inv_pose, nearest_rotation, parallax_deg, pose_essential,
                           pose_pnp, project, reprojection_errors, rotation_angle_deg, scaled_pose, transform,
                           triangulate)
from .keyframes import median_parallax, need_keyframe
from .local_ba import associate, refine_window
from .matching import match
from .schema import KeyframeCriteria, LocalBAConfig, TrackerConfig
from .types import FrameFeatures, Keyframe, TrackResult

log = logging.getLogger(__name__)


class Tracker:
    """Keyframe tracker for one session.

    Args:
        K: (3, 3) intrinsics at working resolution.
        hw: (h, w) working resolution.
        cfg: thresholds.
        session: name stored in the keyframes.
        T_world_first: pose given to the first keyframe.
        first_kf_id: id of the first keyframe (ids increase by one).
        keyframe: when to make a new keyframe (default: the schema's).
        local_ba: the sliding-window adjustment at each new keyframe (default: the schema's).
        seed: RANSAC seed.

    After each :meth:`track`, ``new_keyframes`` and ``new_edges`` hold what the back end should
    add (the caller empties them). An edge is a dict ``{kind: "odometry"|"prior", i, j, T_i_j,
    n_inliers, rmse_px, depth_median}``.
    """

    def __init__(self, K: np.ndarray, hw: tuple[int, int], cfg: TrackerConfig, session: str = "",
                 T_world_first: Optional[np.ndarray] = None, first_kf_id: int = 0,
                 keyframe: Optional[KeyframeCriteria] = None, local_ba: Optional[LocalBAConfig] = None,
                 seed: int = 0) -> None:
        self.K = np.asarray(K, np.float64)
        self.hw = tuple(hw)
        self.cfg = cfg
        self.keyframe_criteria = keyframe or KeyframeCriteria()
        self.local_ba_cfg = local_ba or LocalBAConfig()
        self.seed = int(seed)
        self.session = session
        self.T_world_first = np.eye(4) if T_world_first is None else np.asarray(T_world_first, np.float64)
        self.next_id = int(first_kf_id)
        self.keyframes: dict[int, Keyframe] = {}
        self.ref: Optional[Keyframe] = None
        self.results: list[TrackResult] = []
        self.new_keyframes: list[Keyframe] = []
        self.new_edges: list[dict] = []
        self.segment = 0
        self.n_failures = 0          # frames whose pose came from the prior
        self.n_reinit = 0            # new segments started after tracking loss
        self._fails = 0              # consecutive failures
        self._velocity = np.eye(4)   # T_prev_cur of the last two tracked frames
        self._last: Optional[tuple[int, np.ndarray]] = None  # (ref id, T_ref_prev)
        self._pending: list[tuple[int, FrameFeatures, np.ndarray, float]] = []  # monocular init
        self._init_scale = 1.0
        self._baselines: list[float] = []
        self._next_landmark = 0
        self.ba_stats: list[dict] = []  # one entry per local bundle adjustment that ran
        self._ba_window: list[int] = []  # keyframe ids of the last adjusted window

    # ------------------------------------------------------------------ helpers
    def set_keyframe_poses(self, poses: dict[int, np.ndarray]) -> None:
        """Adopt optimised keyframe poses (only the relative poses of frames are kept).

        The keyframes of the last bundle-adjusted window move as one rigid block with the oldest of
        them: their relative poses (which agree with their keypoint depths) are the adjustment's,
        the pose graph only says where the block is.
        """
        win = [k for k in self._ba_window if k in self.keyframes and k in poses]
        if win:
            anchor = self.keyframes[win[0]]
            C = np.asarray(poses[win[0]], np.float64) @ inv_pose(anchor.T_world_cam)
        for kf_id, T in poses.items():
            if kf_id in self.keyframes and kf_id not in win:
                self.keyframes[kf_id].T_world_cam = np.asarray(T, np.float64)
        for kf_id in win:  # repeated products drift off SO(3): project back
            T = C @ self.keyframes[kf_id].T_world_cam
            T[:3, :3] = nearest_rotation(T[:3, :3])
            self.keyframes[kf_id].T_world_cam = T

    def _has_depth(self, kf: Keyframe) -> bool:
        d = kf.feats.kp_depth
        return d is not None and int(np.isfinite(d).sum()) >= self.cfg.init_min_points // 2

    def _motion_prior(self) -> Optional[np.ndarray]:
        """Constant-velocity ``T_cur_ref``."""
        if self._last is None or self.ref is None:
            return None
        ref_id, T_ref_prev = self._last
        if ref_id != self.ref.kf_id:
            T_ref_prev = inv_pose(self.ref.T_world_cam) @ self.keyframes[ref_id].T_world_cam @ T_ref_prev
        return inv_pose(T_ref_prev @ self._velocity)

    def _prior(self, prior: Optional[tuple[int, np.ndarray]]) -> Optional[np.ndarray]:
        """``T_cur_ref`` from the given (kf_id, T_cur_kf) prior, composed onto the current reference."""
        if prior is None or self.ref is None:
            return self._motion_prior()
        kf_id, T_cur_kf = prior
        if kf_id == self.ref.kf_id or kf_id not in self.keyframes:
            return np.asarray(T_cur_kf, np.float64)
        T_kf_ref = inv_pose(self.keyframes[kf_id].T_world_cam) @ self.ref.T_world_cam
        return np.asarray(T_cur_kf, np.float64) @ T_kf_ref

    def _record(self, res: TrackResult, T_ref_cur: np.ndarray) -> TrackResult:
        if self._last is not None and self.results:
            # both poses through their keyframes' *current* poses: the pose graph may have moved the
            # keyframes since the previous frame was tracked, and that jump is not motion
            prev = self.results[-1]
            kf_prev, kf_cur = self.keyframes.get(prev.ref_kf), self.keyframes.get(res.ref_kf)
            prev_world = kf_prev.T_world_cam @ prev.T_ref_cam if kf_prev is not None else prev.T_world_cam
            cur_world = kf_cur.T_world_cam @ res.T_ref_cam if kf_cur is not None else res.T_world_cam
            # project onto SO(3): frames predicted from the velocity feed the next velocity, and
            # inv_pose's R^T is the inverse only of an exact rotation, so the error doubled per
            # lost frame (over one night outage it grew until the pose graph refused the keyframe)
            V = inv_pose(prev_world) @ cur_world
            V[:3, :3] = nearest_rotation(V[:3, :3])
            self._velocity = V
        self._last = (res.ref_kf, T_ref_cur) if not res.is_keyframe else (res.ref_kf, np.eye(4))
        self.results.append(res)
        return res

    # ------------------------------------------------------------------ keyframes
    def _add_keyframe(self, index: int, image: np.ndarray, feats: FrameFeatures, T_world: np.ndarray,
                      timestamp: float) -> Keyframe:
        T_world = np.array(T_world, np.float64)
        T_world[:3, :3] = nearest_rotation(T_world[:3, :3])
        kf = Keyframe(kf_id=self.next_id, frame_index=index, session=self.session, T_world_cam=T_world,
                      feats=feats, image=image, K=self.K.copy(), timestamp=float(timestamp), segment=self.segment)
        self.next_id += 1
        self.keyframes[kf.kf_id] = kf
        self.new_keyframes.append(kf)
        self.ref = kf
        return kf

    def _depth_for_new_keyframe(self, ref: Keyframe, feats: FrameFeatures, est: dict) -> np.ndarray:
        """Keypoint depths of a monocular keyframe, in the reference's scale.

        Every match (not only the pose inliers: PnP inliers are by construction points that already
        had depth, so the set would only shrink) is triangulated with the tracked pose; it gets the
        triangulated depth where the parallax allows and the reprojection agrees in both views,
        else the reference's depth moved into the new frame (PnP inliers), else NaN.
        """
        c = self.cfg
        T = est["T"]
        m = est["matches"]
        kp_r = ref.feats.keypoints[m[:, 0]].astype(np.float64)
        kp_c = feats.keypoints[m[:, 1]].astype(np.float64)
        out = np.full(len(feats), np.nan, np.float32)
        zr = ref.feats.kp_depth[m[:, 0]] if ref.feats.kp_depth is not None else np.full(len(m), np.nan)
        ok_r = np.isfinite(zr) & est["inliers"]
        z_transfer = np.full(len(m), np.nan)
        if ok_r.any():
            z_transfer[ok_r] = transform(T, backproject(kp_r[ok_r], zr[ok_r].astype(np.float64), self.K))[:, 2]
        z_tri = self._conditioned_depth(T, kp_r, kp_c, np.isfinite(z_transfer))
        both = np.isfinite(z_tri) & np.isfinite(z_transfer)
        if c.rescale_triangulation and both.sum() >= 10:
            # pin the fresh triangulations to the scale the reference's points carry: the step's
            # translation error would otherwise pass straight into the scale of the next keyframe
            z_tri = z_tri * float(np.median(z_transfer[both] / z_tri[both]))
        z = np.where(np.isfinite(z_tri), z_tri, z_transfer)
        z[~(z > 0)] = np.nan
        out[m[:, 1]] = z
        return out

    def _conditioned_depth(self, T: np.ndarray, kp_r: np.ndarray, kp_c: np.ndarray, known: np.ndarray) -> np.ndarray:
        """(N,) triangulated depth in the current camera where the parallax reaches
        ``min_triangulation_deg``, plus the top-up below; NaN elsewhere.

        Why: a new keyframe's depths carry the scale on to the next, and a depth triangulated at a
        small angle turns the step's rotation and pixel errors into depth error in proportion to
        depth over baseline. On the slow turns of KITTI 07 the scale drifted that way (SIFT: the higher
        angle with the top-up gave a much lower ATE; docs/experiments.md). Where that
        leaves fewer than ``min_depth_points`` depths (with the ``known`` ones, transferred from the
        reference), the best-conditioned of the matches down to ``weak_triangulation_deg`` make up
        the count: PnP on the next frames needs points more than it needs them precise.
        """
        c = self.cfg
        floor = min(c.weak_triangulation_deg, c.min_triangulation_deg)
        z, par = self._triangulated_depth(T, kp_r, kp_c, floor, with_parallax=True)
        strong = np.isfinite(z) & (par >= c.min_triangulation_deg)
        weak = np.flatnonzero(np.isfinite(z) & ~strong & ~known)
        short = c.min_depth_points - int((strong | known).sum())
        keep = strong.copy()
        if short > 0 and len(weak):
            keep[weak[np.argsort(-par[weak])[:short]]] = True
        return np.where(keep, z, np.nan)

    def _triangulated_depth(self, T: np.ndarray, kp_r: np.ndarray, kp_c: np.ndarray,
                            min_deg: Optional[float] = None, with_parallax: bool = False
                            ) -> Union[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """(N,) depth in the *current* camera of matches triangulated with ``T_cur_ref``; NaN where
        the parallax is below ``min_deg`` (default ``min_triangulation_deg``) or either reprojection
        exceeds the PnP threshold. With ``with_parallax`` also the (N,) parallax in degrees (0 where NaN)."""
        c = self.cfg
        min_deg = c.min_triangulation_deg if min_deg is None else float(min_deg)
        X = triangulate(T, kp_r, kp_c, self.K)
        good = np.isfinite(X).all(1)
        Xs = np.where(good[:, None], X, 1.0)
        Xc = transform(T, Xs)
        good &= (Xs[:, 2] > 0) & (Xc[:, 2] > 0) & (Xc[:, 2] < c.max_depth)
        par = parallax_deg(T, Xs)
        good &= par >= min_deg
        e_ref = np.linalg.norm(project(Xs, self.K) - kp_r, axis=1)
        e_cur = np.linalg.norm(project(Xc, self.K) - kp_c, axis=1)
        good &= (e_ref < c.pnp_max_error) & (e_cur < c.pnp_max_error)
        z = np.where(good, Xc[:, 2], np.nan)
        return (z, np.where(good, par, 0.0)) if with_parallax else z

    def _emit_edge(self, kind: str, i: int, j: int, T_i_j: np.ndarray, est: Optional[dict]) -> None:
        e = {"kind": kind, "i": int(i), "j": int(j), "T_i_j": T_i_j.copy()}
        if est is not None:
            e.update(n_inliers=int(est["n_inliers"]), rmse_px=float(est["rmse"]), depth_median=float(est["depth"]))
        self.new_edges.append(e)

    def _extra_matches(self, kf: Keyframe) -> list[tuple[Keyframe, dict]]:
        """Covisibility estimates from the new keyframe to a few earlier keyframes of its segment;
        their inlier matches join the landmark tracks."""
        older = [k for k in self.keyframes.values() if k.segment == kf.segment and k.kf_id < kf.kf_id]
        older = sorted(older, key=lambda k: -k.kf_id)[1:1 + self.cfg.extra_edges]
        out = []
        for old in older:
            if not self._has_depth(old):
                continue
            T_prior = inv_pose(kf.T_world_cam) @ old.T_world_cam
            # both poses are known: one guided attempt, no unguided retry (it would only add cost)
            est = self._estimate(old, kf.feats, T_prior, fallback=False)
            if est is not None and est["method"] == "pnp":
                self._next_landmark = associate(old, kf, est["matches"][est["inliers"]], self._next_landmark)
                out.append((old, est))
        return out

    def _local_ba(self, kf: Keyframe) -> bool:
        """Sliding-window bundle adjustment ending at the new keyframe; True when it ran."""
        c = self.local_ba_cfg
        if not c.enabled:
            return False
        seg = sorted((k for k in self.keyframes.values() if k.segment == kf.segment), key=lambda k: k.kf_id)
        stats = refine_window(seg[-c.window:], self.K, c)
        if stats is not None:
            self.ba_stats.append(stats)
            self._ba_window = [k.kf_id for k in seg[-c.window:]]
            log.debug("keyframe %d: local BA over %d keyframes, %d points, %d observations (%d outliers), "
                      "rmse %.2f -> %.2f px", kf.kf_id, len(self._ba_window), stats["points"], stats["observations"],
                      stats["outliers"], stats["rmse_before"], stats["rmse_after"])
        return stats is not None

    # ------------------------------------------------------------------ geometry
    def _estimate(self, ref: Keyframe, feats: FrameFeatures, T_prior: Optional[np.ndarray],
                  fallback: bool = True, gate: bool = True) -> Optional[dict]:
        """Match ``feats`` to ``ref`` and estimate ``T_cur_ref``; None when geometry fails.

        With a prior, matching is guided first; ``fallback`` retries unguided when that gave few inliers.
        """
        c = self.cfg
        if len(feats) < c.min_keypoints or len(ref.feats) < c.min_keypoints:
            return None
        kd = ref.feats.kp_depth if ref.feats.kp_depth is not None else np.full(len(ref.feats), np.nan, np.float32)
        tries = ([True, False] if fallback else [True]) if (c.guided and T_prior is not None) else [False]
        best = None
        for guided in tries:
            prior_pix = None
            if guided:
                zz = np.where(np.isfinite(kd), kd, np.nan).astype(np.float64)
                prior_pix = project(transform(T_prior, backproject(ref.feats.keypoints, zz, self.K)), self.K)
            m = match(ref.feats.descriptors, feats.descriptors, ref.feats.kind, c.ratio, c.mutual,
                      prior_pix=prior_pix, radius=c.radius if guided else None, kp_b=feats.keypoints)
            est = self._geometry(ref, feats, m, kd, T_prior, gate)
            if est is not None and (best is None or est["n_inliers"] > best["n_inliers"]):
                best = est
            if best is not None and best["n_inliers"] >= 2 * c.min_inliers:
                break
        return best

    def _geometry(self, ref: Keyframe, feats: FrameFeatures, m: np.ndarray, kd: np.ndarray,
                  T_prior: Optional[np.ndarray] = None, gate: bool = True) -> Optional[dict]:
        c = self.cfg
        if len(m) < c.min_inliers:
            return None
        T_gate = T_prior if gate else None
        kp_r = ref.feats.keypoints[m[:, 0]].astype(np.float64)
        kp_c = feats.keypoints[m[:, 1]].astype(np.float64)
        z = kd[m[:, 0]].astype(np.float64)
        z = np.where(z < c.max_depth, z, np.nan)
        pnp = self._plausible(pose_pnp(kp_r, z, kp_c, self.K, c.pnp_max_error, self.hw, c.min_inliers, self.seed,
                                       c.max_depth), T_gate, "pnp")
        n_p = int(pnp[1].sum()) if pnp is not None else 0
        # the essential matrix wins only with prefer_essential_ratio times PnP's inliers among the
        # matches with depth; when there are not that many such matches it cannot win: skip it
        ess = None
        if pnp is None or c.prefer_essential_ratio * n_p < int(np.isfinite(z).sum()):
            ess = self._plausible(self._essential(kp_r, kp_c, z, c.min_inliers), T_gate, "essential")
        # compare on the matches PnP could use (those with depth): the essential matrix also
        # explains depth-less matches, which says nothing about which pose is better
        n_e = int((ess[1] & np.isfinite(z)).sum()) if ess is not None else 0
        if pnp is None and ess is None:
            ess = self._plausible(self._essential_prior_scale(kp_r, kp_c, T_prior), T_gate, "essential")
            if ess is None:
                return None
        if pnp is not None and not (ess is not None and n_e > c.prefer_essential_ratio * n_p):
            T, inl, method = pnp[0], pnp[1], "pnp"
        else:
            T, inl, method = ess[0], ess[1], "essential"
        zi = z[inl]
        zi = zi[np.isfinite(zi)]
        if method == "pnp" or len(zi):
            good = inl & np.isfinite(z)
            err = reprojection_errors(T, kp_r[good], z[good], kp_c[good], self.K) if good.any() else np.zeros(1)
            err = np.where(np.isfinite(err), err, 10 * c.pnp_max_error)  # behind the camera: capped
            rmse = float(np.sqrt(np.mean(np.minimum(err, 10 * c.pnp_max_error) ** 2)))
        else:
            rmse = c.essential_max_error
        return {"T": T, "inliers": inl, "n_inliers": int(inl.sum()), "matches": m, "method": method,
                "rmse": rmse, "depth": float(np.median(zi)) if len(zi) else 1.0,
                "parallax": median_parallax(kp_r[inl], kp_c[inl])}

    def _essential(self, kp_r: np.ndarray, kp_c: np.ndarray, depth_ref: Optional[np.ndarray], min_inliers: int
                   ) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """``pose_essential`` with this tracker's camera, threshold, seed and RANSAC budget."""
        c = self.cfg
        return pose_essential(kp_r, kp_c, self.K, depth_ref, c.essential_max_error, self.hw, min_inliers, self.seed,
                              max_trials=c.ransac_max_trials)

    def _plausible(self, est: Optional[tuple], T_prior: Optional[np.ndarray], what: str) -> Optional[tuple]:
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

    def _essential_prior_scale(self, kp_r: np.ndarray, kp_c: np.ndarray, T_prior: Optional[np.ndarray]
                               ) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """Essential matrix with the prior's step length: when too few matches have depth for PnP or
        for the scale (a turn onto unmapped structure, mostly far points), rotation and direction
        still come from the images, only the length from the motion model."""
        c = self.cfg
        step = float(np.linalg.norm(T_prior[:3, 3])) if T_prior is not None else 0.0
        if not step > 0:
            return None
        ess = self._essential(kp_r, kp_c, None, 2 * c.min_inliers)
        if ess is None:
            return None
        T, inl = ess
        return scaled_pose(T, step), inl

    # ------------------------------------------------------------------ monocular initialisation
    def _try_init(self, feats: FrameFeatures) -> Optional[dict]:
        """Essential matrix to the depth-less reference with enough parallax -> unit-scale pose + depths."""
        c = self.cfg
        ref = self.ref
        if len(feats) < c.min_keypoints:
            return None
        m = match(ref.feats.descriptors, feats.descriptors, ref.feats.kind, c.ratio, c.mutual)
        if len(m) < c.init_min_points:
            return None
        kp_r = ref.feats.keypoints[m[:, 0]].astype(np.float64)
        kp_c = feats.keypoints[m[:, 1]].astype(np.float64)
        if median_parallax(kp_r, kp_c) < c.init_min_parallax_px:
            return None
        ess = self._essential(kp_r, kp_c, None, c.init_min_points)
        if ess is None:
            return None
        T, inl = ess
        T = scaled_pose(T, self._init_scale)
        # depths in the reference camera: triangulate with the roles swapped
        z_ref = self._triangulated_depth(inv_pose(T), kp_c[inl], kp_r[inl])
        good = np.isfinite(z_ref)
        if good.sum() < c.init_min_points:
            return None
        depth = np.full(len(ref.feats), np.nan, np.float32)
        depth[m[inl][good, 0]] = z_ref[good]
        return {"T": T, "depth": depth}

    def _finish_init(self, index: int, image: np.ndarray, feats: FrameFeatures, timestamp: float,
                     init: dict) -> TrackResult:
        ref = self.ref
        ref.feats.kp_depth = init["depth"]
        pending, self._pending = self._pending, []
        # frames seen while waiting for parallax: now tracked against the triangulated points
        for idx, f, _img, _ts in pending:
            est = self._estimate(ref, f, None)
            pos = next(k for k in range(len(self.results) - 1, -1, -1) if self.results[k].frame_index == idx)
            if est is not None:
                T_ref_cur = inv_pose(est["T"])
                self.results[pos] = TrackResult(idx, ref.T_world_cam @ T_ref_cur, ref.kf_id, T_ref_cur, est["method"],
                                                len(est["matches"]), est["n_inliers"])
        return self._track_with_ref(index, image, feats, timestamp, init["T"], force_kf="initialised")

    # ------------------------------------------------------------------ main entry
    def skip(self, index: int, reason: str) -> TrackResult:
        """Record a frame that could not be read: pose from the motion model, flagged."""
        T = self._motion_prior()
        if self.ref is None:
            res = TrackResult(index, self.T_world_first.copy(), -1, np.eye(4), "skipped", lost=True, reason=reason)
            self.results.append(res)
            return res
        T_cur_ref = np.eye(4) if T is None else T
        T_ref_cur = inv_pose(T_cur_ref)
        res = TrackResult(index, self.ref.T_world_cam @ T_ref_cur, self.ref.kf_id, T_ref_cur, "skipped",
                          lost=True, reason=reason)
        return self._record(res, T_ref_cur)

    def track(self, index: int, image: np.ndarray, feats: FrameFeatures, timestamp: float = 0.0,
              prior: Optional[tuple[int, np.ndarray]] = None) -> TrackResult:
        """Track one frame.

        Args:
            index: frame index in the sequence.
            image: (h, w, 3) uint8 RGB at working resolution (kept by keyframes).
            feats: the frame's features.
            timestamp: seconds.
            prior: ``(kf_id, T_cur_kf)`` pose prior (PoseNet) relative to keyframe ``kf_id``, or None,
                or a callable returning one: it is then called only when the constant-velocity model
                is not enough (no motion yet, or geometry failed with it), which saves network time.
        """
        lazy = callable(prior)
        if self.ref is None:
            if len(feats) < self.cfg.min_keypoints:
                res = TrackResult(index, self.T_world_first.copy(), -1, np.eye(4), "prior", lost=True,
                                  reason=f"{len(feats)} keypoints: waiting for a textured first frame",
                                  extra={"no_pose": True})  # no prior either: slam.pipeline.frame_status "lost"
                self.results.append(res)
                self.n_failures += 1
                return res
            kf = self._add_keyframe(index, image, feats, self.T_world_first, timestamp)
            for r in self.results:  # frames before the first keyframe hang off it
                r.ref_kf = kf.kf_id
            return self._record(TrackResult(index, kf.T_world_cam.copy(), kf.kf_id, np.eye(4), "init",
                                            is_keyframe=True, reason="first keyframe"), np.eye(4))
        if lazy and (self._last is None or not self._has_depth(self.ref)):
            prior, lazy = prior(), False
        T_prior = self._prior(None if lazy else prior)
        # geometry is judged against the constant-velocity model, not against PoseNet: a network
        # trained elsewhere is the less reliable of the two (KITTI with the synthetic model lost more frames)
        learned = prior is not None and not lazy
        if not self._has_depth(self.ref):
            return self._track_uninitialised(index, image, feats, timestamp, T_prior)
        est = self._estimate(self.ref, feats, T_prior, gate=not learned)
        if est is None and lazy:  # the motion model misled guided matching (or nothing matched): ask the prior
            T_prior = self._prior(prior())
            est = self._estimate(self.ref, feats, T_prior, gate=False)
        if est is None:
            return self._track_failed(index, image, feats, timestamp, T_prior)
        self._densify(self.ref, feats, est)
        return self._track_with_ref(index, image, feats, timestamp, est["T"], est=est)

    def _densify(self, ref: Keyframe, feats: FrameFeatures, est: dict) -> None:
        """Monocular: give the reference's depth-less matched keypoints the depth the tracked pose
        triangulates. A keyframe starts with depth only where it matched its predecessor; without
        this the frames after it match ever fewer points with depth and PnP runs dry."""
        kd = ref.feats.kp_depth
        m = est["matches"]
        if ref.feats.depth is not None or kd is None or not len(m):
            return
        need = m[~np.isfinite(kd[m[:, 0]])]
        if not len(need):
            return
        # triangulate with the roles swapped: depths in the reference camera
        z = self._triangulated_depth(inv_pose(est["T"]), feats.keypoints[need[:, 1]].astype(np.float64),
                                     ref.feats.keypoints[need[:, 0]].astype(np.float64), self.cfg.densify_min_deg)
        good = np.isfinite(z)
        kd[need[good, 0]] = z[good]

    def _track_uninitialised(self, index, image, feats, timestamp, T_prior) -> TrackResult:
        init = self._try_init(feats)
        if init is not None:
            return self._finish_init(index, image, feats, timestamp, init)
        self._pending.append((index, feats, image, timestamp))
        if len(self._pending) > self.cfg.init_max_frames and len(feats) >= self.cfg.min_keypoints:
            # no parallax found with this reference: start over from the current frame
            self._pending = []
            return self._new_segment(index, image, feats, timestamp, np.eye(4), "monocular init timed out")
        res = TrackResult(index, self.ref.T_world_cam.copy(), self.ref.kf_id, np.eye(4), "init",
                          reason="monocular initialisation: waiting for parallax")
        return self._record(res, np.eye(4))

    def _track_failed(self, index, image, feats, timestamp, T_prior) -> TrackResult:
        self._fails += 1
        self.n_failures += 1
        T_cur_ref = np.eye(4) if T_prior is None else T_prior
        if self._fails >= self.cfg.lost_after and len(feats) >= self.cfg.min_keypoints:
            return self._new_segment(index, image, feats, timestamp, T_cur_ref, f"lost for {self._fails} frames")
        T_ref_cur = inv_pose(T_cur_ref)
        res = TrackResult(index, self.ref.T_world_cam @ T_ref_cur, self.ref.kf_id, T_ref_cur, "prior", lost=True,
                          reason="geometry failed: pose from the prior")
        log.debug("frame %d: tracking failed, pose from the prior", index)
        return self._record(res, T_ref_cur)

    def _new_segment(self, index, image, feats, timestamp, T_cur_ref, reason) -> TrackResult:
        """Re-initialise: the current frame becomes a keyframe of a new segment, linked by the prior."""
        old = self.ref
        T_ref_cur = inv_pose(T_cur_ref)
        self.segment += 1
        self.n_reinit += 1
        self._fails = 0
        if self._baselines:  # monocular: keep the scale the last segment had
            self._init_scale = float(np.median(self._baselines[-5:]))
        kf = self._add_keyframe(index, image, feats, old.T_world_cam @ T_ref_cur, timestamp)
        if kf.feats.kp_depth is not None and not np.isfinite(kf.feats.kp_depth).any():
            kf.feats.kp_depth = None
        self._emit_edge("prior", old.kf_id, kf.kf_id, T_ref_cur, None)
        log.info("frame %d: %s -> new segment %d (keyframe %d)", index, reason, self.segment, kf.kf_id)
        res = TrackResult(index, kf.T_world_cam.copy(), kf.kf_id, np.eye(4), "prior", is_keyframe=True, lost=True,
                          reason=reason)
        return self._record(res, np.eye(4))

    def _track_with_ref(self, index, image, feats, timestamp, T_cur_ref, est=None, force_kf="") -> TrackResult:
        ref = self.ref
        T_ref_cur = inv_pose(T_cur_ref)
        T_world = ref.T_world_cam @ T_ref_cur
        self._fails = 0
        if est is None:  # from initialisation: measure the edge on the new depths
            est = self._estimate(ref, feats, T_cur_ref)
            if est is None:
                est = {"T": T_cur_ref, "n_inliers": self.cfg.init_min_points, "rmse": 1.0, "depth": 1.0,
                       "matches": np.zeros((0, 2), np.int64), "inliers": np.zeros(0, bool), "method": "essential",
                       "parallax": 0.0}
        usable = int(np.isfinite(ref.feats.kp_depth).sum()) if ref.feats.kp_depth is not None else len(ref.feats)
        make, reason = need_keyframe(self.keyframe_criteria, est["n_inliers"], usable, est["parallax"],
                                     float(np.linalg.norm(T_cur_ref[:3, 3])), est["depth"],
                                     index - ref.frame_index)
        if force_kf:
            make, reason = True, force_kf
        res = TrackResult(index, T_world, ref.kf_id, T_ref_cur, est["method"], len(est["matches"]),
                          est["n_inliers"], reason=reason)
        if not make:
            return self._record(res, T_ref_cur)
        if feats.depth is None and len(est["matches"]):
            feats.kp_depth = self._depth_for_new_keyframe(ref, feats, est)
        kf = self._add_keyframe(index, image, feats, T_world, timestamp)
        self._join_tracks(ref, kf, est)
        extra = self._extra_matches(kf)
        adjusted = self._local_ba(kf)
        self._baselines.append(float(np.linalg.norm((inv_pose(ref.T_world_cam) @ kf.T_world_cam)[:3, 3])))
        # edges from the adjusted poses when the window was adjusted: they then agree with the depths
        # the next frames are tracked on; otherwise the two-view estimates as measured
        for old, e, T_measured in [(ref, est, T_ref_cur)] + [(o, x, inv_pose(x["T"])) for o, x in extra]:
            T_old_kf = inv_pose(old.T_world_cam) @ kf.T_world_cam if adjusted else T_measured
            self._emit_edge("odometry", old.kf_id, kf.kf_id, T_old_kf, e)
        res.T_world_cam = kf.T_world_cam.copy()
        res.ref_kf, res.T_ref_cam, res.is_keyframe = kf.kf_id, np.eye(4), True
        return self._record(res, np.eye(4))

    def _join_tracks(self, ref: Keyframe, kf: Keyframe, est: dict) -> None:
        """Landmark tracks through the accepted matches: the model's inliers, and (monocular) every
        match that triangulated consistently."""
        m = est["matches"]
        if not len(m):
            return
        keep = est["inliers"].copy()
        if kf.feats.depth is None and kf.feats.kp_depth is not None:
            keep |= np.isfinite(kf.feats.kp_depth[m[:, 1]])
        self._next_landmark = associate(ref, kf, m[keep], self._next_landmark)

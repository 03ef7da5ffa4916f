"""Keyframe tracking of one session: each frame against the reference keyframe, new keyframes, edges.

Per frame: a pose prior (constant velocity, or PoseNet when the motion model is not enough), the pose
against the reference keyframe (:mod:`.estimate`), and the keyframe policy (slam.tracking.keyframes). When
geometry fails the pose comes from the prior and the frame is flagged ``lost``; after ``lost_after``
such frames a new keyframe starts a new segment, linked to the old one by the prior, so the run never
stops. Monocular front ends initialise first (:mod:`.initialise`) and give new keyframes triangulated
depths (:mod:`.depth`).

At each new keyframe the last ``local_ba.window`` keyframes of the segment and the landmark tracks
they share are bundle-adjusted (slam.optim.local_ba), the oldest ``local_ba.fixed`` held; the adjusted
depths are what the next frames are tracked on, and the odometry edges the back end gets are the
adjusted relative poses. The keyframes themselves live in the :class:`.store.KeyframeStore`.
"""
from __future__ import annotations

import logging
from typing import Callable, Optional, Union

import numpy as np

from ..geometry_est import inv_pose, nearest_rotation
from ..optim.local_ba import refine_window
from ..schema import KeyframeCriteria, LocalBAConfig, TrackerConfig
from ..types import Edge, FrameFeatures, Keyframe, PoseEstimate, TrackResult
from .depth import densify, new_keyframe_depth
from .estimate import PoseEstimator
from .initialise import Initialisation, try_initialise
from .keyframes import need_keyframe
from .store import KeyframeStore

log = logging.getLogger(__name__)
Prior = Optional[tuple[int, np.ndarray]]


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

    After each :meth:`track`, :meth:`take_new` gives the keyframes and :class:`~slam.types.Edge` s the
    back end should add.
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
        self.store = KeyframeStore(self.K, session, first_kf_id)
        self.estimator = PoseEstimator(self.K, self.hw, cfg, self.seed)
        self.ref: Optional[Keyframe] = None
        self.results: list[TrackResult] = []
        self.new_edges: list[Edge] = []
        self.segment = 0
        self.n_failures = 0          # frames whose pose came from the prior
        self.n_reinit = 0            # new segments started after tracking loss
        self._fails = 0              # consecutive failures
        self._velocity = np.eye(4)   # T_prev_cur of the last two tracked frames
        self._last: Optional[tuple[int, np.ndarray]] = None  # (ref id, T_ref_prev)
        self._pending: list[tuple[int, FrameFeatures, np.ndarray, float]] = []  # monocular init
        self._init_scale = 1.0
        self._baselines: list[float] = []
        self.ba_stats: list[dict] = []  # one entry per local bundle adjustment that ran

    # ------------------------------------------------------------------ state the back end reads
    @property
    def keyframes(self) -> dict[int, Keyframe]:
        return self.store.keyframes

    def take_new(self) -> tuple[list[Keyframe], list[Edge]]:
        """The keyframes and edges made since the last call (the back end adds them)."""
        edges, self.new_edges = self.new_edges, []
        return self.store.take_new(), edges

    def set_keyframe_poses(self, poses: dict[int, np.ndarray]) -> None:
        """Adopt optimised keyframe poses (frames keep their poses relative to their keyframes)."""
        self.store.set_poses(poses)

    # ------------------------------------------------------------------ priors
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

    def _prior(self, prior: Prior) -> Optional[np.ndarray]:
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

    # ------------------------------------------------------------------ keyframes and edges
    def _add_keyframe(self, index: int, image: np.ndarray, feats: FrameFeatures, T_world: np.ndarray,
                      timestamp: float) -> Keyframe:
        self.ref = self.store.add(index, image, feats, T_world, timestamp, self.segment)
        return self.ref

    def _emit_edge(self, kind: str, i: int, j: int, T_i_j: np.ndarray, est: Optional[PoseEstimate]) -> None:
        e = Edge(kind, int(i), int(j), T_i_j.copy())
        if est is not None:
            e.n_inliers, e.rmse_px, e.depth_median = int(est.n_inliers), float(est.rmse), float(est.depth)
        self.new_edges.append(e)

    def _extra_matches(self, kf: Keyframe) -> list[tuple[Keyframe, PoseEstimate]]:
        """Covisibility estimates from the new keyframe to a few earlier keyframes of its segment;
        their inlier matches join the landmark tracks."""
        older = self.store.segment(kf.segment, before=kf.kf_id)[::-1][1:1 + self.cfg.extra_edges]
        out = []
        for old in older:
            if not self._has_depth(old):
                continue
            T_prior = inv_pose(kf.T_world_cam) @ old.T_world_cam
            # both poses are known: one guided attempt, no unguided retry (it would only add cost); only a
            # PnP pose is kept, so without one no essential matrix is tried
            est = self.estimator.estimate(old, kf.feats, T_prior, fallback=False, pnp_only=True)
            if est is not None and est.method == "pnp":
                self.store.join(old, kf, est.matches[est.inliers])
                out.append((old, est))
        return out

    def _local_ba(self, kf: Keyframe) -> bool:
        """Sliding-window bundle adjustment ending at the new keyframe; True when it ran."""
        c = self.local_ba_cfg
        if not c.enabled:
            return False
        window = self.store.segment(kf.segment)[-c.window:]
        adj = refine_window(window, self.K, c)
        if adj is not None:
            self.store.apply(adj)
            stats = adj.stats
            self.ba_stats.append(stats)
            self.store.rigid_window = [k.kf_id for k in window]
            log.debug("keyframe %d: local BA over %d keyframes, %d points, %d observations (%d outliers), "
                      "rmse %.2f -> %.2f px", kf.kf_id, len(window), stats["points"], stats["observations"],
                      stats["outliers"], stats["rmse_before"], stats["rmse_after"])
        return adj is not None

    def _join_tracks(self, ref: Keyframe, kf: Keyframe, est: PoseEstimate) -> None:
        """Landmark tracks through the accepted matches: the model's inliers, and (monocular) every
        match that triangulated consistently."""
        m = est.matches
        if not len(m):
            return
        keep = est.inliers.copy()
        if kf.feats.depth is None and kf.feats.kp_depth is not None:
            keep |= np.isfinite(kf.feats.kp_depth[m[:, 1]])
        self.store.join(ref, kf, m[keep])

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
              prior: Union[Prior, Callable[[], Prior]] = None) -> TrackResult:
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
        if self.ref is None:
            return self._first_frame(index, image, feats, timestamp)
        lazy = callable(prior)
        if lazy and (self._last is None or not self._has_depth(self.ref)):
            prior, lazy = prior(), False
        T_prior = self._prior(None if lazy else prior)
        # geometry is judged against the constant-velocity model, not against PoseNet: a network
        # trained elsewhere is the less reliable of the two (KITTI with the synthetic model lost more frames)
        learned = prior is not None and not lazy
        if not self._has_depth(self.ref):
            return self._track_uninitialised(index, image, feats, timestamp)
        est = self.estimator.estimate(self.ref, feats, T_prior, gate=not learned)
        if est is None and lazy:  # the motion model misled guided matching (or nothing matched): ask the prior
            T_prior = self._prior(prior())
            est = self.estimator.estimate(self.ref, feats, T_prior, gate=False)
        if est is None:
            return self._track_failed(index, image, feats, timestamp, T_prior)
        densify(self.K, self.cfg, self.ref, feats, est)
        return self._track_with_ref(index, image, feats, timestamp, est.T, est=est)

    def _first_frame(self, index: int, image: np.ndarray, feats: FrameFeatures, timestamp: float) -> TrackResult:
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

    # ------------------------------------------------------------------ monocular initialisation
    def _track_uninitialised(self, index, image, feats, timestamp) -> TrackResult:
        init = try_initialise(self.estimator, self.ref, feats, self._init_scale)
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

    def _finish_init(self, index: int, image: np.ndarray, feats: FrameFeatures, timestamp: float,
                     init: Initialisation) -> TrackResult:
        ref = self.ref
        ref.feats.kp_depth = init.depth
        pending, self._pending = self._pending, []
        # frames seen while waiting for parallax: now tracked against the triangulated points
        for idx, f, _img, _ts in pending:
            est = self.estimator.estimate(ref, f, None)
            pos = next(k for k in range(len(self.results) - 1, -1, -1) if self.results[k].frame_index == idx)
            if est is not None:
                T_ref_cur = inv_pose(est.T)
                self.results[pos] = TrackResult(idx, ref.T_world_cam @ T_ref_cur, ref.kf_id, T_ref_cur, est.method,
                                                len(est.matches), est.n_inliers)
        return self._track_with_ref(index, image, feats, timestamp, init.T, force_kf="initialised")

    # ------------------------------------------------------------------ loss and recovery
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

    # ------------------------------------------------------------------ tracked frames
    def _track_with_ref(self, index, image, feats, timestamp, T_cur_ref, est: Optional[PoseEstimate] = None,
                        force_kf: str = "") -> TrackResult:
        ref = self.ref
        T_ref_cur = inv_pose(T_cur_ref)
        self._fails = 0
        if est is None:  # from initialisation: measure the edge on the new depths
            est = self.estimator.estimate(ref, feats, T_cur_ref) or PoseEstimate(
                T=T_cur_ref, matches=np.zeros((0, 2), np.int64), inliers=np.zeros(0, bool),
                n_inliers=self.cfg.init_min_points, method="essential", rmse=1.0, depth=1.0, parallax=0.0)
        usable = int(np.isfinite(ref.feats.kp_depth).sum()) if ref.feats.kp_depth is not None else len(ref.feats)
        make, reason = need_keyframe(self.keyframe_criteria, est.n_inliers, usable, est.parallax,
                                     float(np.linalg.norm(T_cur_ref[:3, 3])), est.depth, index - ref.frame_index)
        if force_kf:
            make, reason = True, force_kf
        res = TrackResult(index, ref.T_world_cam @ T_ref_cur, ref.kf_id, T_ref_cur, est.method, len(est.matches),
                          est.n_inliers, reason=reason)
        if not make:
            return self._record(res, T_ref_cur)
        kf = self._make_keyframe(ref, index, image, feats, timestamp, res.T_world_cam, T_ref_cur, est)
        res.T_world_cam = kf.T_world_cam.copy()
        res.ref_kf, res.T_ref_cam, res.is_keyframe = kf.kf_id, np.eye(4), True
        return self._record(res, np.eye(4))

    def _make_keyframe(self, ref: Keyframe, index: int, image: np.ndarray, feats: FrameFeatures, timestamp: float,
                       T_world: np.ndarray, T_ref_cur: np.ndarray, est: PoseEstimate) -> Keyframe:
        """The frame as a new keyframe: depths (monocular), landmark tracks, covisibility, local BA, edges."""
        if feats.depth is None and len(est.matches):
            feats.kp_depth = new_keyframe_depth(self.K, self.cfg, ref, feats, est)
        kf = self._add_keyframe(index, image, feats, T_world, timestamp)
        self._join_tracks(ref, kf, est)
        extra = self._extra_matches(kf)
        adjusted = self._local_ba(kf)
        self._baselines.append(float(np.linalg.norm((inv_pose(ref.T_world_cam) @ kf.T_world_cam)[:3, 3])))
        # edges from the adjusted poses when the window was adjusted: they then agree with the depths
        # the next frames are tracked on; otherwise the two-view estimates as measured
        for old, e, T_measured in [(ref, est, T_ref_cur)] + [(o, x, inv_pose(x.T)) for o, x in extra]:
            T_old_kf = inv_pose(old.T_world_cam) @ kf.T_world_cam if adjusted else T_measured
            self._emit_edge("odometry", old.kf_id, kf.kf_id, T_old_kf, e)
        return kf

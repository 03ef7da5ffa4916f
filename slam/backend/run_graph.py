"""The back end of one run: its pose graph, its place database, and the closures between them.

Loop closures go into the graph as they are verified. With a reference session, cross-session
closures are verified while the run goes (retrieved by appearance, then also along the
reference's sequence from the last match) but held in ``cross`` until :meth:`RunGraph.merge`
brings the run, solved alone, into the reference world (slam.backend.merge).
"""
from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from ..frontend.matching import match
from ..types import Edge, Keyframe
from . import pose_graph as be
from . import place as pl
from .merge import CrossClosure, MergeConfig, Similarity, merge_sessions

log = logging.getLogger(__name__)


class RunGraph:
    """Pose graph + place database of one run (and its optional reference session)."""

    def __init__(self, cfg: dict, K: np.ndarray, reference: Optional[list[Keyframe]] = None) -> None:
        """``reference``: the keyframes of a saved session at their optimised poses (fixed; read, never moved)."""
        self.cfg = cfg
        self.focal = float(K[0, 0])
        b = cfg["backend"]
        self.graph = be.PoseGraph(robust=b["robust"], robust_param=b["robust_param"])
        self.db = pl.PlaceDatabase(centre_sessions=cfg["place"]["centre_sessions"])
        self.ref_session: Optional[str] = None
        self.kfs: dict[int, Keyframe] = {}
        self.first_live: Optional[int] = None
        self.cross: list[CrossClosure] = []  # held for the merge at the end (backend.session_merge)
        self.ref_poses: dict[int, np.ndarray] = {}
        self.ref_order: list[int] = []
        if reference is not None:
            self.ref_poses = {kf.kf_id: np.asarray(kf.T_world_cam, np.float64) for kf in reference}
            self.ref_order = sorted(self.ref_poses)
            for kf in reference:
                self.graph.add_keyframe(kf.kf_id, self.ref_poses[kf.kf_id], fixed=True)
                self._add_place(kf)
            self.ref_session = reference[0].session if reference else None

    def _add_place(self, kf: Keyframe) -> None:
        pl.keyframe_descriptor(kf)  # cached on kf.feats before the map it pools is dropped
        kf.feats.dense = None  # pooled into global_desc; the full map would cost MBs per keyframe
        self.db.add(kf)
        self.kfs[kf.kf_id] = kf

    def relocalise(self, kf: Keyframe) -> Optional[np.ndarray]:
        """``T_world_cam`` of a live frame in the reference's world, from a verified retrieval, or None."""
        if self.ref_session is None:
            return None
        hit = self._closures(kf, self.ref_session, exclude=0, first=True)
        if not hit:
            return None
        cand_id, T_cand_query = hit[0][:2]
        return self.kfs[cand_id].T_world_cam @ T_cand_query

    def _guided(self, kf: Keyframe) -> list[tuple[int, float]]:
        """Reference keyframes around the last cross-session match (:func:`place.sequence_candidates`), score NaN."""
        p = self.cfg["place"]
        if not self.cross:
            return []
        last = self.cross[-1]
        gap = sum(1 for k, other in self.kfs.items() if other.session == kf.session and k > last.live_id)
        return [(k, float("nan")) for k in pl.sequence_candidates(self.ref_order, last.ref_id, gap,
                                                                    int(p["guided"]), int(p["guided_window"]))]

    def _verify(self, kf: Keyframe, cand: Keyframe, guided: bool) -> Optional[tuple[np.ndarray, int]]:
        """:func:`place.verify_candidate`; candidates proposed by the sequence, not by appearance, must clear
        the stricter ``place.guided_*`` thresholds, retrieved ones of another session ``place.cross_*``."""
        p = self.cfg["place"]
        gate = "guided_" if guided else "cross_" if cand.session != kf.session else ""
        return pl.verify_candidate(kf, cand, match, ratio=p["ratio"], max_error_px=p["max_error_px"],
                                   min_inliers=p[gate + "min_inliers"], min_inlier_ratio=p[gate + "min_inlier_ratio"],
                                   seed=int(self.cfg["seed"]))

    def _closure_sigmas(self, cand_id: int, n_inliers: int) -> np.ndarray:
        """Closure noise: a tracking edge's with the same inliers at the candidate's depth, times
        ``backend.loop_sigma_scale``."""
        depth = self.kfs[cand_id].feats.kp_depth
        d = float(np.nanmedian(depth)) if depth is not None and np.isfinite(depth).any() else 1.0
        return float(self.cfg["backend"]["loop_sigma_scale"]) * be.noise_from_inliers(
            n_inliers, self.cfg["place"]["max_error_px"] / 2, self.focal, d)

    def backfill_cross(self, live_session: str) -> int:
        """Cross-session closures for live keyframes before each match (:func:`place.backward_matches`)."""
        p = self.cfg["place"]
        if not self.cross or self.ref_session is None:
            return 0
        live_ids = sorted(k for k, kf in self.kfs.items() if kf.session == live_session)
        found = pl.backward_matches(live_ids, self.ref_order, {c.live_id: c.ref_id for c in self.cross},
                                    lambda k, c: self._verify(self.kfs[k], self.kfs[c], guided=True),
                                    int(p["guided"]), int(p["guided_window"]))
        for k, c, T, n_in in found:
            self.cross.append(CrossClosure(k, c, T, self._closure_sigmas(c, n_in), n_in))
        return len(found)

    def _closures(self, kf: Keyframe, session: Optional[str], exclude: int, first: bool = False) -> list[tuple]:
        """Verified candidates in retrieval order; ``first``: stop at the first one (each verification is
        seeded on its own, so the first hit is the same either way, without the PnP of the rest)."""
        p = self.cfg["place"]
        out = []  # the query computes and caches kf's global descriptor (place.keyframe_descriptor)
        found = self.db.query(kf, exclude_recent=exclude, top_k=p["top_k"], session=session, min_score=p["min_score"])
        if session is not None and session == self.ref_session:
            seen = {c for c, _ in found}
            found += [(c, sc) for c, sc in self._guided(kf) if c not in seen]
        for cand_id, score in found:
            cand = self.kfs.get(cand_id)
            if cand is None or cand.session == kf.session and session is None and abs(cand_id - kf.kf_id) < exclude:
                continue
            res = self._verify(kf, cand, guided=not np.isfinite(score))
            log.debug("keyframe %d -> %d: score %.3f, %s", kf.kf_id, cand_id, score,
                      "rejected" if res is None else f"{res[1]} inliers")
            if res is not None:
                out.append((cand_id, res.T_cand_query, res.n_inliers, score, res.scale))
                if first:
                    break
        return out

    def add_keyframe(self, kf: Keyframe, soft_anchor: bool) -> None:
        first = self.first_live is None
        if first:
            self.first_live = kf.kf_id
        if first and soft_anchor:
            self.graph.add_keyframe(kf.kf_id, kf.T_world_cam,
                                    prior_sigmas=np.asarray(self.cfg["backend"]["reference_prior_sigmas"], float))
        else:
            self.graph.add_keyframe(kf.kf_id, kf.T_world_cam, fixed=first)

    def add_edge(self, e: Edge) -> None:
        if e.kind == "prior":
            self.graph.add_pose_prior(e.i, e.j, e.T_i_j, np.asarray(self.cfg["backend"]["prior_sigmas"], float))
        else:
            rmse = e.rmse_px if np.isfinite(e.rmse_px) else float(self.cfg["tracker"]["pnp_max_error"])
            depth = e.depth_median if np.isfinite(e.depth_median) and e.depth_median > 0 else 1.0
            sig = be.noise_from_inliers(max(e.n_inliers, 1), rmse, self.focal, depth)
            self.graph.add_odometry(e.i, e.j, e.T_i_j, sig)

    def merge(self, live: dict[int, np.ndarray]) -> Optional[tuple[Similarity, dict[int, np.ndarray]]]:
        """Bring the live session, solved alone (``live``), into the reference world with the held
        cross-session closures (slam.backend.merge); the merged graph replaces the live one. None: nothing to merge."""
        b = self.cfg["backend"]
        mc = MergeConfig(float(b["merge_min_spread"]), float(b["merge_robust_param"]),
                         float(b["merge_live_sigma_scale"]))
        try:
            out = merge_sessions(self.graph, live, self.ref_poses, self.cross, mc)
        except RuntimeError as e:  # gtsam failed on the merged graph: the live session stays on its own
            log.warning("merging into the reference failed (%s); the run keeps its own frame", str(e).strip()[:200])
            return None
        if out is None:
            return None
        sim, poses, self.graph = out
        log.info("merged into the reference: scale %.4g, %d cross-session closures", sim.s, self.graph.n_cross_session)
        return sim, poses

    def detect_closures(self, kf: Keyframe) -> None:
        """Loop closures within the live session and cross-session closures to the reference."""
        p = self.cfg["place"]
        if not p["enabled"]:
            self._add_place(kf)
            return
        live = self._closures(kf, kf.session, exclude=p["exclude_recent"], first=True)
        cross = self._closures(kf, self.ref_session, exclude=0) if self.ref_session is not None else []
        cross = sorted(cross, key=lambda h: -h[2])  # retrieved and guided alike: the best-supported one
        for hits, kind in ((live[:1], "loop"), (cross[:1], "cross_session")):
            for cand_id, T_cand_query, n_in, score, scale in hits:
                sig = self._closure_sigmas(cand_id, n_in)
                if kind == "cross_session":
                    self.cross.append(CrossClosure(kf.kf_id, cand_id, T_cand_query, sig, n_in))
                if kind == "loop" or not self.cfg["backend"]["session_merge"]:
                    self.graph.add_loop(cand_id, kf.kf_id, T_cand_query, sig, kind=kind, scale=scale)
                log.info("keyframe %d: %s closure with keyframe %d (%d inliers, score %.2f)",
                         kf.kf_id, kind, cand_id, n_in, score)
        self._add_place(kf)

"""The end of a run: the final pose-graph solve, the session merge into a reference, the global bundle
adjustment, and every frame's pose from its keyframe's.

A merged run keeps the merge's result; only runs that were not merged get the final bundle adjustment
(see :func:`global_adjust`).
"""
from __future__ import annotations

import logging
from dataclasses import replace
from typing import NamedTuple, Optional

import numpy as np

from ..geometry_est import scaled_pose
from ..optim.global_ba import adjust_all
from ..optim.rotation_factors import rotation_factors
from ..optim.track_linking import link_tracks
from ..schema import GlobalBAConfig, LocalBAConfig, RotationFactorConfig, TrackLinkingConfig
from ..tracking import Tracker
from . import frame_poses as fp
from .run_graph import RunGraph
from .sim3_graph import Sim3Options, solve_sim3

log = logging.getLogger(__name__)


class FinalPoses(NamedTuple):
    poses: np.ndarray               # (N, 4, 4) every tracked frame, after the final optimisation
    poses_graph: np.ndarray         # (N, 4, 4) after the pose graph, before the global adjustment
    kf_poses: dict[int, np.ndarray]  # the live keyframes' final poses
    merge_scale: Optional[float]    # live -> reference unit of the session merge (None: not merged)
    final_adjustment: dict          # statistics of track linking and the global adjustment


def solve_run(tracker: Tracker, bk: RunGraph, cfg: dict, K: np.ndarray) -> FinalPoses:
    """Solve the run's pose graph, merge it into the reference if there is one, adjust, and place every frame."""
    before = {k: kf.T_world_cam.copy() for k, kf in tracker.keyframes.items()}
    # a run with a reference is merged by its own Sim(3) (merge_reference); the others try the Sim(3) solve first
    after, units = (None, None) if bk.ref_poses else sim3_units(tracker, bk, cfg, before)
    merge_scale = None
    if after is None:
        try:
            after = bk.graph.optimize()
        except RuntimeError as e:
            log.warning("final pose-graph solve failed (%s); keeping the tracked keyframe poses", str(e).strip()[:200])
            after = before
        after, merge_scale = merge_reference(tracker, bk, cfg, after)
    s = 1.0 if merge_scale is None else merge_scale
    frame_to_kf = [(r.ref_kf, scaled_pose(r.T_ref_cam, s * (units or {}).get(r.ref_kf, 1.0))) for r in tracker.results]
    graph_poses = np.stack(fp.interpolate_non_keyframes(before, {k: after[k] for k in tracker.keyframes}, frame_to_kf))
    live_after, final_stats = global_adjust(tracker, bk, cfg, K, after, merged=merge_scale is not None, units=units)
    if cfg["backend"]["rescale_non_keyframes"]:  # the segment factors already hold the merge's scale
        tracked = [(r.ref_kf, r.T_ref_cam) for r in tracker.results]
        segments = {k: kf.segment for k, kf in tracker.keyframes.items()}
        scales = fp.segment_scales(before, live_after, segments)
        poses = np.stack(fp.interpolate_non_keyframes(before, live_after, tracked, scales))
    else:
        poses = np.stack(fp.interpolate_non_keyframes(before, live_after, frame_to_kf))
    final_stats["sim3_units"] = None if units is None else [min(units.values()), max(units.values())]
    return FinalPoses(poses, graph_poses, live_after, merge_scale, final_stats)


def sim3_units(tracker: Tracker, bk: RunGraph, cfg: dict, before: dict[int, np.ndarray]
               ) -> tuple[Optional[dict[int, np.ndarray]], Optional[dict[int, float]]]:
    """The run solved in Sim(3) from its tracked poses (``backend.sim3_loops``): the keyframes' poses and
    units, with their depths moved to those units; (None, None) when off, when no closure measured a scale, or
    when gtsam failed (the caller solves in SE(3))."""
    b = cfg["backend"]
    if not b["sim3_loops"]:
        return None, None
    opts = Sim3Options(float(b["sim3_odometry_scale_sigma"]), float(b["sim3_prior_scale_sigma"]),
                       float(b["sim3_loop_scale_sigma"]))
    try:
        out = solve_sim3(bk.graph, before, opts)
    except RuntimeError as e:
        log.warning("Sim(3) solve failed (%s); solving in SE(3)", str(e).strip()[:200])
        return None, None
    if out is None:
        return None, None
    units = {k: s for k, (_, s) in out.items()}
    tracker.store.rescale_depth(units)
    log.info("Sim(3) solve over %d closures with a scale: keyframe units %.3f-%.3f", len(bk.graph.loop_scales()),
             min(units.values()), max(units.values()))
    return {k: T for k, (T, _) in out.items()}, units


def global_adjust(tracker: Tracker, bk: RunGraph, cfg: dict, K: np.ndarray, after: dict, merged: bool = False,
                  units: Optional[dict[int, float]] = None) -> tuple[dict[int, np.ndarray], dict]:
    """Final bundle adjustment of the live keyframes from the pose-graph solution ``after`` (``units``: each
    keyframe's unit of length after a Sim(3) solve, which the graph's edges are converted by).

    Returns the live keyframe poses (the pose-graph ones if the adjustment is off, fails, or follows a
    session merge) and the statistics ``{"track_linking": ...,
    "global_ba": ...}`` (None where a stage did not run).

    Why not after a merge: the merge bends the live run onto its closures with loosened tracking
    edges, so its depths no longer fit its poses (a much larger reprojection RMSE before the
    adjustment than without a merge), and the adjustment undoes the bend: on synthetic night against
    the day run (defeat) the ATE got worse or stayed the same, never better (docs/experiments.md).
    """
    tracker.store.set_poses({k: after[k] for k in tracker.keyframes}, keep_window_rigid=False)
    live = sorted(tracker.keyframes.values(), key=lambda k: k.kf_id)
    gba = GlobalBAConfig(**cfg["global_ba"])
    if merged:  # as if the stage were off: no linking, no adjustment
        log.info("global bundle adjustment skipped after the session merge")
        gba = replace(gba, enabled=False)
    anchors = {k: after[k] for k in bk.graph.fixed_ids if k not in tracker.keyframes}
    link = TrackLinkingConfig(**cfg["track_linking"])
    st = None
    if link.enabled and gba.applies(len(live)):
        links = link_tracks(live, K, tracker.hw, link)
        tracker.store.relink(links)
        st = links.stats
        log.info("track linking: %d keyframe pairs, %d matches, %d conflicts, %.2f observations per track",
                 st["pairs"], st["matches"], st["conflicts"], st["mean_length"])
    factors = bk.graph.relative_factors(units)
    rot = RotationFactorConfig(**cfg["rotation_factors"])
    if rot.enabled and gba.applies(len(live)):
        extra = rotation_factors(live, K, rot, tracker.hw, int(cfg["seed"]))
        log.info("%d two-view rotation factors for the final adjustment", len(extra))
        factors = factors + extra
    try:
        adj = adjust_all(live, K, factors, anchors, gba, LocalBAConfig(**cfg["local_ba"]))
    except RuntimeError as e:  # gtsam failed inside the solve: nothing was applied
        log.warning("global bundle adjustment failed (%s); keeping the pose-graph poses", str(e).strip()[:200])
        adj = None
    stats = adj.stats if adj is not None else None
    if adj is not None:
        tracker.store.apply(adj)
        log.info("global bundle adjustment: %d keyframes, %d points, rmse %.2f -> %.2f px, %d outliers",
                 len(live), stats["points"], stats["rmse_before"], stats["rmse_after"], stats["outliers"])
        if "focal_after" in stats:
            log.info("global bundle adjustment: focal length %.2f -> %.2f px", stats["focal_before"], stats["focal_after"])
    return {kf.kf_id: np.asarray(kf.T_world_cam, np.float64) for kf in live}, {"track_linking": st, "global_ba": stats}


def merge_reference(tracker: Tracker, bk: RunGraph, cfg: dict, after: dict) -> tuple[dict, Optional[float]]:
    """Keyframe poses after the session merge (``backend.session_merge``) and its scale, or ``after``
    and None when there is nothing to merge. Merged keyframes' depths move to the reference's unit."""
    if not bk.cross or not cfg["backend"]["session_merge"]:
        return after, None
    n = bk.backfill_cross(tracker.session)
    if n:
        log.info("%d more cross-session closures walking back from the matches", n)
    merged = bk.merge({k: after[k] for k in tracker.keyframes})
    if merged is None:
        return after, None
    tracker.store.rescale_depth(merged[0].s)   # merged keyframes' depths in the reference's unit
    return merged[1], merged[0].s

"""Merging a live session into its reference run: a Sim(3), then one pose graph over both.

Why not SE(3) closures alone: a monocular session's unit of length is its own. With the learned
depth nearly flat, the day and night runs of the synthetic town came out an order of magnitude
apart in metres per unit (docs/experiments.md), so rigid cross-session closures pulled each night
keyframe towards a place much too far from its neighbours and the pose graph had to break either the
closures or the odometry.

So the live run is first solved on its own. The verified cross-session closures each imply a pose
of a live keyframe in the reference's world; a similarity ``(s, R, t)`` fitted to those poses
brings the whole live graph over (translations of its edges scaled by ``s``), and one graph with
the reference fixed and the closures under their robust kernel is solved from there. One closure
fixes only a rigid transform (``s`` stays 1); the scale needs closures spread along the run.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..geometry_est import nearest_rotation
from .pose_graph import PoseGraph, scaled_edge


@dataclass
class CrossClosure:
    """A verified cross-session closure: ``T_ref_live`` maps the live keyframe into the reference keyframe."""

    live_id: int
    ref_id: int
    T_ref_live: np.ndarray  # (4, 4), translation in the reference's units
    sigmas: np.ndarray      # (6,) rotation (rad) then translation
    n_inliers: int


@dataclass
class Similarity:
    """``x -> s R x + t``: live world to reference world."""

    s: float
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)

    def pose(self, T: np.ndarray) -> np.ndarray:
        """(4, 4) live ``T_world_cam`` -> reference ``T_world_cam`` (the camera keeps its own unit-free rotation)."""
        out = np.eye(4)
        out[:3, :3] = self.R @ T[:3, :3]
        out[:3, 3] = self.s * self.R @ T[:3, 3] + self.t
        return out


def fit_similarity(live: list[np.ndarray], implied: list[np.ndarray], min_spread: float) -> Similarity:
    """Similarity taking the live poses of closed keyframes onto the poses the closures imply.

    Args:
        live: (4, 4) ``T_world_cam`` of the closed keyframes in the live world.
        implied: (4, 4) the same keyframes' poses in the reference world (reference pose @ closure).
        min_spread: the scale is fitted only if the live positions spread (RMS distance from their
            mean) by at least this much; otherwise ``s = 1`` and the fit is rigid.

    Returns:
        the similarity; rotation is the chordal mean of the per-closure rotations, then ``s`` and
        ``t`` minimise the squared position error under that rotation.
    """
    if not live or len(live) != len(implied):
        raise ValueError(f"fit_similarity: need as many implied as live poses (>= 1), "
                         f"got {len(implied)} and {len(live)}")
    R = nearest_rotation(sum(D[:3, :3] @ N[:3, :3].T for N, D in zip(live, implied)))
    n = np.array([N[:3, 3] for N in live])
    d = np.array([D[:3, 3] for D in implied])
    nc, dc = n - n.mean(0), d - d.mean(0)
    spread2 = float((nc ** 2).sum(1).mean())
    s = 1.0
    if len(live) >= 2 and spread2 >= min_spread ** 2:
        num = float(((nc @ R.T) * dc).sum())
        if num > 0:
            s = num / (spread2 * len(live))
    return Similarity(s, R, d.mean(0) - s * R @ n.mean(0))


def robust_similarity(live: list[np.ndarray], implied: list[np.ndarray], min_spread: float,
                      max_residual: float = 3.0) -> tuple[Similarity, np.ndarray]:
    """:func:`fit_similarity`, refitted once without the closures whose position residual exceeds
    ``max_residual`` times the median (a wrong closure that passed verification); returns the fit
    and the (M,) bool mask of the closures it kept."""
    sim = fit_similarity(live, implied, min_spread)
    keep = np.ones(len(live), bool)
    if len(live) >= 4:
        res = np.array([np.linalg.norm(sim.pose(N)[:3, 3] - D[:3, 3]) for N, D in zip(live, implied)])
        keep = res <= max_residual * max(float(np.median(res)), 1e-12)
        if not keep.all():
            sim = fit_similarity([N for N, k in zip(live, keep) if k], [D for D, k in zip(implied, keep) if k],
                                 min_spread)
    return sim, keep


@dataclass
class MergeConfig:
    """Session merge (the config's ``backend.merge_*``, slam.schema)."""

    min_spread: float = 0.1     # closures' least spread, as a fraction of the live run's, to fit a scale
    robust_param: float = 3.0   # kernel width of the closures in the merged graph (whitened units)
    live_sigma_scale: float = 4.0  # the live run's edges count this much looser than they claim


def merged_graph(graph: PoseGraph, live_poses: dict[int, np.ndarray], ref_poses: dict[int, np.ndarray],
                 closures: list[CrossClosure], sim: Similarity, cfg: MergeConfig = MergeConfig()) -> PoseGraph:
    """One pose graph over both sessions, live part carried over by ``sim``.

    Args:
        graph: the live session's graph (its keyframes and relative edges; its priors are dropped:
            the fixed reference and the closures hold the gauge now).
        live_poses: ``kf_id -> T_world_cam`` of the live keyframes solved alone (live world).
        ref_poses: the reference keyframes (fixed).
        closures: the cross-session closures to add.
        sim: live world -> reference world.
        cfg: the closures' kernel width and how much the live edges are loosened. Why loosen: on
            the synthetic night run the tracking edges' errors against ground truth are several
            times what a Gaussian 6-dof error would give (about 2.4 sigma; docs/experiments.md), so
            at face value they outvote every closure and the merged run keeps its own drift.
    """
    out = PoseGraph(robust=graph.robust, robust_param=cfg.robust_param)
    for k, T in ref_poses.items():
        out.add_keyframe(k, T, fixed=True)
    for k in graph.keyframe_ids:
        if k in live_poses:
            out.add_keyframe(k, sim.pose(live_poses[k]))
    for kind, i, j, T, sig in graph.edges():
        if i in live_poses and j in live_poses:
            T_s, sig_s = scaled_edge(T, sig, sim.s)
            sig_s = sig_s * cfg.live_sigma_scale
            if kind == "odometry":
                out.add_odometry(i, j, T_s, sig_s)
            elif kind == "pose_prior":
                out.add_pose_prior(i, j, T_s, sig_s)
            else:
                out.add_loop(i, j, T_s, sig_s, kind=kind)
    for c in closures:
        out.add_loop(c.ref_id, c.live_id, c.T_ref_live, c.sigmas, kind="cross_session")
    return out


def merge_sessions(graph: PoseGraph, live_poses: dict[int, np.ndarray], ref_poses: dict[int, np.ndarray],
                   closures: list[CrossClosure], cfg: MergeConfig = MergeConfig()
                   ) -> Optional[tuple[Similarity, dict[int, np.ndarray], PoseGraph]]:
    """Bring a live session solved alone into its reference: (similarity, merged poses of every keyframe, merged graph).

    None when no closure touches a live keyframe.
    """
    closures = [c for c in closures if c.live_id in live_poses and c.ref_id in ref_poses]
    if not closures:
        return None
    live = [live_poses[c.live_id] for c in closures]
    implied = [ref_poses[c.ref_id] @ c.T_ref_live for c in closures]
    pos = np.array([T[:3, 3] for T in live_poses.values()])
    extent = float(np.sqrt(((pos - pos.mean(0)) ** 2).sum(1).mean()))
    sim, keep = robust_similarity(live, implied, cfg.min_spread * extent)
    merged = merged_graph(graph, live_poses, ref_poses, [c for c, k in zip(closures, keep) if k], sim, cfg)
    return sim, merged.optimize(), merged

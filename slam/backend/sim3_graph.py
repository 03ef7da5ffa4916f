"""A Sim(3) solve of one run's keyframe graph, for loops that must correct the scale a monocular run drifted.

Why: a monocular run's unit of length drifts along the way, so at a loop closure the two ends measure
length differently. An SE(3) closure can only say where the ends are, so the pose graph bends the loop
shut at the run's drifted scale; a Sim(3) closure also says how long one end's unit is in the other's
(:func:`slam.backend.place.closure_scale`), and the solve spreads that change of unit along the loop
(as ORB-SLAM's essential-graph correction does). Each keyframe gets a similarity ``x_world = s R x_cam + t``:
its pose ``(R, t)`` and the length ``s`` of its unit in the world's.

Edges: tracking odometry and PoseNet priors keep the unit (scale 1, log-scale sigma
``odometry_scale_sigma`` and ``prior_scale_sigma``), loop closures with a measured scale carry it
(``loop_scale_sigma``), loop closures without one are left out. The first keyframe (the run's gauge) is
held, scale included. gtsam's ``Similarity3`` maps ``p -> s (R p + t')``, so ``t' = t / s`` here.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import gtsam
import numpy as np

from ..schema import BackendConfig
from .pose_graph import FIXED_SIGMAS, PoseGraph

SIM3_FIXED_SIGMAS = np.full(7, FIXED_SIGMAS[0])


@dataclass(frozen=True)
class Sim3Options:
    """The config's ``backend.sim3_*`` (slam.schema)."""

    odometry_scale_sigma: float = BackendConfig.sim3_odometry_scale_sigma  # log-scale change per tracking edge
    prior_scale_sigma: float = BackendConfig.sim3_prior_scale_sigma        # the same for prior edges
    loop_scale_sigma: float = BackendConfig.sim3_loop_scale_sigma          # log of a closure's measured scale
    robust_param: float = 3.0            # Huber width of the closures (whitened units)


def to_sim3(T: np.ndarray, s: float) -> gtsam.Similarity3:
    """(4, 4) pose ``(R, t)`` and scale ``s`` (``x -> s R x + t``) as a gtsam ``Similarity3``."""
    T = np.asarray(T, np.float64)
    return gtsam.Similarity3(gtsam.Rot3(T[:3, :3]), T[:3, 3] / s, float(s))


def from_sim3(S: gtsam.Similarity3) -> tuple[np.ndarray, float]:
    """Inverse of :func:`to_sim3`: ((4, 4) pose, scale)."""
    T = np.eye(4)
    T[:3, :3] = S.rotation().matrix()
    T[:3, 3] = S.scale() * np.asarray(S.translation(), np.float64)
    return T, float(S.scale())


def _key(kf_id: int) -> int:
    return gtsam.symbol("s", int(kf_id))


def _edge_factor(i: int, j: int, T: np.ndarray, sig: np.ndarray, scale: float, scale_sigma: float,
                 robust: Optional[float]) -> gtsam.BetweenFactorSimilarity3:
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[sig, scale_sigma])
    if robust is not None:
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(robust), noise)
    return gtsam.BetweenFactorSimilarity3(_key(i), _key(j), to_sim3(T, scale), noise)


def solve_sim3(graph: PoseGraph, poses: dict[int, np.ndarray], opts: Sim3Options = Sim3Options(),
               max_iterations: int = 100) -> Optional[dict[int, tuple[np.ndarray, float]]]:
    """Solve the run's graph in Sim(3) from ``poses`` (``kf_id -> T_world_cam``, unit scale).

    Returns:
        ``kf_id -> (T_world_cam (4, 4), s)``, or None when no closure carries a scale (the SE(3) solve is
        then the same problem) or the graph has a keyframe no edge reaches.
    Raises:
        RuntimeError: gtsam failed (the caller keeps its SE(3) solution).
    """
    scales = graph.loop_scales()
    if not scales:
        return None
    g, init = gtsam.NonlinearFactorGraph(), gtsam.Values()
    ids = [k for k in graph.keyframe_ids if k in poses]
    for k in ids:
        init.insert(_key(k), to_sim3(poses[k], 1.0))
    first = ids[0]
    g.add(gtsam.PriorFactorSimilarity3(_key(first), to_sim3(poses[first], 1.0),
                                       gtsam.noiseModel.Diagonal.Sigmas(SIM3_FIXED_SIGMAS)))
    sigma = {"odometry": opts.odometry_scale_sigma, "pose_prior": opts.prior_scale_sigma}
    for kind, i, j, T, sig in graph.edges():
        if i not in poses or j not in poses:
            continue
        if kind in sigma:
            g.add(_edge_factor(i, j, T, sig, 1.0, sigma[kind], None))
        elif kind == "loop" and (i, j) in scales:
            g.add(_edge_factor(i, j, T, sig, scales[(i, j)], opts.loop_scale_sigma, opts.robust_param))
    if set(g.keyVector()) != {_key(k) for k in ids}:
        return None
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    result = gtsam.LevenbergMarquardtOptimizer(g, init, params).optimize()
    return {k: from_sim3(result.atSimilarity3(_key(k))) for k in ids}

"""Keyframe pose graph on gtsam: odometry, PoseNet priors, loop and cross-session closures.

One ``Pose3`` variable per keyframe holds ``T_world_cam``. Factors:

- tracking odometry: ``BetweenFactorPose3`` with a Gaussian noise from the inlier statistics
  (:func:`noise_from_inliers`);
- PoseNet priors between keyframes: ``BetweenFactorPose3`` with their own (larger) noise;
- loop and cross-session closures: ``BetweenFactorPose3`` under a robust kernel (Cauchy or Huber),
  because a single wrong closure accepted by place recognition must not bend the whole trajectory;
- fixed keyframes (the first one, or reference keyframes loaded from a saved day run): a
  ``PriorFactorPose3`` with tiny sigmas, so the night run lands in the day run's frame.

While the system runs, :meth:`PoseGraph.update` takes one iSAM2 step per new keyframe; at the end
:meth:`PoseGraph.optimize` runs a batch Levenberg-Marquardt solve from the current estimate.
gtsam's ``Pose3`` tangent order is rotation (rad) then translation (m): every ``sigmas`` here follows it.
"""
from __future__ import annotations

from typing import Iterable, Optional

import gtsam
import numpy as np

from ..geometry_est import nearest_rotation, scaled_pose

# Sigmas of a fixed keyframe's prior: small enough to pin it, large enough to keep the system well conditioned.
FIXED_SIGMAS = np.full(6, 1e-5)
# Floor of every edge sigma: a thousand PnP inliers at 0.3 px give ~3e-5 rad; much smaller sigmas next to
# loose PoseNet priors (0.05 rad) make the information matrix so ill-conditioned that iSAM2's Cholesky
# reports "Indeterminate linear system".
MIN_SIGMA = 1e-5
ROBUST_KERNELS = ("cauchy", "huber", "none")


def _key(kf_id: int) -> int:
    return gtsam.symbol("x", int(kf_id))


def _check_pose(T: np.ndarray, what: str) -> gtsam.Pose3:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"{what}: expected a finite (4, 4) pose, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise ValueError(f"{what}: rotation block is not a rotation (R^T R != I or det < 0)")
    # poses read from text files carry rounding: project onto SO(3) so gtsam gets an exact rotation
    T = T.copy()
    T[:3, :3] = nearest_rotation(R)
    return gtsam.Pose3(T)


def _check_sigmas(sigmas: Iterable[float], what: str) -> np.ndarray:
    s = np.asarray(sigmas, dtype=np.float64).reshape(-1)
    if s.shape != (6,) or not np.isfinite(s).all() or (s <= 0).any():
        raise ValueError(f"{what}: expected 6 positive sigmas (rot rad x3, trans m x3), got {s.tolist()}")
    return np.maximum(s, MIN_SIGMA)


def noise_from_inliers(n_inliers: int, reproj_rmse_px: float, focal: float, depth_median: float,
                       min_rmse_px: float = 0.3) -> np.ndarray:
    """Sigmas of a tracking edge from the PnP / essential inlier statistics.

    A bearing measured with ``rmse`` pixels of error has an angular error of ``rmse / focal`` rad;
    averaging ``n`` inliers shrinks it by ``sqrt(n)``. The translation error is that angle times the
    scene depth, three times larger along the optical axis (depth is the weakly observed direction).

    Returns:
        (6,) float64 sigmas: rotation (rad) x3 then translation (m, camera frame) x3.
    """
    if n_inliers <= 0 or focal <= 0 or depth_median <= 0 or not np.isfinite([reproj_rmse_px, focal, depth_median]).all():
        raise ValueError(f"noise_from_inliers: need n_inliers > 0, focal > 0, depth_median > 0 "
                         f"(got {n_inliers}, {focal}, {depth_median}) and a finite rmse ({reproj_rmse_px})")
    ang = max(float(reproj_rmse_px), min_rmse_px) / float(focal) / np.sqrt(float(n_inliers))
    trans = ang * float(depth_median) * np.array([1.0, 1.0, 3.0])
    return np.concatenate([np.full(3, ang), trans])


def scaled_edge(T_i_j: np.ndarray, sigmas: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """A relative pose and its sigmas in units ``s`` times larger: translation and its sigmas scale, rotation not."""
    T = scaled_pose(T_i_j, s)
    sig = np.array(sigmas, np.float64)
    sig[3:] *= s
    return T, sig


def _robust(base: gtsam.noiseModel.Base, kernel: str, k: float) -> gtsam.noiseModel.Base:
    if kernel == "none":
        return base
    est = gtsam.noiseModel.mEstimator.Cauchy.Create(k) if kernel == "cauchy" else gtsam.noiseModel.mEstimator.Huber.Create(k)
    return gtsam.noiseModel.Robust.Create(est, base)


class PoseGraph:
    """A gtsam pose graph over keyframes, solved incrementally (iSAM2) and in batch (LM).

    Args:
        robust: kernel of loop / cross-session closures: "cauchy", "huber" or "none".
        robust_param: kernel width ``k`` in whitened units (residual / sigma); the default is
            the config's ``backend.robust_param`` (slam.schema). A correct 6-dof closure has a
            whitened norm around sqrt(6) ~ 2.4, so ``k`` near 3 keeps it at full weight while a
            smaller ``k`` down-weights closures harder; on gtsam's KITTI 00 VO data Cauchy with
            k = 1 dropped correct closures (docs/experiments.md).
        relinearize_threshold: iSAM2 relinearisation threshold.
    """

    def __init__(self, robust: str = "cauchy", robust_param: float = 1.0,
                 relinearize_threshold: float = 0.01) -> None:
        if robust not in ROBUST_KERNELS:
            raise ValueError(f"PoseGraph: robust must be one of {ROBUST_KERNELS}, got {robust!r}")
        if robust_param <= 0:
            raise ValueError(f"PoseGraph: robust_param must be > 0, got {robust_param}")
        self.robust, self.robust_param = robust, float(robust_param)
        self._graph = gtsam.NonlinearFactorGraph()     # every non-closure factor, for the batch solve
        # iSAM2 cannot revisit a closure it has down-weighted, so it uses the convex Huber kernel;
        # a redescending Cauchy is only applied in the batch solve, warm-started from Huber.
        self._isam_kernel = "none" if robust == "none" else "huber"
        self._values = gtsam.Values()                  # initial guesses of every keyframe
        self._new_graph = gtsam.NonlinearFactorGraph()  # not yet given to iSAM2
        self._new_values = gtsam.Values()
        self._isam_params = gtsam.ISAM2Params()
        self._isam_params.setRelinearizeThreshold(relinearize_threshold)
        self._isam_params.relinearizeSkip = 1  # keyframes are few: relinearise at every step
        self._isam = gtsam.ISAM2(self._isam_params)
        self._given: set[int] = set()                  # keys iSAM2 holds
        self._current: Optional[gtsam.Values] = None   # latest solution (iSAM2 or LM)
        self._ids: list[int] = []
        self._fixed: set[int] = set()
        self._has_prior = False
        self._counts = {"odometry": 0, "pose_prior": 0, "loop": 0, "cross_session": 0}
        self._edges: list[tuple] = []                  # (kind, i, j, Pose3, sigmas) of every relative factor
        self._loop_scales: dict[tuple[int, int], float] = {}  # (i, j) -> j's unit in i's (slam.backend.sim3_graph)

    # ---------------------------------------------------------------- building
    def add_keyframe(self, kf_id: int, T_world_cam: np.ndarray, fixed: bool = False,
                     prior_sigmas: Optional[np.ndarray] = None) -> None:
        """Add a keyframe variable with initial guess ``T_world_cam``.

        ``fixed`` pins it with a tight prior (first keyframe, reference-session keyframes);
        ``prior_sigmas`` instead adds a soft prior, e.g. to anchor a night run's first keyframe
        while cross-session closures are still free to move it into the reference frame.
        """
        kf_id = int(kf_id)
        if kf_id in self._ids:
            raise ValueError(f"PoseGraph.add_keyframe: keyframe {kf_id} already exists (ids must be unique across sessions)")
        pose = _check_pose(T_world_cam, f"PoseGraph.add_keyframe({kf_id})")
        self._ids.append(kf_id)
        self._values.insert(_key(kf_id), pose)
        self._new_values.insert(_key(kf_id), pose)
        if fixed or prior_sigmas is not None:
            sig = FIXED_SIGMAS if fixed else _check_sigmas(prior_sigmas, f"prior of keyframe {kf_id}")
            self._add(gtsam.PriorFactorPose3(_key(kf_id), pose, gtsam.noiseModel.Diagonal.Sigmas(sig)))
            self._has_prior = True
            if fixed:
                self._fixed.add(kf_id)

    def add_odometry(self, i: int, j: int, T_i_j: np.ndarray, sigmas: np.ndarray) -> None:
        """Tracking edge: ``T_i_j = inv(T_world_i) @ T_world_j``, Gaussian noise ``sigmas``."""
        self._between(i, j, T_i_j, sigmas, robust=False, kind="odometry")

    def add_pose_prior(self, i: int, j: int, T_i_j: np.ndarray, sigmas: np.ndarray) -> None:
        """PoseNet prior between keyframes (give it larger sigmas than tracking)."""
        self._between(i, j, T_i_j, sigmas, robust=False, kind="pose_prior")

    def add_loop(self, i: int, j: int, T_i_j: np.ndarray, sigmas: np.ndarray, kind: str = "loop",
                 scale: float = float("nan")) -> None:
        """Loop ("loop") or cross-session ("cross_session") closure under the robust kernel.

        ``scale``: j's unit of length in i's (slam.backend.place.closure_scale), kept for a Sim(3)
        solve (:meth:`loop_scales`); the SE(3) graph ignores it. NaN: unknown.
        """
        if kind not in ("loop", "cross_session"):
            raise ValueError(f"PoseGraph.add_loop: kind must be 'loop' or 'cross_session', got {kind!r}")
        if np.isfinite(scale) and scale <= 0:
            raise ValueError(f"PoseGraph.add_loop({i}, {j}): scale must be positive or NaN, got {scale}")
        self._between(i, j, T_i_j, sigmas, robust=True, kind=kind)
        if np.isfinite(scale):
            self._loop_scales[(int(i), int(j))] = float(scale)

    def loop_scales(self) -> dict[tuple[int, int], float]:
        """``(i, j) -> scale`` of the closures added with a known relative scale."""
        return dict(self._loop_scales)

    def _between(self, i: int, j: int, T_i_j: np.ndarray, sigmas: np.ndarray, robust: bool, kind: str) -> None:
        for k in (i, j):
            if int(k) not in self._ids:
                raise ValueError(f"PoseGraph.add_{kind}({i}, {j}): keyframe {k} was not added")
        meas = _check_pose(T_i_j, f"PoseGraph.add_{kind}({i}, {j})")
        sig = _check_sigmas(sigmas, f"{kind} edge ({i}, {j})")
        self._counts[kind] += 1
        self._edges.append((kind, int(i), int(j), meas, sig))
        if robust:
            self._new_graph.add(self._closure_factor((int(i), int(j), meas, sig), self._isam_kernel))
        else:
            self._add(gtsam.BetweenFactorPose3(_key(i), _key(j), meas, gtsam.noiseModel.Diagonal.Sigmas(sig)))

    def closures(self) -> list[tuple[str, int, int]]:
        """(kind, i, j) of every loop ("loop") and cross-session ("cross_session") closure in the graph."""
        return [(kind, i, j) for kind, i, j, _, _ in self._edges if kind in ("loop", "cross_session")]

    @property
    def _closures(self) -> list[tuple]:
        """(i, j, Pose3, sigmas) of every loop and cross-session closure: the kernel is chosen per solve."""
        return [(i, j, meas, sig) for kind, i, j, meas, sig in self._edges if kind in ("loop", "cross_session")]

    def _closure_factor(self, closure: tuple, kernel: str) -> gtsam.BetweenFactorPose3:
        i, j, meas, sig = closure
        noise = _robust(gtsam.noiseModel.Diagonal.Sigmas(sig), kernel, self.robust_param)
        return gtsam.BetweenFactorPose3(_key(i), _key(j), meas, noise)

    def _full_graph(self, kernel: str) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph(self._graph)
        for c in self._closures:
            g.add(self._closure_factor(c, kernel))
        return g

    def _add(self, factor) -> None:
        # base factors (priors, odometry, PoseNet priors) go to both the batch and the iSAM2 graph
        self._graph.add(factor)
        self._new_graph.add(factor)

    # ---------------------------------------------------------------- solving
    def _ensure_anchor(self) -> None:
        # Without any prior the gauge is free and the linear system singular: pin the first keyframe.
        if not self._has_prior and self._ids:
            first = self._ids[0]
            self._add(gtsam.PriorFactorPose3(_key(first), self._values.atPose3(_key(first)),
                                             gtsam.noiseModel.Diagonal.Sigmas(FIXED_SIGMAS)))
            self._fixed.add(first)
            self._has_prior = True

    def update(self, extra_iterations: int = 0) -> None:
        """One iSAM2 step with the keyframes and factors added since the last step.

        ``extra_iterations`` more relinearisation steps help after a loop closure moved many poses.
        A keyframe no factor touches yet stays pending (iSAM2 would find the system indeterminate).
        If gtsam still throws, iSAM2 is rebuilt from the whole graph (then from a damped batch
        solve); if that fails too, everything is left pending for the next call and a
        RuntimeError is raised, so the object stays usable either way.
        """
        self._ensure_anchor()
        if self._new_graph.size() or self._new_values.size():
            try:
                self._isam_step(self._new_graph, self._new_values)
            except RuntimeError as e:
                self._rebuild(str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__)
        elif self._current is None:
            return
        for _ in range(extra_iterations):
            self._isam.update()
        self._current = self._isam.calculateEstimate()

    def _isam_step(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """Give iSAM2 ``graph`` and the values it references; unreferenced values stay pending."""
        touched = self._given | set(graph.keyVector())
        ready, held = gtsam.Values(), gtsam.Values()
        for k in values.keys():
            (ready if k in touched else held).insert(k, values.atPose3(k))
        self._isam.update(graph, ready)
        self._given |= set(ready.keys())
        self._new_graph, self._new_values = gtsam.NonlinearFactorGraph(), held

    def _reset_isam(self) -> None:
        """Fresh iSAM2 with every factor and keyframe pending (a consistent state to retry from)."""
        self._isam = gtsam.ISAM2(self._isam_params)
        self._given = set()
        self._new_graph = self._full_graph(self._isam_kernel)
        self._new_values = self._initial_for_solve()

    def _rebuild(self, why: str) -> None:
        self._reset_isam()
        try:  # a fresh factorisation from the current estimate often succeeds where the update failed
            self._isam_step(self._new_graph, self._new_values)
            return
        except RuntimeError:
            self._reset_isam()
        try:  # Levenberg-Marquardt is damped: it copes with a nearly singular step
            self.optimize()
        except RuntimeError as e2:
            self._reset_isam()
            raise RuntimeError(f"PoseGraph.update: iSAM2 failed ({why}) and the batch solve failed too "
                               f"({str(e2).strip()[:200]}); the graph is kept, nothing was applied") from e2

    def optimize(self, max_iterations: int = 100) -> dict[int, np.ndarray]:
        """Batch Levenberg-Marquardt on the whole graph from the current estimate.

        With ``robust="cauchy"`` the solve runs twice: Huber first, then Cauchy from the Huber
        solution. Cauchy alone, started from dead reckoning, sees a correct loop closure as a
        many-sigma outlier and ignores it; the convex Huber stage first pulls the loop shut.
        Afterwards iSAM2 is re-seeded with the solution, so later :meth:`update` calls continue from it.
        """
        self._ensure_anchor()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(1e-10)
        params.setAbsoluteErrorTol(1e-12)
        stages = ["huber", "cauchy"] if self.robust == "cauchy" and self._closures else [self.robust]
        result, loose = self._initial_for_solve(), gtsam.Values()
        in_graph = set(self._graph.keyVector())  # keyframes no factor touches yet keep their guess
        for k in result.keys():
            if k not in in_graph:
                loose.insert(k, result.atPose3(k))
                result.erase(k)
        for kernel in stages:
            result = gtsam.LevenbergMarquardtOptimizer(self._full_graph(kernel), result, params).optimize()
        result.insert(loose)
        self._current = result
        self._isam = gtsam.ISAM2(self._isam_params)
        self._given = set()
        try:
            self._isam_step(self._full_graph(self._isam_kernel), result)
        except RuntimeError:  # keep the batch solution; iSAM2 retries everything at the next update
            self._reset_isam()
        return self.estimate()

    def _initial_for_solve(self) -> gtsam.Values:
        init = gtsam.Values()
        for kf_id in self._ids:
            k = _key(kf_id)
            src = self._current if self._current is not None and self._current.exists(k) else self._values
            init.insert(k, src.atPose3(k))
        return init

    # ---------------------------------------------------------------- reading
    def estimate(self) -> dict[int, np.ndarray]:
        """Current ``T_world_cam`` of every keyframe (initial guess for ones not yet solved)."""
        vals = self._initial_for_solve()
        return {kf_id: vals.atPose3(_key(kf_id)).matrix() for kf_id in self._ids}

    def error(self, poses: Optional[dict[int, np.ndarray]] = None) -> float:
        """Total graph error (0.5 * sum of squared whitened, robustified residuals) at ``poses`` or the estimate."""
        poses = self.estimate() if poses is None else poses
        vals = gtsam.Values()
        for kf_id in self._ids:
            vals.insert(_key(kf_id), gtsam.Pose3(np.asarray(poses[kf_id], dtype=np.float64)))
        return float(self._full_graph(self.robust).error(vals))

    def edges(self) -> list[tuple[str, int, int, np.ndarray, np.ndarray]]:
        """Every relative edge as added: ``(kind, i, j, T_i_j (4, 4), sigmas (6,))``."""
        return [(kind, i, j, meas.matrix(), sig.copy()) for kind, i, j, meas, sig in self._edges]

    def relative_factors(self, units: Optional[dict[int, float]] = None
                         ) -> list[tuple[str, int, int, np.ndarray, gtsam.noiseModel.Base]]:
        """Every relative-pose factor as ``(kind, i, j, T_i_j (4, 4), noise model)``, closures under
        the graph's robust kernel: the pose graph's constraints, for a solver that adds its own.

        ``units``: keyframe id -> the length of its unit in the world's (a Sim(3) solve); each edge's
        translation was measured in its first keyframe's unit and is converted (1 where absent).
        """
        out = []
        for kind, i, j, T, sig in self.edges():
            if units is not None:
                T, sig = scaled_edge(T, sig, units.get(i, 1.0))
            base = gtsam.noiseModel.Diagonal.Sigmas(sig)
            robust = kind in ("loop", "cross_session")
            out.append((kind, i, j, T, _robust(base, self.robust, self.robust_param) if robust else base))
        return out

    @property
    def keyframe_ids(self) -> list[int]:
        return list(self._ids)

    @property
    def fixed_ids(self) -> set[int]:
        return set(self._fixed)

    @property
    def n_loops(self) -> int:
        return self._counts["loop"]

    @property
    def n_cross_session(self) -> int:
        return self._counts["cross_session"]

    @property
    def n_factors(self) -> int:
        return int(self._graph.size()) + len(self._closures)

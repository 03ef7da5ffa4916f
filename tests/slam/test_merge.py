"""slam.backend.merge: a live session brought into its reference by a Sim(3) and one pose graph."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_backend import _circle as _loop, _pose  # same circle and pose helpers as the pose-graph tests

from eval.trajectory.align import umeyama
from slam.backend.pose_graph import PoseGraph
from slam.backend.merge import (CrossClosure, MergeConfig, Similarity, fit_similarity, merge_sessions, merged_graph,
                        robust_similarity, scaled_edge)

ODO = np.array([0.002, 0.002, 0.002, 0.01, 0.01, 0.01])
CLOSE = np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05])
SIM = Similarity(8.0, Rotation.from_rotvec([0.1, -0.3, 0.7]).as_matrix(), np.array([4.0, -2.0, 1.0]))


def _inverse(sim: Similarity, T: np.ndarray) -> np.ndarray:
    """Reference-world pose -> live-world pose (the inverse of ``sim.pose``)."""
    out = np.eye(4)
    out[:3, :3] = sim.R.T @ T[:3, :3]
    out[:3, 3] = sim.R.T @ (T[:3, 3] - sim.t) / sim.s
    return out


def test_similarity_pose_maps_positions_and_keeps_relative_rotation():
    a, b = _pose([0.2, 0.1, 0.0], [1, 2, 3]), _pose([0.0, 0.4, 0.1], [-1, 0, 2])
    A, B = SIM.pose(a), SIM.pose(b)
    np.testing.assert_allclose(A[:3, 3], SIM.s * SIM.R @ a[:3, 3] + SIM.t, atol=1e-12)
    rel, Rel = np.linalg.inv(a) @ b, np.linalg.inv(A) @ B
    np.testing.assert_allclose(Rel[:3, :3], rel[:3, :3], atol=1e-12)
    np.testing.assert_allclose(Rel[:3, 3], SIM.s * rel[:3, 3], atol=1e-9)  # relative translations scale by s
    np.testing.assert_allclose(_inverse(SIM, A), a, atol=1e-12)


def test_fit_recovers_similarity_and_agrees_with_umeyama():
    ref = _loop()[::5]
    live = [_inverse(SIM, T) for T in ref]
    fit = fit_similarity(live, ref, min_spread=0.0)
    assert fit.s == pytest.approx(SIM.s, rel=1e-9)
    np.testing.assert_allclose(fit.R, SIM.R, atol=1e-9)
    np.testing.assert_allclose(fit.t, SIM.t, atol=1e-8)
    # independent reference: Umeyama's closed form on the positions alone
    u = umeyama(np.array([T[:3, 3] for T in live]), np.array([T[:3, 3] for T in ref]), with_scale=True)
    assert u.scale == pytest.approx(fit.s, rel=1e-9)
    np.testing.assert_allclose(u.R, fit.R, atol=1e-9)


def test_one_closure_or_a_tight_cluster_gives_a_rigid_fit():
    ref = _loop()
    live = [_inverse(SIM, T) for T in ref]
    one = fit_similarity(live[:1], ref[:1], min_spread=0.0)
    assert one.s == 1.0
    np.testing.assert_allclose(one.pose(live[0]), ref[0], atol=1e-9)  # the closed keyframe lands exactly
    tight = fit_similarity(live[:2], ref[:2], min_spread=10.0)  # neighbours 1.6 m apart: too close for a scale
    assert tight.s == 1.0
    with pytest.raises(ValueError, match="as many"):
        fit_similarity(live[:2], ref[:1], min_spread=0.0)


def test_robust_fit_drops_a_wrong_closure():
    ref = _loop()[::4]
    live = [_inverse(SIM, T) for T in ref]
    implied = [T.copy() for T in ref]
    implied[3] = _pose([0, 0, 0], ref[7][:3, 3])  # verified against the wrong place
    plain = fit_similarity(live, implied, 0.0)
    fit, keep = robust_similarity(live, implied, 0.0)
    assert not keep[3] and keep.sum() == len(ref) - 1
    assert abs(fit.s - SIM.s) < 1e-9 < abs(plain.s - SIM.s)


def test_scaled_edge_scales_translation_and_its_sigmas_only():
    T, sig = scaled_edge(_pose([0.1, 0.2, 0.3], [1, -2, 3]), ODO, 5.0)
    np.testing.assert_allclose(T[:3, 3], [5, -10, 15])
    np.testing.assert_allclose(T[:3, :3], _pose([0.1, 0.2, 0.3], [0, 0, 0])[:3, :3])
    np.testing.assert_allclose(sig, np.r_[ODO[:3], 5 * ODO[3:]])


def _sessions(seed: int = 0):
    """A reference loop (fixed) and a live run of the same places in its own frame, 8x smaller, with noisy odometry."""
    rng = np.random.default_rng(seed)
    gt = _loop()
    ref = {100 + k: T for k, T in enumerate(gt)}
    live_gt = [_inverse(SIM, T) for T in gt]
    g = PoseGraph()
    odo = []
    for a, b in zip(live_gt[:-1], live_gt[1:]):
        odo.append(np.linalg.inv(a) @ b @ _pose(rng.normal(0, ODO[:3]), rng.normal(0, ODO[3:] / SIM.s)))
    est = [live_gt[0]]
    for T in odo:
        est.append(est[-1] @ T)
    g.add_keyframe(0, est[0], fixed=True)
    for j in range(1, len(gt)):
        g.add_keyframe(j, est[j])
        g.add_odometry(j - 1, j, odo[j - 1], ODO / np.r_[1, 1, 1, SIM.s, SIM.s, SIM.s])
    live = g.optimize()
    closures = [CrossClosure(j, 100 + j, np.eye(4), CLOSE, 200) for j in (5, 15, 25, 35)]
    return gt, ref, g, live, closures


def test_merge_sessions_lands_the_live_run_on_the_reference():
    gt, ref, g, live, closures = _sessions()
    sim, poses, merged = merge_sessions(g, live, ref, closures, MergeConfig(live_sigma_scale=1.0))
    assert sim.s == pytest.approx(SIM.s, rel=0.02)
    err = np.sqrt(np.mean([np.sum((poses[j][:3, 3] - gt[j][:3, 3]) ** 2) for j in range(len(gt))]))
    assert err < 0.1, err  # metres, in the reference's unit
    for k, T in ref.items():  # the reference does not move
        np.testing.assert_allclose(poses[k], T, atol=1e-4)
    assert merged.n_cross_session == 4 and merged.fixed_ids == set(ref)
    assert any(k == "odometry" and np.linalg.norm(T[:3, 3]) > 1.0 for k, _, _, T, _ in merged.edges())  # edges scaled


def test_rigid_closures_alone_cannot_land_a_run_at_another_scale():
    """What the merge fixes: the same closures added as SE(3) factors to the live graph."""
    gt, ref, g, live, closures = _sessions()
    pg = PoseGraph()
    for k, T in ref.items():
        pg.add_keyframe(k, T, fixed=True)
    for j, T in live.items():
        pg.add_keyframe(j, T, prior_sigmas=np.r_[1.0, 1.0, 1.0, 100.0, 100.0, 100.0] if j == 0 else None)
    for kind, i, j, T, sig in g.edges():
        pg.add_odometry(i, j, T, sig)
    for c in closures:
        pg.add_loop(c.ref_id, c.live_id, c.T_ref_live, c.sigmas, kind="cross_session")
    est = pg.optimize()
    err = np.sqrt(np.mean([np.sum((est[j][:3, 3] - gt[j][:3, 3]) ** 2) for j in range(len(gt))]))
    assert err > 1.0


def test_merge_with_nothing_to_merge_returns_none():
    _, ref, g, live, closures = _sessions()
    assert merge_sessions(g, live, ref, []) is None
    stray = [CrossClosure(999, 100, np.eye(4), CLOSE, 50)]  # a keyframe the live run does not hold
    assert merge_sessions(g, live, ref, stray) is None


def test_merged_graph_loosens_and_scales_live_edges_only():
    _, ref, g, live, closures = _sessions()
    sim = fit_similarity([live[c.live_id] for c in closures], [ref[c.ref_id] @ c.T_ref_live for c in closures], 0.0)
    cfg = MergeConfig(robust_param=3.0, live_sigma_scale=4.0)
    merged = merged_graph(g, live, ref, closures, sim, cfg)
    before = {(i, j): sig for kind, i, j, _, sig in g.edges()}
    for kind, i, j, T, sig in merged.edges():
        if kind == "odometry":
            np.testing.assert_allclose(sig, 4.0 * np.r_[before[(i, j)][:3], sim.s * before[(i, j)][3:]])
        else:
            np.testing.assert_allclose(sig, CLOSE)  # closures keep their own noise
    assert merged.robust_param == 3.0 and len(merged.edges()) == len(before) + len(closures)

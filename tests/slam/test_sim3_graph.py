"""The Sim(3) solve of a run's graph (slam.backend.sim3_graph) against truths built by hand."""
import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam.backend.pose_graph import PoseGraph
from slam.backend.sim3_graph import Sim3Options, from_sim3, solve_sim3, to_sim3

SIG = np.r_[np.full(3, 1e-3), np.full(3, 1e-2)]


def _pose(yaw, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", yaw).as_matrix()
    T[:3, 3] = t
    return T


def test_sim3_round_trip_and_action():
    """to_sim3 / from_sim3 are inverse, and the gtsam object maps x to s R x + t (a float64 check)."""
    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    S = to_sim3(T, 1.7)
    T2, s2 = from_sim3(S)
    np.testing.assert_allclose(T2, T, atol=1e-12)
    assert s2 == pytest.approx(1.7)
    x = rng.normal(size=3)
    np.testing.assert_allclose(S.transformFrom(x), 1.7 * T[:3, :3] @ x + T[:3, 3], atol=1e-12)
    # composition of the gtsam objects is composition of the maps
    U = to_sim3(_pose(0.3, [1.0, 0.0, 2.0]), 0.5)
    np.testing.assert_allclose((S * U).transformFrom(x), S.transformFrom(U.transformFrom(x)), atol=1e-12)


def _drifting_loop(n=24, drift=0.97, radius=10.0):
    """A circle of keyframes whose tracked unit shrinks by ``drift`` per keyframe: truth, dead reckoning,
    and the graph with odometry (scale 1, as tracking claims) and one closure from the first to the last."""
    truth = [_pose(-2 * np.pi * k / n, [radius * np.sin(2 * np.pi * k / n), 0.0,
                                         radius * (1 - np.cos(2 * np.pi * k / n))]) for k in range(n)]
    unit = [drift ** k for k in range(n)]  # keyframe k's unit of length, in metres
    g = PoseGraph(robust="huber", robust_param=3.0)
    dead = [truth[0]]
    for k in range(n):
        if k:
            T = np.linalg.inv(truth[k - 1]) @ truth[k]
            T[:3, 3] /= unit[k - 1]   # measured in the previous keyframe's unit
            dead.append(dead[-1] @ T)
        g.add_keyframe(k, dead[-1], fixed=k == 0)
    for k in range(1, n):
        T = np.linalg.inv(dead[k - 1]) @ dead[k]
        g.add_odometry(k - 1, k, T, SIG)
    T_loop = np.linalg.inv(truth[0]) @ truth[n - 1]
    g.add_loop(0, n - 1, T_loop, 3 * SIG, scale=unit[n - 1] / unit[0])
    return truth, {k: T for k, T in enumerate(dead)}, g


def _position_error(truth, poses):
    """RMS position error after the best similarity (Umeyama, float64)."""
    a = np.array([T[:3, 3] for T in poses])
    b = np.array([T[:3, 3] for T in truth])
    ac, bc = a - a.mean(0), b - b.mean(0)
    U, D, Vt = np.linalg.svd(bc.T @ ac / len(a))
    S = np.eye(3)
    S[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ S @ Vt
    s = np.trace(np.diag(D) @ S) / (ac ** 2).sum(1).mean()
    return float(np.sqrt((((s * ac @ R.T) - bc) ** 2).sum(1).mean()))


def test_sim3_closure_undoes_scale_drift_that_se3_bends():
    truth, dead, g = _drifting_loop()
    se3 = g.optimize()
    sim3 = solve_sim3(g, dead)
    assert sim3 is not None
    err_se3 = _position_error(truth, [se3[k] for k in sorted(se3)])
    err_sim3 = _position_error(truth, [sim3[k][0] for k in sorted(sim3)])
    err_dead = _position_error(truth, [dead[k] for k in sorted(dead)])
    print(f"dead reckoning {err_dead:.3f} m, SE(3) {err_se3:.3f} m, Sim(3) {err_sim3:.3f} m")
    assert err_sim3 < 0.25 * err_se3
    # the solved scales follow the drift: keyframe k's unit, relative to the first's
    s = np.array([sim3[k][1] for k in sorted(sim3)])
    assert s[0] == pytest.approx(1.0, abs=1e-4)
    assert (np.diff(s) < 0).all()
    assert s[-1] == pytest.approx(0.97 ** (len(s) - 1), rel=0.15)


def test_sim3_needs_a_closure_with_a_scale():
    truth, dead, g = _drifting_loop()
    g2 = PoseGraph(robust="huber")
    for k, T in dead.items():
        g2.add_keyframe(k, T, fixed=k == 0)
    for kind, i, j, T, sig in g.edges():
        if kind == "odometry":
            g2.add_odometry(i, j, T, sig)
        else:
            g2.add_loop(i, j, T, sig)  # no scale measured
    assert solve_sim3(g2, dead) is None
    with pytest.raises(ValueError, match="scale"):
        g2.add_loop(0, 5, np.eye(4), SIG, scale=-1.0)


def test_sim3_consistent_graph_stays_put():
    """Measurements that agree with the poses (no drift, closure scale 1): the solve changes nothing."""
    truth, dead, g = _drifting_loop(drift=1.0)
    sim3 = solve_sim3(g, dead, Sim3Options())
    for k, (T, s) in sim3.items():
        np.testing.assert_allclose(T, truth[k], atol=1e-6)
        assert s == pytest.approx(1.0, abs=1e-6)
    assert isinstance(to_sim3(np.eye(4), 1.0), gtsam.Similarity3)


def test_final_solve_moves_depths_and_edges_to_the_solved_units():
    """slam.backend.final_solve.sim3_units on the drifting loop: each keyframe's depths are multiplied by its
    solved unit, and the graph's edges handed to the final adjustment are converted by their first keyframe's."""
    from types import SimpleNamespace

    from slam.backend.final_solve import sim3_units
    from slam.config import load_config
    from slam.tracking.store import KeyframeStore
    from slam.types import FrameFeatures

    truth, dead, g = _drifting_loop()
    store = KeyframeStore(np.eye(3))
    for k, T in dead.items():
        feats = FrameFeatures(np.zeros((3, 2), np.float32), np.zeros((3, 4), np.float32),
                              kp_depth=np.array([1.0, 2.0, np.nan], np.float32), depth=np.ones((2, 2), np.float32))
        store.add(k, np.zeros((2, 2, 3), np.uint8), feats, T, 0.0, 0)
    cfg = load_config(overrides=["backend.sim3_loops=false"])
    assert sim3_units(SimpleNamespace(store=store), SimpleNamespace(graph=g), cfg, dead) == (None, None)  # off
    cfg = load_config()
    poses, units = sim3_units(SimpleNamespace(store=store), SimpleNamespace(graph=g), cfg, dead)
    assert set(poses) == set(units) == set(dead)
    assert units[len(units) - 1] < 0.7
    for k, kf in store.keyframes.items():
        np.testing.assert_allclose(kf.feats.kp_depth, np.array([1.0, 2.0, np.nan]) * units[k], rtol=1e-6)
        np.testing.assert_allclose(kf.feats.depth, units[k], rtol=1e-6)
    for (kind, i, j, T, _), (_, _, _, T_u, _) in zip(g.relative_factors(), g.relative_factors(units)):
        np.testing.assert_allclose(T_u[:3, 3], units[i] * T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(T_u[:3, :3], T[:3, :3], atol=1e-12)

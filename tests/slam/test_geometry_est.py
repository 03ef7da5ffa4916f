"""PnP and essential-matrix pose on a synthetic two-view scene with a known pose."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam.geometry_est import (backproject, pose_essential, pose_pnp, project, ransac_trials, sample_map,
                               transform, triangulate)

K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
HW = (240, 320)


def _scene(seed=0, n=300, outliers=0.2, noise=0.3):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.02, -0.05, 0.01]).as_matrix()
    T[:3, 3] = [0.3, -0.05, -0.8]  # T_cur_ref: camera moves forward 0.8 m and right
    kp_ref = np.c_[rng.uniform(10, 310, n), rng.uniform(10, 230, n)]
    z = rng.uniform(3.0, 20.0, n)
    X = backproject(kp_ref, z, K)
    kp_cur = project(transform(T, X), K) + rng.normal(0, noise, (n, 2))
    bad = rng.random(n) < outliers
    kp_cur[bad] = np.c_[rng.uniform(0, 320, bad.sum()), rng.uniform(0, 240, bad.sum())]
    return T, kp_ref, z, kp_cur, bad


def _pose_err(A, B):
    dR = A[:3, :3].T @ B[:3, :3]
    ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    return ang, np.linalg.norm(A[:3, 3] - B[:3, 3])


def test_pnp_recovers_pose_from_keypoint_depth():
    T, kp_ref, z, kp_cur, bad = _scene()
    out = pose_pnp(kp_ref, z, kp_cur, K, max_error_px=2.0, hw=HW, seed=0)
    assert out is not None
    T_est, inl = out
    ang, dt = _pose_err(T, T_est)
    assert ang < 0.1 and dt < 0.01
    assert (inl & bad).sum() <= 3 and inl[~bad].mean() > 0.95


def test_pnp_with_dense_depth_map_sampled_subpixel():
    T, kp_ref, z, kp_cur, bad = _scene(seed=1, outliers=0.0)
    # a planar-ish scene: depth map linear in v, so bilinear sampling is exact
    vv, uu = np.mgrid[0:HW[0], 0:HW[1]].astype(np.float32)
    depth = 4.0 + 0.05 * vv + 0.01 * uu
    z = sample_map(depth, kp_ref)
    assert np.allclose(z, 4.0 + 0.05 * kp_ref[:, 1] + 0.01 * kp_ref[:, 0], atol=1e-4)
    kp_cur = project(transform(T, backproject(kp_ref, z, K)), K)
    T_est, inl = pose_pnp(kp_ref, depth, kp_cur, K, hw=HW)
    ang, dt = _pose_err(T, T_est)
    assert ang < 1e-3 and dt < 1e-4 and inl.all()


@pytest.mark.parametrize("solver", ["colmap", "magsac"])
def test_essential_scale_from_depth(solver):
    T, kp_ref, z, kp_cur, bad = _scene(seed=2)
    out = pose_essential(kp_ref, kp_cur, K, depth_ref=z, max_error_px=1.0, hw=HW, solver=solver)
    assert out is not None
    T_est, inl = out
    ang, dt = _pose_err(T, T_est)
    assert ang < 0.2 and dt < 0.03  # scale from the depths: metric translation back
    # an outlier may fall inside the 1 px epipolar band by chance, so a few are "inliers" of the true model
    assert (inl & bad).sum() <= 0.1 * bad.sum() and inl[~bad].mean() > 0.9
    unit, _ = pose_essential(kp_ref, kp_cur, K, depth_ref=None, hw=HW, solver=solver)
    assert abs(np.linalg.norm(unit[:3, 3]) - 1.0) < 1e-9
    cosang = unit[:3, 3] @ T[:3, 3] / np.linalg.norm(T[:3, 3])
    assert cosang > 0.999
    # the sample cap: the minimum number of samples still finds this scene's model (20 % outliers)
    capped, _ = pose_essential(kp_ref, kp_cur, K, depth_ref=z, max_error_px=1.0, hw=HW, max_trials=100,
                               solver=solver)
    assert max(_pose_err(T, capped)) < 0.2


def test_magsac_essential_is_deterministic_and_rejects_unknown_solver():
    """The same seed gives the same pose and inliers (runs are reproducible); a typo is an error, not colmap."""
    _, kp_ref, z, kp_cur, _ = _scene(seed=4, outliers=0.5)
    a = pose_essential(kp_ref, kp_cur, K, depth_ref=z, hw=HW, solver="magsac", seed=3)
    b = pose_essential(kp_ref, kp_cur, K, depth_ref=z, hw=HW, solver="magsac", seed=3)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    with pytest.raises(ValueError, match="solver"):
        pose_essential(kp_ref, kp_cur, K, depth_ref=z, hw=HW, solver="ransac")


def test_triangulate_matches_known_points():
    T, kp_ref, z, kp_cur, bad = _scene(seed=3, outliers=0.0, noise=0.0)
    X = triangulate(T, kp_ref, kp_cur, K)
    assert np.allclose(X[:, 2], z, rtol=1e-6)


def test_too_few_points_returns_none():
    T, kp_ref, z, kp_cur, _ = _scene(n=6, outliers=0.0)
    assert pose_pnp(kp_ref, z, kp_cur, K, hw=HW) is None
    assert pose_essential(kp_ref, kp_cur, K, z, hw=HW) is None
    # all depth unknown
    assert pose_pnp(*_scene()[1:2], np.full(300, np.nan), _scene()[3], K, hw=HW) is None


def test_inv_pose_and_nearest_rotation_against_numpy():
    from scipy.spatial.transform import Rotation

    from slam.geometry_est import inv_pose, nearest_rotation

    rng = np.random.default_rng(3)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T[:3, 3] = rng.normal(size=3) * 5
    np.testing.assert_allclose(inv_pose(T), np.linalg.inv(T), atol=1e-12)
    R = T[:3, :3]
    np.testing.assert_allclose(nearest_rotation(R), R, atol=1e-12)  # a rotation is its own nearest
    noisy = R + rng.normal(scale=1e-3, size=(3, 3))
    P = nearest_rotation(noisy)
    np.testing.assert_allclose(P.T @ P, np.eye(3), atol=1e-12)
    assert np.linalg.det(P) > 0 and np.abs(P - R).max() < 5e-3


def test_rotation_angle_against_rotation_vectors():
    """Against scipy's rotation-vector norm, from 1e-9 rad (where arccos of the trace fails) to near pi."""
    from slam.geometry_est import rotation_angle_deg

    rng = np.random.default_rng(5)
    for ang in (0.0, 1e-9, 1e-6, 1e-3, 0.3, 1.0, 2.0, 3.0, np.pi - 1e-6):
        axis = rng.normal(size=3)
        R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * ang).as_matrix()
        assert abs(rotation_angle_deg(R) - np.degrees(ang)) < 1e-7 * max(1.0, np.degrees(ang))


def test_magsac_inliers_mean_what_colmaps_do():
    """colmap's essential-matrix inliers are the matches within the threshold (Sampson, px) that triangulate in
    front of both cameras; the MAGSAC path counts its inliers the same way, so PnP-against-essential comparisons
    do not depend on the solver."""
    from slam.geometry_est import in_front, sampson_distance

    T, kp_ref, z, kp_cur, bad = _scene(seed=5, outliers=0.4)
    for solver in ("colmap", "magsac"):
        T_est, inl = pose_essential(kp_ref, kp_cur, K, depth_ref=None, max_error_px=1.0, hw=HW, solver=solver)
        want = (sampson_distance(T_est, kp_ref, kp_cur, K) < 1.0) & in_front(T_est, kp_ref, kp_cur, K)
        assert np.array_equal(inl, want), solver


@pytest.mark.parametrize("ratio,s,conf", [(0.3, 3, 0.99999), (0.45, 5, 0.9999), (0.9, 5, 0.99), (0.2, 1, 0.5)])
def test_ransac_trials_is_the_least_count_reaching_the_confidence(ratio, s, conf):
    # brute force: the smallest N with P(at least one all-inlier sample in N draws) >= conf
    p, n, miss = ratio ** s, 0, 1.0
    while 1.0 - miss < conf - 1e-12:
        n, miss = n + 1, miss * (1.0 - p)
    assert ransac_trials(ratio, s, conf, multiplier=1.0) in (n, n + 1)   # the closed form's ceil, float rounding
    assert ransac_trials(ratio, s, conf) == int(np.ceil(3.0 * np.log(1 - conf) / np.log(1 - p)))
    assert ransac_trials(1.0, s, conf) == 1 and ransac_trials(0.0, s, conf) > 10 ** 12
    with pytest.raises(ValueError):
        ransac_trials(ratio, s, 1.0)


@pytest.mark.parametrize("solver", ["colmap", "magsac"])
def test_a_needed_inlier_ratio_the_data_meet_changes_no_model(solver):
    # 70 % inliers: a caller needing 50 % gets the pose it gets without the bound (RANSAC's own stopping rule,
    # on the best model so far, ends it before the bound's sample count)
    T, kp_ref, z, kp_cur, bad = _scene(seed=3, outliers=0.3)
    for est in (lambda **k: pose_essential(kp_ref, kp_cur, K, depth_ref=z, hw=HW, solver=solver, **k),
                lambda **k: pose_pnp(kp_ref, z, kp_cur, K, hw=HW, **k) if solver == "colmap" else None):
        free, bounded = est(), est(min_inlier_ratio=0.5)
        if free is None:
            continue
        assert np.allclose(free[0], bounded[0]) and np.array_equal(free[1], bounded[1])

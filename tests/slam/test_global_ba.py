"""Global bundle adjustment: scale drift over a chain of keyframes, which edges it keeps, the gauge."""
import gtsam
import numpy as np
import pytest

from slam.optim.global_ba import GlobalBAConfig, adjust_all, held_start, shared_tracks
from slam.optim.local_ba import LocalBAConfig

from test_local_ba import applied, K, _kf, _observe, _pose_err, _rot  # same folder: pytest puts it on sys.path


def _chain(n=10, seed=3):
    """Cameras 1 m apart along z with a slow yaw; points on side walls and ahead, seen by a few cameras each."""
    rng = np.random.default_rng(seed)
    poses = []
    for c in range(n):
        T = np.eye(4)
        T[:3, :3] = _rot([0, 1, 0], 1.5 * c)
        T[:3, 3] = [0.05 * c * c / 2, 0.0, 1.0 * c]
        poses.append(T)
    X = np.c_[rng.choice([-5.0, 5.0], 900) + rng.normal(0, 0.3, 900), rng.uniform(-2, 2, 900),
              rng.uniform(3, n + 18, 900)]
    return poses, X


def _drifted_keyframes(poses, X, drift=0.96, noise_px=0.2):
    """Keyframes as a drifting monocular tracker leaves them: each step and each keyframe's depths
    shrink by ``drift`` per keyframe after the first two (which fix the scale)."""
    cam, pt, uv = _observe(poses, X, noise_px=noise_px, seed=4)
    kfs, scale = [], 1.0
    T_prev_true, T_prev = poses[0], poses[0].copy()
    for c, T in enumerate(poses):
        if c >= 2:
            scale *= drift
        step = np.linalg.inv(T_prev_true) @ T
        step[:3, 3] *= scale
        T0 = T.copy() if c == 0 else T_prev @ step
        sel = cam == c
        Xc = (np.linalg.inv(T) @ np.c_[X[pt[sel]], np.ones(sel.sum())].T).T[:, :3]
        kf = _kf(c, uv[sel], T0, depth=(Xc[:, 2] * scale).astype(np.float32))
        kf.landmarks = pt[sel].astype(np.int64)
        kfs.append(kf)
        T_prev_true, T_prev = T, T0
    return kfs


def _noise(sig=0.01):
    return gtsam.noiseModel.Diagonal.Sigmas(np.full(6, sig))


def test_shared_tracks_against_sets():
    poses, X = _chain(n=6)
    kfs = _drifted_keyframes(poses, X)
    kfs[2].landmarks[::3] = -1
    got = shared_tracks(kfs)
    for a in range(len(kfs)):
        for b in range(a + 1, len(kfs)):
            sa = {int(v) for v in kfs[a].landmarks if v >= 0}
            sb = {int(v) for v in kfs[b].landmarks if v >= 0}
            assert got.get((a, b), 0) == len(sa & sb)


@pytest.mark.parametrize("noise_px,tol_m", [(0.0, 1e-4), (0.2, 0.08)])
def test_adjust_all_removes_scale_drift_and_holds_the_gauge(noise_px, tol_m):
    poses, X = _chain()
    kfs = _drifted_keyframes(poses, X, noise_px=noise_px)
    held = [kf.T_world_cam.copy() for kf in kfs[:2]]
    before = max(_pose_err(kf.T_world_cam, T)[1] for kf, T in zip(kfs, poses))
    assert before > 1.0  # 4 % per keyframe: the last one is metres off
    stats = applied(adjust_all(kfs, K, [], {}, GlobalBAConfig(iterations=30), LocalBAConfig()), kfs)
    assert stats is not None and stats["rmse_after"] < 0.5 < stats["rmse_before"]
    assert stats["outliers"] == 0
    for kf, T in zip(kfs[:2], held):
        np.testing.assert_array_equal(kf.T_world_cam, T)
    errs = [_pose_err(kf.T_world_cam, T) for kf, T in zip(kfs, poses)]
    assert max(e[1] for e in errs) < tol_m and max(e[0] for e in errs) < 0.05  # noise-limited with noise
    # the depths written back are the true ones again (they were up to 30 % short)
    last = kfs[-1]
    z_true = (np.linalg.inv(poses[-1]) @ np.c_[X[last.landmarks[last.landmarks >= 0]],
                                               np.ones((last.landmarks >= 0).sum())].T).T[:, 2]
    rel = np.abs(last.feats.kp_depth[last.landmarks >= 0] / z_true - 1)
    assert np.nanmedian(rel) < 0.01 + tol_m


def test_adjust_all_keeps_edges_only_where_tracks_do_not_hold_the_pose():
    poses, X = _chain(n=8)
    kfs = _drifted_keyframes(poses, X, drift=1.0)
    lost = kfs[-1]  # a keyframe after tracking loss: no tracks, linked by an odometry edge only
    lost.landmarks[:] = -1
    lost.T_world_cam = lost.T_world_cam @ np.c_[np.r_[_rot([1, 0, 0], 5.0), np.zeros((1, 3))], [1.0, -0.5, 0.3, 1]]
    T_true_67 = np.linalg.inv(poses[6]) @ poses[7]
    wrong = np.eye(4)
    wrong[:3, 3] = [3.0, 0, 0]  # an edge the tracks contradict: dropped, it must not pull
    factors = [("odometry", 6, 7, T_true_67, _noise()), ("odometry", 3, 4, wrong, _noise(1e-3)),
               ("loop", 0, 5, np.linalg.inv(poses[0]) @ poses[5], _noise(0.05))]
    stats = applied(adjust_all(kfs, K, factors, {}, GlobalBAConfig(iterations=30), LocalBAConfig()), kfs)
    assert stats["edges"] == 2  # the loop and the lost keyframe's edge
    rot, pos = _pose_err(kfs[4].T_world_cam, poses[4])
    assert pos < 0.02 and rot < 0.05
    rot, pos = _pose_err(lost.T_world_cam, kfs[6].T_world_cam @ T_true_67)
    assert pos < 1e-3 and rot < 1e-2


def test_adjust_all_holds_reference_anchors_and_skips_small_or_disabled_runs():
    poses, X = _chain(n=6)
    kfs = _drifted_keyframes(poses, X, drift=1.0)
    T_ref = np.eye(4)
    T_ref[:3, 3] = [0.0, 0.0, -2.0]
    # a cross-session closure to a held reference keyframe that no keyframe observes tracks with
    factors = [("cross_session", 100, 3, np.linalg.inv(T_ref) @ poses[3], _noise(0.05))]
    stats = applied(adjust_all(kfs, K, factors, {100: T_ref}, GlobalBAConfig(iterations=20), LocalBAConfig()), kfs)
    assert stats["edges"] == 1
    assert _pose_err(kfs[3].T_world_cam, poses[3])[1] < 0.02
    assert adjust_all(kfs[:2], K, [], {}, GlobalBAConfig(), LocalBAConfig()) is None
    assert adjust_all(kfs, K, [], {}, GlobalBAConfig(enabled=False), LocalBAConfig()) is None
    assert adjust_all(kfs, K, [], {}, GlobalBAConfig(max_keyframes=5), LocalBAConfig()) is None


def test_adjust_all_refines_a_wrong_focal_length():
    """Observations made with f = 300 px, the adjustment given 309 px (3 % off): with ``refine_focal``
    it finds the focal length and the poses. Without it the poses bend to fit the wrong focal length,
    and almost as well (reprojection RMSE 0.257 against 0.248 px): the error shows in the poses only."""
    poses, X = _chain(n=10)
    K_wrong = K.copy()
    K_wrong[0, 0] = K_wrong[1, 1] = 1.03 * K[0, 0]
    runs = {}
    for refine in (False, True):
        kfs = _drifted_keyframes(poses, X, drift=1.0, noise_px=0.2)
        for kf in kfs:
            kf.K = K_wrong.copy()
        stats = applied(adjust_all(kfs, K_wrong, [], {}, GlobalBAConfig(iterations=30, refine_focal=refine), LocalBAConfig()), kfs)
        runs[refine] = (kfs, stats)
    kfs, stats = runs[True]
    assert stats["focal_before"] == K_wrong[0, 0]
    assert abs(stats["focal_after"] / K[0, 0] - 1) < 2e-3
    for kf in kfs:  # the keyframes carry the refined intrinsics: principal point and aspect kept
        np.testing.assert_allclose(kf.K, [[stats["focal_after"], 0, K[0, 2]], [0, stats["focal_after"], K[1, 2]], [0, 0, 1]])
    assert stats["rmse_after"] < 0.35  # the 0.2 px noise
    pos = max(_pose_err(kf.T_world_cam, T)[1] for kf, T in zip(kfs, poses))
    assert pos < 0.08  # as with the true focal length (test above)
    kfs_fixed, stats_fixed = runs[False]
    assert "focal_after" not in stats_fixed and stats_fixed["rmse_after"] > stats["rmse_after"]
    assert max(_pose_err(kf.T_world_cam, T)[1] for kf, T in zip(kfs_fixed, poses)) > 1.5 * pos
    assert all(np.array_equal(kf.K, K_wrong) for kf in kfs_fixed)


def test_refine_focal_needs_square_pixels():
    poses, X = _chain(n=4)
    kfs = _drifted_keyframes(poses, X, drift=1.0)
    K_rect = K.copy()
    K_rect[1, 1] *= 1.01
    with pytest.raises(ValueError, match="square pixels"):
        adjust_all(kfs, K_rect, [], {}, GlobalBAConfig(refine_focal=True), LocalBAConfig())


def test_held_keyframes_can_sit_inside_the_run():
    """held_at=0.5: keyframes 5 and 6 of 10 are held, and the rest of the noise-free drifted chain comes back
    as the truth up to the similarity those two fix (their rotations are true, their distance drifted)."""
    poses, X = _chain()
    kfs = _drifted_keyframes(poses, X, noise_px=0.0)
    cfg = GlobalBAConfig(iterations=30, held_at=0.5)
    m = held_start(len(kfs), cfg)
    assert m == 5
    held = [kf.T_world_cam.copy() for kf in kfs[m:m + 2]]
    assert applied(adjust_all(kfs, K, [], {}, cfg, LocalBAConfig()), kfs) is not None
    for kf, T in zip(kfs[m:m + 2], held):
        np.testing.assert_array_equal(kf.T_world_cam, T)
    s = np.linalg.norm(held[1][:3, 3] - held[0][:3, 3]) / np.linalg.norm(poses[m + 1][:3, 3] - poses[m][:3, 3])
    assert abs(s - 1) > 0.1  # the held pair drifted: the solution is a scaled truth, not the truth
    for kf, T in zip(kfs, poses):
        np.testing.assert_allclose(kf.T_world_cam[:3, 3] - held[0][:3, 3], s * (T[:3, 3] - poses[m][:3, 3]), atol=2e-3)
        assert _pose_err(kf.T_world_cam, T)[0] < 0.01
    assert held_start(10, GlobalBAConfig(held_at=1.0)) == 8 and held_start(1, GlobalBAConfig(held_at=0.5)) == 0
    with pytest.raises(ValueError, match="held_at"):
        held_start(10, GlobalBAConfig(held_at=1.5))

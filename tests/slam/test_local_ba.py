"""Local bundle adjustment: accuracy on a synthetic multi-view scene, robustness, track bookkeeping."""
import cv2
import numpy as np
import pytest

from slam.optim.adjustment import apply_to
from slam.optim.local_ba import LocalBAConfig, associate, bundle_adjust, refine_window, observation_errors
from slam.types import FrameFeatures, Keyframe

K = np.array([[300.0, 0, 160], [0, 300.0, 96], [0, 0, 1]])
HW = (192, 320)


def applied(adj, kfs):
    """Apply an adjustment to plain keyframes (production code goes through the keyframe store); its stats."""
    if adj is None:
        return None
    apply_to(adj, {kf.kf_id: kf for kf in kfs})
    return adj.stats


def _rot(axis, deg):
    R, _ = cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * np.radians(deg))
    return R


def _scene(n_cams=5, n_pts=300, seed=0):
    """Cameras driving forward (z) with a slow yaw, points on a box of walls ahead: all visible."""
    rng = np.random.default_rng(seed)
    poses = []
    for c in range(n_cams):
        T = np.eye(4)
        T[:3, :3] = _rot([0, 1, 0], 2.0 * c)
        T[:3, 3] = [0.1 * c, 0.0, 1.0 * c]
        poses.append(T)
    X = np.c_[rng.uniform(-6, 6, n_pts), rng.uniform(-2, 2, n_pts), rng.uniform(10, 25, n_pts)]
    return poses, X


def _observe(poses, X, noise_px=0.3, seed=1):
    rng = np.random.default_rng(seed)
    cam, pt, uv = [], [], []
    for c, T in enumerate(poses):
        # independent projection: cv2 with the world-to-camera rotation vector
        R = T[:3, :3].T
        t = -R @ T[:3, 3]
        p, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, None)
        p = p.reshape(-1, 2)
        ok = (p[:, 0] > 0) & (p[:, 0] < HW[1]) & (p[:, 1] > 0) & (p[:, 1] < HW[0])
        idx = np.flatnonzero(ok)
        cam.append(np.full(len(idx), c))
        pt.append(idx)
        uv.append(p[idx] + rng.normal(0, noise_px, (len(idx), 2)))
    return np.concatenate(cam), np.concatenate(pt), np.concatenate(uv)


def _perturb(T, deg, metres, seed):
    rng = np.random.default_rng(seed)
    out = T.copy()
    out[:3, :3] = _rot(rng.normal(size=3), deg) @ T[:3, :3]
    out[:3, 3] += rng.normal(size=3) / np.sqrt(3) * metres
    return out


def _pose_err(A, B):
    dR = A[:3, :3].T @ B[:3, :3]
    ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    return ang, np.linalg.norm(A[:3, 3] - B[:3, 3])


def test_observation_errors_match_opencv():
    poses, X = _scene()
    cam, pt, uv = _observe(poses, X, noise_px=0.0)
    err = observation_errors(poses, K, cam, pt, uv, X)
    assert err.shape == cam.shape and np.max(err) < 1e-9
    moved = X + [0.0, 0.0, 0.0]
    moved[0, 0] += 1.0  # one point off by 1 m laterally: its observations move
    err = observation_errors(poses, K, cam, pt, uv, moved)
    assert np.all(err[pt == 0] > 1.0) and np.max(err[pt != 0]) < 1e-9


def test_bundle_adjust_recovers_poses_and_points():
    poses, X = _scene()
    cam, pt, uv = _observe(poses, X)
    init = poses[:2] + [_perturb(T, 1.0, 0.15, s) for s, T in enumerate(poses[2:])]
    rng = np.random.default_rng(3)
    X0 = X * (1 + rng.normal(0, 0.05, (len(X), 1)))  # 5 % depth noise
    cfg = LocalBAConfig(iterations=30)
    out, Xo, err, _ = bundle_adjust(init, K, cam, pt, uv, X0, 2, cfg)
    for c in (0, 1):  # held exactly
        np.testing.assert_allclose(out[c], poses[c], atol=1e-12)
    for c in range(2, len(poses)):
        a0, t0 = _pose_err(init[c], poses[c])
        a1, t1 = _pose_err(out[c], poses[c])
        assert a1 < 0.05 and t1 < 0.02, (c, a1, t1)
        assert t1 < t0 / 5
    assert np.sqrt(np.mean(err ** 2)) < 0.5  # the 0.3 px noise, not the perturbation
    # depth along 4 m of baseline at 10-25 m is the weak direction: ask for a clear gain, not truth
    assert np.median(np.linalg.norm(Xo - X, axis=1)) < 0.5 * np.median(np.linalg.norm(X0 - X, axis=1))


def test_bundle_adjust_survives_outliers():
    poses, X = _scene(seed=4)
    cam, pt, uv = _observe(poses, X, seed=5)
    rng = np.random.default_rng(6)
    bad = rng.random(len(uv)) < 0.1
    uv = uv.copy()
    uv[bad] += rng.uniform(15, 40, (bad.sum(), 2)) * rng.choice([-1, 1], (bad.sum(), 2))
    init = poses[:2] + [_perturb(T, 0.5, 0.1, s) for s, T in enumerate(poses[2:])]
    out, _, err, _ = bundle_adjust(init, K, cam, pt, uv, X, 2, LocalBAConfig(iterations=30))
    for c in range(2, len(poses)):
        a, t = _pose_err(out[c], poses[c])
        assert a < 0.2 and t < 0.05, (c, a, t)
    assert np.mean(err[bad] > 4.0) > 0.9 and np.mean(err[~bad] < 4.0) > 0.98


def test_bundle_adjust_needs_a_gauge():
    poses, X = _scene()
    cam, pt, uv = _observe(poses, X)
    with pytest.raises(ValueError, match="n_fixed"):
        bundle_adjust(poses, K, cam, pt, uv, X, 0, LocalBAConfig())


def _kf(i, kp, T, depth=None):
    f = FrameFeatures(kp.astype(np.float32), np.zeros((len(kp), 4), np.float32), kp_depth=depth)
    return Keyframe(kf_id=i, frame_index=i, session="s", T_world_cam=T.copy(), feats=f,
                    image=np.zeros(HW + (3,), np.uint8), K=K.copy())


def test_associate_joins_extends_and_never_duplicates():
    a = _kf(0, np.zeros((5, 2)), np.eye(4))
    b = _kf(1, np.zeros((5, 2)), np.eye(4))
    c = _kf(2, np.zeros((5, 2)), np.eye(4))
    nxt = associate(a, b, np.array([[0, 0], [1, 1], [2, 2]]), 0)
    assert nxt == 3 and list(a.landmarks[:3]) == list(b.landmarks[:3]) == [0, 1, 2]
    nxt = associate(b, c, np.array([[0, 4], [1, 3], [4, 0]]), nxt)  # extends 0, 1; b[4] starts track 3
    assert list(c.landmarks) == [3, -1, -1, 1, 0] and b.landmarks[4] == 3 and nxt == 4
    # c already holds track 0 at keypoint 4: a second keypoint of c may not take it too
    nxt = associate(a, c, np.array([[0, 1]]), nxt)
    assert c.landmarks[1] == -1 and np.sum(c.landmarks == 0) == 1
    # two different tracks are not merged
    nxt = associate(a, c, np.array([[2, 3]]), nxt)
    assert a.landmarks[2] == 2 and c.landmarks[3] == 1


def test_refine_window_fixes_the_scale_of_the_newest_keyframe():
    """Chained two-view depth with a 10 % scale error in the newest keyframe: the window pulls it back."""
    poses, X = _scene(n_cams=4, n_pts=250, seed=7)
    cam, pt, uv = _observe(poses, X, noise_px=0.2, seed=8)
    kfs = []
    for c, T in enumerate(poses):
        sel = cam == c
        T0 = T.copy()
        if c == 3:
            T0[:3, 3] = poses[2][:3, 3] + 1.1 * (T[:3, 3] - poses[2][:3, 3])  # scale-off step
        Xc = (np.linalg.inv(T0) @ np.c_[X[pt[sel]], np.ones(sel.sum())].T).T[:, :3]
        kf = _kf(c, uv[sel], T0, depth=(Xc[:, 2] * (1.1 if c == 3 else 1.0)).astype(np.float32))
        kf.landmarks = pt[sel].astype(np.int64)
        kfs.append(kf)
    before = [(kf.T_world_cam.copy(), kf.feats.kp_depth.copy(), kf.landmarks.copy()) for kf in kfs]
    adj = refine_window(kfs, K, LocalBAConfig(window=4, fixed=2, iterations=30))
    for kf, (T, z, lm) in zip(kfs, before):   # the optimiser only computes; the store applies
        assert np.array_equal(kf.T_world_cam, T) and np.array_equal(kf.feats.kp_depth, z, equal_nan=True)
        assert np.array_equal(kf.landmarks, lm)
    assert set(adj.poses) == {2, 3} and [i for i, _ in adj.changes] == [0, 1, 2, 3]
    stats = applied(adj, kfs)
    assert stats is not None and stats["rmse_after"] < 0.5 < stats["rmse_before"]
    step_true = np.linalg.norm(poses[3][:3, 3] - poses[2][:3, 3])
    step = np.linalg.norm(kfs[3].T_world_cam[:3, 3] - kfs[2].T_world_cam[:3, 3])
    assert abs(step / step_true - 1) < 0.02
    # the newest keyframe's keypoint depths now agree with the true scene
    Xc_true = (np.linalg.inv(poses[3]) @ np.c_[X[kfs[3].landmarks], np.ones(len(kfs[3].feats))].T).T[:, 2]
    rel = np.abs(kfs[3].feats.kp_depth / Xc_true - 1)
    assert np.nanmedian(rel) < 0.03  # they started 10 % (scale) off


def test_refine_window_without_shared_tracks_does_nothing():
    poses, X = _scene(n_cams=3)
    kfs = [_kf(c, np.zeros((4, 2)), T, depth=np.ones(4, np.float32)) for c, T in enumerate(poses)]
    assert refine_window(kfs, K, LocalBAConfig()) is None
    assert refine_window(kfs[:1], K, LocalBAConfig()) is None
    for kf, T in zip(kfs, poses):
        np.testing.assert_array_equal(kf.T_world_cam, T)


def test_bundle_adjust_steps_in_a_small_unit_of_length():
    """The scene in units 100x smaller (network depth units put points ~0.1 away): LM must converge.

    With gtsam's default damping ceiling (1e5) this start stopped at a median 6.9 px; a synthetic
    day run's final adjustment took 0 steps and kept every pose."""
    poses, X = _scene(n_cams=10)
    cam, pt, uv = _observe(poses, X)
    rng = np.random.default_rng(3)
    unit = 1e-2
    P = [T.copy() for T in poses]
    for T in P:
        T[:3, 3] *= unit
    init = P[:2] + [_perturb(T, 15.0, 3.0 * unit, s) for s, T in enumerate(P[2:])]
    X0 = X * unit * np.clip(1 + rng.normal(0, 0.3, (len(X), 1)), 0.2, None)
    out, _, err, _ = bundle_adjust(init, K, cam, pt, uv, X0, 2, LocalBAConfig(iterations=50))
    assert np.median(err) < 0.5  # the 0.3 px noise
    assert max(_pose_err(o, t)[1] for o, t in zip(out, P)) < 0.05 * unit

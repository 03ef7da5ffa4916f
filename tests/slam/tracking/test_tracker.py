"""Tracker on real KITTI 07 frames (ORB, reduced size): tracks, and survives a blank segment."""
import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from defeat.data.kitti_odometry import read_kitti_odometry
from defeat.data.sequence import scale_intrinsics
from slam.frontend.classical import ClassicalSource
from slam.schema import TrackerConfig
from slam.tracking import Tracker
from slam.tracking.depth import conditioned_depth, densify
from slam.tracking.estimate import PoseEstimator
from slam.types import PoseEstimate

DATA = Path(__file__).resolve().parents[3] / ".." / "shared" / "data"
HW = (185, 613)


@pytest.fixture(scope="module")
def kitti():
    root = DATA / "kitti_odometry"
    assert root.is_dir(), f"real data missing: {root} (see ../shared/data/README.md)"
    seq = read_kitti_odometry(root, "07")
    imgs = [cv2.resize(seq.image(i), HW[::-1], interpolation=cv2.INTER_AREA) for i in range(14)]
    return seq, imgs, scale_intrinsics(seq.K, seq.size, HW)


def _run(imgs, K, blank=()):
    src = ClassicalSource("orb", n_features=1000)
    tr = Tracker(K, HW, TrackerConfig(lost_after=2))
    for i, img in enumerate(imgs):
        if i in blank:
            img = np.zeros_like(img)
        f = src.extract([img])[0]
        tr.track(i, (img * 255).astype(np.uint8), f, float(i))
    return tr


def test_tracks_kitti_and_moves_forward(kitti):
    seq, imgs, K = kitti
    tr = _run(imgs, K)
    assert len(tr.results) == len(imgs) and tr.n_failures == 0
    assert {r.method for r in tr.results[1:]} <= {"pnp", "essential"}
    t = np.stack([r.T_world_cam[:3, 3] for r in tr.results])
    gt = seq.poses[:len(imgs), :3, 3]
    # monocular: compare directions of travel (scale is the first baseline)
    d_est, d_gt = t[-1] - t[0], gt[-1] - gt[0]
    assert d_est @ d_gt / np.linalg.norm(d_est) / np.linalg.norm(d_gt) > 0.98
    assert len(tr.keyframes) >= 2 and tr.new_edges  # odometry edges for the back end


def test_blank_segment_is_flagged_and_recovered(kitti):
    _, imgs, K = kitti
    blank = set(range(6, 10))
    tr = _run(imgs, K, blank=blank)
    assert len(tr.results) == len(imgs)
    for r in tr.results:
        assert np.isfinite(r.T_world_cam).all()
        if r.frame_index in blank:
            assert r.lost and r.method == "prior"
    assert tr.n_failures >= len(blank)
    # tracking resumes after the blank frames (against the old keyframe or a new segment)
    assert any(r.method in ("pnp", "essential", "init") for r in tr.results if r.frame_index > 10)
    assert all(e.kind in ("odometry", "prior") for e in tr.new_edges)


def test_all_blank_never_crashes(kitti):
    _, imgs, K = kitti
    tr = _run(imgs[:4], K, blank=range(4))
    assert len(tr.results) == 4 and all(r.lost for r in tr.results) and not tr.keyframes


def test_local_bundle_adjustment_runs_on_kitti(kitti):
    """The window adjustment runs at keyframes, lowers the reprojection error, and leaves tracks."""
    _, imgs, K = kitti
    tr = _run(imgs, K)
    assert len(tr.keyframes) >= 3 and tr.ba_stats
    for s in tr.ba_stats:
        assert s["rmse_after"] < s["rmse_before"] and s["rmse_after"] < 1.5
        assert s["points"] >= 10 and s["outliers"] < 0.2 * s["observations"]
    shared = [np.intersect1d(a.landmarks[a.landmarks >= 0], b.landmarks[b.landmarks >= 0]).size
              for a, b in zip(list(tr.keyframes.values())[:-1], list(tr.keyframes.values())[1:])]
    assert min(shared) >= 20  # consecutive keyframes share tracks


def _two_view(n=300, seed=0):
    """Points 8-30 m ahead seen from a reference camera and one 1.5 m further on, turned by 3 degrees."""
    rng = np.random.default_rng(seed)
    K = np.array([[400.0, 0, 320], [0, 400.0, 96], [0, 0, 1]])
    X = np.c_[rng.uniform(-8, 8, n), rng.uniform(-2, 1.5, n), rng.uniform(8, 30, n)]
    T_cur_ref = np.eye(4)
    T_cur_ref[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(3.0), 0.0]))[0]
    T_cur_ref[:3, 3] = -T_cur_ref[:3, :3] @ np.array([0.2, 0.0, 1.5])
    def proj(T, P):
        Pc = P @ T[:3, :3].T + T[:3, 3]
        return (Pc[:, :2] / Pc[:, 2:]) * [K[0, 0], K[1, 1]] + K[:2, 2], Pc[:, 2]
    kp_r, z_r = proj(np.eye(4), X)
    kp_c, _ = proj(T_cur_ref, X)
    return K, kp_r + rng.normal(0, 0.2, kp_r.shape), kp_c + rng.normal(0, 0.2, kp_c.shape), z_r, T_cur_ref


def test_essential_with_the_prior_step_length():
    """No depth to scale with: rotation and direction from the images, the length from the prior."""
    K, kp_r, kp_c, _, T_true = _two_view()
    est = PoseEstimator(K, (192, 640), TrackerConfig())
    T_prior = np.eye(4)
    T_prior[:3, 3] = [0.0, 0.0, -2.0]  # a constant-velocity guess: right length (2 m), rough direction
    T, inl = est.essential_prior_scale(kp_r, kp_c, T_prior)
    assert inl.mean() > 0.9
    np.testing.assert_allclose(np.linalg.norm(T[:3, 3]), 2.0, rtol=1e-9)
    t_dir = T_true[:3, 3] / np.linalg.norm(T_true[:3, 3])
    assert T[:3, 3] @ t_dir / 2.0 > 0.999
    dR = T[:3, :3].T @ T_true[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.1
    assert est.essential_prior_scale(kp_r, kp_c, None) is None


def test_densify_fills_depthless_keypoints_of_the_reference():
    """Monocular: a tracked frame triangulates the reference's matched keypoints that had no depth."""
    from slam.types import FrameFeatures, Keyframe

    K, kp_r, kp_c, z_r, T_true = _two_view(seed=1)
    n = len(kp_r)
    depth = z_r.astype(np.float32).copy()
    depth[n // 2:] = np.nan  # half the reference's keypoints unknown
    ref = Keyframe(0, 0, "s", np.eye(4), FrameFeatures(kp_r, np.zeros((n, 4), np.float32), kp_depth=depth),
                   np.zeros((192, 640, 3), np.uint8), K)
    cur = FrameFeatures(kp_c, np.zeros((n, 4), np.float32))
    m = np.c_[np.arange(n), np.arange(n)]
    est = PoseEstimate(T=T_true, matches=m, inliers=np.ones(n, bool), n_inliers=n, method="essential", rmse=0.0,
                       depth=1.0, parallax=0.0)
    densify(K, TrackerConfig(densify_min_deg=1.0), ref, cur, est)
    filled = np.isfinite(ref.feats.kp_depth[n // 2:])
    assert filled.mean() > 0.5  # those with parallax >= 1 degree
    rel = np.abs(ref.feats.kp_depth[n // 2:][filled] / z_r[n // 2:][filled] - 1)
    assert np.median(rel) < 0.02 and rel.max() < 0.15
    np.testing.assert_array_equal(ref.feats.kp_depth[:n // 2], depth[:n // 2])  # known depths untouched


def test_motion_model_ignores_pose_graph_corrections(kitti):
    """Moving the keyframes (as a loop closure does) must not read as camera motion in the next frame."""
    _, imgs, K = kitti
    tr = _run(imgs[:8], K)
    v_before = tr._velocity.copy()
    shift = np.eye(4)
    shift[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.3, 0.0]))[0]
    shift[:3, 3] = [5.0, 0.0, -3.0]
    tr.set_keyframe_poses({k: shift @ kf.T_world_cam for k, kf in tr.keyframes.items()})
    src = ClassicalSource("orb", n_features=1000)
    img = imgs[8]
    tr.track(8, (img * 255).astype(np.uint8), src.extract([img])[0], 8.0)
    step = np.linalg.norm(tr._velocity[:3, 3])
    assert step < 3 * max(np.linalg.norm(v_before[:3, 3]), 1e-3)  # one frame's motion, not the 5.8 m shift
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(tr._velocity[:3, :3])[0])) < 2.0


def test_pose_far_from_the_prior_in_rotation_is_rejected():
    """A geometric pose 20 degrees away from the motion model's rotation is a degenerate solution."""
    from slam.types import FrameFeatures, Keyframe

    K, kp_r, kp_c, z_r, T_true = _two_view(seed=2)
    n = len(kp_r)
    ref = Keyframe(0, 0, "s", np.eye(4), FrameFeatures(kp_r, np.zeros((n, 4), np.float32),
                                                       kp_depth=z_r.astype(np.float32)),
                   np.zeros((192, 640, 3), np.uint8), K)
    cur = FrameFeatures(kp_c, np.zeros((n, 4), np.float32))
    pe = PoseEstimator(K, (192, 640), TrackerConfig(max_rotation_change_deg=10.0))
    m = np.c_[np.arange(n), np.arange(n)]

    def turned(deg):
        T = T_true.copy()
        T[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(deg), 0.0]))[0] @ T[:3, :3]
        return T

    for deg, accepted in ((0.0, True), (6.0, True), (-20.0, False), (20.0, False)):
        est = pe.geometry(ref, cur, m, ref.feats.kp_depth, turned(deg))
        assert (est is not None) == accepted, deg
        if accepted:
            dR = est.T[:3, :3].T @ T_true[:3, :3]
            assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.1
    assert pe.geometry(ref, cur, m, ref.feats.kp_depth, None) is not None  # no prior: no gate


def test_posenet_prior_does_not_gate_the_geometry():
    """The rotation gate trusts the motion model, not PoseNet: a learned prior 20 degrees off still
    lets the correct PnP pose through (a network trained elsewhere is often that wrong)."""
    from slam.types import FrameFeatures

    K, kp_r, kp_c, z_r, T_true = _two_view(seed=3)
    n = len(kp_r)
    desc = np.random.default_rng(4).normal(size=(n, 32)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    img = np.zeros((192, 640, 3), np.uint8)
    tr = Tracker(K, (192, 640), TrackerConfig(max_rotation_change_deg=10.0))
    tr.track(0, img, FrameFeatures(kp_r.astype(np.float32), desc, kp_depth=z_r.astype(np.float32)))
    T_off = T_true.copy()
    T_off[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(20.0), 0.0]))[0] @ T_off[:3, :3]
    res = tr.track(1, img, FrameFeatures(kp_c.astype(np.float32), desc.copy()), prior=(0, T_off))
    assert res.method == "pnp" and not res.lost
    T_cur_ref = np.linalg.inv(res.T_ref_cam)
    dR = T_cur_ref[:3, :3].T @ T_true[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.1


def test_long_outage_keeps_poses_on_so3():
    """Frames predicted from the velocity feed the next velocity: without re-projection onto SO(3)
    a 1e-6 error doubled per lost frame until the pose graph refused a keyframe (found by the bench:
    ORB + learned depth at night). Thirty skipped frames must leave every pose a rotation."""
    from slam.types import FrameFeatures

    K, kp_r, _, z_r, _ = _two_view(seed=5)
    n = len(kp_r)
    desc = np.random.default_rng(6).normal(size=(n, 8)).astype(np.float32)
    tr = Tracker(K, (192, 640), TrackerConfig())
    tr.track(0, np.zeros((192, 640, 3), np.uint8), FrameFeatures(kp_r.astype(np.float32), desc,
                                                                   kp_depth=z_r.astype(np.float32)))
    V = np.eye(4)
    V[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(3.0), 0.0]))[0] * (1 + 1e-6)  # slightly off SO(3)
    V[:3, 3] = [0.0, 0.0, 1.0]
    tr._velocity = V
    for i in range(1, 31):
        tr.skip(i, "unreadable")

    def orth(T):
        return np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max()

    assert orth(tr._velocity) < 1e-12
    assert max(orth(r.T_world_cam) for r in tr.results) < 1e-5


def _true_parallax_deg(K, kp_r, z_r, T_cur_ref):
    """Angle between the two viewing rays of each point, from the true points (independent of the tracker)."""
    X = np.c_[(kp_r - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones(len(kp_r))] * z_r[:, None]
    centre_cur = -T_cur_ref[:3, :3].T @ T_cur_ref[:3, 3]
    a, b = X, X - centre_cur
    cos = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_new_keyframe_depth_keeps_well_conditioned_triangulations():
    """Depths only where the parallax reaches min_triangulation_deg, topped up by the best-conditioned
    weaker ones to min_depth_points; the points already known count towards that number."""
    K, kp_r, kp_c, z_r, T_true = _two_view(seed=2)
    par = _true_parallax_deg(K, kp_r, z_r, T_true)
    t = float(np.median(par))
    z_cur = (np.c_[(kp_r - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones(len(kp_r))] * z_r[:, None]) @ T_true[:3, :3].T \
        + T_true[:3, 3]
    clear = np.abs(par - t) > 0.1  # the noise moves the measured angle by a few hundredths of a degree
    none_known = np.zeros(len(kp_r), bool)

    cfg = TrackerConfig(min_triangulation_deg=t, weak_triangulation_deg=0.5, min_depth_points=0)
    z = conditioned_depth(K, cfg, T_true, kp_r, kp_c, none_known)
    np.testing.assert_array_equal(np.isfinite(z)[clear], (par >= t)[clear])
    assert np.median(np.abs(z[np.isfinite(z)] / z_cur[np.isfinite(z), 2] - 1)) < 0.03  # 0.2 px noise at 400 px focal

    n_strong = int(np.isfinite(z).sum())
    cfg = dataclasses.replace(cfg, min_depth_points=n_strong + 40)
    z2 = conditioned_depth(K, cfg, T_true, kp_r, kp_c, none_known)
    assert int(np.isfinite(z2).sum()) == n_strong + 40
    added = np.isfinite(z2) & ~np.isfinite(z)
    left = ~np.isfinite(z2)
    assert par[added].min() >= par[left].max() - 0.1  # the best-conditioned of the weak ones

    known = np.zeros(len(kp_r), bool)
    known[np.flatnonzero(~np.isfinite(z))[:40]] = True  # 40 weak points have a depth from the reference already
    z3 = conditioned_depth(K, cfg, T_true, kp_r, kp_c, known)
    assert int(np.isfinite(z3).sum()) == n_strong and not np.isfinite(z3[known]).any()


def test_pnp_only_gives_no_essential_fallback_and_the_same_pnp_pose():
    """Covisibility edges keep only PnP poses: without keypoint depth (no PnP) they get None, not the
    essential matrix a tracked frame gets; with depth, the same pose as without the flag."""
    from slam.types import FrameFeatures, Keyframe

    K, kp_r, kp_c, z_r, T_true = _two_view(seed=3)
    n = len(kp_r)
    cur = FrameFeatures(kp_c, np.zeros((n, 4), np.float32))
    m = np.c_[np.arange(n), np.arange(n)]
    pe = PoseEstimator(K, (192, 640), TrackerConfig())
    no_depth = np.full(n, np.nan)
    ref = Keyframe(0, 0, "s", np.eye(4), FrameFeatures(kp_r, np.zeros((n, 4), np.float32)),
                   np.zeros((192, 640, 3), np.uint8), K)
    assert pe.geometry(ref, cur, m, no_depth, T_true).method == "essential"
    assert pe.geometry(ref, cur, m, no_depth, T_true, pnp_only=True) is None
    with_depth = z_r.astype(np.float64)
    a, b = pe.geometry(ref, cur, m, with_depth, T_true), pe.geometry(ref, cur, m, with_depth, T_true, pnp_only=True)
    assert a.method == b.method == "pnp" and np.allclose(a.T, b.T)

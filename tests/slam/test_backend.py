"""slam.backend.pose_graph: pose-graph optimisation on synthetic loops and gtsam's real KITTI 00 VO poses."""
from __future__ import annotations

import os

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam.backend.frame_poses import interpolate_non_keyframes, segment_scales
from slam.backend.pose_graph import PoseGraph, noise_from_inliers

ODO_SIGMAS = np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05])
LOOP_SIGMAS = ODO_SIGMAS


def _pose(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _circle(n: int = 40, radius: float = 10.0) -> list[np.ndarray]:
    """Ground-truth T_world_cam on a horizontal circle, camera looking along the tangent (y down)."""
    out = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        # camera z (forward) = tangent, camera y = world -z (down), x = y cross z
        z = np.array([-np.sin(a), np.cos(a), 0.0])
        y = np.array([0.0, 0.0, -1.0])
        x = np.cross(y, z)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, z], axis=1)
        T[:3, 3] = radius * np.array([np.cos(a), np.sin(a), 0.0])
        out.append(T)
    return out


def _noisy_odometry(gt: list[np.ndarray], seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    odo = []
    for a, b in zip(gt[:-1], gt[1:]):
        noise = _pose(rng.normal(0, ODO_SIGMAS[:3]), rng.normal(0, ODO_SIGMAS[3:]))
        odo.append(np.linalg.inv(a) @ b @ noise)
    return odo


def _dead_reckoning(T0: np.ndarray, odo: list[np.ndarray]) -> list[np.ndarray]:
    poses = [T0]
    for T in odo:
        poses.append(poses[-1] @ T)
    return poses


def _trans_err(est: dict[int, np.ndarray] | list[np.ndarray], gt: list[np.ndarray]) -> float:
    est = [est[i] for i in range(len(gt))] if isinstance(est, dict) else est
    return float(np.sqrt(np.mean([np.sum((e[:3, 3] - g[:3, 3]) ** 2) for e, g in zip(est, gt)])))


def _build(gt, odo, robust="cauchy", loops=(), incremental=False, robust_param=None) -> PoseGraph:
    """Pose graph of a chain with dead-reckoning initial guesses, optional iSAM2 step per keyframe
    (``robust_param`` None: PoseGraph's default)."""
    pg = PoseGraph(robust=robust) if robust_param is None else PoseGraph(robust=robust, robust_param=robust_param)
    init = _dead_reckoning(gt[0], odo)
    pg.add_keyframe(0, init[0], fixed=True)
    for j in range(1, len(gt)):
        pg.add_keyframe(j, init[j])
        pg.add_odometry(j - 1, j, odo[j - 1], ODO_SIGMAS)
        if incremental:
            pg.update()
    for i, j, T in loops:
        pg.add_loop(i, j, T, LOOP_SIGMAS)
    return pg


@pytest.fixture(scope="module")
def loop_case():
    gt = _circle()
    odo = _noisy_odometry(gt, seed=3)
    n = len(gt)
    true_loop = (n - 1, 0, np.linalg.inv(gt[n - 1]) @ gt[0])
    return gt, odo, true_loop


@pytest.mark.parametrize("robust", ["cauchy", "huber", "none"])
def test_loop_closure_lowers_error(robust):
    gt = _circle()
    n = len(gt)
    loop = (n - 1, 0, np.linalg.inv(gt[n - 1]) @ gt[0])
    before, after = [], []
    for seed in range(4):
        odo = _noisy_odometry(gt, seed)
        before.append(_trans_err(_dead_reckoning(gt[0], odo), gt))
        pg = _build(gt, odo, robust, loops=[loop])
        after.append(_trans_err(pg.optimize(), gt))
        assert pg.n_loops == 1 and pg.n_cross_session == 0
    print(f"{robust}: pose graph RMSE translation over 4 seeds: dead reckoning {np.mean(before):.3f} m "
          f"-> optimised {np.mean(after):.3f} m")
    assert min(before) > 0.3  # the synthetic drift must be visible for the test to mean anything
    assert np.mean(after) < 0.5 * np.mean(before)
    assert all(a < b for a, b in zip(after, before))


def test_robust_kernel_resists_outlier_loop(loop_case):
    gt, odo, loop = loop_case
    # A wrong closure: claims keyframes 10 and 30 (opposite sides of the circle) are 1 m apart.
    wrong = (10, 30, _pose([0.0, 0.3, 0.0], [0.0, 0.0, 1.0]))
    good = _trans_err(_build(gt, odo, loops=[loop]).optimize(), gt)
    robust = _trans_err(_build(gt, odo, "cauchy", loops=[loop, wrong]).optimize(), gt)
    huber = _trans_err(_build(gt, odo, "huber", loops=[loop, wrong]).optimize(), gt)
    plain = _trans_err(_build(gt, odo, "none", loops=[loop, wrong]).optimize(), gt)
    print(f"outlier loop RMSE: correct only {good:.3f}, cauchy {robust:.3f}, huber {huber:.3f}, none {plain:.3f} m")
    assert plain - good > 2.0
    assert robust - good < 0.1 * (plain - good)
    assert huber < plain


def test_isam2_matches_batch(loop_case):
    gt, odo, loop = loop_case
    pg = _build(gt, odo, "huber", incremental=True)
    pg.add_loop(*loop, LOOP_SIGMAS)
    pg.update(extra_iterations=3)
    inc = pg.estimate()
    batch = _build(gt, odo, "huber", loops=[loop]).optimize()
    dt = max(np.abs(inc[i][:3, 3] - batch[i][:3, 3]).max() for i in batch)
    dr = max(np.abs(inc[i][:3, :3] - batch[i][:3, :3]).max() for i in batch)
    print(f"iSAM2 vs LM: max |dt| {dt:.2e} m, max |dR| {dr:.2e}")
    assert dt < 1e-3 and dr < 1e-4
    # the final LM solve from the iSAM2 estimate lands on the same optimum
    final = pg.optimize()
    assert max(np.abs(final[i] - batch[i]).max() for i in batch) < 1e-4


def test_fixed_reference_keyframes_do_not_move(loop_case):
    """A day run's keyframes are fixed; the night run is pulled into their frame by cross-session closures."""
    gt, odo, _ = loop_case
    pg = PoseGraph()
    ref_ids = list(range(100, 110))
    for k, kf in enumerate(ref_ids):
        pg.add_keyframe(kf, gt[k], fixed=True)
    # night run: same places 0..9, its own origin is wrong by a big offset
    offset = _pose([0.0, 0.0, 0.5], [3.0, -2.0, 0.5])
    night = [offset @ T for T in _dead_reckoning(gt[0], odo[:9])]
    pg.add_keyframe(0, night[0], prior_sigmas=np.array([1.0, 1.0, 1.0, 100.0, 100.0, 100.0]))
    for j in range(1, 10):
        pg.add_keyframe(j, night[j])
        pg.add_odometry(j - 1, j, odo[j - 1], ODO_SIGMAS)
    for j in (0, 5, 9):
        pg.add_loop(ref_ids[j], j, np.eye(4), LOOP_SIGMAS, kind="cross_session")
    pg.update()
    est = pg.optimize()
    for k, kf in enumerate(ref_ids):
        np.testing.assert_allclose(est[kf], gt[k], atol=1e-5)
    err = _trans_err([est[j] for j in range(10)], gt[:10])
    print(f"night run in day frame: RMSE {err:.3f} m (offset was {np.linalg.norm(offset[:3, 3]):.1f} m)")
    assert err < 0.2
    assert pg.n_cross_session == 3 and pg.fixed_ids == set(ref_ids)


def test_first_keyframe_auto_anchored_and_errors():
    pg = PoseGraph()
    pg.add_keyframe(0, _pose([0, 0, 0.2], [1, 2, 3]))
    pg.add_keyframe(1, np.eye(4))
    pg.add_odometry(0, 1, _pose([0, 0.1, 0], [0, 0, 1]), ODO_SIGMAS)
    est = pg.optimize()
    np.testing.assert_allclose(est[0], _pose([0, 0, 0.2], [1, 2, 3]), atol=1e-6)
    np.testing.assert_allclose(np.linalg.inv(est[0]) @ est[1], _pose([0, 0.1, 0], [0, 0, 1]), atol=1e-6)
    with pytest.raises(ValueError, match="keyframe 7 was not added"):
        pg.add_odometry(1, 7, np.eye(4), ODO_SIGMAS)
    with pytest.raises(ValueError, match="already exists"):
        pg.add_keyframe(1, np.eye(4))
    with pytest.raises(ValueError, match="positive sigmas"):
        pg.add_loop(0, 1, np.eye(4), np.zeros(6))
    with pytest.raises(ValueError, match="robust must be"):
        PoseGraph(robust="tukeyish")
    with pytest.raises(ValueError, match="not a rotation"):
        pg.add_keyframe(2, np.diag([1.0, 1.0, -1.0, 1.0]))


def test_noise_from_inliers_scales():
    s = noise_from_inliers(100, 1.0, 500.0, 10.0)
    # independent arithmetic: 1 px / 500 px / sqrt(100) rad; translation = angle * depth, 3x along z
    np.testing.assert_allclose(s, [2e-4, 2e-4, 2e-4, 2e-3, 2e-3, 6e-3])
    assert (noise_from_inliers(25, 1.0, 500.0, 10.0) > s).all()
    with pytest.raises(ValueError):
        noise_from_inliers(0, 1.0, 500.0, 10.0)


def test_interpolate_non_keyframes():
    before = {0: np.eye(4), 1: _pose([0, 0, 0], [0, 0, 1])}
    after = {0: _pose([0, 0.1, 0], [1, 0, 0]), 1: _pose([0, 0.2, 0], [1, 0, 1.1])}
    rel = _pose([0.01, 0, 0], [0.1, 0, 0.3])
    out = interpolate_non_keyframes(before, after, [(0, np.eye(4)), (0, rel), (1, rel)])
    np.testing.assert_allclose(out[0], after[0])
    # T_world_frame = T_world_kf @ T_kf_frame, checked via the point a frame sees at its origin
    p = np.array([0.1, 0, 0.3, 1.0])
    np.testing.assert_allclose(out[2] @ np.array([0, 0, 0, 1.0]), after[1] @ p)
    with pytest.raises(ValueError, match="keyframe 5"):
        interpolate_non_keyframes(before, after, [(5, np.eye(4))])


def test_segment_scales_and_rescaled_frames_keep_their_place_between_keyframes():
    # keyframes on a line at z = 0, 1, 3 (steps 1 and 2); afterwards 0, 1.5, 3.5 and the frame
    # half-way between the first two: it should stay half-way, at 0.75
    before = {0: np.eye(4), 1: _pose([0, 0, 0], [0, 0, 1.0]), 2: _pose([0, 0, 0], [0, 0, 3.0])}
    after = {0: np.eye(4), 1: _pose([0, 0, 0], [0, 0, 1.5]), 2: _pose([0, 0, 0], [0, 0, 3.5])}
    sc = segment_scales(before, after)
    assert sc == pytest.approx({0: 1.5, 1: 1.0, 2: 1.0})
    half = _pose([0, 0, 0], [0, 0, 0.5])
    out = interpolate_non_keyframes(before, after, [(0, half), (2, half)], scales=sc)
    np.testing.assert_allclose(out[0][:3, 3], [0, 0, 0.75], atol=1e-12)
    np.testing.assert_allclose(out[1][:3, 3], [0, 0, 4.0], atol=1e-12)  # the last keyframe: its predecessor's factor
    # rotated keyframes: the factor scales the offset in the keyframe's frame, rotations stay rigid
    rel = _pose([0.02, -0.01, 0.03], [0.2, 0.1, 0.4])
    after_r = {k: _pose([0, 0.3, 0], [1, 2, 3]) @ T for k, T in after.items()}
    got = interpolate_non_keyframes(before, after_r, [(0, rel)], scales=segment_scales(before, after_r))[0]
    want = after_r[0] @ np.block([[rel[:3, :3], 1.5 * rel[:3, 3:]], [np.zeros((1, 3)), np.ones((1, 1))]])
    np.testing.assert_allclose(got, want, atol=1e-12)
    # keyframes that had not moved apart take the median of the others
    before[3], after[3] = before[2].copy(), after[2].copy()
    before[4], after[4] = _pose([0, 0, 0], [0, 0, 5.0]), _pose([0, 0, 0], [0, 0, 7.5])
    sc = segment_scales(before, after)
    assert sc[2] == pytest.approx(np.median([1.5, 1.0, 2.0]))
    assert segment_scales({0: np.eye(4)}, {0: np.eye(4)}) == {0: 1.0}
    # a tracking loss after keyframe 1: its jump to the new segment (2 -> 10 m) does not scale its frames
    seg_before = {0: np.eye(4), 1: _pose([0, 0, 0], [0, 0, 1.0]), 2: _pose([0, 0, 0], [0, 0, 3.0]),
                  3: _pose([0, 0, 0], [0, 0, 4.0])}
    seg_after = {0: np.eye(4), 1: _pose([0, 0, 0], [0, 0, 2.0]), 2: _pose([0, 0, 0], [0, 0, 10.0]),
                 3: _pose([0, 0, 0], [0, 0, 10.5])}
    sc = segment_scales(seg_before, seg_after, {0: 0, 1: 0, 2: 1, 3: 1})
    assert sc == pytest.approx({0: 2.0, 1: 2.0, 2: 0.5, 3: 0.5})
    assert segment_scales(seg_before, seg_after)[1] == pytest.approx(4.0)  # without the segments: the jump


def _kitti_vo_poses() -> list[np.ndarray]:
    path = os.path.join(os.path.dirname(gtsam.__file__), "Data", "VO_camera_poses00.txt")
    rows = np.loadtxt(path)
    assert rows.shape[1] == 17, f"{path}: expected id + 16 numbers per row"
    return [r[1:].reshape(4, 4) for r in rows]


def test_kitti00_vo_smoke():
    """gtsam's shipped real KITTI 00 VO poses: perturbed odometry + loop edges, LM pulls the chain back."""
    poses = _kitti_vo_poses()  # rotations printed with 6 digits: PoseGraph projects them onto SO(3)
    odo = _noisy_odometry(poses, seed=0)
    n = len(poses)
    closures = [(i, i + 20, np.linalg.inv(poses[i]) @ poses[i + 20]) for i in range(0, n - 20, 20)]
    before = _trans_err(_dead_reckoning(poses[0], odo), poses)
    # all closures here are correct: a kernel width near 3 whitened units keeps them at full weight
    # (the default, backend.robust_param's 1.0, down-weights them; see PoseGraph)
    pg = _build(poses, odo, loops=closures, incremental=True, robust_param=3.0)
    pg.update()
    after = _trans_err(pg.optimize(), poses)
    print(f"KITTI 00 VO ({n} poses, {len(closures)} closures): RMSE {before:.2f} m -> {after:.2f} m")
    assert after < 0.5 * before


def _chain_with_tiny_sigmas(pg, n: int, s_odo: float, s_prior: float) -> None:
    """A chain whose PnP-like edges are far tighter than its PoseNet-like links: before the sigma
    floor this made iSAM2 report "Indeterminate linear system" at keyframe 7, after which every
    update failed with "key x8 already exists"."""
    step = np.eye(4)
    step[2, 3] = 1.0
    pg.add_keyframe(0, np.eye(4), fixed=True)
    T = np.eye(4)
    for i in range(1, n):
        T = T @ step
        pg.add_keyframe(i, T)
        if i % 7 == 0:
            pg.add_pose_prior(i - 1, i, step, np.full(6, s_prior))
        else:
            pg.add_odometry(i - 1, i, step, np.full(6, s_odo))
        if i > 5 and i % 5 == 0:
            pg.add_loop(i - 5, i, np.linalg.matrix_power(step, 5), np.full(6, s_odo / 10))
        pg.update()


def test_isam2_survives_the_graph_that_used_to_throw():
    pg = PoseGraph()
    _chain_with_tiny_sigmas(pg, 12, 1e-8, 100.0)
    est = pg.estimate()
    z = np.array([est[i][2, 3] for i in range(12)])
    np.testing.assert_allclose(z, np.arange(12.0), atol=1e-6)
    pg.add_keyframe(12, est[11] @ np.diag([1.0, 1, 1, 1]))
    pg.add_odometry(11, 12, np.eye(4), np.full(6, 0.01))
    pg.update()  # no "key already exists": nothing stayed half-inserted
    assert set(pg.optimize()) == set(range(13))


def test_isam2_holds_back_a_keyframe_without_factors():
    pg = PoseGraph()
    pg.add_keyframe(0, np.eye(4), fixed=True)
    step = np.eye(4)
    step[0, 3] = 1.0
    pg.add_keyframe(1, step)
    pg.add_odometry(0, 1, step, np.full(6, 0.01))
    pg.update()
    pg.add_keyframe(2, step @ step)  # its edge arrives one step later
    pg.update()
    pg.add_odometry(1, 2, step, np.full(6, 0.01))
    pg.update()
    np.testing.assert_allclose(pg.estimate()[2][:3, 3], [2.0, 0, 0], atol=1e-9)


def test_relative_factors_list_every_edge_with_its_noise(loop_case):
    """What the global bundle adjustment receives: every relative factor, closures under the kernel."""
    gt, odo, loop = loop_case[0], loop_case[1], loop_case[2]
    pg = _build(gt, odo, robust="huber")
    pg.add_pose_prior(0, 2, np.linalg.inv(gt[0]) @ gt[2], np.full(6, 0.5))
    pg.add_loop(*loop, LOOP_SIGMAS)
    f = pg.relative_factors()
    assert [k for k, *_ in f] == ["odometry"] * (len(gt) - 1) + ["pose_prior", "loop"]
    kind, i, j, T, noise = f[0]
    assert (i, j) == (0, 1)
    np.testing.assert_allclose(T, odo[0], atol=1e-9)
    np.testing.assert_allclose(noise.sigmas(), np.maximum(ODO_SIGMAS, 1e-5))
    assert isinstance(f[-1][4], gtsam.noiseModel.Robust) and not isinstance(noise, gtsam.noiseModel.Robust)

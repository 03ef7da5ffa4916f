"""The issue's yardstick VO: two-view pose on a synthetic scene, calibration parsing, and the real excerpt."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval.errors import EvalInputError
from eval.reference_vo import ReferenceVOConfig, evaluate_reference, read_p0, relative_pose

K = np.array([[700.0, 0, 610.0], [0, 700.0, 185.0], [0, 0, 1]])


def _project(X_cam: np.ndarray) -> np.ndarray:
    uv = (K @ X_cam.T).T
    return uv[:, :2] / uv[:, 2:]


def test_relative_pose_two_view_scene():
    """Exact pixels of a random scene give back T_a_b: the rotation and the translation direction."""
    rng = np.random.default_rng(0)
    X_a = np.c_[rng.uniform(-10, 10, 300), rng.uniform(-3, 2, 300), rng.uniform(4, 40, 300)]
    T_a_b = np.eye(4)
    T_a_b[:3, :3] = Rotation.from_euler("y", 4, degrees=True).as_matrix()
    T_a_b[:3, 3] = [0.1, -0.02, 1.0]
    T_b_a = np.linalg.inv(T_a_b)
    X_b = X_a @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    T = relative_pose(_project(X_a), _project(X_b), K, ReferenceVOConfig())
    assert T is not None
    ang = np.degrees(np.linalg.norm(Rotation.from_matrix(T[:3, :3].T @ T_a_b[:3, :3]).as_rotvec()))
    assert ang < 1e-3
    t_true = T_a_b[:3, 3] / np.linalg.norm(T_a_b[:3, 3])
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(1.0)
    assert np.degrees(np.arccos(np.clip(T[:3, 3] @ t_true, -1, 1))) < 1e-3


def test_read_p0(tmp_path, data_root):
    K07 = read_p0(data_root / "kitti_odometry" / "sequences" / "07" / "calib.txt")
    np.testing.assert_allclose(K07, [[707.0912, 0, 601.8873], [0, 707.0912, 183.1104], [0, 0, 1]])
    bad = tmp_path / "calib.txt"
    bad.write_text("P0: 1 2 3\n")
    with pytest.raises(EvalInputError, match="12"):
        read_p0(bad)
    with pytest.raises(EvalInputError, match="not found"):
        read_p0(tmp_path / "missing.txt")


def test_reference_on_real_excerpt(data_root):
    """First 30 real KITTI 07 frames (the slow start): steps of the true length, rotations that
    chain to within a centimetre of the ground truth (measured 0.0013 m), directions within 0.15 m
    (measured 0.074 m: the first steps are 0.1 m long)."""
    odo = data_root / "kitti_odometry"
    res = evaluate_reference(odo / "sequences" / "07", odo / "poses" / "07.txt", ReferenceVOConfig("sift"), 30)
    assert res["frames"] == 30 and res["trajectory"].shape == (30, 4, 4)
    gt = np.loadtxt(odo / "poses" / "07.txt")[:30].reshape(30, 3, 4)[:, :, 3]
    steps = np.linalg.norm(np.diff(res["trajectory"][:, :3, 3], axis=0), axis=1)
    # rtol 1e-6: the file's 6-digit rotations are orthonormal only to ~1e-7
    np.testing.assert_allclose(steps, np.linalg.norm(np.diff(gt, axis=0), axis=1), rtol=1e-6)
    assert res["ate_sim3_reference_translations"] < 0.01
    assert res["ate_sim3_gt_step_lengths"] < 0.15


def test_reference_missing_folder(tmp_path):
    with pytest.raises(EvalInputError, match="no PNG images"):
        evaluate_reference(tmp_path, tmp_path / "poses.txt", ReferenceVOConfig())

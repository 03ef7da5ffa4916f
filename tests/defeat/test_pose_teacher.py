"""The two-view teacher: poses of rendered frames against the renderer's, the cache, and the batches' mirrored poses."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from defeat.data.synthetic import generate
from defeat.data.synthetic.storage import read_synthetic
from defeat.data.triplets import TripletSet
from defeat.pose_teacher import TeacherConfig, cached_teacher, sequence_teacher


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """Four frames of a synthetic town by day at the demo's size (the teacher reads frames as stored)."""
    return read_synthetic(generate(tmp_path_factory.mktemp("teacher") / "day", 4, "day", seed=3, size=(192, 640)))


def _rotation_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1))))


def test_teacher_recovers_the_rendered_motion(drive):
    T, inliers = sequence_teacher(drive, gap=1)
    assert T.shape == (3, 4, 4) and inliers.shape == (3,)
    for t in range(3):
        truth = np.linalg.inv(drive.poses[t + 1]) @ drive.poses[t]  # T_{t+1}_t, read only to score the teacher
        assert inliers[t] >= TeacherConfig().min_inliers
        assert _rotation_deg(truth[:3, :3], T[t, :3, :3]) < 0.3
        assert np.linalg.norm(T[t, :3, 3]) == pytest.approx(1.0, abs=1e-9)
        assert T[t, :3, 3] @ truth[:3, 3] / np.linalg.norm(truth[:3, 3]) > 0.99  # the direction, sign included


def test_a_pair_without_texture_has_no_teacher_pose(drive, tmp_path):
    flat = drive.subset([0, 1])
    flat.image_loader = lambda path: np.full((192, 640, 3), 0.5, np.float32)
    T, inliers = sequence_teacher(flat, gap=1)
    assert np.isnan(T).all() and inliers.tolist() == [0]


def test_cache_is_reused_and_follows_the_frames(drive, tmp_path):
    T1, n1 = cached_teacher(drive, 2, tmp_path)
    files = list(tmp_path.iterdir())
    assert len(files) == 1 and T1.dtype == torch.float32 and T1.shape == (2, 4, 4)
    T2, n2 = cached_teacher(drive, 2, tmp_path)
    assert torch.equal(T1, T2) and torch.equal(n1, n2) and len(list(tmp_path.iterdir())) == 1
    assert torch.load(files[0], weights_only=True)["T"].shape == (2, 4, 4)
    cached_teacher(drive, 1, tmp_path)  # another gap, another entry
    assert len(list(tmp_path.iterdir())) == 2


def test_a_changed_frame_is_matched_again(tmp_path):
    root = generate(tmp_path / "d", 3, "day", seed=3, size=(96, 320))
    seq = read_synthetic(root)
    cache = tmp_path / "cache"
    cached_teacher(seq, 1, cache)
    img = cv2.imread(str(seq.image_paths[1]))
    cv2.imwrite(str(seq.image_paths[1]), np.ascontiguousarray(img[:, ::-1]))
    cached_teacher(read_synthetic(root), 1, cache)
    assert len(list(cache.iterdir())) == 2


def _project(K: np.ndarray, T: np.ndarray, X: np.ndarray) -> np.ndarray:
    Y = X @ T[:3, :3].T + T[:3, 3]
    uv = Y @ K.T
    return uv[:, :2] / uv[:, 2:]


def test_batch_teacher_poses_follow_the_triplet_and_the_flip(drive):
    rng = np.random.default_rng(0)
    teach = torch.from_numpy(rng.normal(size=(3, 4, 4)))
    for i in range(3):  # rigid transforms with a unit translation
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        teach[i] = torch.eye(4, dtype=torch.float64)
        teach[i, :3, :3] = torch.from_numpy(q * np.sign(np.linalg.det(q)))
        teach[i, :3, 3] = torch.from_numpy(rng.normal(size=3))
    teach[2] = float("nan")
    ts = TripletSet([drive], (96, 320), 1, teacher=[teach])
    b = ts.batch([0, 1], torch.tensor([False, True]))
    inv0 = torch.linalg.inv(teach[0].double())
    assert torch.allclose(b["teacher"][0, 0].double(), inv0, atol=1e-5)
    assert torch.allclose(b["teacher"][0, 1].double(), teach[1], atol=1e-6)
    assert torch.isnan(b["teacher"][1, 1]).all()  # the pair (2, 3) has none, flipped or not
    # Mirrored frames: a point that projects to u through a pose projects to w-1-u through the mirrored pose, in
    # the mirrored camera (sample 1 is the flipped triplet (1, 2, 3); its pair t-1 -> t has the pose inv(teach[1])).
    K, Kf = ts.K[0].double().numpy(), b["K"][1].double().numpy()
    X = np.c_[rng.uniform(-5, 5, (50, 2)), rng.uniform(4, 30, 50)]
    expected = _project(K, np.linalg.inv(teach[1].numpy()), X)
    mirrored = _project(Kf, b["teacher"][1, 0].double().numpy(), X * np.array([-1.0, 1.0, 1.0]))
    assert np.allclose(mirrored[:, 0], 319 - expected[:, 0], atol=1e-3)
    assert np.allclose(mirrored[:, 1], expected[:, 1], atol=1e-3)


def test_teacher_of_the_wrong_length_is_refused(drive):
    with pytest.raises(ValueError, match="teacher poses"):
        TripletSet([drive], (96, 320), 1, teacher=[torch.zeros(4, 4, 4)])


def test_errors_against_the_ground_truth_and_the_command(drive, capsys):
    from defeat.pose_teacher import main, teacher_errors

    T, _ = sequence_teacher(drive, gap=2)
    T[1] = np.nan
    rot, cos = teacher_errors(T, drive.poses, 2)
    truth = np.linalg.inv(drive.poses[2]) @ drive.poses[0]
    assert rot.shape == cos.shape == (1,)
    assert rot[0] == pytest.approx(_rotation_deg(truth[:3, :3], T[0, :3, :3]), abs=1e-9)
    assert cos[0] == pytest.approx(T[0, :3, 3] @ truth[:3, 3] / np.linalg.norm(truth[:3, 3]), abs=1e-12)
    assert main(["--sequence", str(drive.root), "--gap", "1"]) == 0
    out = capsys.readouterr().out
    assert "3 of 3 pairs with a teacher pose" in out and "rotation error median" in out
    assert main(["--sequence", str(drive.root / "missing")]) == 2


def test_intrinsics_as_a_strided_view_give_the_same_poses(drive):
    """A sequence's K is often a view into its 3x4 projection matrix; OpenCV must not see the strides."""
    from defeat.pose_teacher import _keypoints, detectors, pair_pose

    P = np.zeros((3, 4))
    P[:, :3] = drive.K
    strided = P[:, :3]
    assert not strided.flags["C_CONTIGUOUS"]
    cfg = TeacherConfig()
    sift, clahe = detectors(cfg)
    f0, f1 = (_keypoints(drive.image(i), sift, clahe) for i in (0, 1))
    T_view, n_view = pair_pose(f0, f1, strided, cfg)
    T_copy, n_copy = pair_pose(f0, f1, np.array(drive.K, order="C"), cfg)
    assert n_view == n_copy and np.allclose(T_view, T_copy, atol=1e-12)

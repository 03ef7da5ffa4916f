"""python -m defeat.profile on a tiny random checkpoint: timings present and positive; PoseNet chaining."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from defeat.checkpoint import make_checkpoint, save_atomic
from defeat.config import validate
from defeat.model import DeFeatModel
from defeat.profile import chain_relative, main, posenet_vo, write_kitti_poses

CFG = validate({"data": {"size": [64, 192]}, "train": {"batch_size": 2},
                "model": {"width": 16, "feat_width": 8, "feat_dims": 8, "feat_blocks": [1, 1, 1, 1]},
                "loss": {"max_positives": 300, "n_negatives": 2, "num_scales": 1}})


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ck") / "tiny.pt"
    save_atomic(make_checkpoint(CFG, 0, DeFeatModel(CFG).state_dict()), path)
    return path


def test_profile_json_keys_positive(checkpoint, capsys):
    assert main(["--checkpoint", str(checkpoint), "--repeats", "1", "--warmup", "0", "--train-batch", "1",
                 "--size", "64x128", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["size"] == [64, 128] and res["train_batch"] == 1 and res["has_features"]
    for key in ("disp_feat_fps", "pose_pairs_per_s", "all_nets_fps", "disp_feat_s_per_batch", "pose_s_per_batch",
                "disp_feat_points_s_per_batch", "points_nets_fps"):
        assert res["forward"][key] > 0, key
    for key in ("train_step_s", "bare_fwd_bwd_s", "train_over_bare"):
        assert res["train"][key] > 0, key
    # all three nets per frame cannot be faster than the dense pair alone
    assert res["forward"]["all_nets_fps"] < res["forward"]["disp_feat_fps"]


def test_profile_size_override_and_text(checkpoint, capsys):
    assert main(["--checkpoint", str(checkpoint), "--size", "64x128", "--repeats", "1", "--warmup", "0",
                 "--no-train"]) == 0
    out = capsys.readouterr().out
    assert "64x128" in out and "frames/s" in out and "training step" not in out


def test_profile_bad_input(checkpoint, tmp_path, capsys):
    assert main(["--checkpoint", str(tmp_path / "none.pt"), "--json"]) == 2
    assert "not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--checkpoint", str(checkpoint), "--size", "30x90"])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_chain_relative_recovers_a_trajectory():
    # Independent construction: a random trajectory, its relative motions, chained back.
    rng = np.random.default_rng(3)
    poses = np.tile(np.eye(4), (6, 1, 1))
    for i in range(1, 6):
        poses[i, :3, :3] = _rot_z(rng.normal(0, 0.3)) @ poses[i - 1, :3, :3]
        poses[i, :3, 3] = poses[i - 1, :3, 3] + rng.normal(0, 1, 3)
    # PoseNet's convention: T_{t+1}_t maps points of camera t into camera t+1.
    rel = np.stack([np.linalg.inv(poses[i + 1]) @ poses[i] for i in range(5)])
    got = chain_relative(rel, poses[0])
    assert np.allclose(got, poses, atol=1e-10)


def _folder(root, n=4, size=(48, 160)):
    """A folder in the synthetic layout, written by hand (noise frames, a straight drive)."""
    h, w = size
    for sub in ("image_2", "depth"):
        (root / sub).mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        cv2.imwrite(str(root / "image_2" / f"{i:06d}.png"), (rng.random((h, w, 3)) * 255).astype(np.uint8))
        cv2.imwrite(str(root / "depth" / f"{i:06d}.png"), np.full((h, w), 2560, np.uint16))
    poses = np.tile(np.eye(4)[:3], (n, 1, 1))
    poses[:, 2, 3] = np.arange(n)
    np.savetxt(root / "poses.txt", poses.reshape(n, 12))
    np.savetxt(root / "times.txt", np.arange(n) / 10.0)
    (root / "calib.txt").write_text("P2: 90 0 80 0 0 90 24 0 0 0 1 0\n")
    (root / "meta.json").write_text(json.dumps({"frames": n, "size": [h, w], "condition": "day"}))
    return root


def test_posenet_vo_on_synthetic_folder(checkpoint, tmp_path):
    folder = _folder(tmp_path / "syn")
    out, gt_out = tmp_path / "vo.txt", tmp_path / "gt.txt"
    assert main(["vo", "--checkpoint", str(checkpoint), "--sequence", str(folder), "--out", str(out),
                 "--gt-out", str(gt_out), "--device", "cpu"]) == 0
    est = np.loadtxt(out).reshape(-1, 3, 4)
    gt = np.loadtxt(gt_out).reshape(-1, 3, 4)
    assert est.shape == gt.shape == (4, 3, 4) and np.allclose(gt[:, 2, 3], [0, 1, 2, 3])
    assert np.allclose(est[0], np.eye(4)[:3])
    # The chained poses equal the predictor's own relative poses, applied by hand.
    poses, gt_direct, _ = posenet_vo(checkpoint, str(folder), device="cpu", batch=2)
    assert np.allclose(poses[:, :3], est, atol=1e-9) and np.allclose(gt_direct[:, :3], gt, atol=1e-9)
    assert np.allclose(poses[:, :3, :3] @ poses[:, :3, :3].transpose(0, 2, 1), np.eye(3), atol=1e-6)


def test_write_kitti_poses_roundtrip(tmp_path):
    p = np.tile(np.eye(4), (2, 1, 1))
    p[1, :3, 3] = [1, 2, 3]
    write_kitti_poses(tmp_path / "a" / "t.txt", p)
    assert np.allclose(np.loadtxt(tmp_path / "a" / "t.txt").reshape(2, 3, 4), p[:, :3])

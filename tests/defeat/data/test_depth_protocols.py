"""The paper's depth protocols (``python -m defeat.depth_eval``) and the RobotCar training config, on miniature
trees in the real formats: KITTI raw with the real 2011_09_26 calibration and velodyne scans in the real binary
layout; RobotCar runs with the SDK's real extrinsics, Bayer frames, INS and LMS scans."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from test_robotcar import T0, _make_run        # same folder: pytest puts it on sys.path
from test_split_triplets import DRIVE, REPO, _tree

from defeat.checkpoint import make_checkpoint, save_atomic
from defeat.config import validate
from defeat.data.kitti_raw import read_raw_calibration
from defeat.data.robotcar import read_robotcar
from defeat.depth_eval import main
from defeat.model import DeFeatModel
from defeat.predict import DeFeatPredictor

CFG = validate({"data": {"size": [64, 192]}, "model": {"width": 8, "feat_width": 8, "feat_dims": 8,
                                                        "feat_blocks": [1, 1, 1, 1]}})


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ck") / "model.pt"
    save_atomic(make_checkpoint(CFG, 3, DeFeatModel(CFG).state_dict()), path)
    return path


def _hand_metrics(pred: np.ndarray, gt: np.ndarray, box: tuple[int, int, int, int] | None, cap: float) -> dict:
    """Eigen's metrics written out: crop box (top, bottom, left, right) rows/cols, median scaling, clip."""
    keep = np.zeros(gt.shape, bool)
    t, b, l, r = box if box else (0, gt.shape[0], 0, gt.shape[1])
    keep[t:b, l:r] = True
    keep &= (gt > 1e-3) & (gt < cap)
    g, p = gt[keep].astype(np.float64), pred[keep].astype(np.float64)
    p = np.clip(p * np.median(g) / np.median(p), 1e-3, cap)
    worst = np.maximum(g / p, p / g)
    return {"abs_rel": np.mean(np.abs(g - p) / g), "sq_rel": np.mean((g - p) ** 2 / g),
            "rmse": np.sqrt(np.mean((g - p) ** 2)), "rmse_log": np.sqrt(np.mean(np.log(g / p) ** 2)),
            "a1": np.mean(worst < 1.25), "a2": np.mean(worst < 1.5625), "a3": np.mean(worst < 1.953125)}


def _predicted(checkpoint: Path, rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    import cv2

    pred = DeFeatPredictor.from_checkpoint(checkpoint, device="cpu")
    small = cv2.resize(rgb, pred.input_size[::-1], interpolation=cv2.INTER_AREA)
    with torch.inference_mode():
        d = pred.depth_and_features(torch.from_numpy(small).permute(2, 0, 1)[None])[0][0, 0].numpy()
    return cv2.resize(d, hw[::-1], interpolation=cv2.INTER_LINEAR).astype(np.float64)


def _wall(seed: int) -> np.ndarray:
    """A velodyne scan (N, 4) float32: a bumpy wall 6-60 m ahead, half of it inside camera 2's view."""
    rng = np.random.default_rng(seed)
    y, z = np.meshgrid(np.linspace(-12, 12, 120), np.linspace(-1.6, 1.0, 40))
    x = 6.0 + 54.0 * rng.random(y.shape)
    return np.column_stack([x.ravel(), y.ravel(), z.ravel(), np.full(y.size, 0.5)]).astype("<f4")


def _project(points: np.ndarray, P: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Velodyne depth by a loop over the points (monodepth2's MATLAB-style round(u) - 1, nearest wins)."""
    out = np.zeros(hw)
    for x, y, z, _ in points.astype(np.float64):
        if x < 0:
            continue
        u, v, w = P @ np.array([x, y, z, 1.0])
        if w <= 0:
            continue
        c, r = int(np.round(u / w)) - 1, int(np.round(v / w)) - 1
        if 0 <= r < hw[0] and 0 <= c < hw[1] and (out[r, c] == 0 or w < out[r, c]):
            out[r, c] = w
    return out


def test_kitti_eigen_protocol_reproduces_hand_computed_metrics(tmp_path, checkpoint, capsys):
    root = _tree(tmp_path)
    velo = root / "2011_09_26" / DRIVE / "velodyne_points" / "data"
    velo.mkdir(parents=True)
    frames = (1, 3)
    for f in frames:
        _wall(f).tofile(velo / f"{f:010d}.bin")
    split = root / "splits" / "eigen" / "test_files.txt"
    split.parent.mkdir(parents=True)
    split.write_text("".join(f"2011_09_26/{DRIVE} {f} l\n" for f in frames))
    out = tmp_path / "eigen.json"
    assert main(["--protocol", "kitti_eigen", "--checkpoint", str(checkpoint), "--data-root", str(root),
                 "--device", "cpu", "--out", str(out)]) == 0
    got = json.loads(out.read_text())
    P = read_raw_calibration(root / "2011_09_26", 2).P_velo_to_image
    hw = (375, 1242)
    box = (int(0.40810811 * 375), int(0.99189189 * 375), int(0.03594771 * 1242), int(0.96405229 * 1242))
    rgb = np.full((*hw, 3), 0.0, np.float32)
    want = []
    for f in frames:
        rgb[:] = round(20 * f) / 255.0   # the tree's grey frames
        want.append(_hand_metrics(_predicted(checkpoint, rgb, hw), _project(_wall(f), P, hw), box, 80.0))
    assert got["n_images"] == 2 and got["settings"]["crop"] == "garg" and got["settings"]["max_depth"] == 80.0
    for k in want[0]:
        assert got[k] == pytest.approx(np.mean([w[k] for w in want]), rel=1e-5, abs=1e-7), k
    assert "abs_rel" in capsys.readouterr().out


def _robotcar_root(tmp: Path, n: int) -> Path:
    """Data root with both registry runs (same frames), a stationary vehicle and one LMS scan per frame."""
    rc = tmp / "data" / "robotcar"
    rc.mkdir(parents=True)
    night = _make_run(rc, n=n)
    ins = night / "gps" / "ins.csv"
    lines = ins.read_text().splitlines()
    ins.write_text("\n".join([lines[0]] + [ln.replace(ln.split(",")[5], "5735000.0").rsplit(",", 1)[0] + ",0.0"
                                           for ln in lines[1:]]) + "\n")
    (night / "lms_front").mkdir()
    stamps = [T0 + 500_000 * (i + 1) + 12_345 for i in range(n)]
    (night / "lms_front.timestamps").write_text("".join(f"{t} 1\n" for t in stamps))
    rng = np.random.default_rng(0)
    for t in stamps:   # points 0.6-1.5 m below the laser plane's x axis: in view of the stereo camera
        x, y = np.meshgrid(np.linspace(-1.5, -0.6, 40), np.linspace(-1.5, 1.5, 40))
        scan = np.column_stack([x.ravel() * (1 + rng.random(x.size)), y.ravel(), np.full(x.size, 0.7)])
        scan.astype("<f8").tofile(night / "lms_front" / f"{t}.bin")
    shutil.copytree(night, rc / "2015-08-27-10-06-57")
    return tmp / "data"


def test_robotcar_protocol_reproduces_hand_computed_metrics(tmp_path, checkpoint):
    root = _robotcar_root(tmp_path, n=3)
    run = root / "robotcar" / "2014-12-16-18-44-24"
    out = tmp_path / "night.json"
    assert main(["--protocol", "robotcar_night", "--checkpoint", str(checkpoint), "--data-root", str(root),
                 "--sequence", str(run), "--max-depth", "3", "--device", "cpu", "--out", str(out)]) == 0
    got = json.loads(out.read_text())
    seq = read_robotcar(run)
    want = [_hand_metrics(_predicted(checkpoint, seq.image(i), seq.size), seq.depth(i), None, 3.0)
            for i in range(len(seq))]
    assert got["n_images"] == 3 and got["settings"]["crop"] is None and got["settings"]["max_depth"] == 3.0
    assert all((seq.depth(i) > 0).sum() > 50 for i in range(3))
    for k in want[0]:
        assert got[k] == pytest.approx(np.mean([w[k] for w in want]), rel=1e-5, abs=1e-7), k


def test_protocol_errors_name_what_is_missing(tmp_path, checkpoint, capsys):
    root = _tree(tmp_path)   # no splits/eigen/test_files.txt, and its drive has no velodyne scans
    assert main(["--protocol", "kitti_eigen", "--checkpoint", str(checkpoint), "--data-root", str(root)]) != 0
    assert "eigen/test_files.txt" in capsys.readouterr().err
    assert main(["--protocol", "robotcar_day", "--checkpoint", str(checkpoint), "--data-root", str(root),
                 "--sequence", str(root / "2011_09_26" / DRIVE)]) != 0
    assert "no ground-truth depth" in capsys.readouterr().err


def test_robotcar_day_night_config_trains(tmp_path, monkeypatch):
    """configs/train/robotcar_day_night.yaml starts and takes steps on both registry runs (networks shrunk)."""
    from defeat.train import main as train

    root = _robotcar_root(tmp_path, n=5)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "run"
    rc = train(["--config", str(REPO / "configs" / "train" / "robotcar_day_night.yaml"), "--data-root", str(root),
                "--out", str(out), "--device", "cpu", "--set", "data.size=[64, 96]", "--set", "model.width=8",
                "--set", "model.feat_width=8", "--set", "model.feat_dims=8", "--set", "model.feat_blocks=[1, 1, 1, 1]",
                "--set", "loss.max_positives=100", "--set", "train.batch_size=2", "--set", "train.max_steps=2",
                "--set", "train.ckpt_every=1", "--set", "train.amp=false", "--set", "data.warmup_steps=1"])
    assert rc == 0
    run = json.loads((out / "run.json").read_text())
    assert run["triplets"] == 2   # frames 0, 2, 4 of each run (the registry's step 2): one triplet per run
    logged = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logged if "loss" in r][-1] == 2 and all(np.isfinite(r["loss"]) for r in logged if "loss" in r)

"""Training from a monodepth2 split list over KITTI raw, on a miniature tree in the real formats (the real
2011_09_26 calibration and timestamps of ../shared/data, frames written as the KITTI PNGs)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from defeat.config import ConfigError, load_config
from defeat.data.errors import DatasetError
from defeat.data.kitti_raw import read_raw_calibration, read_split
from defeat.data.split_triplets import SplitTriplets

REPO = Path(__file__).resolve().parents[3]
DATA = REPO / ".." / "shared" / "data"
DAY = DATA / "kitti_raw" / "2011_09_26"
DRIVE = "2011_09_26_drive_0001_sync"
N = 5


def _value(frame: int, camera: int) -> int:
    return 20 * frame + (7 if camera == 3 else 0)   # each frame and camera its own grey level


def _tree(tmp: Path) -> Path:
    """KITTI raw root with one drive of N frames for cameras 2 and 3 and a split file under splits/."""
    assert DAY.is_dir(), f"real test data missing: {DAY} (see ../shared/data/README.md)"
    day = tmp / "raw" / "2011_09_26"
    day.mkdir(parents=True)
    for f in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        shutil.copy(DAY / f, day / f)
    for cam in (2, 3):
        folder = day / DRIVE / f"image_{cam:02d}"
        (folder / "data").mkdir(parents=True)
        shutil.copy(DAY / DRIVE / f"image_{cam:02d}" / "timestamps.txt", folder / "timestamps.txt")
        for i in range(N):
            cv2.imwrite(str(folder / "data" / f"{i:010d}.png"), np.full((375, 1242, 3), _value(i, cam), np.uint8))
    split = tmp / "raw" / "splits" / "mini" / "train_files.txt"
    split.parent.mkdir(parents=True)
    # frames 0 and 4 lack a neighbour (left out, as monodepth2's lists never hold them)
    split.write_text("\n".join(f"2011_09_26/{DRIVE} {f} {s}" for f, s in
                               [(1, "l"), (2, "l"), (3, "r"), (0, "l"), (4, "r"), (3, "l")]) + "\n")
    return tmp / "raw"


def test_split_targets_and_their_neighbours(tmp_path):
    root = _tree(tmp_path)
    trip = SplitTriplets(read_split(root / "splits" / "mini" / "train_files.txt"), root, (64, 192))
    assert len(trip) == 4 and trip.skipped == 2
    b = trip.batch(list(range(len(trip))))
    assert b["images"].shape == (4, 3, 3, 64, 192)
    got = sorted(tuple(int(round(float(x) * 255)) for x in b["images"][k].mean(dim=(1, 2, 3))) for k in range(4))
    want = sorted(tuple(_value(f + d, cam) for d in (-1, 0, 1)) for f, cam in [(1, 2), (2, 2), (3, 3), (3, 2)])
    assert got == want
    # intrinsics of each camera, resized by the pixel-edge convention (written out here, not from the package)
    for k, (s, _) in enumerate(trip.index):
        cam = trip.sequences[s].meta["camera"]
        K = read_raw_calibration(root / "2011_09_26", cam).K
        sx, sy = 192 / 1242, 64 / 375
        want_K = np.array([[K[0, 0] * sx, 0, (K[0, 2] + 0.5) * sx - 0.5], [0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5],
                           [0, 0, 1]])
        np.testing.assert_allclose(b["K"][k].double().numpy(), want_K, rtol=1e-6)
    flipped = trip.batch([0], torch.tensor([True]))
    np.testing.assert_array_equal(flipped["images"][0].numpy(), b["images"][0].flip(-1).numpy())
    assert float(flipped["K"][0, 0, 2]) == pytest.approx(191 - float(b["K"][0, 0, 2]))


def test_split_errors_name_the_path(tmp_path):
    root = _tree(tmp_path)
    lonely = tmp_path / "lonely.txt"
    lonely.write_text(f"2011_09_26/{DRIVE} 0 l\n")
    with pytest.raises(DatasetError, match="none of the split's 1 targets"):
        SplitTriplets(read_split(lonely), root, (64, 192))
    missing = tmp_path / "missing.txt"
    missing.write_text("2011_09_26/2011_09_26_drive_0099_sync 3 l\n")
    with pytest.raises(DatasetError, match="drive_0099"):
        SplitTriplets(read_split(missing), root, (64, 192))
    with pytest.raises(ConfigError, match="data.sequences: \\[\\]"):
        load_config(REPO / "configs" / "train" / "kitti_eigen_zhou.yaml", ["data.sequences=[kitti_07]"])


def test_eigen_zhou_config_trains_on_a_split(tmp_path, monkeypatch):
    """configs/train/kitti_eigen_zhou.yaml starts and takes steps (networks shrunk to fit a test); the split's
    relative path is found under the data root."""
    from defeat.train import main

    root = _tree(tmp_path)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "run"
    rc = main(["--config", str(REPO / "configs" / "train" / "kitti_eigen_zhou.yaml"), "--data-root", str(root),
               "--out", str(out), "--device", "cpu",
               "--set", "data.split=splits/mini/train_files.txt", "--set", "data.size=[64, 192]",
               "--set", "model.width=8", "--set", "model.feat_width=8", "--set", "model.feat_dims=8",
               "--set", "model.feat_blocks=[1, 1, 1, 1]", "--set", "loss.max_positives=100",
               "--set", "train.batch_size=2", "--set", "train.max_steps=2", "--set", "train.ckpt_every=1"])
    assert rc == 0
    logged = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logged if "loss" in r][-1] == 2 and all(np.isfinite(r["loss"]) for r in logged if "loss" in r)
    assert (out / "checkpoints" / "last.pt").is_file()

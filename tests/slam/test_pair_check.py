"""slam.pair_check: the mechanics on the real RobotCar pairs with the shipped model, the counts on
a pair whose answer is known, MAGSAC as the cv2.USAC_MAGSAC flag runs it, and the errors."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from slam.pair_check import fundamental_inliers, main

DEMO = Path(__file__).resolve().parents[2] / "defeat" / "assets" / "demo.pt"


def test_shipped_model_on_the_real_pairs(data_root, tmp_path, capsys):
    """Mechanics only: the shipped FeatNet is not yet good enough for its counts to mean anything."""
    out = tmp_path / "pairs.json"
    assert main(["--checkpoint", str(DEMO), "--pairs-dir", str(data_root / "day_night_pairs"), "--out", str(out)]) == 0
    rec = json.loads(out.read_text())
    assert rec["frontend"] == "defeat" and rec["checkpoint"] == str(DEMO) and rec["image_size"] == [512, 512]
    assert [p["pair"] for p in rec["pairs"]] == [0, 1]
    for p in rec["pairs"]:
        assert all(isinstance(n, int) and n > 0 for n in p["keypoints"].values())
        for side in ("same_place", "other_place"):
            m, k = p[side]["matches"], p[side]["inliers"]
            assert isinstance(m, int) and isinstance(k, int) and 0 <= k <= m
        assert p["inlier_ratio"] == pytest.approx(p["same_place"]["inliers"] / max(p["other_place"]["inliers"], 1))
    assert capsys.readouterr().out.count("same place") == 2


def test_counts_separate_a_known_same_place(data_root, tmp_path):
    """A 'night' image that is the day image shifted 9 px is the same place beyond doubt: SIFT must find
    it consistent and the other place not."""
    src = data_root / "day_night_pairs"
    pairs = tmp_path / "pairs"
    pairs.mkdir()
    anchor = cv2.imread(str(src / "anchor_0.png"))
    cv2.imwrite(str(pairs / "anchor_0.png"), anchor)
    cv2.imwrite(str(pairs / "positive_0.png"), np.ascontiguousarray(anchor[:, 9:]))
    shutil.copy(src / "negative_0.png", pairs / "negative_0.png")
    out = tmp_path / "sift.json"
    assert main(["--pairs-dir", str(pairs), "--frontend", "sift", "--out", str(out)]) == 0
    p = json.loads(out.read_text())["pairs"][0]
    assert p["same_place"]["inliers"] > 0.8 * p["same_place"]["matches"] > 100
    assert p["other_place"]["inliers"] < 0.2 * p["other_place"]["matches"]
    assert p["inlier_ratio"] > 5


def test_magsac_seed_zero_is_the_usac_magsac_flag():
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-5, 5, (300, 2)), rng.uniform(8, 30, 300)]
    K = np.array([[400.0, 0, 256], [0, 400.0, 256], [0, 0, 1]])
    a = (X @ K.T)[:, :2] / X[:, 2:]
    Xb = X - [1.0, 0.0, 0.5]
    b = (Xb @ K.T)[:, :2] / Xb[:, 2:] + rng.normal(scale=0.3, size=(300, 2))
    b[200:] = rng.uniform(0, 512, (100, 2))  # a third outliers
    _, mask = cv2.findFundamentalMat(a, b, cv2.USAC_MAGSAC, 1.0, 0.999, 10000)
    n = fundamental_inliers(a, b, 1.0, seed=0)
    assert n == int(mask.sum()) and 170 < n <= 220
    assert fundamental_inliers(a[:7], b[:7], 1.0) == 0


def test_errors_name_the_path(data_root, tmp_path, capsys):
    assert main(["--pairs-dir", str(tmp_path / "none"), "--frontend", "orb"]) == 2
    assert str(tmp_path / "none") in capsys.readouterr().err
    (tmp_path / "p").mkdir()
    shutil.copy(data_root / "day_night_pairs" / "anchor_0.png", tmp_path / "p" / "anchor_0.png")
    assert main(["--pairs-dir", str(tmp_path / "p"), "--frontend", "orb"]) == 2
    assert "positive_0.png" in capsys.readouterr().err
    missing = tmp_path / "none.pt"
    assert main(["--checkpoint", str(missing), "--pairs-dir", str(data_root / "day_night_pairs")]) == 2
    assert str(missing) in capsys.readouterr().err


def test_a_real_image_descriptor_tells_the_real_places_apart(data_root, tmp_path, xfeat_installed):
    """XFeat (trained on real photographs) finds the same place by night about three times as consistent as
    another place on both real pairs: the check can tell places apart when the descriptor can."""
    out = tmp_path / "xfeat.json"
    assert main(["--pairs-dir", str(data_root / "day_night_pairs"), "--frontend", "xfeat", "--out", str(out)]) == 0
    rec = json.loads(out.read_text())
    assert rec["frontend"] == "xfeat" and rec["checkpoint"] is None
    for p in rec["pairs"]:
        assert p["same_place"]["inliers"] > 2 * p["other_place"]["inliers"] > 0

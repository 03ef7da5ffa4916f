"""Depth metrics against the formulas, computed here pixel by pixel on hand-made arrays."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from eval.depth import (CROPS, compute_depth_metrics, crop_mask, evaluate_depth, evaluate_depth_folders,
                        read_depth)
from eval.errors import EvalInputError

REPO = Path(__file__).resolve().parents[2]


def _by_hand(pred, gt, lo, hi, median, box=None):
    pairs = []
    for r in range(gt.shape[0]):
        for c in range(gt.shape[1]):
            if box is not None and not (box[0] <= r < box[1] and box[2] <= c < box[3]):
                continue
            if lo < gt[r, c] < hi:
                pairs.append((float(pred[r, c]), float(gt[r, c])))
    p = [a for a, _ in pairs]
    g = [b for _, b in pairs]
    s = float(np.median(g) / np.median(p)) if median else 1.0
    p = [min(max(x * s, lo), hi) for x in p]
    n = len(p)
    abs_rel = sum(abs(a - b) / b for a, b in zip(p, g)) / n
    sq_rel = sum((a - b) ** 2 / b for a, b in zip(p, g)) / n
    rmse = math.sqrt(sum((a - b) ** 2 for a, b in zip(p, g)) / n)
    rmse_log = math.sqrt(sum((math.log(a) - math.log(b)) ** 2 for a, b in zip(p, g)) / n)
    acc = [sum(max(a / b, b / a) < 1.25 ** k for a, b in zip(p, g)) / n for k in (1, 2, 3)]
    return dict(abs_rel=abs_rel, sq_rel=sq_rel, rmse=rmse, rmse_log=rmse_log, a1=acc[0], a2=acc[1], a3=acc[2],
                scale=s, n_pixels=n)


def _arrays(seed=0, shape=(37, 122)):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(1.0, 90.0, shape)
    gt[rng.random(shape) < 0.3] = 0.0  # no LiDAR return
    pred = 0.3 * gt * np.exp(rng.normal(scale=0.25, size=shape)) + rng.uniform(0, 0.2, shape)
    pred[0, :5] = 500.0  # beyond the cap
    return pred, gt


@pytest.mark.parametrize("median", [True, False])
@pytest.mark.parametrize("crop", [None, "garg", "eigen"])
def test_matches_formulas(median, crop):
    pred, gt = _arrays()
    h, w = gt.shape
    box = None
    if crop:
        t, b, l, r = CROPS[crop]
        box = (int(t * h), int(b * h), int(l * w), int(r * w))
    want = _by_hand(pred, gt, 1e-3, 80.0, median, box)
    got = compute_depth_metrics(pred, gt, median_scaling=median, crop=crop)
    assert got.keys() == want.keys()
    for k in want:
        assert got[k] == pytest.approx(want[k], rel=1e-12), k


def test_hand_computed_tiny_case():
    gt = np.array([[2.0, 4.0], [10.0, 0.0]])
    pred = np.array([[1.0, 5.0], [10.0, 7.0]])
    m = compute_depth_metrics(pred, gt, median_scaling=False, crop=None)
    assert m["abs_rel"] == pytest.approx((0.5 + 0.25 + 0.0) / 3)
    assert m["sq_rel"] == pytest.approx((1 / 2 + 1 / 4 + 0) / 3)
    assert m["rmse"] == pytest.approx(math.sqrt(2 / 3))
    # ratios 2, 1.25, 1: the 1.25 threshold is strict; 2 > 1.25^3 = 1.953
    assert m["a1"] == pytest.approx(1 / 3) and m["a2"] == pytest.approx(2 / 3) and m["a3"] == pytest.approx(2 / 3)
    assert m["n_pixels"] == 3


def test_median_scaling_removes_a_global_scale():
    _, gt = _arrays(1)
    m = compute_depth_metrics(gt * 0.01 + 0.0, gt, median_scaling=True, crop="garg")
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-12) and m["a1"] == 1.0
    assert m["scale"] == pytest.approx(100.0)


def test_crop_boxes_are_the_published_fractions():
    mask = crop_mask((375, 1242), "garg")
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == (153, 371, 44, 1197)


def test_prediction_is_resized_to_ground_truth():
    _, gt = _arrays(2, shape=(40, 120))
    pred = np.full((20, 60), 7.0)
    m = compute_depth_metrics(pred, gt, median_scaling=False, crop=None)
    assert m["n_pixels"] == int(((gt > 1e-3) & (gt < 80)).sum())


def test_aggregate_is_mean_over_images():
    pairs = [_arrays(s) for s in range(3)]
    agg = evaluate_depth([p for p, _ in pairs], [g for _, g in pairs], crop=None)
    per = [compute_depth_metrics(p, g, crop=None) for p, g in pairs]
    assert agg["rmse"] == pytest.approx(np.mean([m["rmse"] for m in per]))
    assert agg["n_images"] == 3


def test_folders_npy_and_png_and_cli(tmp_path):
    (tmp_path / "pred").mkdir()
    (tmp_path / "gt").mkdir()
    pairs = [_arrays(s, shape=(30, 50)) for s in range(2)]
    for i, (p, g) in enumerate(pairs):
        np.save(tmp_path / "pred" / f"{i:06d}.npy", p)
        g16 = np.round(g * 256).astype(np.uint16)
        cv2.imwrite(str(tmp_path / "gt" / f"{i:06d}.png"), g16)
    back = read_depth(tmp_path / "gt" / "000000.png")
    np.testing.assert_allclose(back, pairs[0][1], atol=0.5 / 256)
    want = evaluate_depth([p for p, _ in pairs], [read_depth(tmp_path / "gt" / f"{i:06d}.png") for i in range(2)])
    got = evaluate_depth_folders(tmp_path / "pred", tmp_path / "gt")
    assert got["abs_rel"] == pytest.approx(want["abs_rel"], rel=1e-12)
    out = subprocess.run([sys.executable, "-m", "eval.depth", "--pred", str(tmp_path / "pred"), "--gt",
                          str(tmp_path / "gt"), "--json"], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["a1"] == pytest.approx(want["a1"])


def test_bad_depth_input(tmp_path):
    (tmp_path / "pred").mkdir()
    (tmp_path / "gt").mkdir()
    cv2.imwrite(str(tmp_path / "gt" / "a.png"), np.zeros((4, 4, 3), np.uint8))
    np.save(tmp_path / "pred" / "b.npy", np.ones((4, 4)))
    with pytest.raises(EvalInputError, match="no prediction for 1 ground-truth maps"):
        evaluate_depth_folders(tmp_path / "pred", tmp_path / "gt")
    with pytest.raises(EvalInputError, match="expected single-channel 16-bit"):
        read_depth(tmp_path / "gt" / "a.png")
    with pytest.raises(ValueError, match="no valid ground-truth pixels"):
        compute_depth_metrics(np.ones((4, 4)), np.zeros((4, 4)))


@pytest.mark.parametrize("protocol,box_crop,hi", [("kitti_eigen", "garg", 80.0), ("robotcar_night", None, 40.0)])
def test_protocols_reproduce_hand_computed_metrics(tmp_path, protocol, box_crop, hi):
    """--protocol sets the crop and the cap (explicit flags still win); the figures are the formulas by hand."""
    pairs = [_arrays(s, shape=(40, 130)) for s in range(2)]
    for d in ("pred", "gt"):
        (tmp_path / d).mkdir()
    for i, (p, g) in enumerate(pairs):
        np.save(tmp_path / "pred" / f"{i:06d}.npy", p)
        np.save(tmp_path / "gt" / f"{i:06d}.npy", g)
    h, w = pairs[0][1].shape
    box = None
    if box_crop:
        t, b, l, r = CROPS[box_crop]
        box = (int(t * h), int(b * h), int(l * w), int(r * w))
    want = [_by_hand(p, g, 1e-3, hi, True, box) for p, g in pairs]
    out = subprocess.run([sys.executable, "-m", "eval.depth", "--pred", str(tmp_path / "pred"), "--gt",
                          str(tmp_path / "gt"), "--protocol", protocol, "--json"], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1"):
        assert got[k] == pytest.approx(np.mean([x[k] for x in want]), rel=1e-9), k
    assert got["settings"]["max_depth"] == hi and got["settings"]["crop"] == box_crop
    from eval.depth import settings

    assert settings(protocol, max_depth=60.0)["max_depth"] == 60.0 and settings(protocol, crop="none")["crop"] is None

"""Bad input to ``python -m eval.depth``: refused naming the file, never a traceback or a silent score."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from reliability_helpers import call, refused
from eval.depth import main

H, W = 24, 32


def _folders(tmp_path: Path, n: int = 2) -> tuple[Path, Path]:
    pred, gt = tmp_path / "pred", tmp_path / "gt"
    pred.mkdir()
    gt.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        d = rng.uniform(2, 40, (H, W))
        cv2.imwrite(str(gt / f"{i:06d}.png"), np.round(d * 256).astype(np.uint16))
        np.save(pred / f"{i:06d}.npy", (d * 1.1).astype(np.float32))
    return pred, gt


def _run(pred: Path, gt: Path, capsys, *extra: str):
    return call(main, ["--pred", pred, "--gt", gt, "--crop", "none", *extra], capsys)


def test_good_folders_score(tmp_path, capsys):
    res = _run(*_folders(tmp_path), capsys, "--json")
    assert res.rc == 0 and '"abs_rel"' in res.out


@pytest.mark.parametrize("content,words", [
    (b"", "not a readable .npy"),                                   # empty file
    (b"\x93NUMPY\x01\x00v\x00{'descr': '<f4', 'fortran_order': False, 'shape': (24, 32), }", "not a readable"),
    (b"not numpy at all", "not a readable"),
])
def test_corrupt_npy_prediction(content, words, tmp_path, capsys):
    pred, gt = _folders(tmp_path)
    (pred / "000001.npy").write_bytes(content)
    refused(_run(pred, gt, capsys), "000001.npy", words)


def test_truncated_npy_prediction(tmp_path, capsys):
    pred, gt = _folders(tmp_path)
    raw = (pred / "000001.npy").read_bytes()
    (pred / "000001.npy").write_bytes(raw[: len(raw) // 2])
    refused(_run(pred, gt, capsys), "000001.npy", "not a readable")


def test_pickled_npy_is_not_loaded(tmp_path, capsys):
    pred, gt = _folders(tmp_path)
    np.save(pred / "000001.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    refused(_run(pred, gt, capsys), "000001.npy", "pickle")


@pytest.mark.parametrize("value,words", [(np.nan, "non-finite"), (np.inf, "non-finite"), (0.0, "median")])
def test_prediction_values_that_cannot_be_scored(value, words, tmp_path, capsys):
    pred, gt = _folders(tmp_path)
    d = np.load(pred / "000000.npy")
    d[:] = value if value == 0.0 else d
    if value != 0.0:
        d[5, 5] = value
    np.save(pred / "000000.npy", d)
    refused(_run(pred, gt, capsys), "000000.npy", words)


def test_prediction_of_wrong_shape(tmp_path, capsys):
    pred, gt = _folders(tmp_path)
    np.save(pred / "000000.npy", np.ones((2, 3, H, W), np.float32))
    refused(_run(pred, gt, capsys), "shape")


def test_ground_truth_8bit_and_corrupt_png(tmp_path, capsys):
    pred, gt = _folders(tmp_path)
    cv2.imwrite(str(gt / "000000.png"), np.full((H, W), 10, np.uint8))
    refused(_run(pred, gt, capsys), "000000.png", "16-bit")
    (gt / "000000.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    refused(_run(pred, gt, capsys), "000000.png", "cannot read")


def test_ground_truth_without_valid_pixels(tmp_path, capsys):
    pred, gt = _folders(tmp_path)
    cv2.imwrite(str(gt / "000000.png"), np.zeros((H, W), np.uint16))
    refused(_run(pred, gt, capsys), "no valid ground-truth pixels")


def test_missing_and_empty_folders_and_missing_prediction(tmp_path, capsys):
    pred, gt = _folders(tmp_path)
    refused(_run(tmp_path / "none", gt, capsys), "not found")
    (tmp_path / "empty").mkdir()
    refused(_run(tmp_path / "empty", gt, capsys), "no .npy or .png")
    (pred / "000001.npy").unlink()
    refused(_run(pred, gt, capsys), "no prediction", "000001")


def test_same_frame_as_npy_and_png(tmp_path, capsys):
    pred, gt = _folders(tmp_path)
    cv2.imwrite(str(pred / "000000.png"), np.ones((H, W), np.uint16))
    refused(_run(pred, gt, capsys), "both .npy and .png")


@pytest.mark.parametrize("argv,words", [
    (["--png-scale", "0"], "--png-scale"), (["--png-scale", "-256"], "--png-scale"),
    (["--png-scale", "nan"], "finite"), (["--pred-png-scale", "0"], "--pred-png-scale"),
    (["--min-depth", "-1"], "--min-depth"), (["--max-depth", "0"], "--max-depth"),
    (["--min-depth", "50", "--max-depth", "10"], "greater than"), (["--max-depth", "inf"], "finite"),
    (["--crop", "kitti"], "--crop"),
])
def test_bad_option_values(argv, words, tmp_path, capsys):
    refused(_run(*_folders(tmp_path), capsys, *argv), words)

"""Bad input to ``python -m defeat.predict``: refused before the networks run; only its own outputs replaced."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from reliability_helpers import UNWRITABLE, call, refused, snapshot
from defeat.predict import DeFeatPredictor, main


@pytest.fixture
def images(tmp_path: Path) -> Path:
    d = tmp_path / "images"
    d.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(d / f"{i:06d}.png"), rng.integers(0, 255, (48, 160, 3), dtype=np.uint8))
    return d


def _argv(ck: Path, images: Path, out: Path, *extra) -> list:
    return ["--checkpoint", ck, "--images", images, "--out", out, "--device", "cpu", *extra]


@pytest.mark.parametrize("batch", ["-2", "0", "two", "1.5"])
def test_batch_that_is_not_a_positive_count(batch, tiny_checkpoint, images, tmp_path, capsys):
    out = tmp_path / "out"
    refused(call(main, _argv(tiny_checkpoint, images, out, "--batch", batch), capsys), "--batch")
    assert not out.exists()  # no folders claimed or made


def test_out_holding_a_users_file_is_refused_and_kept(tiny_checkpoint, images, user_folder, capsys):
    before = snapshot(user_folder)
    refused(call(main, _argv(tiny_checkpoint, images, user_folder), capsys), "notes.txt", "not an earlier")
    assert snapshot(user_folder) == before


def test_out_is_the_images_folder(tiny_checkpoint, images, capsys):
    before = snapshot(images)
    refused(call(main, _argv(tiny_checkpoint, images, images), capsys), "000000.png")
    assert snapshot(images) == before


def test_out_that_is_a_file_or_unwritable(tiny_checkpoint, images, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("keep")
    refused(call(main, _argv(tiny_checkpoint, images, f), capsys), "is a file")
    assert f.read_text() == "keep"
    refused(call(main, _argv(tiny_checkpoint, images, UNWRITABLE), capsys), "cannot write")


def test_earlier_output_is_replaced_whole(tiny_checkpoint, images, tmp_path, capsys):
    out = tmp_path / "out"
    assert call(main, _argv(tiny_checkpoint, images, out, "--save-features"), capsys).rc == 0
    assert len(list((out / "features_npy").iterdir())) == 3
    (images / "000002.png").unlink()
    res = call(main, _argv(tiny_checkpoint, images, out), capsys)
    assert res.rc == 0 and "for 2 images" in res.out
    assert sorted(p.name for p in (out / "depth16").iterdir()) == ["000000.png", "000001.png"]
    assert not (out / "features_npy").exists()  # the stale maps of the earlier run went with it
    assert json.loads((out / "predict.json").read_text())["images"] == 2


def test_corrupt_image_leaves_nothing_half_written(tiny_checkpoint, images, tmp_path, capsys):
    (images / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    out = tmp_path / "out"
    refused(call(main, _argv(tiny_checkpoint, images, out), capsys), "000001.png", "failed to decode")
    assert not out.exists() and not list(tmp_path.glob(".out.*"))


@pytest.mark.parametrize("which,words", [("nan", "nan or infinite"), ("truncated", "not a loadable"),
                                         ("missing", "not found")])
def test_checkpoint_that_cannot_be_used(which, words, nan_checkpoint, truncated_checkpoint, images, tmp_path, capsys):
    ck = {"nan": nan_checkpoint, "truncated": truncated_checkpoint, "missing": tmp_path / "none.pt"}[which]
    refused(call(main, _argv(ck, images, tmp_path / "out"), capsys), words)
    assert not (tmp_path / "out").exists()


def test_images_folder_missing_empty_or_a_file(tiny_checkpoint, tmp_path, capsys):
    refused(call(main, _argv(tiny_checkpoint, tmp_path / "none", tmp_path / "o"), capsys), "not found")
    (tmp_path / "empty").mkdir()
    refused(call(main, _argv(tiny_checkpoint, tmp_path / "empty", tmp_path / "o"), capsys), "no images")
    (tmp_path / "f.png").write_text("x")
    refused(call(main, _argv(tiny_checkpoint, tmp_path / "f.png", tmp_path / "o"), capsys), "is a file")


def test_cuda_asked_for_where_there_is_none(tiny_checkpoint, images, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # a machine without CUDA
    argv = ["--checkpoint", tiny_checkpoint, "--images", images, "--out", tmp_path / "o", "--device", "cuda"]
    refused(call(main, argv, capsys), "no cuda device")


def test_non_finite_network_output_is_refused(tiny_checkpoint):
    pred = DeFeatPredictor.from_checkpoint(tiny_checkpoint, device="cpu")
    with torch.no_grad():
        next(pred.model.nets["feat"].parameters()).fill_(float("inf"))  # damaged after loading
    with pytest.raises(ValueError, match="NaN or infinite"):
        pred.depth_and_features(torch.rand(1, 3, 64, 192))
    x = torch.rand(1, 3, 64, 192)
    with torch.no_grad():
        next(pred.model.nets["pose"].parameters()).fill_(float("nan"))
    with pytest.raises(ValueError, match="relative pose"):
        pred.relative_pose(x, x)


def test_two_images_of_one_name(tiny_checkpoint, images, tmp_path, capsys):
    cv2.imwrite(str(images / "000001.jpg"), np.zeros((48, 160, 3), np.uint8))  # outputs would collide
    refused(call(main, _argv(tiny_checkpoint, images, tmp_path / "out"), capsys), "two suffixes", "000001")

"""Bad input to ``python -m defeat.data {check,list}``: every frame decoded, each broken one reported."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from reliability_helpers import DATA, call, refused
from defeat.data.check import main
from defeat.data.synthetic.storage import generate


@pytest.fixture(scope="module")
def render(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("seq") / "town", 6, "day", seed=1, size=(32, 96))


def _broken(tmp_path: Path, render: Path, how: str, frame: int = 3) -> Path:
    import shutil

    seq = tmp_path / "seq"
    shutil.copytree(render, seq)
    f = seq / "image_2" / f"{frame:06d}.png"
    if how == "truncated":
        f.write_bytes(f.read_bytes()[:60])
    elif how == "empty":
        f.write_bytes(b"")
    elif how == "resized":
        cv2.imwrite(str(f), np.zeros((16, 48, 3), np.uint8))
    elif how == "not_an_image":
        f.write_text("hello")
    return seq


@pytest.mark.parametrize("how,words", [("truncated", "failed to decode"), ("empty", "failed to decode"),
                                       ("resized", "48x16, expected 96x32"), ("not_an_image", "failed to decode")])
def test_frame_in_the_middle_is_reported(how, words, tmp_path, render, capsys):
    seq = _broken(tmp_path, render, how)
    res = call(main, ["check", "--sequence", seq], capsys)
    refused(res, "broken", "1 of 6 frames", "frame 3", "000003.png", words, rc=1)
    rep = json.loads(call(main, ["check", "--sequence", seq, "--json"], capsys).out)
    assert rep["ok"] is False and [b["frame"] for b in rep["bad_frames"]] == [3]


def test_every_bad_frame_is_listed(tmp_path, render, capsys):
    seq = _broken(tmp_path, render, "empty", frame=1)
    (seq / "image_2" / "000004.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    rep = json.loads(call(main, ["check", "--sequence", seq, "--json"], capsys).out)
    assert [b["frame"] for b in rep["bad_frames"]] == [1, 4] and "2 of 6" in rep["problem"]


def test_intact_sequence_is_ok_and_no_decode_skips(tmp_path, render, capsys):
    assert call(main, ["check", "--sequence", render], capsys).rc == 0
    seq = _broken(tmp_path, render, "truncated")
    assert call(main, ["check", "--sequence", seq, "--no-decode"], capsys).rc == 0  # asked not to decode


def test_missing_frame_file_and_metadata(tmp_path, render, capsys):
    seq = _broken(tmp_path, render, "none")
    (seq / "image_2" / "000002.png").unlink()
    refused(call(main, ["check", "--sequence", seq], capsys), "000002.png", "missing", rc=1)
    (seq / "meta.json").write_text("{ truncated")
    refused(call(main, ["check", "--sequence", seq], capsys), "meta.json", rc=1)


def test_unknown_name_missing_root_and_file_as_sequence(tmp_path, capsys):
    refused(call(main, ["check", "--sequence", "no_such_sequence"], capsys), "no_such_sequence", rc=1)
    refused(call(main, ["check", "--sequence", "kitti_07", "--data-root", tmp_path / "nowhere"], capsys),
            "nowhere", rc=1)
    (tmp_path / "f.txt").write_text("x")
    refused(call(main, ["check", "--sequence", tmp_path / "f.txt"], capsys), "f.txt", rc=1)


def test_real_kitti_sequence_decodes_every_frame(capsys):
    res = call(main, ["check", "--sequence", "kitti_07", "--data-root", DATA, "--json"], capsys)
    assert res.rc == 0 and json.loads(res.out)["frames"] == 160


@pytest.mark.parametrize("argv", [[], ["check"], ["frobnicate"], ["list", "--bogus"]])
def test_usage_errors(argv, capsys):
    assert call(main, argv, capsys).rc == 2

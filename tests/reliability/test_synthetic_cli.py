"""Bad input to ``python -m defeat.data.synthetic``: refused before rendering; it replaces only its own renders."""
from __future__ import annotations

import json

import pytest

from reliability_helpers import UNWRITABLE, call, refused, snapshot
from defeat.data.synthetic.__main__ import main
from defeat.data.synthetic.storage import generate

TINY = ["--frames", "2", "--size", "32x96", "--seed", "1"]


def test_folder_holding_a_users_files_is_refused_and_kept(user_folder, capsys):
    (user_folder / "sub").mkdir()
    (user_folder / "sub" / "photo.png").write_bytes(b"not mine to delete")
    before = snapshot(user_folder)
    refused(call(main, ["--out", user_folder, *TINY], capsys), "notes.txt", "not an earlier", "choose")
    assert snapshot(user_folder) == before
    assert not list(user_folder.parent.glob(f".{user_folder.name}.*"))  # no staging folder left behind


def test_plain_file_is_refused_and_kept(tmp_path, capsys):
    f = tmp_path / "a_file"
    f.write_text("precious")
    refused(call(main, ["--out", f, *TINY], capsys), "is a file")
    assert f.read_text() == "precious"


def test_earlier_render_holding_a_users_file_is_refused(tmp_path, capsys):
    out = generate(tmp_path / "r", 2, "day", seed=1, size=(32, 96))
    (out / "my_labels.json").write_text("{}")
    before = snapshot(out)
    refused(call(main, ["--out", out, *TINY], capsys), "my_labels.json")
    assert snapshot(out) == before


def test_foreign_meta_json_is_not_a_render(user_folder, capsys):
    (user_folder / "meta.json").write_text(json.dumps({"generator": "my_tool"}))
    before = snapshot(user_folder)
    refused(call(main, ["--out", user_folder, *TINY], capsys), "meta.json")
    assert snapshot(user_folder) == before


def test_earlier_render_and_empty_folder_are_replaced(tmp_path, capsys):
    out = generate(tmp_path / "r", 2, "day", seed=1, size=(32, 96))
    assert call(main, ["--out", out, "--frames", "3", "--size", "32x96", "--seed", "1"], capsys).rc == 0
    assert json.loads((out / "meta.json").read_text())["frames"] == 3
    (tmp_path / "empty").mkdir()
    assert call(main, ["--out", tmp_path / "empty", *TINY], capsys).rc == 0
    assert (tmp_path / "empty" / "image_2" / "000001.png").is_file()


def test_unwritable_place_is_refused_before_rendering(capsys):
    refused(call(main, ["--out", UNWRITABLE, *TINY], capsys), "cannot write")


def test_parent_that_is_a_file(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    refused(call(main, ["--out", tmp_path / "f" / "render", *TINY], capsys), "is a file")
    assert (tmp_path / "f").read_text() == "x"


@pytest.mark.parametrize("argv,words", [
    (["--frames", "0"], "--frames"), (["--frames", "-3"], "--frames"), (["--frames", "two"], "--frames"),
    (["--size", "0x0"], "--size"), (["--size", "-8x16"], "--size"), (["--size", "abc"], "192x640"),
    (["--size", "4x4"], "size >= (8, 8)"), (["--seed", "-1"], "--seed"), (["--condition", "dusk"], "--condition"),
    (["--motion-blur", "2"], "motion_blur"), (["--motion-blur", "nan"], "finite"),
    (["--start-offset-m", "inf"], "finite"), (["--lateral-offset-m", "nan"], "finite"),
])
def test_bad_option_values(argv, words, tmp_path, capsys):
    out = tmp_path / "render"
    argv = ["--out", out, "--frames", "2", "--size", "32x96"] + argv  # later values win
    refused(call(main, argv, capsys), words)
    assert not out.exists()

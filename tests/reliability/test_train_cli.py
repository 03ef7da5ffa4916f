"""Bad input to ``python -m defeat.train``: refused before any work; a damaged last.pt falls back."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from reliability_helpers import UNWRITABLE, call, refused, snapshot
from defeat.checkpoint import make_checkpoint, save_atomic
from defeat.config import load_config
from defeat.train import Trainer, main

TINY = ["data.sequences=[kitti_07]", "data.size=[64,192]", "data.max_frames=6", "model.width=16",
        "model.feat_width=8", "model.feat_dims=8", "model.feat_blocks=[1,1,1,1]", "train.batch_size=1",
        "train.ckpt_every=2", "loss.max_positives=200"]


def _args(out, data_root, *extra: str, steps: int | None = 2) -> list:
    sets = sum((["--set", s] for s in TINY + list(extra)), [])
    return (["--config", "configs/train/kitti07.yaml", "--out", out, "--data-root", data_root, "--device", "cpu"]
            + ([] if steps is None else ["--max-steps", str(steps)]) + sets)


def _run_folder(out: Path, step: int = 2) -> Path:
    """A run folder with resumable checkpoints at ``step`` (made without training: fast)."""
    cfg = load_config("configs/train/kitti07.yaml", TINY)
    t = Trainer(cfg, out, torch.device("cpu"), None)
    t.step = step
    t.save()
    (out / "metrics.jsonl").write_text("".join(json.dumps({"step": s, "loss": 1.0}) + "\n" for s in range(1, step + 1)))
    return out


@pytest.mark.parametrize("steps", ["-1", "0", "ten", "2.5"])
def test_max_steps_that_is_not_a_positive_count(steps, tmp_path, data_root, capsys):
    out = tmp_path / "run"
    argv = _args(out, data_root, steps=None) + ["--max-steps", steps]
    refused(call(main, argv, capsys), "--max-steps")
    assert not out.exists()  # no last.pt named, none written


@pytest.mark.parametrize("override,key", [
    ("train.batch_size=0", "train.batch_size"), ("train.lr=-1e-4", "train.lr"), ("train.lr=.nan", "train.lr"),
    ("train.ckpt_every=0", "train.ckpt_every"), ("train.log_every=0", "train.log_every"),
    ("train.keep_checkpoints=-1", "train.keep_checkpoints"), ("train.max_bad_steps=0", "train.max_bad_steps"),
    ("train.grad_clip=-1.0", "train.grad_clip"), ("data.frame_gap=0", "data.frame_gap"), ("data.stride=0", "data.stride"),
    ("data.max_frames=0", "data.max_frames"), ("data.max_frames=-3", "data.max_frames"),
    ("data.size=[0,0]", "data.size"), ("data.color_jitter=-0.5", "data.color_jitter"), ("seed=-1", "seed"),
    ("train.init_from=/no/such/ck.pt", "train.init_from"), ("train.lrr=1", "train.lrr"),
    ("train.batch_size=two", "train.batch_size"),
])
def test_config_value_out_of_range(override, key, tmp_path, data_root, capsys):
    out = tmp_path / "run"
    res = call(main, _args(out, data_root, override), capsys)
    refused(res, key)
    assert not out.exists()


def test_config_file_missing_or_not_yaml(tmp_path, data_root, capsys):
    argv = _args(tmp_path / "run", data_root)
    argv[1] = tmp_path / "none.yaml"
    refused(call(main, argv, capsys), "not found")
    (tmp_path / "bad.yaml").write_text("train: [unclosed\n")
    argv[1] = tmp_path / "bad.yaml"
    refused(call(main, argv, capsys), "bad.yaml")


def test_pretrained_that_does_not_exist(tmp_path, data_root, capsys):
    refused(call(main, _args(tmp_path / "run", data_root) + ["--pretrained", tmp_path / "no.pt"], capsys),
            "--pretrained")


def test_out_that_is_a_file_or_unwritable(tmp_path, data_root, capsys):
    f = tmp_path / "file"
    f.write_text("keep")
    refused(call(main, _args(f, data_root), capsys), "is a file")
    assert f.read_text() == "keep"
    refused(call(main, _args(UNWRITABLE, data_root), capsys), "cannot write")


def test_fresh_run_over_an_existing_run_is_refused(tmp_path, data_root, capsys):
    out = _run_folder(tmp_path / "run")
    (out / "notes.txt").write_text("mine")
    before = snapshot(out)
    refused(call(main, _args(out, data_root), capsys), "already holds a training run", "--resume")
    assert snapshot(out) == before  # log and checkpoints untouched


def test_resume_without_any_checkpoint(tmp_path, data_root, capsys):
    refused(call(main, _args(tmp_path / "run", data_root) + ["--resume"], capsys), "no checkpoint")


def test_truncated_last_falls_back_to_the_periodic_checkpoint(tmp_path, data_root, capsys):
    out = _run_folder(tmp_path / "run")
    last = out / "checkpoints" / "last.pt"
    last.write_bytes(last.read_bytes()[:3000])
    res = call(main, _args(out, data_root, steps=3) + ["--resume"], capsys)
    assert res.rc == 0, res.err[-2000:]
    assert "resuming from" in res.err and "step_0000002.pt" in res.err and "not a loadable" in res.err
    assert torch.load(last, weights_only=True)["step"] == 3  # training went on and wrote an intact last.pt


def test_inference_checkpoint_as_last_falls_back(tmp_path, data_root, capsys):
    """What `defeat.export --out RUN/checkpoints/last.pt` did before it was refused: no AttributeError."""
    out = _run_folder(tmp_path / "run")
    ck = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    save_atomic(make_checkpoint(ck["config"], ck["step"], ck["model"]), out / "checkpoints" / "last.pt")
    res = call(main, _args(out, data_root, steps=2) + ["--resume"], capsys)
    assert res.rc == 0 and "no optimiser" in res.err and "step_0000002.pt" in res.err
    assert "checkpoint " + str(out / "checkpoints" / "step_0000002.pt") in res.err  # the state it ended in


def test_every_checkpoint_damaged(tmp_path, data_root, capsys):
    out = _run_folder(tmp_path / "run")
    for p in (out / "checkpoints").glob("*.pt"):
        p.write_bytes(b"")
    refused(call(main, _args(out, data_root) + ["--resume"], capsys), "no intact checkpoint", "last.pt",
            "step_0000002.pt")


def test_nan_weights_in_last_fall_back(tmp_path, data_root, capsys):
    out = _run_folder(tmp_path / "run")
    last = out / "checkpoints" / "last.pt"
    ck = torch.load(last, weights_only=True)
    ck["model"] = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v for k, v in ck["model"].items()}
    save_atomic(ck, last)
    res = call(main, _args(out, data_root) + ["--resume"], capsys)
    assert res.rc == 0 and "nan or infinite" in res.err.lower() and "step_0000002.pt" in res.err


def test_other_networks_do_not_fall_back(tmp_path, data_root, capsys):
    out = _run_folder(tmp_path / "run")
    refused(call(main, _args(out, data_root, "model.width=8") + ["--resume"], capsys), "model.width: 16 != 8")


def test_damaged_log_line_from_a_kill(tmp_path, data_root, capsys):
    out = _run_folder(tmp_path / "run")
    with open(out / "metrics.jsonl", "a") as f:
        f.write('{"step": 3, "lo')  # killed mid-write
    res = call(main, _args(out, data_root, steps=2) + ["--resume"], capsys)
    assert res.rc == 0 and "damaged log line" in res.err
    assert [json.loads(l)["step"] for l in (out / "metrics.jsonl").read_text().splitlines()] == [1, 2]


def test_users_file_in_out_is_kept(user_folder, data_root, capsys):
    before = snapshot(user_folder)
    res = call(main, _args(user_folder, data_root, steps=1), capsys)
    assert res.rc == 0, res.err[-2000:]
    assert (user_folder / "checkpoints" / "last.pt").is_file()
    assert {k: v for k, v in snapshot(user_folder).items() if k in before} == before

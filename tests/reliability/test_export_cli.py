"""Bad input to ``python -m defeat.export``: a run's resumable checkpoint is never replaced."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from reliability_helpers import UNWRITABLE, call, refused, snapshot, tiny_state
from defeat.checkpoint import make_checkpoint, save_atomic
from defeat.export import main


@pytest.fixture
def run(tmp_path: Path) -> Path:
    """A training run folder: last.pt and a periodic checkpoint with optimiser state."""
    cfg, state = tiny_state()
    model_params = [torch.nn.Parameter(v.clone()) for v in state.values() if v.is_floating_point()]
    opt = torch.optim.Adam(model_params)
    ck = make_checkpoint(cfg, 4, state, opt.state_dict(), {"last_epoch": 4}, {"bad_steps": 0})
    run = tmp_path / "run"
    save_atomic(ck, run / "checkpoints" / "step_0000004.pt")
    save_atomic(ck, run / "checkpoints" / "last.pt")
    return run


@pytest.mark.parametrize("name", ["last.pt", "step_0000004.pt", "exported.pt"])
def test_out_inside_the_runs_checkpoints_folder(name, run, capsys):
    before = snapshot(run)
    res = call(main, ["--run", run, "--out", run / "checkpoints" / name], capsys)
    refused(res, "checkpoints folder", "--resume")
    assert snapshot(run) == before
    assert torch.load(run / "checkpoints" / "last.pt", weights_only=True)["optimizer"] is not None


def test_out_beside_periodic_checkpoints_under_another_name(run, tmp_path, capsys):
    other = tmp_path / "elsewhere"
    save_atomic({"x": torch.zeros(1)}, other / "step_0000009.pt")
    refused(call(main, ["--run", run, "--out", other / "small.pt"], capsys), "checkpoints folder")


def test_out_that_is_a_users_file(run, user_folder, capsys):
    before = snapshot(user_folder)
    refused(call(main, ["--run", run, "--out", user_folder / "notes.txt"], capsys), "not an earlier export")
    assert snapshot(user_folder) == before


def test_out_that_is_a_folder_or_unwritable(run, user_folder, capsys):
    refused(call(main, ["--run", run, "--out", user_folder], capsys), "is a folder")
    refused(call(main, ["--run", run, "--out", UNWRITABLE / "x.pt"], capsys), "cannot write")


def test_earlier_export_is_replaced(run, tmp_path, capsys):
    out = tmp_path / "small.pt"
    assert call(main, ["--run", run, "--out", out], capsys).rc == 0
    res = call(main, ["--run", run, "--checkpoint", "step_0000004.pt", "--out", out], capsys)
    assert res.rc == 0 and "step 4" in res.out
    assert "step_0000004.pt" in torch.load(out, weights_only=True)["extra"]["exported_from"]


@pytest.mark.parametrize("bad", ["truncated", "nan", "garbage"])
def test_source_checkpoint_that_cannot_be_used(bad, run, tmp_path, capsys):
    last = run / "checkpoints" / "last.pt"
    if bad == "truncated":
        last.write_bytes(last.read_bytes()[:5000])
    elif bad == "garbage":
        last.write_text("not a checkpoint")
    else:
        ck = torch.load(last, weights_only=True)
        k = next(k for k, v in ck["model"].items() if v.is_floating_point())
        ck["model"][k] = torch.full_like(ck["model"][k], float("inf"))
        save_atomic(ck, last)
    out = tmp_path / "small.pt"
    refused(call(main, ["--run", run, "--out", out], capsys), "nan or infinite" if bad == "nan" else "not a loadable")
    assert not out.exists()


def test_missing_run_checkpoint_name_and_path_as_name(run, tmp_path, capsys):
    refused(call(main, ["--run", tmp_path / "none", "--out", tmp_path / "a.pt"], capsys), "not found")
    refused(call(main, ["--run", run, "--checkpoint", "step_9.pt", "--out", tmp_path / "a.pt"], capsys), "not found")
    refused(call(main, ["--run", run, "--checkpoint", "../checkpoints/last.pt", "--out", tmp_path / "a.pt"], capsys),
            "file name")

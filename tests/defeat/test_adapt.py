"""defeat.adapt: self-supervised fine-tuning on a recording without ground truth, resumable, usable by slam.run."""
from __future__ import annotations

import shutil

import pytest
import torch

from defeat.adapt import adapt_config, main
from defeat.checkpoint import load_checkpoint, make_checkpoint, save_atomic, shipped_checkpoint
from defeat.config import validate
from defeat.model import DeFeatModel
from defeat.predict import DeFeatPredictor

CFG = validate({"data": {"size": [64, 192], "sequences": ["synthetic_day_town2", "synthetic_night_town2"]},
                "model": {"width": 8, "feat_width": 8, "feat_dims": 8, "feat_blocks": [1, 1, 1, 1]},
                "loss": {"max_positives": 300, "known_warp_weight": 0.25, "feat_warp_warmup": 1500},
                "cross_domain": {"weight": 1.0, "runs": [["a", "b"]]}, "train": {"batch_size": 2}})


@pytest.fixture(scope="module")
def recording(tmp_path_factory, data_root):
    """Eight KITTI 07 frames and their calibration, without poses: nothing to cheat with."""
    src = data_root / "kitti_odometry" / "sequences" / "07"
    dst = tmp_path_factory.mktemp("rec") / "07"
    (dst / "image_0").mkdir(parents=True)
    for f in sorted((src / "image_0").iterdir())[:8]:
        shutil.copy(f, dst / "image_0" / f.name)
    shutil.copy(src / "calib.txt", dst / "calib.txt")
    lines = (src / "times.txt").read_text().splitlines()[:8]
    (dst / "times.txt").write_text("\n".join(lines) + "\n")
    return dst


@pytest.fixture(scope="module")
def start(tmp_path_factory):
    torch.manual_seed(0)
    return save_atomic(make_checkpoint(CFG, 7, DeFeatModel(CFG).state_dict()), tmp_path_factory.mktemp("ck") / "start.pt")


def test_config_keeps_the_model_and_drops_supervised_terms(start):
    cfg = adapt_config(CFG, "my_run", start, 40, 5e-5, 3, None)
    assert cfg["data"]["sequences"] == ["my_run"] and cfg["data"]["warmup_steps"] == 0
    assert cfg["cross_domain"]["weight"] == 0.0 and cfg["train"]["objective"] == "full"
    assert cfg["model"] == CFG["model"] and cfg["data"]["size"] == CFG["data"]["size"]
    assert cfg["loss"]["known_warp_weight"] == 0.25 and cfg["loss"]["feat_warp_warmup"] == 0
    assert cfg["train"]["max_steps"] == 40 and cfg["train"]["lr"] == 5e-5 and cfg["seed"] == 3


def test_adapts_a_recording_without_ground_truth(recording, start, tmp_path, capsys):
    out = tmp_path / "adapted.pt"
    assert main(["--sequence", str(recording), "--checkpoint", str(start), "--out", str(out), "--steps", "2",
                 "--device", "cpu"]) == 0
    assert "slam.run --checkpoint" in capsys.readouterr().err
    ck = load_checkpoint(out)
    assert ck["extra"]["train_step"] == 2 and ck.get("optimizer") is None
    before = load_checkpoint(start)["model"]
    changed = [k for k, v in ck["model"].items() if v.dtype.is_floating_point and not torch.equal(v, before[k])]
    assert any(k.startswith("nets.disp.") for k in changed) and any(k.startswith("nets.feat.") for k in changed)
    pred = DeFeatPredictor.from_checkpoint(out, device="cpu")  # what slam.run --checkpoint loads
    assert pred.trained_size == (64, 192)
    # the same command again continues the finished run instead of starting over
    assert main(["--sequence", str(recording), "--checkpoint", str(start), "--out", str(out), "--steps", "3",
                 "--device", "cpu"]) == 0
    assert load_checkpoint(out)["extra"]["train_step"] == 3


def test_missing_sequence_is_named(start, tmp_path, capsys):
    assert main(["--sequence", str(tmp_path / "nowhere"), "--checkpoint", str(start),
                 "--out", str(tmp_path / "x.pt")]) != 0
    assert "nowhere" in capsys.readouterr().err


def test_shipped_model_exists():
    assert shipped_checkpoint() is not None and shipped_checkpoint().name == "demo_xdomain.pt"


def test_refuses_to_continue_another_run_or_overwrite_its_model(recording, start, tmp_path, capsys):
    out = tmp_path / "a.pt"
    args = ["--sequence", str(recording), "--checkpoint", str(start), "--out", str(out), "--steps", "1", "--device", "cpu"]
    assert main(args) == 0
    assert main(args[:-4] + ["--lr", "1e-3", "--steps", "2", "--device", "cpu"]) != 0  # another rate: refused
    assert "train.lr" in capsys.readouterr().err
    assert load_checkpoint(out)["extra"]["train_step"] == 1
    assert main(["--sequence", str(recording), "--checkpoint", str(start), "--out", str(start)]) != 0
    assert "adapted from" in capsys.readouterr().err
    foreign = tmp_path / "notes.pt"
    foreign.write_bytes(b"not a checkpoint")
    assert main(["--sequence", str(recording), "--checkpoint", str(start), "--out", str(foreign)]) != 0
    assert foreign.read_bytes() == b"not a checkpoint"

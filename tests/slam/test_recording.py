"""slam.run --rerun and slam.view: recordings read back with rerun's own reader match the run's outputs
(real KITTI 07 frames, ORB)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader  # the view extra: scripts/setup.sh installs it with the test extra

from defeat.data.kitti_odometry import read_kitti_odometry
from eval.trajectory import read_tum
from slam.run import main

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
FAST = ["--frontend", "orb", "--quiet", "--set", "frontend.max_width=613", "--set", "frontend.classical.n_features=1000",
        "--set", "keyframe.max_frames=5"]


def _entities(path: Path) -> dict[str, list]:
    """entity path -> its chunks' record batches (static and per-frame alike)."""
    out: dict[str, list] = {}
    for ch in RrdReader(path).stream():
        out.setdefault(ch.entity_path, []).append(ch.to_record_batch())
    return out


def _column(batches: list, name: str) -> list:
    return [v for b in batches if name in b.schema.names for v in b.column(name).to_pylist()]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    assert (DATA / "kitti_odometry" / "sequences" / "07").is_dir(), f"real data missing under {DATA}"
    out = tmp_path_factory.mktemp("rec")
    rc = main(["--sequence", "kitti_07", "--data-root", str(DATA), "--max-frames", "12", "--out", str(out), "--rerun",
               *FAST])
    assert rc == 0
    return out


def test_recording_holds_the_run(recorded):
    m = json.loads((recorded / "metrics.json").read_text())
    assert m["outputs"]["recording"].endswith("run.rrd") and m["recording"]["keyframes"] == m["keyframes"]
    ents = _entities(recorded / "run.rrd")
    for e in ("/world/trajectory", "/world/ground_truth", "/world/keyframes", "/world/map", "/world/camera",
              "/world/camera/image", "/world/closures/loop", "/world/closures/cross_session"):
        assert e in ents, e
    translations = [t[0] for t in _column(ents["/world/camera"], "Transform3D:translation") if t]  # one per row
    assert len(translations) == m["frames"] == 12
    assert len(_column(ents["/world/camera/image"], "EncodedImage:blob")) == m["keyframes"]
    assert len(_column(ents["/world/keyframes"], "Points3D:positions")[0]) == m["keyframes"]  # one row of points
    assert m["recording"]["loop"] == m["loop_closures"] == 0 and m["recording"]["map_points"] > 0
    # everything is in the ground truth's frame: that path is the sequence's own, and the camera at frame k
    # sits on the recorded trajectory at point k
    gt = read_kitti_odometry(DATA / "kitti_odometry", "07").poses[:12, :3, 3]
    strip = np.array(_column(ents["/world/ground_truth"], "LineStrips3D:strips")[0][0])  # row 0, strip 0
    np.testing.assert_allclose(strip, gt, atol=1e-5)
    path = np.array(_column(ents["/world/trajectory"], "LineStrips3D:strips")[0][0])
    np.testing.assert_allclose(np.array(translations[7]), path[7], atol=1e-5)
    assert np.sqrt(np.mean(np.sum((path - gt) ** 2, axis=1))) == pytest.approx(m["ate_sim3"], rel=1e-4)


def test_view_builds_a_recording_from_a_run_folder(recorded, tmp_path, capsys):
    from slam.view import main as view

    folder = tmp_path / "copy"
    shutil.copytree(recorded, folder)
    (folder / "run.rrd").unlink()
    assert view([str(folder), "--no-spawn"]) == 0
    assert "wrote" in capsys.readouterr().out
    ents = _entities(folder / "run.rrd")
    _, poses = read_tum(folder / "trajectory.tum.txt")
    got = np.array([t[0] for t in _column(ents["/world/camera"], "Transform3D:translation") if t])
    np.testing.assert_allclose(got, poses[:, :3, 3], atol=1e-5)
    with pytest.raises(SystemExit) as exc:  # argparse refuses a folder that is not there
        view([str(tmp_path / "missing"), "--no-spawn"])
    assert exc.value.code == 2 and "folder not found" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert view([str(empty), "--no-spawn"]) == 2 and "not a slam.run output folder" in capsys.readouterr().err


def test_depth_images_are_16_bit_steps():
    from slam.io.recording import DEPTH_STEPS, _depth_u16

    d = np.array([[1.0, np.nan], [0.0, 200.0]], np.float32)
    got = _depth_u16(d, (2, 2))
    assert got.dtype == np.uint16 and got.tolist() == [[int(DEPTH_STEPS), 0], [0, 65535]]  # NaN, 0: none; far: clipped
    assert _depth_u16(np.full((2, 3), 2.0, np.float32), (4, 6)).shape == (4, 6)


def test_a_failed_recording_costs_the_run_nothing(tmp_path, monkeypatch):
    import slam.io.recording as recording

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(recording, "write_recording", broken)
    out = tmp_path / "run"
    assert main(["--sequence", "kitti_07", "--data-root", str(DATA), "--max-frames", "6", "--out", str(out), "--rerun",
                 *FAST]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["recording"]["error"] == "RuntimeError: disk full" and "recording" not in m["outputs"]
    assert not (out / "run.rrd").exists() and len(read_tum(out / "trajectory.tum.txt")[0]) == 6


def test_view_draws_a_picture_of_the_recording(recorded, tmp_path, capsys):
    import cv2

    from slam.io.recording_figure import read_static
    from slam.view import main as view

    png = tmp_path / "overview.png"
    assert view([str(recorded), "--png", str(png)]) == 0   # --png never spawns the viewer
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 300
    blue = np.abs(img.astype(int) - [180, 119, 31]).max(axis=2) < 30   # the path and keyframes (tab:blue, BGR)
    assert blue.sum() > 200
    ents = read_static(recorded / "run.rrd")
    m = json.loads((recorded / "metrics.json").read_text())
    assert len(ents["/world/keyframes"]["Points3D:positions"][0]) == m["keyframes"]

"""python -m slam.run end to end on a few real KITTI 07 frames (ORB), and its error paths."""
import json
from pathlib import Path

import numpy as np
import pytest

from slam.run import main

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
FAST = ["--frontend", "orb", "--quiet", "--set", "frontend.max_width=613", "--set", "frontend.classical.n_features=1000"]


def _need_data():
    assert (DATA / "kitti_odometry" / "sequences" / "07").is_dir(), f"real data missing under {DATA}"


@pytest.fixture(scope="module")
def orb_run(tmp_path_factory):
    _need_data()
    out = tmp_path_factory.mktemp("orb")
    # keyframe.max_frames: 12 frames (~1 m) are too little motion for the default criteria to renew a keyframe
    rc = main(["--sequence", "kitti_07", "--data-root", str(DATA), "--max-frames", "12", "--out", str(out), *FAST,
               "--set", "keyframe.max_frames=5"])
    assert rc == 0
    return out


def test_end_to_end_outputs(orb_run):
    out = orb_run
    for name in ("trajectory.kitti.txt", "trajectory.tum.txt", "keyframes.tum.txt", "metrics.json",
                 "trajectory.png", "session.npz", "session.json"):
        assert (out / name).is_file(), name
    assert len((out / "trajectory.kitti.txt").read_text().splitlines()) == 12
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 12 and m["keyframes"] >= 2 and m["fps"] > 0
    assert np.isfinite(m["ate_sim3"]) and m["ate_sim3"] < 0.5  # ~1 m of driving
    for key in ("ate_se3", "rpe_trans", "kitti_t_err_pct", "ate_sim3_frontend_only", "ate_sim3_pose_graph",
                "loop_closures", "cross_session_closures",
                "tracking_failures", "config", "checkpoint", "version"):
        assert key in m
    assert m["config"]["frontend"]["kind"] == "orb"
    # which frames the pose rests on, and over which frames the metrics ran
    assert m["valid"] is True and m["invalid_reason"] is None and m["generator"] == "slam.run"
    assert sum(m["frame_status"].values()) == 12 and m["tracked_fraction"] >= 0.5
    assert m["frame_status"]["tracked"] == 12 - len(m["frames_predicted"]) - len(m["frames_lost"])
    assert "all 12 frames" in m["metrics_over"] and np.isfinite(m["ate_sim3_tracked_only"])


def test_reference_with_other_frontend_is_a_clear_error(orb_run, tmp_path, capsys):
    rc = main(["--sequence", "kitti_07", "--data-root", str(DATA), "--max-frames", "3", "--out", str(tmp_path),
               "--reference", str(orb_run), "--frontend", "sift", "--quiet"])
    assert rc == 2 and "frontend" in capsys.readouterr().err


def _kitti_copy(tmp_path, n=10, corrupt=None):
    """A KITTI-layout folder of links to the real frames (nothing copied), one frame optionally corrupt."""
    src = DATA / "kitti_odometry" / "sequences" / "07"
    seq = tmp_path / "kitti" / "sequences" / "07"
    (seq / "image_0").mkdir(parents=True)
    for name in ("calib.txt", "times.txt"):
        (seq / name).symlink_to(src / name)
    (tmp_path / "kitti" / "poses").mkdir()
    (tmp_path / "kitti" / "poses" / "07.txt").symlink_to(DATA / "kitti_odometry" / "poses" / "07.txt")
    for i in range(n):
        dst = seq / "image_0" / f"{i:06d}.png"
        if i == corrupt:
            dst.write_bytes(b"\x89PNG\r\n\x1a\n" + (src / "image_0" / f"{i:06d}.png").read_bytes()[8:40])
        else:
            dst.symlink_to(src / "image_0" / f"{i:06d}.png")
    return seq


def test_corrupt_frame_is_skipped_with_warning(tmp_path, caplog):
    _need_data()
    seq = _kitti_copy(tmp_path, n=10, corrupt=5)
    out = tmp_path / "out"
    rc = main(["--sequence", str(seq), "--out", str(out), *FAST])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 10 and len(m["skipped_frames"]) == 1 and "000005.png" in m["skipped_frames"][0]
    assert 5 in m["frames_lost"]  # an unreadable frame has no pose estimate of its own
    assert "000005.png" in caplog.text
    assert len((out / "trajectory.tum.txt").read_text().splitlines()) == 10


def test_empty_sequence_exits_2(tmp_path, capsys):
    _need_data()
    seq = _kitti_copy(tmp_path, n=0)
    assert main(["--sequence", str(seq), "--out", str(tmp_path / "o"), *FAST]) == 2
    assert "image" in capsys.readouterr().err


def test_missing_robotcar_says_what_is_missing(tmp_path, capsys):
    assert main(["--sequence", "robotcar_night", "--data-root", str(tmp_path), "--frontend", "orb", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "robotcar" in err and "Traceback" not in err


def test_config_errors(capsys):
    assert main(["--sequence", "kitti_07", "--data-root", str(DATA), "--set", "tracker.no_such_key=1", *FAST]) == 2
    assert "tracker.no_such_key" in capsys.readouterr().err
    assert main(["--sequence", "kitti_07", "--data-root", str(DATA), "--set", "novalue", *FAST]) == 2


def test_defeat_without_or_with_bad_checkpoint(tmp_path, capsys):
    _need_data()
    import slam.frontend.build as fe
    if fe.default_checkpoint() is None:
        assert main(["--sequence", "kitti_07", "--data-root", str(DATA), "--frontend", "defeat", "--quiet"]) == 2
        assert "checkpoint" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["--sequence", "kitti_07", "--data-root", str(DATA), "--frontend", "defeat",
                 "--checkpoint", str(bad), "--quiet"]) == 2
    assert "bad.pt" in capsys.readouterr().err


def test_reference_round_trip(orb_run, tmp_path):
    """A second run over the same frames localises against the first: the reference loads, the
    cross-session path runs (relocalisation + verified closures) and every output is written."""
    rc = main(["--sequence", "kitti_07", "--data-root", str(DATA), "--max-frames", "8", "--out", str(tmp_path),
               "--reference", str(orb_run), *FAST])
    assert rc == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["reference"] == str(orb_run) and m["relocalised"]
    assert m["cross_session_closures"] >= 1
    assert m["merge_scale"] == pytest.approx(1.0, abs=0.2)  # the same frames: the same unit of length
    # merged: the final adjustment is skipped, the pose-graph result is final
    assert m["final_adjustment"]["global_ba"] is None and m["ate_sim3"] == pytest.approx(m["ate_sim3_pose_graph"])
    assert (tmp_path / "session.npz").is_file() and len((tmp_path / "trajectory.tum.txt").read_text().splitlines()) == 8
    # localised in the reference's world frame: the first pose is the reference's first pose
    ref0 = np.loadtxt(orb_run / "trajectory.kitti.txt")[0].reshape(3, 4)
    live0 = np.loadtxt(tmp_path / "trajectory.kitti.txt")[0].reshape(3, 4)
    assert np.abs(ref0[:, 3] - live0[:, 3]).max() < 0.2


def test_checkpoint_digest_tells_weights_apart(tmp_path):
    from slam.run import checkpoint_digest

    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    a.write_bytes(b"weights one")
    b.write_bytes(b"weights two")
    assert checkpoint_digest(str(a)) == checkpoint_digest(str(a)) != checkpoint_digest(str(b))
    assert len(checkpoint_digest(str(a))) == 16 and checkpoint_digest(None) is None


def test_keyframe_reason_counts():
    from slam.run import _reason_counts

    got = _reason_counts(["first keyframe", "inliers 30", "inliers 12", "parallax 90.0px", "20 frames", ""])
    assert got == {"first": 1, "inliers": 2, "parallax": 1, "frames": 1, "?": 1}


def test_sift_with_track_linking(tmp_path, caplog):
    """configs/slam/kitti_sift.yaml end to end: the final adjustment runs on the linked tracks and refines the
    focal length, and the second pass tracks with the focal length the first one found."""
    _need_data()
    cfg = Path(__file__).resolve().parents[2] / "configs" / "slam" / "kitti_sift.yaml"
    with caplog.at_level("INFO", logger="slam"):
        rc = main(["--sequence", "kitti_07", "--data-root", str(DATA), "--max-frames", "20", "--out", str(tmp_path),
                   "--frontend", "sift", "--config", str(cfg), "--quiet", "--set", "frontend.max_width=613"])
    assert rc == 0
    linked = [r.getMessage() for r in caplog.records if r.getMessage().startswith("track linking:")]
    assert len(linked) == 2 and not any(" 0 matches" in x for x in linked), linked  # once per pass
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["config"]["track_linking"]["enabled"] is True
    linking, adjusted = m["final_adjustment"]["track_linking"], m["final_adjustment"]["global_ba"]
    assert linking["matches"] > 0 and linking["pairs"] > 0 and linking["mean_length"] >= 2.0
    assert adjusted["rmse_after"] < adjusted["rmse_before"]
    assert np.isfinite(m["ate_sim3"]) and m["ate_sim3"] < 0.5
    f0 = 707.0912 * 613 / 1226  # seq 07's P0 at half width
    (a0, a1), (b0, b1) = m["final_adjustment"]["focal_passes"]
    assert a0 == pytest.approx(f0, rel=1e-9) and b0 == pytest.approx(a1, rel=1e-9) and b1 == adjusted["focal_after"]
    assert abs(b1 / f0 - 1) < 0.05
    K = np.load(tmp_path / "session.npz")["K"]  # the saved keyframes carry the refined focal length
    np.testing.assert_allclose(K[:, 0, 0], b1)
    np.testing.assert_allclose(K[:, 1, 1], b1)


def test_rotation_factors_and_rescaled_frames_end_to_end(tmp_path, caplog):
    """Both options of the final solve switched on for a short ORB run: the factors reach the adjustment
    (from the first pass here: one pass without refine_focal) and every frame still gets a finite pose."""
    _need_data()
    with caplog.at_level("INFO", logger="slam"):
        rc = main(["--sequence", "kitti_07", "--data-root", str(DATA), "--max-frames", "12", "--out", str(tmp_path),
                   *FAST, "--set", "keyframe.max_frames=5", "--set", "rotation_factors.enabled=true",
                   "--set", "rotation_factors.from_pass=1", "--set", "backend.rescale_non_keyframes=true"])
    assert rc == 0
    msgs = [r.getMessage() for r in caplog.records if "two-view rotation factors" in r.getMessage()]
    assert len(msgs) == 1 and int(msgs[0].split()[0]) > 0, msgs
    m = json.loads((tmp_path / "metrics.json").read_text())
    n = int(msgs[0].split()[0])
    assert m["final_adjustment"]["global_ba"]["edges"] >= n - 1  # the one between the two held keyframes is left out
    poses = np.loadtxt(tmp_path / "trajectory.kitti.txt")
    assert poses.shape == (12, 12) and np.isfinite(poses).all()

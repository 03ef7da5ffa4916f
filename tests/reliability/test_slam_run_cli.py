"""Bad input to ``python -m slam.run``: refused before the run, or a run on garbage flagged invalid (exit 3)."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from reliability_helpers import DATA, UNWRITABLE, call, refused, snapshot
from slam.run import EXIT_INVALID, main

KITTI = ["--sequence", "kitti_07", "--data-root", str(DATA), "--quiet"]


@pytest.mark.parametrize("override,key", [
    ("tracker.ratio=-5", "tracker.ratio"), ("tracker.ratio=0", "tracker.ratio"), ("tracker.ratio=1.5", "tracker.ratio"),
    ("tracker.ratio=.nan", "tracker.ratio"), ("tracker.radius=.inf", "tracker.radius"),
    ("tracker.min_inliers=0", "tracker.min_inliers"), ("tracker.lost_after=0", "tracker.lost_after"),
    ("tracker.pnp_max_error=0", "tracker.pnp_max_error"), ("frontend.chunk=0", "frontend.chunk"),
    ("keyframe.max_frames=0", "keyframe.max_frames"), ("keyframe.min_inlier_ratio=2", "keyframe.min_inlier_ratio"),
    ("local_ba.window=1", "local_ba.window"), ("local_ba.fixed=8", "local_ba.fixed"), ("place.top_k=0", "place.top_k"),
    ("backend.robust=tukey", "backend.robust"), ("backend.prior_sigmas=[1,2]", "backend.prior_sigmas"),
    ("frontend.net_size=[100,300]", "frontend.net_size"), ("frontend.size=[0,10]", "frontend.size"),
    ("frontend.kind=lidar", "frontend.kind"), ("frontend.posenet_prior=sometimes", "frontend.posenet_prior"),
    ("frontend.keypoints.method=sift", "frontend.keypoints.method"), ("mapping.voxel=0", "mapping.voxel"),
    ("validity.min_tracked_fraction=1.5", "validity.min_tracked_fraction"), ("seed=-1", "seed"),
    ("track_linking.min_gap=20", "track_linking.min_gap"), ("global_ba.held_at=2.0", "global_ba.held_at"),
    ("tracker.no_such_key=1", "tracker.no_such_key"), ("tracker.ratio=[", "not valid yaml"),
])
def test_config_value_out_of_range(override, key, tmp_path, capsys):
    out = tmp_path / "out"
    refused(call(main, [*KITTI, "--out", out, "--set", override], capsys), key)
    assert not out.exists()


@pytest.mark.parametrize("frames", ["0", "-5", "many"])
def test_max_frames_that_is_not_a_positive_count(frames, tmp_path, capsys):
    refused(call(main, [*KITTI, "--out", tmp_path / "o", "--max-frames", frames], capsys), "--max-frames")


def test_config_file_missing_not_yaml_or_not_a_mapping(tmp_path, capsys):
    refused(call(main, [*KITTI, "--config", tmp_path / "none.yaml"], capsys), "not found")
    (tmp_path / "bad.yaml").write_text("tracker: {ratio: 0.8\n")
    refused(call(main, [*KITTI, "--config", tmp_path / "bad.yaml"], capsys), "bad.yaml", "not valid yaml")
    (tmp_path / "list.yaml").write_text("- tracker\n- ratio\n")
    refused(call(main, [*KITTI, "--config", tmp_path / "list.yaml"], capsys), "list.yaml", "mapping")


def test_out_that_is_a_file_or_unwritable_is_refused_before_the_run(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("keep")
    refused(call(main, [*KITTI, "--out", f], capsys), "is a file")
    assert f.read_text() == "keep"
    refused(call(main, [*KITTI, "--out", UNWRITABLE], capsys), "cannot write")


def test_out_holding_files_named_like_outputs_is_refused(user_folder, capsys):
    (user_folder / "trajectory.tum.txt").write_text("my own trajectory\n")
    before = snapshot(user_folder)
    refused(call(main, [*KITTI, "--out", user_folder, "--frontend", "orb"], capsys), "trajectory.tum.txt",
            "not written by an earlier slam.run")
    assert snapshot(user_folder) == before


def test_out_is_the_reference_folder(tmp_path, capsys):
    ref = _session(tmp_path / "ref")
    before = snapshot(ref)
    refused(call(main, [*KITTI, "--frontend", "orb", "--reference", ref, "--out", ref], capsys), "--reference")
    assert snapshot(ref) == before


@pytest.mark.parametrize("which,words", [("nan", "nan or infinite"), ("truncated", "not a loadable"),
                                         ("missing", "not found")])
def test_checkpoint_that_cannot_be_used(which, words, nan_checkpoint, truncated_checkpoint, tmp_path, capsys):
    ck = {"nan": nan_checkpoint, "truncated": truncated_checkpoint, "missing": tmp_path / "none.pt"}[which]
    out = tmp_path / "out"
    refused(call(main, [*KITTI, "--checkpoint", ck, "--out", out], capsys), words)
    assert not out.exists()


def _session(folder: Path) -> Path:
    """A saved ORB session of two fake keyframes (the format slam.io.session writes)."""
    from slam.io import session as ses
    from slam.types import FrameFeatures, Keyframe

    rng = np.random.default_rng(0)
    kfs = [Keyframe(i, i, "ref", np.eye(4), FrameFeatures(rng.uniform(0, 90, (40, 2)),
                                                          rng.integers(0, 255, (40, 32), dtype=np.uint8), "binary"),
                    np.zeros((96, 320, 3), np.uint8), np.eye(3)) for i in range(2)]
    ses.save_run(folder, kfs, {k.kf_id: np.eye(4) for k in kfs}, {"frontend": "orb"})
    return folder


@pytest.mark.parametrize("damage,words", [
    ("truncated_npz", "truncated"), ("json_garbage", "not valid json"), ("json_list", "not a session record"),
    ("missing", "no saved slam session"), ("nan_pose", "non-finite"),
])
def test_reference_that_cannot_be_used(damage, words, tmp_path, capsys):
    ref = _session(tmp_path / "ref")
    if damage == "truncated_npz":
        raw = (ref / "session.npz").read_bytes()
        (ref / "session.npz").write_bytes(raw[: len(raw) // 2])
    elif damage == "json_garbage":
        (ref / "session.json").write_text("{ not json")
    elif damage == "json_list":
        (ref / "session.json").write_text("[1, 2]")
    elif damage == "missing":
        ref = tmp_path / "nowhere"
    else:
        with np.load(ref / "session.npz") as z:
            arr = {k: z[k] for k in z.files}
        arr["pose"][1, 0, 3] = np.nan
        np.savez_compressed(ref / "session.npz", **arr)
    out = tmp_path / "out"
    refused(call(main, [*KITTI, "--frontend", "orb", "--reference", ref, "--out", out], capsys), words)
    assert not out.exists()


def test_unknown_sequence_and_malformed_set(tmp_path, capsys):
    refused(call(main, ["--sequence", "no_such_sequence", "--out", tmp_path / "o"], capsys), "no_such_sequence")
    refused(call(main, [*KITTI, "--set", "novalue"], capsys), "key=value")


def _black_sequence(root: Path, n: int = 6, size: tuple[int, int] = (96, 320)) -> Path:
    """A synthetic-layout folder of all-black frames with a ground-truth path (1 m a frame)."""
    (root / "image_2").mkdir(parents=True)
    (root / "depth").mkdir()
    H, W = size
    for i in range(n):
        cv2.imwrite(str(root / "image_2" / f"{i:06d}.png"), np.zeros((H, W, 3), np.uint8))
        cv2.imwrite(str(root / "depth" / f"{i:06d}.png"), np.full((H, W), 2560, np.uint16))
    rows = [[1, 0, 0, 0.3 * i * (i % 3), 0, 1, 0, 0.1 * i, 0, 0, 1, 1.0 * i] for i in range(n)]
    (root / "poses.txt").write_text("".join(" ".join(f"{x:.6e}" for x in r) + "\n" for r in rows))
    f = 0.58 * W
    (root / "calib.txt").write_text("P2: " + " ".join(f"{x:.6e}" for x in [f, 0, W / 2, 0, 0, f, H / 2, 0, 0, 0, 1, 0]))
    (root / "times.txt").write_text("".join(f"{i / 10:.6e}\n" for i in range(n)))
    (root / "meta.json").write_text(json.dumps({"frames": n, "size": [H, W], "condition": "night"}))
    return root


def test_all_black_frames_are_an_invalid_run(tmp_path, user_folder, capsys):
    """PoseNet's guess on black frames scored a better ATE than real frames: now every frame reads
    "predicted", the run says invalid and exits 3, and a user's file in --out is left alone."""
    seq = _black_sequence(tmp_path / "black")
    before = snapshot(user_folder)
    res = call(main, ["--sequence", seq, "--out", user_folder, "--quiet", "--set", "frontend.net_size=null"], capsys)
    refused(res, "invalid run", "frames tracked", rc=EXIT_INVALID)
    m = json.loads((user_folder / "metrics.json").read_text())
    assert m["valid"] is False and "tracked" in m["invalid_reason"]
    assert m["frame_status"]["tracked"] <= 1 and m["frame_status"]["predicted"] + m["frame_status"]["lost"] >= 5
    assert m["ate_sim3_tracked_only"] is None and "all 6 frames" in m["metrics_over"]
    assert {k: v for k, v in snapshot(user_folder).items() if k in before} == before
    assert not list(user_folder.glob(".*tmp*"))  # the staging folder went


def test_blank_frames_with_a_classical_front_end(tmp_path, capsys):
    seq = _black_sequence(tmp_path / "black", n=4)
    refused(call(main, ["--sequence", seq, "--out", tmp_path / "o", "--quiet", "--frontend", "orb"], capsys),
            "no frame", "keypoints")


def test_every_numeric_config_key_has_a_range():
    """A new numeric key of slam.schema gets its allowed values in slam.config.BOUNDS (choices are Literal types)."""
    from common.config import defaults
    from slam.config import BOUNDS, SlamConfig

    def leaves(d: dict, prefix: str = ""):
        for k, v in d.items():
            yield from leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else [(prefix + k, v)]

    numeric = [k for k, v in leaves(defaults(SlamConfig))
               if (v is None or isinstance(v, (int, float, list))) and not isinstance(v, bool)]
    assert [k for k in numeric if k not in BOUNDS] == []


def test_front_end_names_agree_with_the_factory():
    import slam.frontend.build
    from slam.config import FRONTEND_KINDS

    assert set(getattr(slam.frontend.build, "FRONTENDS", ("defeat", "orb", "sift"))) <= set(FRONTEND_KINDS)


def test_non_finite_pose_or_missing_verdict_makes_a_run_invalid():
    from types import SimpleNamespace

    from slam.run import validity

    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[2, 0, 3] = np.nan
    v = validity(SimpleNamespace(poses=poses, status=["tracked"] * 4), 0.25)
    assert v["valid"] is False and "not finite" in v["invalid_reason"]
    v = validity(SimpleNamespace(poses=np.tile(np.eye(4), (4, 1, 1)), status=[]), 0.25)
    assert v["valid"] is False and v["frame_status"]["lost"] == 4  # no per-frame verdict: nothing claimed

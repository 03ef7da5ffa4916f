"""eval.bench: table / Markdown / aggregation from fixture results, and the features section end to end."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from eval.bench import main
from eval.bench_features import Pair, choose_pairs, classical_descriptors, score_pairs
from eval.bench_report import build_rows, format_markdown, format_table, format_value, speed_rows
from eval.bench_runner import Runner, StepError, SyntheticGT, parse_json_stdout, read_calib_K
from eval.bench_sections import BenchConfig, probe_costs, read_frame_times, same_place_probe, section_speed

SECTIONS = {
    "speed": {"nets_fps": 20.0, "nets_size": [96, 320], "train_step_s": 0.9, "bare_fwd_bwd_s": 0.3,
              "train_over_bare": 3.0, "slam_defeat": {"synthetic_night": {"fps": 5.0, "working_size": [96, 320]}},
              "slam_over_nets": {"synthetic_night": 0.25}, "profile": {"train_batch": 4}},
    "long": {"frontend": "orb", "frames": 1100, "size": [96, 320], "fps": 8.0, "probes": [100, 1000],
             "cost_s": {"100": 0.1, "1000": 0.12}, "growth": 1.2},
    "accuracy": {"kitti_07": {"defeat": {"ate_sim3": 1.5, "rpe_trans": 0.1, "rpe_rot_deg": 0.2, "frames": 160,
                                         "fps": 3.0},
                              "sift": {"ate_sim3": 0.12, "rpe_trans": 0.02, "rpe_rot_deg": 0.1, "frames": 160,
                                       "fps": 2.0, "config": "kitti_sift.yaml"},
                              "orb": {"error": "StepError: slam.run exited 1: boom | bang"}},
                 "synthetic_night": {"posenet": {"ate_sim3": 4.0, "rpe_trans": 0.3, "rpe_rot_deg": 0.5}}},
    "ablation": {"depth": {"full": {"day": {"abs_rel": 0.1, "a1": 0.9, "n_images": 5}},
                           "no_feat": {"night": {"error": "StepError: no checkpoint"}}},
                 "ate_night": {"full": {"ate_sim3": 2.0}}},
    "features": {"day-day": {"pairs": 3, "featnet": {"auc_global": 0.95, "auc_local": 0.9, "points": 100}},
                 "protocol": {}},
}


def _rows_by(rows, section, case, metric):
    hit = [r for r in rows if (r["section"], r["case"], r["metric"]) == (section, case, metric)]
    assert len(hit) == 1, (section, case, metric, hit)
    return hit[0]


def test_rows_aggregate_every_section():
    rows = build_rows(SECTIONS)
    assert [r["section"] for r in rows][0] == "speed"  # fixed order, whatever the dict order
    assert _rows_by(rows, "speed", "SLAM / bare forward at 96x320, synthetic_night", "ratio")["value"] == 0.25
    assert _rows_by(rows, "speed", "training step (batch 4)", "s")["value"] == 0.9
    assert _rows_by(rows, "long drive", "1100 synthetic frames 96x320, orb", "late / early per-frame cost"
                    )["value"] == 1.2
    assert _rows_by(rows, "accuracy", "kitti_07, defeat", "ATE Sim3 [m]")["value"] == 1.5
    assert _rows_by(rows, "accuracy", "kitti_07, sift", "ATE Sim3 [m]")["note"] == "160 frames, 2.00 fps, kitti_sift.yaml"
    failed = _rows_by(rows, "accuracy", "kitti_07, orb", "ATE Sim3 [m]")
    assert failed["value"] is None and "boom" in failed["note"]
    assert _rows_by(rows, "ablation", "full model, depth, day", "a1")["value"] == 0.9
    assert _rows_by(rows, "ablation", "no_feat model, depth, night", "abs_rel")["value"] is None
    assert _rows_by(rows, "features", "day-day, featnet", "AUC local")["value"] == 0.9
    assert _rows_by(rows, "features", "day-night", "AUC global")["note"] == "no usable pairs"
    assert all(set(r) == {"section", "case", "metric", "value", "note"} for r in rows)


def test_missing_frame_times_are_reported_not_invented():
    rows = build_rows({"long": {"frontend": "orb", "frames": 130, "size": [96, 320], "fps": 8.0,
                                "probes": [20, 110], "missing": "slam.run wrote no per-frame times"}})
    probes = [r for r in rows if r["metric"].startswith("per-frame")]
    assert len(probes) == 2 and all(r["value"] is None and "no per-frame" in r["note"] for r in probes)


def test_table_and_markdown_formatting():
    rows = build_rows(SECTIONS)
    text = format_table(rows).splitlines()
    assert text[0].split() == ["Section", "Case", "Metric", "Value", "Note"]
    assert set(text[1].replace(" ", "")) == {"-"}
    assert len(text) == len(rows) + 2
    meta = {"version": "0.1.0", "git": {"commit": "abcdef1234567890", "dirty": True}, "date": "2026-01-01",
            "machine": {"cpu_count": 2, "platform": "Linux"}, "config": {"quick": True}, "seconds": 120.0}
    md = format_markdown(rows, meta).splitlines()
    assert md[0].startswith("DeFeat-SLAM bench (quick, 2.0 min)") and "abcdef123456 (modified)" in md[0]
    assert md[2].startswith("Config: ")
    table = [ln for ln in md if ln.startswith("|")]
    assert table[0] == "| Section | Case | Metric | Value | Note |" and table[1] == "|---|---|---|--:|---|"
    assert len(table) == len(rows) + 2
    assert all(ln.count("|") - ln.count("\\|") == 6 for ln in table)  # a '|' in a note is escaped
    assert "| accuracy | kitti_07, orb | ATE Sim3 [m] | — | failed: StepError: slam.run exited 1: boom \\| bang |" in md


@pytest.mark.parametrize("value,text", [(None, "—"), (0.0, "0"), (0.8876, "0.888"), (12.345, "12.3"),
                                        (123.45, "123.5"), (5123.4, "5123"), (0.00123, "1.23e-03")])
def test_format_value(value, text):
    assert format_value(value) == text


def test_speed_ratio_against_the_bare_forward_at_each_working_size():
    profile = {"size": [96, 320], "forward": {"all_nets_fps": 10.0}, "train": {"train_step_s": 1.0,
               "bare_fwd_bwd_s": 0.5, "train_over_bare": 2.0}}
    acc = {"a": {"defeat": {"fps": 2.0, "working_size": [96, 320]}},
           "b": {"defeat": {"fps": 4.0, "working_size": [192, 640]}},
           "b2": {"defeat": {"fps": 1.0, "working_size": [192, 640]}}, "c": {"defeat": {"error": "x"}}}
    asked = []
    s = section_speed(None, profile, acc, bare_fps=lambda size: asked.append(size) or 5.0)
    assert asked == [(192, 640)]  # timed once per distinct size other than the profile's
    assert s["slam_over_nets"] == {"a": 0.2, "b": 0.8, "b2": 0.2} and set(s["slam_defeat"]) == {"a", "b", "b2"}
    assert s["bare_fps_at"] == {"96x320": 10.0, "192x640": 5.0}
    assert s["recording_over_run"] == {}
    acc["a"]["defeat"].update(recording_s=0.5, seconds=100.0)
    s = section_speed(None, profile, acc, bare_fps=lambda size: 5.0)
    assert s["recording_over_run"] == {"a": 0.005}
    assert [r["value"] for r in speed_rows(s) if r["metric"] == "ratio" and "rerun" in r["case"]] == [0.005]


def test_probe_costs_and_frame_time_readers(tmp_path):
    t = np.r_[np.full(50, 0.1), np.full(50, 0.3)]
    t[9] = 5.0  # one slow frame (a keyframe, a loop closure) does not move the median
    got = probe_costs(t.tolist(), (10, 90), window=5)
    assert got == {"10": pytest.approx(0.1), "90": pytest.approx(0.3)}
    with pytest.raises(ValueError, match="probe needs frame 200"):
        probe_costs(t.tolist(), (10, 200), 5)
    assert read_frame_times(tmp_path, {"frame_seconds": [1, 2]}) == [1.0, 2.0]
    assert read_frame_times(tmp_path, {}) is None
    (tmp_path / "frame_times.txt").write_text("# frame seconds\n0 0.5\n1 0.25\n")
    assert read_frame_times(tmp_path, {}) == [0.5, 0.25]


def test_config_overrides():
    cfg = BenchConfig.preset(True).with_overrides(["synth_size=96x320", "long_probes=100,1000", "kitti_frames=none"])
    assert cfg.synth_size == (96, 320) and cfg.long_probes == (100, 1000) and cfg.kitti_frames is None and cfg.quick
    with pytest.raises(ValueError, match="synth_frame"):
        cfg.with_overrides(["synth_frame=3"])


def test_runner_errors_name_the_command(tmp_path):
    r = Runner(tmp_path / "logs")
    with pytest.raises(StepError, match="json.tool exited"):
        r.module("json.tool", [str(tmp_path / "absent.json")], log="bad")
    assert (tmp_path / "logs" / "bad.log").is_file() and r.history[-1]["rc"] != 0
    assert parse_json_stdout('noise\n{"a": 1}\n', "x") == {"a": 1}
    with pytest.raises(StepError):
        parse_json_stdout("no json here", "x")


def test_classical_descriptors_at_given_points():
    rng = np.random.default_rng(0)
    gray = (rng.random((96, 320)) * 255).astype(np.uint8)
    pts = np.array([[2.0, 2.0], [160.0, 48.0], [100.5, 40.25], [318.0, 90.0]])
    d, ok = classical_descriptors("orb", gray, pts)
    assert d.shape == (4, 32) and d.dtype == np.uint8 and ok.tolist() == [False, True, True, False]
    s, ok2 = classical_descriptors("sift", gray, pts)
    assert s.shape == (4, 128) and ok2[1] and ok2[2]
    # Same image content at a point: same descriptor wherever it lies (translation of the image).
    shifted = np.roll(gray, 7, axis=1)
    d2, _ = classical_descriptors("orb", shifted, pts[1:2] + [7.0, 0.0])
    assert np.array_equal(d[1], d2[0])


def _toy_world(root: Path, n: int = 6, size=(64, 160)) -> SyntheticGT:
    """A textured fronto-parallel wall at 10 m seen by a camera sliding along x (independent of the renderer)."""
    h, w = size
    K = np.array([[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]])
    (root / "image_2").mkdir(parents=True)
    (root / "depth").mkdir()
    rng = np.random.default_rng(1)
    tex = cv2.GaussianBlur((rng.random((h, w + 10 * n)) * 255).astype(np.uint8), (3, 3), 0)
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        # shift by 1 m at 10 m depth = 10 px with f = 100
        poses[i, 0, 3] = float(i)
        img = tex[:, 10 * i:10 * i + w]
        cv2.imwrite(str(root / "image_2" / f"{i:06d}.png"), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
        cv2.imwrite(str(root / "depth" / f"{i:06d}.png"), np.full((h, w), 2560, np.uint16))
    np.savetxt(root / "poses.txt", poses[:, :3].reshape(n, 12))
    (root / "calib.txt").write_text("P2: " + " ".join(map(str, np.c_[K, np.zeros(3)].ravel())) + "\n")
    (root / "meta.json").write_text(json.dumps({"size": [h, w], "frames": n}))
    return SyntheticGT.read(root)


def test_score_pairs_prefers_true_descriptors(tmp_path):
    gt = _toy_world(tmp_path / "w")
    assert np.allclose(read_calib_K(tmp_path / "w" / "calib.txt")[0, 0], 100.0)
    pairs = [Pair("day-day", ("day", 0), ("day", 2)), Pair("day-day", ("day", 1), ("day", 3))]
    h, w = gt.size
    # "Perfect" dense maps: an encoding of the wall's own x coordinate, so true matches have distance 0.
    u = np.arange(w, dtype=np.float32)
    maps = {}
    for i in range(4):
        x = (u + 10 * i) / 30.0
        F = np.stack([np.cos(x), np.sin(x)])[:, None, :].repeat(h, 1)
        maps[("day", i)] = F[:, ::2, ::2]  # at half resolution, like the network's
    res = score_pairs(pairs, {"day": gt}, maps, n_points=300, n_neg=10)
    dd = res["day-day"]
    assert dd["pairs"] == 2
    assert dd["featnet"]["auc_global"] > 0.97 and dd["featnet"]["mu_pos"] < 0.05
    assert dd["orb"]["auc_global"] > 0.9 and dd["sift"]["auc_global"] > 0.9
    assert dd["orb"]["points"] == dd["sift"]["points"] == dd["featnet"]["points"] > 0
    # among a frame's 1000 points the exact code is nearest almost always; a code of the image row alone never is
    assert dd["featnet"]["top1_frame"] > 0.9
    flat = {k: np.repeat(np.linspace(0, 1, h, dtype=np.float32)[None, ::2, None], w // 2, axis=2) for k in maps}
    flat = {k: np.concatenate([np.cos(v), np.sin(v)]) for k, v in flat.items()}
    assert score_pairs(pairs, {"day": gt}, flat, n_points=300, n_neg=10)["day-day"]["featnet"]["top1_frame"] < 0.05
    # choose_pairs: day-night partner is the nearest frame when it faces the same way
    p = choose_pairs(gt, gt, 2)
    assert [x.b for x in p if x.kind == "day-night"] == [("night", x.a[1]) for x in p if x.kind == "day-night"]


def test_position_reference_scores_what_pixel_distance_predicts(tmp_path):
    """The "position" row uses the point's coordinates as its descriptor: its true-match distance is the flow,
    and its global AUC is the chance that a describable pixel drawn anywhere lies farther from the source point
    than that flow, counted here over every such pixel instead of the bench's sampled negatives."""
    gt = _toy_world(tmp_path / "w", size=(112, 224))
    h, w = gt.size
    pairs = [Pair("day-day", ("day", 0), ("day", 2))]
    maps = {("day", i): np.zeros((2, h // 2, w // 2), np.float32) for i in (0, 2)}
    rec = score_pairs(pairs, {"day": gt}, maps, n_points=400, n_neg=20)["day-day"]["position"]
    assert np.isclose(rec["mu_pos"], 20.0)  # the wall slides 10 px a frame, two frames apart
    # every method is scored where ORB and SIFT can describe a point (the bench drops the rest for all)
    vv, uu = np.mgrid[0:h, 0:w]
    grid = np.stack([uu.ravel(), vv.ravel()], -1).astype(float)
    gray = cv2.imread(str(gt.image_path(2)), cv2.IMREAD_GRAYSCALE)
    ok = classical_descriptors("orb", gray, grid)[1] & classical_descriptors("sift", gray, grid)[1]
    cand = grid[ok]
    expect = []
    for u, v in cand[::7]:  # a source point at (u + 20, v) in frame 0 matches (u, v) in frame 2
        d_dst = np.hypot(*(cand - (u, v)).T)
        far = np.hypot(*(cand - (u + 20, v)).T) > 20.0
        expect.append(far[d_dst >= 1.0].mean())  # the sampler never draws the true match itself
    assert abs(rec["auc_global"] - np.mean(expect)) < 0.03
    assert 0.5 < rec["auc_global"] < 1.0 and rec["auc_local"] < rec["auc_global"]


def test_features_section_end_to_end(tmp_path, capsys):
    """Renders a tiny world, runs defeat.predict on a tiny random checkpoint, scores SAND: the real pipeline."""
    import torch

    from defeat.checkpoint import make_checkpoint, save_atomic
    from defeat.config import validate
    from defeat.model import DeFeatModel

    cfg = validate({"data": {"size": [64, 192]},
                    "model": {"width": 16, "feat_width": 8, "feat_dims": 8, "feat_blocks": [1, 1, 1, 1]}})
    torch.manual_seed(0)
    ck = save_atomic(make_checkpoint(cfg, 0, DeFeatModel(cfg).state_dict()), tmp_path / "tiny.pt")
    out = tmp_path / "bench"
    rc = main(["--sections", "features", "--checkpoint", str(ck), "--out", str(out), "--data-cache",
               str(tmp_path / "cache"), "--set", "synth_frames=6", "--set", "synth_size=96x320",
               "--set", "feature_pairs=2", "--set", "feature_points=300", "--set", "feature_negatives=8",
               "--set", "diag_frames=2", "--set", "pair_frontends=defeat"])
    assert rc == 0
    rec = json.loads((out / "bench.json").read_text())
    assert "error" not in rec["sections"]["features"], rec["sections"]["features"]
    for key in ("version", "git", "machine", "date", "config", "seconds"):
        assert key in rec
    assert rec["machine"]["cpu_count"] >= 1 and rec["config"]["synth_frames"] == 6
    feats = rec["sections"]["features"]
    for kind in ("day-day", "day-night"):
        for m in ("featnet", "orb", "sift"):
            assert 0.0 <= feats[kind][m]["auc_global"] <= 1.0 and feats[kind][m]["points"] > 0
    md = (out / "bench.md").read_text()
    assert "| features | day-night, featnet | AUC global |" in md
    for cond in ("day", "night"):  # defeat.diagnose on the bench's renders, at the checkpoint's size
        d = feats["diagnostics"][cond]
        assert "error" not in d, d
        assert 0.0 <= d["positional_share"] <= 1.0 and d["size"] == [64, 192] and d["pairs"] == 2
        assert f"| features | synthetic_{cond}, featnet | true match beats same pixel |" in md
    assert "| features | synthetic_day, featnet | L_F argmin translation scale |" in md
    pairs = feats["day_night_pairs"]["defeat"]  # slam.pair_check on the real RobotCar pairs
    assert "error" not in pairs, pairs
    assert [p["pair"] for p in pairs["pairs"]] == [0, 1]
    assert "| features | RobotCar day/night pair 1, featnet | same / other place inliers |" in md
    assert {r["module"] for r in rec["runs"]} >= {"defeat.diagnose", "slam.pair_check"}
    assert "features" in capsys.readouterr().out
    assert any(p.name.startswith("predict_") for p in (out / "logs").iterdir())


def test_feature_diagnostic_and_pair_rows():
    diag = {"positional_share": 0.97, "descriptor_spread": 0.01, "true_match_rate": 0.3, "true_match_points": 1000,
            "min_flow_px": 5.0, "feat_warp_argmin_scale": 0.25, "photo_warp_argmin_scale": 1.0,
            "frames": list(range(12)), "size": [96, 320]}
    pair = {"pair": 0, "same_place": {"matches": 40, "inliers": 30}, "other_place": {"matches": 50, "inliers": 10},
            "inlier_ratio": 3.0}
    s = {"error": "StepError: defeat.predict exited 1", "diagnostics": {"day": diag, "night": {"error": "boom"}},
         "day_night_pairs": {"defeat": {"pairs": [pair], "working_size": [192, 640]}, "sift": {"error": "bang"}}}
    rows = build_rows({"features": s})
    assert "defeat.predict exited" in _rows_by(rows, "features", "SAND", "AUC global")["note"]  # SAND failed alone
    day = "synthetic_day, featnet"
    assert _rows_by(rows, "features", day, "positional share of descriptor variance")["value"] == 0.97
    assert "12 frames at 96x320" in _rows_by(rows, "features", day, "positional share of descriptor variance")["note"]
    assert _rows_by(rows, "features", day, "true match beats same pixel")["value"] == 0.3
    assert _rows_by(rows, "features", day, "descriptor spread")["value"] == 0.01
    got = _rows_by(rows, "features", day, "L_F argmin translation scale")
    assert got["value"] == 0.25 and "L_P (RGB control) argmin 1.0" in got["note"]
    night = [r for r in rows if r["case"] == "synthetic_night, featnet"]
    assert len(night) == 1 and night[0]["value"] is None and "boom" in night[0]["note"]
    case = "RobotCar day/night pair 0, featnet"
    assert _rows_by(rows, "features", case, "F inliers, same place")["value"] == 30
    assert "40 matches at 192x640" in _rows_by(rows, "features", case, "F inliers, same place")["note"]
    assert _rows_by(rows, "features", case, "F inliers, other place")["value"] == 10
    assert _rows_by(rows, "features", case, "same / other place inliers")["value"] == 3.0
    assert "bang" in _rows_by(rows, "features", "RobotCar day/night pairs, sift", "F inliers, same place")["note"]


def test_multisession_rows_and_ratio():
    from eval.bench_report import multisession_rows
    run = lambda ate, cross=0: {"ate_sim3": ate, "loop_closures": 4, "cross_session_closures": cross}  # noqa: E731
    s = {"checkpoint": "demo_xdomain.pt",
         "seeds": {"0": {"day": run(5.0), "night": run(12.0), "night_with_day": run(6.0, 26)},
                   "1": {"day": run(4.0), "night": run(8.0), "night_with_day": run(6.0, 30)},
                   "2": {"day": {"error": "StepError: boom"}, "night": run(9.0),
                         "night_with_day": {"error": "no day run to localise against"}}}}
    rows = multisession_rows(s)
    got = _rows_by(rows, "multisession", "synthetic_night + day, seed 0", "ATE Sim3 [m]")
    assert got["value"] == 6.0 and "26 cross-session" in got["note"]
    assert "boom" in _rows_by(rows, "multisession", "synthetic_day, seed 2", "ATE Sim3 [m]")["note"]
    ratio = _rows_by(rows, "multisession", "synthetic_night, mean over seeds", "ATE with / without the day run")
    assert ratio["value"] == pytest.approx(12.0 / 20.0) and "2 seeds" in ratio["note"]  # seed 2 has no pair
    assert "boom" in multisession_rows({"error": "boom"})[0]["note"]


def test_multisession_is_asked_for_by_name():
    from eval.bench import DEFAULT_SECTIONS, SECTIONS
    assert "multisession" in SECTIONS and "multisession" not in DEFAULT_SECTIONS
    assert BenchConfig().with_overrides(["slam_seeds=3,4"]).slam_seeds == (3, 4)


def test_accuracy_section_runs_kitti_on_the_tuned_configs():
    from eval.bench_sections import accuracy_config
    from slam.config import load_config  # the test may use slam; eval itself does not
    sift, orb = accuracy_config("kitti_07", "sift"), accuracy_config("kitti_07", "orb")
    assert sift.name == "kitti_sift.yaml" and orb.name == "kitti.yaml"
    assert load_config(sift)["track_linking"]["enabled"] is True
    assert load_config(orb)["track_linking"]["ratio"] == 0.7
    assert accuracy_config("kitti_07", "defeat") is None and accuracy_config("synthetic_day", "sift") is None


def test_late_probe_is_the_same_place_on_a_later_lap():
    lap = 37  # frames per lap of a circular drive, three and a half laps
    a = 2 * np.pi * np.arange(130) / lap
    centres = np.stack([10 * np.cos(a), 10 * np.sin(a), np.zeros_like(a)], axis=1)
    late = same_place_probe(centres, early=5, late_from=60, window=4)
    assert late == 5 + 2 * lap  # frame 79: the first revisit at or after frame 60
    best = min(range(60, 127), key=lambda i: np.linalg.norm(centres[i - 1] - centres[4]))
    assert late == best
    with pytest.raises(ValueError, match="drive longer"):
        same_place_probe(centres, early=5, late_from=128, window=4)
    with pytest.raises(ValueError, match="overlap"):
        same_place_probe(centres, early=5, late_from=12, window=4)


def test_a_failed_bare_timing_leaves_the_rest_of_the_speed_section():
    from eval.bench_runner import StepError

    profile = {"size": [96, 320], "forward": {"all_nets_fps": 10.0}, "train": {}}
    acc = {"a": {"defeat": {"fps": 2.0, "working_size": [192, 640]}}}

    def fails(size):
        raise StepError("defeat.profile exited 1")

    s = section_speed(None, profile, acc, bare_fps=fails)
    assert s["slam_over_nets"] == {} and "192x640" in s["bare_errors"]

"""ATE / RPE / association against evo itself (the GPL-3 oracle, used only here) on real trajectories."""
from __future__ import annotations

import copy
import functools
from pathlib import Path

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync as evo_sync
from evo.main_ape import ape as evo_ape
from evo.main_rpe import rpe as evo_rpe
from evo.tools import file_interface as evo_io

from eval.trajectory import evaluate, load_pair

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
EVO = DATA / "trajectories" / "evo_test"
KITTI_GT = DATA / "kitti_odometry" / "poses" / "00.txt"
REL = 1e-6
ALIGNS = ("none", "se3", "sim3", "scale")
# name -> (ground truth, estimate, format)
CASES = {
    "kitti00_orb": (KITTI_GT, EVO / "KITTI_00_ORB.txt", "kitti"),
    "kitti00_sptam": (KITTI_GT, EVO / "KITTI_00_SPTAM.txt", "kitti"),
    "fr2_desk_orb": (EVO / "fr2_desk_groundtruth.txt", EVO / "fr2_desk_ORB.txt", "tum"),
    "fr1_xyz_rgbdslam": (EVO / "freiburg1_xyz-groundtruth.txt", EVO / "freiburg1_xyz-rgbdslam.txt", "tum"),
    "fr1_xyz_orb_mono": (EVO / "freiburg1_xyz-groundtruth.txt", EVO / "freiburg1_xyz-ORB_kf_mono.txt", "tum"),
    "euroc_v102": (EVO / "V102_groundtruth.csv", EVO / "V102.txt", "euroc"),
}
EVO_ALIGN = {"none": (False, False), "se3": (True, False), "sim3": (True, True), "scale": (False, True)}

_MAX_REL: dict[str, float] = {}


def test_data_present():
    # Fails (never skips) when the shared real data is missing.
    for gt, est, _ in CASES.values():
        assert gt.is_file(), f"missing real data file {gt}"
        assert est.is_file(), f"missing real data file {est}"


@functools.lru_cache(maxsize=None)
def _evo_pair(gt: Path, est: Path, fmt: str):
    # Cached: callers only ever hand deep copies to evo, which aligns in place.
    if fmt == "kitti":
        return evo_io.read_kitti_poses_file(str(gt)), evo_io.read_kitti_poses_file(str(est))
    ref = evo_io.read_euroc_csv_trajectory(str(gt)) if fmt == "euroc" else evo_io.read_tum_trajectory_file(str(gt))
    return evo_sync.associate_trajectories(ref, evo_io.read_tum_trajectory_file(str(est)), max_diff=0.01)


@functools.lru_cache(maxsize=None)
def _load(name: str):
    # evo's own files repeat a few timestamps (V102.txt, fr2_desk_groundtruth.txt) and evo keeps each
    # row: the comparison needs the same rows, so the repeats are allowed here (refused by default)
    return load_pair(*CASES[name], allow_duplicate_stamps=True)


def _evo_numbers(ref, est, align: str, delta: float, unit: str, rotation: bool = True) -> dict:
    al, sc = EVO_ALIGN[align]
    evo_unit = evo_metrics.Unit.frames if unit == "frames" else evo_metrics.Unit.meters
    a = evo_ape(copy.deepcopy(ref), copy.deepcopy(est), evo_metrics.PoseRelation.translation_part,
                align=al, correct_scale=sc).stats
    rt = evo_rpe(copy.deepcopy(ref), copy.deepcopy(est), evo_metrics.PoseRelation.translation_part,
                 delta=delta, delta_unit=evo_unit, align=al, correct_scale=sc).stats
    out = dict(ate_rmse=a["rmse"], ate_mean=a["mean"], ate_median=a["median"], ate_max=a["max"],
               rpe_trans_rmse=rt["rmse"], n_poses=est.num_poses)
    if rotation:
        out["rpe_rot_deg_rmse"] = evo_rpe(
            copy.deepcopy(ref), copy.deepcopy(est), evo_metrics.PoseRelation.rotation_angle_deg,
            delta=delta, delta_unit=evo_unit, align=al, correct_scale=sc).stats["rmse"]
    return out


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


@pytest.mark.parametrize("name", list(CASES))
def test_matches_evo_every_alignment(name):
    gt_path, est_path, fmt = CASES[name]
    ref, est = _evo_pair(gt_path, est_path, fmt)
    gt, mine_est, ids = _load(name)
    assert ids is None
    evo_rot = {}
    # Association picks the same poses as evo's.
    np.testing.assert_array_equal(gt[:, :3, 3], ref.positions_xyz)
    np.testing.assert_array_equal(mine_est[:, :3, 3], est.positions_xyz)
    for align in ALIGNS:
        ours = evaluate(gt, mine_est, align=align)
        # evo's rotation RPE costs ~1.7 s on KITTI 00; the relative rotations do not depend
        # on the alignment (it left-multiplies every pose by one rotation), so on KITTI
        # evo runs it for none and sim3, and se3 / scale are checked against those values.
        slow = fmt == "kitti" and align in ("se3", "scale")
        theirs = _evo_numbers(ref, est, align, 1, "frames", rotation=not slow)
        if slow:
            theirs["rpe_rot_deg_rmse"] = evo_rot["none" if align == "se3" else "sim3"]
        evo_rot[align] = theirs["rpe_rot_deg_rmse"]
        assert ours["n_poses"] == theirs["n_poses"]
        for key, want in theirs.items():
            if key == "n_poses":
                continue
            r = _rel(ours[key], want)
            _MAX_REL[f"{name}/{align}/{key}"] = r
            assert r <= REL, f"{name} {align} {key}: ours {ours[key]!r} evo {want!r} (rel {r:.2e})"


@pytest.mark.parametrize("name,delta", [("kitti00_orb", 20.0), ("fr2_desk_orb", 0.2), ("euroc_v102", 0.5)])
@pytest.mark.parametrize("align", ["se3", "sim3"])
def test_rpe_delta_in_metres_matches_evo(name, delta, align):
    ref, est = _evo_pair(*CASES[name])
    gt, e, _ = _load(name)
    ours = evaluate(gt, e, align=align, delta=delta, delta_unit="m")
    theirs = _evo_numbers(ref, est, align, delta, "m")
    for key in ("rpe_trans_rmse", "rpe_rot_deg_rmse"):
        r = _rel(ours[key], theirs[key])
        _MAX_REL[f"{name}/{align}/{key}/{delta}m"] = r
        assert r <= REL, f"{name} {align} {key} delta {delta} m: ours {ours[key]} evo {theirs[key]}"


def test_rpe_delta_frames_matches_evo():
    ref, est = _evo_pair(*CASES["kitti00_sptam"])
    gt, e, _ = _load("kitti00_sptam")
    ours = evaluate(gt, e, align="sim3", delta=10)
    theirs = _evo_numbers(ref, est, "sim3", 10, "frames")
    assert _rel(ours["rpe_trans_rmse"], theirs["rpe_trans_rmse"]) <= REL
    assert _rel(ours["rpe_rot_deg_rmse"], theirs["rpe_rot_deg_rmse"]) <= REL


def test_sim3_scale_matches_evo():
    ref, est = _evo_pair(*CASES["fr1_xyz_orb_mono"])
    r, t, s = copy.deepcopy(est).align(ref, correct_scale=True)
    gt, e, _ = _load("fr1_xyz_orb_mono")
    ours = evaluate(gt, e, align="sim3")
    assert _rel(ours["scale"], s) <= REL
    assert evaluate(gt, e, align="se3")["scale"] == 1.0


def test_report_max_relative_difference():
    # Runs after the comparisons above (file order); prints the figure the report quotes.
    assert _MAX_REL, "the evo comparisons did not run"
    worst = max(_MAX_REL, key=_MAX_REL.get)
    print(f"\nmax relative difference to evo over {len(_MAX_REL)} numbers: {_MAX_REL[worst]:.3e} ({worst})")
    assert _MAX_REL[worst] <= REL

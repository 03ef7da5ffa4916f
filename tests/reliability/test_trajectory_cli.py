"""Bad input to ``python -m eval.trajectory``: refused with the file, line and rule, never scored."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from reliability_helpers import UNWRITABLE, call, refused, snapshot
from eval.trajectory.__main__ import main

N = 8


def _poses(n: int = N) -> np.ndarray:
    """A bending path with turning cameras (Sim(3) alignment is well posed on it)."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_euler("y", np.linspace(0, 0.5, n)[:, None]).as_matrix()
    T[:, :3, 3] = np.stack([np.sin(np.arange(n) / 3.0), 0.1 * np.arange(n), np.arange(n, dtype=float)], 1)
    return T


def _kitti(path: Path, poses: np.ndarray) -> Path:
    path.write_text("".join(" ".join(f"{x:.12e}" for x in T[:3].reshape(-1)) + "\n" for T in poses))
    return path


def _tum(path: Path, stamps, poses: np.ndarray, quat=None) -> Path:
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat() if quat is None else np.asarray(quat)
    rows = [f"{float(t)!r} {p[0]} {p[1]} {p[2]} {a} {b} {c} {d}" for t, p, (a, b, c, d) in zip(stamps, poses[:, :3, 3], q)]
    path.write_text("\n".join(rows) + "\n")
    return path


def _euroc(path: Path, stamps_ns, poses: np.ndarray) -> Path:
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x y z w
    rows = [f"{int(t)},{p[0]},{p[1]},{p[2]},{w},{x},{y},{z}" for t, p, (x, y, z, w) in zip(stamps_ns, poses[:, :3, 3], q)]
    path.write_text("#timestamp,px,py,pz,qw,qx,qy,qz\n" + "\n".join(rows) + "\n")
    return path


@pytest.fixture
def kitti_gt(tmp_path: Path) -> Path:
    return _kitti(tmp_path / "gt.txt", _poses())


def _bad_rotation(kind: str) -> np.ndarray:
    P = _poses()
    if kind == "shear":
        P[3, 0, 1] += 0.2
    elif kind == "reflection":
        P[3, :3, 0] *= -1
    elif kind == "scaled":
        P[3, :3, :3] *= 2.0
    elif kind == "zero":
        P[3, :3, :3] = 0.0
    return P


@pytest.mark.parametrize("kind", ["shear", "reflection", "scaled", "zero"])
def test_kitti_estimate_whose_rotation_is_not_one(kind, tmp_path, kitti_gt, capsys):
    est = _kitti(tmp_path / "est.txt", _bad_rotation(kind))
    res = call(main, ["--gt", kitti_gt, "--est", est], capsys)
    refused(res, "line 4", "tolerance", "reflection" if kind == "reflection" else "not a rotation")


def test_kitti_ground_truth_with_a_shear(tmp_path, capsys):
    gt = _kitti(tmp_path / "gt.txt", _bad_rotation("shear"))
    est = _kitti(tmp_path / "est.txt", _poses())
    refused(call(main, ["--gt", gt, "--est", est], capsys), "gt.txt", "line 4")


def test_kitti_rounded_rotations_are_accepted(tmp_path, capsys):
    P = _poses()
    rows = "".join(" ".join(f"{x:.5f}" for x in T[:3].reshape(-1)) + "\n" for T in P)  # 5 decimals
    (tmp_path / "gt.txt").write_text(rows)
    res = call(main, ["--gt", tmp_path / "gt.txt", "--est", _kitti(tmp_path / "est.txt", P), "--json"], capsys)
    assert res.rc == 0 and '"ate_rmse"' in res.out


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_kitti_non_finite_value(value, tmp_path, kitti_gt, capsys):
    est = _kitti(tmp_path / "est.txt", _poses())
    lines = est.read_text().splitlines()
    lines[2] = " ".join([value] + lines[2].split()[1:])
    est.write_text("\n".join(lines) + "\n")
    refused(call(main, ["--gt", kitti_gt, "--est", est], capsys), "line 3", "nan or infinite")


def test_kitti_duplicate_frame_index(tmp_path, kitti_gt, capsys):
    rows = [f"{i} " + " ".join(f"{x:.9e}" for x in T[:3].reshape(-1)) for i, T in zip([0, 1, 1, 2], _poses(4))]
    (tmp_path / "est.txt").write_text("\n".join(rows) + "\n")
    refused(call(main, ["--gt", kitti_gt, "--est", tmp_path / "est.txt"], capsys), "line 3", "does not increase")


@pytest.mark.parametrize("fmt", ["tum", "euroc"])
@pytest.mark.parametrize("order", ["duplicate", "decreasing"])
def test_timestamps_that_repeat_or_go_back(fmt, order, tmp_path, capsys):
    stamps = np.arange(N, dtype=float) * 0.1 + 100.0
    stamps[4] = stamps[3] if order == "duplicate" else stamps[2]
    P = _poses()
    good = _tum(tmp_path / "gt.txt", np.arange(N) * 0.1 + 100.0, P)
    if fmt == "tum":
        bad = _tum(tmp_path / "est.txt", stamps, P)
        argv = ["--gt", good, "--est", bad]
    else:
        bad = _euroc(tmp_path / "gt.csv", stamps * 1e9, P)
        argv = ["--gt", bad, "--est", good, "--format", "euroc"]
    res = call(main, argv, capsys)
    refused(res, "repeats" if order == "duplicate" else "goes back", "line 5" if fmt == "tum" else "line 6")


def test_duplicate_stamps_kept_on_request(tmp_path, capsys):
    stamps = np.arange(N) * 0.1 + 100.0
    stamps[4] = stamps[3]
    P = _poses()
    gt, est = _tum(tmp_path / "gt.txt", np.arange(N) * 0.1 + 100.0, P), _tum(tmp_path / "est.txt", stamps, P)
    assert call(main, ["--gt", gt, "--est", est, "--allow-duplicate-stamps"], capsys).rc == 0
    stamps[4] = stamps[2]  # going back stays refused
    _tum(est, stamps, P)
    refused(call(main, ["--gt", gt, "--est", est, "--allow-duplicate-stamps"], capsys), "goes back")


@pytest.mark.parametrize("quat,words", [([0, 0, 0, 0], "zero quaternion"), ([0, 0, 0, 2.0], "norm 2"),
                                        ([0.1, 0.2, 0.3, 5.0], "column")])
def test_tum_quaternion_that_is_not_a_rotation(quat, words, tmp_path, capsys):
    P = _poses()
    q = Rotation.from_matrix(P[:, :3, :3]).as_quat()
    q[2] = quat
    stamps = np.arange(N) * 0.1
    gt, est = _tum(tmp_path / "gt.txt", stamps, P), _tum(tmp_path / "est.txt", stamps, P, q)
    refused(call(main, ["--gt", gt, "--est", est], capsys), "line 3", words)


def test_tum_nan_timestamp(tmp_path, capsys):
    stamps = np.arange(N) * 0.1
    P = _poses()
    gt = _tum(tmp_path / "gt.txt", stamps, P)
    est = _tum(tmp_path / "est.txt", [float("nan")] + list(stamps[1:]), P)
    refused(call(main, ["--gt", gt, "--est", est], capsys), "line 1", "nan")


@pytest.mark.parametrize("argv,words", [
    (["--delta", "0"], "--delta"), (["--delta", "-1"], "--delta"), (["--delta", "nan"], "finite"),
    (["--delta", "1.5"], "whole number"), (["--max-diff", "-0.1"], "--max-diff"), (["--max-diff", "inf"], "finite"),
    (["--align", "affine"], "--align"), (["--format", "csv"], "--format"), (["--delta-unit", "s"], "--delta-unit"),
])
def test_bad_option_values(argv, words, tmp_path, kitti_gt, capsys):
    est = _kitti(tmp_path / "est.txt", _poses())
    refused(call(main, ["--gt", kitti_gt, "--est", est, *argv], capsys), words)


def test_plot_path_that_is_a_folder_or_unwritable(tmp_path, kitti_gt, capsys, user_folder):
    est = _kitti(tmp_path / "est.txt", _poses())
    before = snapshot(user_folder)
    refused(call(main, ["--gt", kitti_gt, "--est", est, "--plot", user_folder], capsys), "is a folder")
    refused(call(main, ["--gt", kitti_gt, "--est", est, "--plot", UNWRITABLE / "p.png"], capsys), "cannot write")
    refused(call(main, ["--gt", kitti_gt, "--est", est, "--plot", user_folder / "notes.txt" / "p.png"], capsys),
            "is a file")
    refused(call(main, ["--gt", kitti_gt, "--est", est, "--plot", tmp_path / "p.txt"], capsys), ".png")
    assert snapshot(user_folder) == before


def test_missing_binary_empty_and_short_files(tmp_path, kitti_gt, capsys):
    refused(call(main, ["--gt", kitti_gt, "--est", tmp_path / "none.txt"], capsys), "not found")
    (tmp_path / "bin.txt").write_bytes(bytes(range(256)) * 4)
    refused(call(main, ["--gt", kitti_gt, "--est", tmp_path / "bin.txt"], capsys), "not a text file")
    (tmp_path / "empty.txt").write_text("# nothing\n")
    refused(call(main, ["--gt", kitti_gt, "--est", tmp_path / "empty.txt", "--format", "kitti"], capsys), "no poses")
    est = _kitti(tmp_path / "short.txt", _poses(N - 2))
    refused(call(main, ["--gt", kitti_gt, "--est", est], capsys), f"{N - 2} poses")


def test_degenerate_estimate_cannot_be_aligned(tmp_path, kitti_gt, capsys):
    P = _poses()
    P[:, :3, 3] = 0.0  # every position the same
    est = _kitti(tmp_path / "est.txt", P)
    refused(call(main, ["--gt", kitti_gt, "--est", est, "--align", "sim3"], capsys), "degenerate")


def test_good_input_still_scores(tmp_path, kitti_gt, capsys):
    res = call(main, ["--gt", kitti_gt, "--est", _kitti(tmp_path / "est.txt", _poses()), "--plot", tmp_path / "p.png"],
               capsys)
    assert res.rc == 0 and (tmp_path / "p.png").stat().st_size > 0
    assert not list(tmp_path.glob(".p.png.*"))  # the temporary sibling is gone

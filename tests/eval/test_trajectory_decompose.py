"""ATE decomposition against a reference built in world coordinates with plain loops."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval.trajectory import evaluate, read_kitti
from eval.trajectory.decompose import (decompose, with_reference_rotations, with_reference_step_lengths,
                                       with_reference_translations)


def _drive(n: int = 40, seed: int = 0) -> np.ndarray:
    """(n, 4, 4) a curving drive: yaw and small pitch/roll wobble, forward steps of varying length."""
    rng = np.random.default_rng(seed)
    T = [np.eye(4)]
    for _ in range(n - 1):
        S = np.eye(4)
        S[:3, :3] = Rotation.from_rotvec(rng.normal(0, [0.005, 0.05, 0.005])).as_matrix()
        S[:3, 3] = [rng.normal(0, 0.05), rng.normal(0, 0.02), rng.uniform(0.3, 1.5)]
        T.append(T[-1] @ S)
    return np.stack(T)


def _perturb(gt: np.ndarray, seed: int, rot: float, trans: float) -> np.ndarray:
    """gt with every step's rotation perturbed by ``rot`` rad and translation by ``trans`` (relative)."""
    rng = np.random.default_rng(seed)
    est = [gt[0].copy()]
    for a, b in zip(gt[:-1], gt[1:]):
        S = np.linalg.inv(a) @ b
        S[:3, :3] = S[:3, :3] @ Rotation.from_rotvec(rng.normal(0, rot, 3)).as_matrix()
        S[:3, 3] = S[:3, 3] * rng.uniform(0.5, 2.0) + rng.normal(0, trans, 3)
        est.append(est[-1] @ S)
    return np.stack(est)


def _positions_step_lengths_loop(gt, est):
    """Reference for with_reference_step_lengths: walk the estimate's world directions with gt lengths."""
    p = [est[0][:3, 3].copy()]
    for k in range(len(est) - 1):
        d = est[k + 1][:3, 3] - est[k][:3, 3]
        length = np.sqrt(sum((gt[k + 1][i, 3] - gt[k][i, 3]) ** 2 for i in range(3)))
        p.append(p[-1] + d / np.linalg.norm(d) * length)
    return np.array(p)


def test_step_lengths_match_world_walk():
    gt = _drive()
    est = _perturb(gt, 1, 0.01, 0.05)
    out = with_reference_step_lengths(gt, est)
    np.testing.assert_allclose(out[:, :3, 3], _positions_step_lengths_loop(gt, est), atol=1e-9)
    np.testing.assert_allclose(out[:, :3, :3], est[:, :3, :3], atol=1e-9)  # rotations untouched
    steps = np.linalg.norm(np.diff(out[:, :3, 3], axis=0), axis=1)
    np.testing.assert_allclose(steps, np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1), rtol=1e-9)


@pytest.mark.parametrize("fn,kind", [(with_reference_step_lengths, "scale"),
                                     (with_reference_translations, "translation"),
                                     (with_reference_rotations, "rotation")])
def test_replacing_the_only_error_recovers_ground_truth(fn, kind):
    """An estimate wrong only in the replaced part comes back as the ground truth."""
    gt = _drive(seed=2)
    rng = np.random.default_rng(3)
    est = [gt[0].copy()]
    for a, b in zip(gt[:-1], gt[1:]):
        S = np.linalg.inv(a) @ b
        if kind == "scale":
            S[:3, 3] *= rng.uniform(0.5, 2.0)
        elif kind == "translation":
            S[:3, 3] += rng.normal(0, 0.1, 3)
        else:  # the step's translation (direction and length) stays exact
            S[:3, :3] = S[:3, :3] @ Rotation.from_rotvec(rng.normal(0, 0.02, 3)).as_matrix()
        est.append(est[-1] @ S)
    est = np.stack(est)
    assert evaluate(gt, est)["ate_rmse"] > 0.05
    assert evaluate(gt, fn(gt, est))["ate_rmse"] < 1e-9


def test_decompose_real_trajectory(data_root):
    """A real published KITTI 09 estimate: each replacement helps, and ``as_is`` is the plain ATE."""
    gt, _ = read_kitti(data_root / "kitti_odometry" / "poses" / "09.txt")
    est, _ = read_kitti(data_root / "trajectories" / "kitti_odom_eval_examples" / "example_0" / "09.txt")
    gt, est = gt[:400], est[:400]
    parts = decompose(gt, est)
    assert parts["as_is"] == pytest.approx(evaluate(gt, est)["ate_rmse"], rel=1e-12)
    assert all(parts[k] < parts["as_is"] for k in parts if k != "as_is")


def test_decompose_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="same N"):
        decompose(_drive(10), _drive(9))


def test_cli_decompose(tmp_path, capsys):
    import json

    from eval.trajectory import write_kitti
    from eval.trajectory.__main__ import main

    gt = _drive(30, seed=4)
    est = _perturb(gt, 5, 0.005, 0.02)
    write_kitti(tmp_path / "gt.txt", gt)
    write_kitti(tmp_path / "est.txt", est)
    assert main(["--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt"), "--decompose", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    want = decompose(gt, est)
    for k in ("reference_step_lengths", "reference_translations", "reference_rotations"):
        assert out[f"ate_rmse_{k}"] == pytest.approx(want[k], rel=1e-6)
    assert out["ate_rmse"] == pytest.approx(want["as_is"], rel=1e-6)

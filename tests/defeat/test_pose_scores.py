"""PoseNet's pose scores against hand-built poses: right, read off the scene, the wrong way round."""
from __future__ import annotations

import numpy as np
import pytest

from defeat.pose_scores import pose_scores


def _T(yaw_deg: float, t: tuple[float, float, float]) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = t
    return T


TRUE = np.stack([_T(0.0, (0, 0, -1.0)), _T(4.0, (0.05, 0, -0.9)), _T(5.0, (0.05, 0, -0.9)), _T(0.2, (0, 0, -1.1))])


def test_a_perfect_posenet():
    rev = np.stack([np.linalg.inv(T) for T in TRUE])
    r = pose_scores(TRUE, rev, TRUE)
    assert r["pose_rotation_gain"] == pytest.approx(1.0) and r["pose_turning_pairs"] == 2
    assert r["pose_cycle_ratio"] == pytest.approx(0.0, abs=1e-12)


def test_a_pose_read_off_the_scene():
    """The same transform whichever way the pair is read, half the turn and the wrong way round."""
    pred = np.stack([_T(-0.5 * _yaw(T), (0, 0, -0.01)) for T in TRUE])
    r = pose_scores(pred, pred, TRUE)
    assert r["pose_rotation_gain"] == pytest.approx(-0.5)
    assert r["pose_cycle_ratio"] == pytest.approx(2.0, rel=1e-3)  # twice the step (the small rotation bends it)


def test_no_turning_pair_gives_no_gain():
    flat = np.stack([_T(0.0, (0, 0, -1.0))] * 3)
    assert pose_scores(flat, flat, flat)["pose_rotation_gain"] is None


def test_shapes_are_checked():
    with pytest.raises(ValueError, match="must be"):
        pose_scores(TRUE, TRUE[:2], TRUE)


def _yaw(T: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(T[0, 2], T[2, 2])))

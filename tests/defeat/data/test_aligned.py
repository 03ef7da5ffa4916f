"""Aligned day/night frame pairs: partner choice, relative poses, swapping, and bad runs."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from defeat.data.aligned import AlignedPairs, nearest_partners
from defeat.data.errors import DatasetError
from defeat.data.registry import open_sequence
from defeat.data.synthetic import generate
from defeat.losses.cross_domain import aligned_correspondences

SIZE = (64, 192)


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    root = tmp_path_factory.mktemp("aligned")
    return {c: open_sequence(generate(root / c, 8, c, seed=3, size=SIZE)) for c in ("day", "night")}


def _random_poses(n, rng):
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.3).as_matrix()
    out[:, :3, 3] = rng.uniform(-3, 3, (n, 3))
    return out


def test_nearest_partners_match_a_brute_force_search():
    rng = np.random.default_rng(0)
    A, B = _random_poses(30, rng), _random_poses(40, rng)
    got = dict(nearest_partners(A, B, max_dist=2.0, max_angle_deg=25.0))
    for i in range(len(A)):
        best, best_d = None, np.inf
        for j in range(len(B)):
            cosang = float(A[i, :3, 2] @ B[j, :3, 2])
            d = float(np.linalg.norm(A[i, :3, 3] - B[j, :3, 3]))
            if np.degrees(np.arccos(np.clip(cosang, -1, 1))) <= 25.0 and d < best_d:
                best, best_d = j, d
        if best is not None and best_d <= 2.0:
            assert got[i] == best
        else:
            assert i not in got
    assert 0 < len(got) < len(A)


def test_pairs_carry_relative_pose_and_swap_inverts_it(town):
    day, night = town["day"], town["night"]
    pairs = AlignedPairs([(day, night)], (32, 96), max_dist=3.0, max_angle_deg=15.0)
    expect = nearest_partners(day.poses, night.poses, 3.0, 15.0)
    assert len(pairs) == len(expect) > 0
    b = pairs.batch([0, 1], swap=torch.tensor([False, True]))
    assert b["image_a"].shape == (2, 3, 32, 96) and b["depth_a"].shape == (2, 1, 32, 96)
    (i0, j0), (i1, j1) = expect[0], expect[1]
    np.testing.assert_allclose(b["T_b_a"][0].double().numpy(), np.linalg.inv(night.poses[j0]) @ day.poses[i0], atol=1e-5)
    np.testing.assert_allclose(b["T_b_a"][1].double().numpy(), np.linalg.inv(day.poses[i1]) @ night.poses[j1], atol=1e-5)
    plain = pairs.batch([1])
    assert torch.equal(b["image_a"][1], plain["image_b"][0]) and torch.equal(b["depth_b"][1], plain["depth_a"][0])


def test_within_run_pairs_are_added_with_their_relative_pose(town):
    day, night = town["day"], town["night"]
    cross = len(nearest_partners(day.poses, night.poses, 3.0, 15.0))
    pairs = AlignedPairs([(day, night)], (32, 96), within_gap=2)
    assert len(pairs) == cross + (len(day) - 2) + (len(night) - 2)
    b = pairs.batch([cross, len(pairs) - 1])  # first within-day pair (0, 2), last within-night pair
    np.testing.assert_allclose(b["T_b_a"][0].double().numpy(), np.linalg.inv(day.poses[2]) @ day.poses[0], atol=1e-5)
    n = len(night)
    np.testing.assert_allclose(b["T_b_a"][1].double().numpy(), np.linalg.inv(night.poses[n - 1]) @ night.poses[n - 3],
                               atol=1e-5)


def test_ground_truth_correspondences_of_the_two_runs_mostly_agree(town):
    """Day and night share the town's geometry: most pixels of a pair see the same surface."""
    pairs = AlignedPairs([(town["day"], town["night"])], (32, 96))
    b = pairs.batch(list(range(len(pairs))))
    _, valid = aligned_correspondences(b["depth_a"], b["depth_b"], b["T_b_a"], b["K"], depth_tol=0.05, max_depth=60.0)
    assert valid.float().mean() > 0.3


def test_runs_without_depth_or_with_other_cameras_are_refused(town, data_root):
    kitti = open_sequence("kitti_07", data_root=data_root, stop=5)
    with pytest.raises(DatasetError, match="depth"):
        AlignedPairs([(kitti, kitti)], (32, 96))
    small = open_sequence(generate(town["day"].root.parent / "small", 4, "night", seed=3, size=(32, 96)))
    with pytest.raises(DatasetError, match="different cameras"):
        AlignedPairs([(town["day"], small)], (32, 96))

"""SAND feature metrics against brute-force loops, plus the identical / random sanity checks."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval.features import (correspondences_from_depth, hamming_distance, l2_distance, sample_descriptors,
                           sample_negatives, sand_from_distances, sand_metrics, top1_rate)


def _unit_map(n, h, w, seed):
    F = np.random.default_rng(seed).normal(size=(n, h, w))
    return F / np.linalg.norm(F, axis=0, keepdims=True)


def test_sand_from_distances_matches_loops():
    rng = np.random.default_rng(0)
    d_pos = rng.integers(0, 6, 40).astype(float)  # small integers: plenty of ties
    d_neg = rng.integers(0, 8, (40, 13)).astype(float)
    d_neg[3, 5] = np.nan
    wins = n = 0.0
    negs = []
    for i in range(40):
        for j in range(13):
            if np.isnan(d_neg[i, j]):
                continue
            negs.append(d_neg[i, j])
            wins += 1.0 if d_neg[i, j] > d_pos[i] else 0.5 if d_neg[i, j] == d_pos[i] else 0.0
            n += 1
    mu_pos, mu_neg, auc = sand_from_distances(d_pos, d_neg)
    assert mu_pos == pytest.approx(d_pos.mean()) and mu_neg == pytest.approx(np.mean(negs))
    assert auc == pytest.approx(wins / n)


def test_top1_rate_matches_a_loop_with_ties_and_missing_candidates():
    rng = np.random.default_rng(3)
    d_pos = rng.integers(0, 5, 30).astype(float)
    d_cand = rng.integers(0, 9, (30, 7)).astype(float)
    d_cand[4, 2] = np.nan
    d_cand[9] = np.nan                                  # no candidates: the row is left out
    hits = rows = 0
    for i in range(30):
        present = [c for c in d_cand[i] if not np.isnan(c)]
        if not present:
            continue
        rows += 1
        hits += all(d_pos[i] < c for c in present)     # a tie is a miss
    assert top1_rate(d_pos, d_cand) == pytest.approx(hits / rows)
    with pytest.raises(ValueError):
        top1_rate(d_pos, np.full((30, 7), np.nan))
    with pytest.raises(ValueError):
        top1_rate(d_pos, d_cand[:5])


def test_hamming_matches_bit_counting():
    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, (5, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (5, 4, 32), dtype=np.uint8)
    got = hamming_distance(a[:, None, :], b)
    want = [[sum(bin(int(x) ^ int(y)).count("1") for x, y in zip(a[i], b[i, j])) for j in range(4)]
            for i in range(5)]
    np.testing.assert_array_equal(got, want)


def test_bilinear_sampling_against_formula():
    F = _unit_map(3, 6, 7, 2)
    pts = np.array([[2.25, 3.5], [0.0, 0.0], [6.0, 5.0], [-3.0, 2.0], [np.nan, 1.0]])
    got = sample_descriptors(F, pts)
    u, v = 2.25, 3.5
    want0 = (F[:, 3, 2] * 0.75 * 0.5 + F[:, 3, 3] * 0.25 * 0.5 + F[:, 4, 2] * 0.75 * 0.5
             + F[:, 4, 3] * 0.25 * 0.5)
    np.testing.assert_allclose(got[0], want0)
    np.testing.assert_allclose(got[1], F[:, 0, 0])
    np.testing.assert_allclose(got[2], F[:, 5, 6])
    np.testing.assert_allclose(got[3], F[:, 2, 0])  # border padding
    assert np.isnan(got[4]).all()


def test_negatives_respect_radius_bounds_and_seed():
    dst = np.array([[2.0, 3.0], [30.0, 20.0], [59.0, 39.0]])
    loc = sample_negatives(dst, (40, 60), 50, radius=25, seed=3)
    assert loc.shape == (3, 50, 2) and not np.isnan(loc).any()
    r = np.linalg.norm(loc - dst[:, None], axis=-1)
    assert r.max() <= 25 and r.min() >= 1
    assert loc[..., 0].min() >= 0 and loc[..., 0].max() <= 59 and loc[..., 1].max() <= 39
    np.testing.assert_array_equal(loc, sample_negatives(dst, (40, 60), 50, radius=25, seed=3))
    glob = sample_negatives(dst, (40, 60), 50, seed=4)
    assert np.linalg.norm(glob - dst[:, None], axis=-1).max() > 25


def test_identical_maps_give_auc_one_and_random_maps_about_half():
    F = _unit_map(8, 48, 64, 5)
    yy, xx = np.mgrid[4:44:3, 4:60:3]
    pts = np.stack([xx.ravel(), yy.ravel()], -1).astype(float)
    same = sand_metrics(F, F.copy(), pts, pts, n_neg=20, seed=0)
    assert same["mu_pos"] == 0.0 and same["auc_global"] == 1.0 and same["auc_local"] == 1.0
    rnd = sand_metrics(F, _unit_map(8, 48, 64, 6), pts, pts, n_neg=20, seed=0)
    assert abs(rnd["auc_global"] - 0.5) < 0.03 and abs(rnd["auc_local"] - 0.5) < 0.03
    assert rnd["mu_pos"] == pytest.approx(np.sqrt(2), rel=0.05)


def test_sand_metrics_matches_core_on_its_negatives():
    F1, F2 = _unit_map(4, 30, 40, 7), _unit_map(4, 30, 40, 8)
    src = np.array([[3.0, 4.0], [10.5, 7.25], [38.0, 29.0]])
    dst = src + np.array([0.5, -0.25])
    got = sand_metrics(F1, F2, src, dst, n_neg=7, local_radius=5, seed=11)
    neg = sample_negatives(dst, (30, 40), 7, radius=5, seed=12)
    d1 = np.array([sample_descriptors(F1, s[None])[0] for s in src])
    d_pos = np.array([np.linalg.norm(d1[i] - sample_descriptors(F2, dst[i][None])[0]) for i in range(3)])
    d_neg = np.array([[np.linalg.norm(d1[i] - sample_descriptors(F2, neg[i, j][None])[0]) for j in range(7)]
                      for i in range(3)])
    _, mu_neg, auc = sand_from_distances(d_pos, d_neg)
    assert got["mu_neg_local"] == pytest.approx(mu_neg) and got["auc_local"] == pytest.approx(auc)
    assert got["mu_pos"] == pytest.approx(d_pos.mean())
    assert l2_distance(d1, d1).max() == 0.0


def test_correspondences_match_per_pixel_projection():
    h, w = 12, 16
    K = np.array([[14.0, 0, 7.5], [0, 13.0, 5.5], [0, 0, 1]])
    rng = np.random.default_rng(9)
    depth1 = rng.uniform(2.0, 6.0, (h, w))
    depth1[0, 0] = 0.0
    depth1[1, 1] = np.nan
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.02, -0.1, 0.03]).as_matrix()
    T[:3, 3] = [0.4, -0.1, 0.2]
    want_src, want_dst = [], []
    Kinv = np.linalg.inv(K)
    for v in range(h):
        for u in range(w):
            z = depth1[v, u]
            if not (np.isfinite(z) and z > 0):
                continue
            X = T[:3, :3] @ (z * Kinv @ np.array([u, v, 1.0])) + T[:3, 3]
            if X[2] <= 0:
                continue
            x = K @ X
            u2, v2 = x[0] / x[2], x[1] / x[2]
            if 0 <= u2 <= w - 1 and 0 <= v2 <= h - 1:
                want_src.append((u, v))
                want_dst.append((u2, v2))
    src, dst = correspondences_from_depth(depth1, K, T)
    assert len(want_src) > 20
    np.testing.assert_array_equal(src, np.array(want_src, float))
    np.testing.assert_allclose(dst, np.array(want_dst), rtol=1e-12)


def test_occlusion_drops_hidden_points():
    h, w = 10, 10
    K = np.array([[10.0, 0, 4.5], [0, 10.0, 4.5], [0, 0, 1]])
    depth = np.full((h, w), 5.0)
    T = np.eye(4)  # same camera: every pixel maps to itself
    src, dst = correspondences_from_depth(depth, K, T, depth2=depth)
    assert len(src) == h * w
    np.testing.assert_allclose(src, dst, atol=1e-12)
    occluder = depth.copy()
    occluder[2:5, 3:7] = 2.0  # something nearer covers these pixels in image 2
    src, dst = correspondences_from_depth(depth, K, T, depth2=occluder)
    assert len(src) == h * w - 12
    assert not ((src[:, 0] >= 3) & (src[:, 0] < 7) & (src[:, 1] >= 2) & (src[:, 1] < 5)).any()

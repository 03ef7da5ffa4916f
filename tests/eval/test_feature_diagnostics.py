"""eval.feature_diagnostics against brute-force references and the cases that define the scores."""
from __future__ import annotations

import numpy as np
import pytest

from eval.feature_diagnostics import descriptor_spread, positional_share, true_match_counts, true_match_rate


def _share_brute(desc: np.ndarray) -> float:
    """1 - within-pixel / total sum of squares, by explicit loops (the ANOVA identity, not the formula used)."""
    N, n, H, W = desc.shape
    mu = np.zeros(n)
    for t in range(N):
        for y in range(H):
            for x in range(W):
                mu += desc[t, :, y, x]
    mu /= N * H * W
    total = within = 0.0
    for y in range(H):
        for x in range(W):
            m = sum(desc[t, :, y, x] for t in range(N)) / N
            for t in range(N):
                total += float(np.sum((desc[t, :, y, x] - mu) ** 2))
                within += float(np.sum((desc[t, :, y, x] - m) ** 2))
    return 1.0 - within / total


def _bilinear_brute(F: np.ndarray, u: float, v: float) -> np.ndarray:
    """One bilinear sample with the border clamped, written out per neighbour."""
    _, h, w = F.shape
    u, v = min(max(u, 0.0), w - 1.0), min(max(v, 0.0), h - 1.0)
    x0, y0 = int(np.floor(u)), int(np.floor(v))
    x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
    a, b = u - x0, v - y0
    return ((1 - a) * (1 - b) * F[:, y0, x0] + a * (1 - b) * F[:, y0, x1]
            + (1 - a) * b * F[:, y1, x0] + a * b * F[:, y1, x1])


def test_positional_share_matches_brute_force():
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(4, 3, 5, 6)) + rng.normal(size=(1, 3, 5, 6))  # half positional, half per frame
    got = positional_share(desc)
    assert got == pytest.approx(_share_brute(desc), rel=1e-10)
    assert 0.3 < got < 0.8


def test_positional_code_gives_one_and_noise_gives_one_over_n():
    rng = np.random.default_rng(1)
    v, u = np.mgrid[0:24, 0:40] / 10.0
    code = np.stack([np.sin(u), np.cos(u), np.sin(v), np.cos(v + u)])  # a function of (u, v) only
    frames = np.repeat(code[None], 6, axis=0) + 1e-3 * rng.normal(size=(6, 4, 24, 40))
    assert positional_share(frames) > 0.999
    noise = rng.normal(size=(20, 8, 24, 40))
    assert positional_share(noise) == pytest.approx(1 / 20, abs=0.004)
    assert positional_share(np.ones((3, 2, 4, 4))) == 0.0  # no variance at all
    with pytest.raises(ValueError, match="N >= 2"):
        positional_share(noise[:1])


def test_true_match_counts_match_brute_force():
    rng = np.random.default_rng(2)
    f_a, f_b = rng.normal(size=(2, 4, 12, 16))
    src = rng.uniform([0, 0], [15, 11], size=(200, 2))
    dst = np.clip(src + rng.normal(scale=6.0, size=(200, 2)), [0, 0], [15, 11])
    wins = n = 0
    for s, d in zip(src, dst):
        if np.hypot(*(d - s)) <= 5.0:
            continue
        a = _bilinear_brute(f_a, *s)
        n += 1
        wins += np.linalg.norm(a - _bilinear_brute(f_b, *d)) < np.linalg.norm(a - _bilinear_brute(f_b, *s))
    assert 50 < n < 200  # the flow threshold removed some but not all
    assert true_match_counts(f_a, f_b, src, dst) == (wins, n)
    assert true_match_rate(f_a, f_b, src, dst) == pytest.approx(wins / n)


def test_shifted_copy_always_wins_positional_code_never():
    rng = np.random.default_rng(3)
    f_a = rng.normal(size=(8, 10, 30))
    shift = 7
    f_b = np.roll(f_a, shift, axis=2)  # the scene moved 7 px to the right
    v, u = np.mgrid[0:10, 0:30 - shift]
    src = np.stack([u.ravel(), v.ravel()], 1).astype(float)
    dst = src + [shift, 0.0]
    assert true_match_rate(f_a, f_b, src, dst) == 1.0
    assert true_match_rate(f_a, f_a, src, dst) == 0.0  # the same pixel is always the better match
    assert np.isnan(true_match_rate(f_a, f_b, src, src + [3.0, 0.0]))  # nothing moved more than 5 px
    assert true_match_counts(f_a, f_b, src, src + [3.0, 0.0], min_flow=2.0)[1] == len(src)
    with pytest.raises(ValueError):
        true_match_rate(f_a, f_b[:, :5], src, dst)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_descriptor_spread_is_half_the_mean_squared_distance_of_all_pairs():
    rng = np.random.default_rng(2)
    desc = _unit(rng.normal(size=(3, 4, 3, 5)) + np.array([2.0, 0, 0, 0])[None, :, None, None])
    vecs = desc.transpose(0, 2, 3, 1).reshape(-1, 4)
    brute = np.mean([[np.sum((a - b) ** 2) for b in vecs] for a in vecs]) / 2.0   # every ordered pair
    assert descriptor_spread(desc) == pytest.approx(brute, rel=1e-12)
    assert 0.05 < descriptor_spread(desc) < 0.9


def test_descriptor_spread_of_one_vector_is_zero_and_of_opposite_pairs_one():
    one = _unit(np.ones((2, 3, 4, 4)))
    assert descriptor_spread(one) == pytest.approx(0.0, abs=1e-12)
    both = np.concatenate([one, -one])
    assert descriptor_spread(both) == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError, match="unit"):
        descriptor_spread(2.0 * one)

"""Matching against a brute-force loop implementation of mutual NN + ratio test."""
import numpy as np
import pytest

from slam.frontend.matching import distance_matrix, match


def _brute(A, B, dist, ratio, mutual, allowed=None):
    out = []
    for i in range(len(A)):
        cands = [(dist(A[i], B[j]), j) for j in range(len(B)) if allowed is None or allowed(i, j)]
        if not cands:
            continue
        cands.sort()
        d1, j = cands[0]
        d2 = cands[1][0] if len(cands) > 1 else float("inf")
        if not d1 < ratio * d2:
            continue
        if mutual:
            back = min((dist(A[k], B[j]), k) for k in range(len(A)) if allowed is None or allowed(k, j))
            if back[1] != i:
                continue
        out.append((i, j))
    return out


def _unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.mark.parametrize("ratio,mutual", [(0.8, True), (0.95, False), (1.0, True)])
def test_float_matches_brute_force(ratio, mutual):
    rng = np.random.default_rng(0)
    A = _unit(rng.normal(size=(40, 16))).astype(np.float32)
    B = _unit(np.r_[A[:25] + 0.3 * rng.normal(size=(25, 16)), rng.normal(size=(20, 16))]).astype(np.float32)
    got = [tuple(r) for r in match(A, B, "float", ratio=ratio, mutual=mutual)]
    want = _brute(A.astype(np.float64), B.astype(np.float64), lambda a, b: np.sqrt(((a - b) ** 2).sum()), ratio, mutual)
    assert got == want
    assert len(got) > 5


def test_binary_hamming_matches_brute_force():
    rng = np.random.default_rng(1)
    A = rng.integers(0, 256, (30, 8), dtype=np.uint8)
    B = A.copy()
    flip = rng.integers(0, 256, B.shape, dtype=np.uint8) & rng.integers(0, 256, B.shape, dtype=np.uint8) \
        & rng.integers(0, 256, B.shape, dtype=np.uint8)
    B ^= flip
    B = np.r_[B, rng.integers(0, 256, (10, 8), dtype=np.uint8)]
    ham = lambda a, b: sum(bin(int(x) ^ int(y)).count("1") for x, y in zip(a, b))  # noqa: E731
    D = distance_matrix(A, B, "binary")
    assert D[3, 7] == ham(A[3], B[7])
    got = [tuple(r) for r in match(A, B, "binary", ratio=0.9, mutual=True)]
    assert got == _brute(A, B, ham, 0.9, True)


def test_guided_matching_restricts_candidates():
    rng = np.random.default_rng(2)
    A = _unit(rng.normal(size=(30, 8))).astype(np.float32)
    B = _unit(A + 0.2 * rng.normal(size=A.shape)).astype(np.float32)
    kp_b = rng.uniform(0, 200, (30, 2)).astype(np.float32)
    prior = kp_b + rng.normal(0, 3, kp_b.shape).astype(np.float32)
    prior[::3] += 100.0  # wrong priors: their true match is out of reach
    prior[5] = np.nan    # unknown prior: unconstrained
    radius = 15.0
    ok = lambda i, j: (not np.isfinite(prior[i]).all()) or np.linalg.norm(prior[i] - kp_b[j]) <= radius  # noqa: E731
    got = [tuple(r) for r in match(A, B, "float", 0.9, True, prior_pix=prior, radius=radius, kp_b=kp_b)]
    want = _brute(A.astype(np.float64), B.astype(np.float64), lambda a, b: np.sqrt(((a - b) ** 2).sum()), 0.9, True, ok)
    assert got == want
    assert all(i % 3 != 0 or j != i for i, j in got)


def test_empty_inputs_and_bad_kind():
    assert match(np.zeros((0, 4), np.float32), np.ones((3, 4), np.float32)).shape == (0, 2)
    with pytest.raises(ValueError, match="kind"):
        match(np.ones((2, 4)), np.ones((2, 4)), kind="hamming")
    with pytest.raises(ValueError, match="kp_b"):
        match(np.eye(4, dtype=np.float32), np.eye(4, dtype=np.float32), prior_pix=np.zeros((4, 2)), radius=3)

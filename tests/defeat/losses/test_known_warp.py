"""Known-warp positives: the warp's algebra, the warped view, and the contrastive terms on it."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from defeat.losses.known_warp import (WarpRange, apply_warp, invert_warp, known_warp_contrastive,
                                      random_similarity, shows_frame, warp_image)


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_similarity_is_a_rotation_and_scale_with_bounded_shift():
    H, W = 24, 40
    r = WarpRange(max_rot_deg=10.0, scale=(0.8, 1.25), max_shift=0.25)
    M = random_similarity(64, H, W, _gen(), r)
    A = M[:, :, :2]
    s = torch.sqrt(torch.linalg.det(A))
    assert torch.all((s >= 0.8 - 1e-9) & (s <= 1.25 + 1e-9))
    R = A / s[:, None, None]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(2, dtype=torch.float64).expand(64, 2, 2), atol=1e-12)
    angle = torch.rad2deg(torch.atan2(R[:, 1, 0], R[:, 0, 0]))
    assert angle.abs().max() <= 10.0 + 1e-9
    centre = torch.tensor([(W - 1) / 2, (H - 1) / 2], dtype=torch.float64)
    moved = apply_warp(M, centre.expand(64, 1, 2))[:, 0] - centre   # the centre moves by the shift alone
    assert torch.all(moved[:, 0].abs() <= 0.25 * W + 1e-9) and torch.all(moved[:, 1].abs() <= 0.25 * H + 1e-9)
    assert moved.abs().max() > 2.0  # shifts are drawn, not all zero


def test_apply_and_invert_agree_with_a_per_point_loop():
    M = random_similarity(3, 20, 30, _gen(1))
    pts = torch.rand(3, 7, 2, generator=_gen(2), dtype=torch.float64) * 30
    q = apply_warp(M, pts)
    for b in range(3):
        for i in range(7):
            x, y = pts[b, i].tolist()
            m = M[b].tolist()
            ref = (m[0][0] * x + m[0][1] * y + m[0][2], m[1][0] * x + m[1][1] * y + m[1][2])
            assert math.isclose(q[b, i, 0].item(), ref[0], abs_tol=1e-10)
            assert math.isclose(q[b, i, 1].item(), ref[1], abs_tol=1e-10)
    assert torch.allclose(apply_warp(invert_warp(M), q), pts, atol=1e-10)


def test_warped_view_samples_the_source_at_the_inverse_warp():
    """A linear image is reproduced exactly by bilinear sampling: out(q) = I(A^-1 (q - t))."""
    H, W = 24, 32
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    img = torch.stack([0.01 * u + 0.02 * v + 0.1, 0.5 - 0.005 * u, 0.03 * v])[None]
    M = random_similarity(1, H, W, _gen(3), WarpRange(max_rot_deg=8, scale=(0.9, 1.1), max_shift=0.1))
    out = warp_image(img, M)
    q = torch.stack([u, v], -1)[None]
    src = apply_warp(invert_warp(M), q)[0]
    inside = (src[..., 0] >= 0) & (src[..., 0] <= W - 1) & (src[..., 1] >= 0) & (src[..., 1] <= H - 1)
    su, sv = src[..., 0], src[..., 1]
    ref = torch.stack([0.01 * su + 0.02 * sv + 0.1, 0.5 - 0.005 * su, 0.03 * sv])
    assert inside.sum() > 0.5 * H * W
    assert torch.allclose(out[0][:, inside], ref[:, inside], atol=1e-9)
    assert torch.all(out[0][:, ~inside & ((src[..., 0] < -1) | (src[..., 0] > W))] == 0)  # zeros well outside


def test_reflection_fill_mirrors_the_frame_outside_and_keeps_the_inside():
    H, W = 24, 32
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    lin = lambda a, b: torch.stack([0.01 * a + 0.02 * b + 0.1, 0.5 - 0.005 * a])
    img = lin(u, v)[None]
    M = random_similarity(1, H, W, _gen(3), WarpRange(max_rot_deg=8, scale=(0.8, 0.9), max_shift=0.2))
    zeros, mirrored = warp_image(img, M), warp_image(img, M, "reflection")
    src = apply_warp(invert_warp(M), torch.stack([u, v], -1)[None])[0]
    inside = shows_frame(M, torch.stack([u, v], -1)[None], H, W)[0]
    assert torch.allclose(zeros[0][:, inside], mirrored[0][:, inside], atol=1e-9)
    # outside: the frame reflected about its edges (pixel edges at -0.5 and W - 0.5, as grid_sample does)
    mirror = lambda x, n: torch.where(x < -0.5, -1 - x, torch.where(x > n - 0.5, 2 * n - 1 - x, x))
    mu, mv = mirror(src[..., 0], W), mirror(src[..., 1], H)
    ok = ~inside & (mu >= 0) & (mu <= W - 1) & (mv >= 0) & (mv <= H - 1)
    assert ok.sum() > 20
    assert torch.allclose(mirrored[0][:, ok], lin(mu, mv)[:, ok], atol=1e-9)
    with pytest.raises(ValueError):
        warp_image(img, M, "wrap")


def test_reflection_fill_leaves_out_negatives_on_the_mirrored_margin():
    g = _gen(8)
    f = F.normalize(torch.randn(1, 8, 20, 28, generator=g), dim=1)
    M = _shift(8, 0)   # the view's first 8 columns show no frame
    a = known_warp_contrastive(f, warp_image(f, M), M, 200, 8, 0.5, "global", (2.0, 8.0), 8.0, _gen(5))
    b = known_warp_contrastive(f, warp_image(f, M, "reflection"), M, 200, 8, 0.5, "global", (2.0, 8.0), 8.0, _gen(5),
                               fill="reflection")
    assert a.n_pos == b.n_pos and b.n_neg < a.n_neg
    # 8 of 28 columns are margin: about 2/7 of the uniformly drawn global negatives go
    assert 0.15 < 1 - b.n_neg / a.n_neg < 0.45
    assert not shows_frame(M, torch.tensor([[[7.0, 3.0]]]), 20, 28).item()
    assert shows_frame(M, torch.tensor([[[8.0, 3.0]]]), 20, 28).item()


def _shift(dx: int, dy: int) -> torch.Tensor:
    return torch.tensor([[[1.0, 0.0, dx], [0.0, 1.0, dy]]], dtype=torch.float64)


def test_contrastive_is_zero_on_positives_when_the_view_is_the_warped_map():
    g = _gen(4)
    f = F.normalize(torch.randn(1, 8, 20, 28, generator=g), dim=1)
    M = _shift(5, -3)
    f_warp = warp_image(f, M)
    t = known_warp_contrastive(f, f_warp, M, 200, 6, 0.5, "global+local", (2.0, 8.0), 8.0, _gen(5))
    assert t.n_pos == 200 and t.n_neg > 0
    assert t.pos_sum.abs() < 1e-10
    # The same map unwarped (a positional code's answer) pays on every positive.
    wrong = known_warp_contrastive(f, f, M, 200, 6, 0.5, "global+local", (2.0, 8.0), 8.0, _gen(5))
    assert wrong.pos_sum / wrong.n_pos > 0.5
    # positive_margin: a positive pays only beyond it (distances of unit vectors are at most 2)
    spared = known_warp_contrastive(f, f, M, 200, 6, 0.5, "global+local", (2.0, 8.0), 8.0, _gen(5), positive_margin=2.0)
    assert spared.pos_sum == 0 and torch.equal(spared.neg_sum, wrong.neg_sum)


def test_positives_land_inside_the_view_and_match_a_brute_force_sum():
    g = _gen(6)
    f_src = F.normalize(torch.randn(1, 4, 12, 16, generator=g, dtype=torch.float64), dim=1)
    f_warp = F.normalize(torch.randn(1, 4, 12, 16, generator=g, dtype=torch.float64), dim=1)
    M = _shift(6, 2)   # integer shift: target features are exact look-ups
    t = known_warp_contrastive(f_src, f_warp, M, 10_000, 1, 0.5, "local", (1.0, 3.0), 3.0, _gen(7))
    # Source pixels that land inside: u + 6 <= 15 and v + 2 <= 11.
    assert int(t.n_pos) == 10 * 10
    ref = sum(0.5 * float(((f_src[0, :, v, u] - f_warp[0, :, v + 2, u + 6]) ** 2).sum())
              for v in range(10) for u in range(10))
    assert math.isclose(float(t.pos_sum), ref, rel_tol=1e-10)


def test_gradcheck_through_both_feature_maps():
    g = _gen(8)
    f_src = torch.randn(1, 3, 8, 10, generator=g, dtype=torch.float64).requires_grad_()
    f_warp = torch.randn(1, 3, 8, 10, generator=g, dtype=torch.float64).requires_grad_()
    M = random_similarity(1, 8, 10, _gen(9), WarpRange(max_rot_deg=5, scale=(0.95, 1.05), max_shift=0.1))

    def fn(a, b):
        return known_warp_contrastive(a, b, M, 30, 3, 2.0, "global+local", (1.0, 3.0), 3.0, _gen(10)).loss

    assert torch.autograd.gradcheck(fn, (f_src, f_warp), eps=1e-6, atol=1e-5)


def test_other_image_negatives_reach_the_known_warp_term():
    """other_negatives > 0 adds negatives in another frame of the batch near the source pixel: a code of position
    shared by every frame is punished there. Their draws come after the positives' and the mined negatives', so
    those are unchanged and only the added pairs differ."""
    H, W = 12, 16
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    code = F.normalize(torch.stack([torch.sin(u / 5), torch.cos(u / 5), torch.sin(v / 4), torch.cos(v / 4)]), dim=0)
    f = code[None].expand(2, -1, -1, -1)
    M = torch.cat([_shift(3, 1), _shift(-2, 2)])

    def loss(n, other_margin=None):
        return known_warp_contrastive(f, f, M, 500, 4, 0.5, "local", (1.0, 3.0), 3.0, _gen(3), other_negatives=n,
                                      other_margin=other_margin)

    off, on = loss(0), loss(4)
    assert torch.equal(on.pos_sum, off.pos_sum) and torch.equal(on.n_pos, off.n_pos)
    assert int(on.n_neg - off.n_neg) == 4 * int(on.n_pos)      # every positive gets its 4 (inside the frame)
    assert on.neg_sum > off.neg_sum + 1e-3 and on.loss > off.loss + 1e-3
    # Their own margin reaches them: the margin itself changes nothing, a wider one only their part of the sum.
    assert torch.equal(loss(4, 0.5).neg_sum, on.neg_sum)
    wide = loss(4, 1.5)
    assert torch.equal(wide.n_neg, on.n_neg) and wide.neg_sum > on.neg_sum + 1e-3
    assert torch.equal(loss(0, 1.5).neg_sum, off.neg_sum)

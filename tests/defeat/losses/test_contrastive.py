"""Pixel-wise contrastive loss (eq. 7-8) vs a brute-force double sum over a label mask Y."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from defeat.geometry import bilinear_sample
from defeat.losses.contrastive import pixelwise_contrastive


def _brute_force(F1: np.ndarray, F2: np.ndarray, Y: np.ndarray, m: float,
                 m_pos: float = 0.0) -> tuple[float, int, float, int]:
    """Eq. 8 literally: sum over every pixel pair (p1, p2) of l(Y(p1, p2), F1(p1), F2(p2))."""
    n, H, W = F1.shape
    pos, neg, n_pos, n_neg = 0.0, 0.0, 0, 0
    for i1 in range(H * W):
        for i2 in range(H * W):
            y = Y[i1, i2]
            if y < 0:
                continue
            d = np.linalg.norm(F1[:, i1 // W, i1 % W] - F2[:, i2 // W, i2 % W])
            if y == 1:
                pos += 0.5 * max(0.0, d - m_pos) ** 2
                n_pos += 1
            else:
                neg += 0.5 * max(0.0, m - d) ** 2
                n_neg += 1
    return pos, n_pos, neg, n_neg


def _case(seed=0, H=4, W=5, n=3, P=6, N=3):
    g = torch.Generator().manual_seed(seed)
    F1 = torch.nn.functional.normalize(torch.randn(1, n, H, W, generator=g, dtype=torch.float64), dim=1)
    F2 = torch.nn.functional.normalize(torch.randn(1, n, H, W, generator=g, dtype=torch.float64), dim=1)
    F2 = F2 * 0.3  # keep some negative distances below the margin so both hinge branches occur
    perm = torch.randperm(H * W, generator=g)
    src_idx = perm[:P]
    tgt_idx = torch.randperm(H * W, generator=g)[:P]
    # distinct negatives per positive, none equal to its positive target
    neg_idx = torch.stack([torch.tensor([j for j in torch.randperm(H * W, generator=g).tolist()
                                         if j != tgt_idx[p]][:N]) for p in range(P)])
    to_uv = lambda idx: torch.stack([idx % W, idx // W], dim=-1)
    return F1, F2, to_uv(src_idx)[None], to_uv(tgt_idx)[None], to_uv(neg_idx)[None], src_idx, tgt_idx, neg_idx


def test_contrastive_equals_brute_force_over_label_mask():
    H, W, m = 4, 5, 1.2  # distances lie in [0.7, 1.3]: some hinges active, some not
    F1, F2, src, tgt, neg, si, ti, ni = _case(H=H, W=W)
    pos_valid = torch.tensor([[True, True, True, True, False, True]])
    neg_valid = torch.ones(1, 6, 3, dtype=torch.bool)
    neg_valid[0, 0, 1] = False
    Y = -np.ones((H * W, H * W), int)
    for p in range(6):
        if not pos_valid[0, p]:
            continue
        Y[si[p], ti[p]] = 1
        for j in range(3):
            if neg_valid[0, p, j]:
                Y[si[p], ni[p, j]] = 0
    pos, n_pos, negs, n_neg = _brute_force(F1[0].numpy(), F2[0].numpy(), Y, m)
    assert n_neg > 0 and 0 < negs
    t = pixelwise_contrastive(F1, F2, src, tgt, pos_valid, neg, neg_valid, margin=m)
    assert t.n_pos.item() == n_pos and t.n_neg.item() == n_neg
    assert t.pos_sum.item() == pytest.approx(pos, abs=1e-9)
    assert t.neg_sum.item() == pytest.approx(negs, abs=1e-9)
    assert t.total_sum.item() == pytest.approx(pos + negs, abs=1e-9)
    assert t.loss.item() == pytest.approx(pos / n_pos + negs / n_neg, abs=1e-9)
    # float coordinates at pixel centres give the same numbers as integer look-ups
    tf = pixelwise_contrastive(F1, F2, src.double(), tgt.double(), pos_valid, neg, neg_valid, margin=m)
    assert tf.loss.item() == pytest.approx(t.loss.item(), abs=1e-12)


def test_positive_margin_equals_brute_force_and_spares_close_positives():
    H, W, m = 4, 5, 1.2
    F1, F2, src, tgt, neg, si, ti, ni = _case(H=H, W=W)
    pv = torch.ones(1, 6, dtype=torch.bool)
    nv = torch.ones(1, 6, 3, dtype=torch.bool)
    Y = -np.ones((H * W, H * W), int)
    for p in range(6):
        Y[si[p], ti[p]] = 1
        for j in range(3):
            Y[si[p], ni[p, j]] = 0
    d = (F1[0, :, src[0, :, 1], src[0, :, 0]] - F2[0, :, tgt[0, :, 1], tgt[0, :, 0]]).norm(dim=0)
    m_pos = float(d.median())   # about half the positives inside the margin, half outside
    pos, n_pos, negs, n_neg = _brute_force(F1[0].numpy(), F2[0].numpy(), Y, m, m_pos)
    t = pixelwise_contrastive(F1, F2, src, tgt, pv, neg, nv, margin=m, positive_margin=m_pos)
    assert t.pos_sum.item() == pytest.approx(pos, abs=1e-9) and t.neg_sum.item() == pytest.approx(negs, abs=1e-9)
    assert 0 < t.pos_sum.item() < pixelwise_contrastive(F1, F2, src, tgt, pv, neg, nv, margin=m).pos_sum.item()
    # positives inside the margin get no gradient
    a = F1.clone().requires_grad_()
    pixelwise_contrastive(a, F2, src, tgt, pv, neg, torch.zeros_like(nv), margin=m, positive_margin=m_pos).pos_sum.backward()
    g = a.grad[0, :, src[0, :, 1], src[0, :, 0]].norm(dim=0)
    assert bool((g[d < m_pos] == 0).all()) and bool((g[d > m_pos] > 0).all())


def test_positive_margin_gradients():
    F1, F2, src, tgt, neg, *_ = _case(seed=3, H=3, W=4, n=2, P=4, N=2)
    F1.requires_grad_()
    F2.requires_grad_()
    pv = torch.ones(1, 4, dtype=torch.bool)
    nv = torch.ones(1, 4, 2, dtype=torch.bool)
    fn = lambda a, b: pixelwise_contrastive(a, b, src, tgt.double(), pv, neg, nv, margin=2.0, positive_margin=0.3).loss
    assert torch.autograd.gradcheck(fn, (F1, F2))


def test_contrastive_subpixel_targets_use_bilinear_features():
    F1, F2, src, tgt, neg, *_ = _case(seed=1)
    tgt_sub = tgt.double() + torch.tensor([0.3, 0.6], dtype=torch.float64)
    tgt_sub = tgt_sub.clamp(max=3.0)
    pv = torch.ones(1, 6, dtype=torch.bool)
    t = pixelwise_contrastive(F1, F2, src, tgt_sub, pv, neg, torch.zeros(1, 6, 3, dtype=torch.bool))
    f1 = F1[0, :, src[0, :, 1], src[0, :, 0]]
    f2 = bilinear_sample(F2, tgt_sub[:, :, None]).reshape(3, 6)
    assert t.pos_sum.item() == pytest.approx((0.5 * ((f1 - f2) ** 2).sum(0)).sum().item(), abs=1e-12)
    assert t.neg_sum.item() == 0 and t.loss.item() == pytest.approx(t.pos_sum.item() / 6)


def test_contrastive_gradients():
    F1, F2, src, tgt, neg, *_ = _case(seed=2, H=3, W=4, n=2, P=4, N=2)
    F1.requires_grad_()
    F2.requires_grad_()
    tgt_sub = (tgt.double() * 0.5 + 0.25).requires_grad_()
    pv = torch.ones(1, 4, dtype=torch.bool)
    nv = torch.ones(1, 4, 2, dtype=torch.bool)
    fn = lambda a, b: pixelwise_contrastive(a, b, src, tgt_sub, pv, neg, nv, margin=2.0).loss
    assert torch.autograd.gradcheck(fn, (F1, F2))
    pixelwise_contrastive(F1, F2, src, tgt_sub, pv, neg, nv).loss.backward()
    assert tgt_sub.grad is None  # coordinates are detached: features learn from the geometry


def test_integer_coordinates_out_of_map_are_rejected():
    F1, F2, src, tgt, neg, *_ = _case()
    bad = neg.clone()
    bad[0, 0, 0, 0] = 5
    with pytest.raises(ValueError):
        pixelwise_contrastive(F1, F2, src, tgt, torch.ones(1, 6, dtype=torch.bool), bad,
                              torch.ones(1, 6, 3, dtype=torch.bool))


def _other_case(seed=5, B=3, H=6, W=7, n=3, P=5):
    g = torch.Generator().manual_seed(seed)
    unit = lambda: torch.nn.functional.normalize(torch.randn(B, n, H, W, generator=g, dtype=torch.float64), dim=1)
    F1, F2 = unit(), unit() * 0.4
    src = torch.stack([torch.randint(0, W, (B, P), generator=g), torch.randint(0, H, (B, P), generator=g)], -1)
    tgt = torch.stack([torch.randint(0, W, (B, P), generator=g), torch.randint(0, H, (B, P), generator=g)], -1)
    neg = torch.stack([torch.randint(0, W, (B, P, 2), generator=g), torch.randint(0, H, (B, P, 2), generator=g)], -1)
    return F1, F2, src, tgt, neg, g


def test_other_image_negatives_lie_near_the_anchor_in_the_previous_image():
    from defeat.losses.contrastive import other_image_negatives
    F1, _, src, *_, g = _other_case()
    f_other, pix, ok = other_image_negatives(F1, src, 6, 2.5, g)
    assert torch.equal(f_other[1], F1[0]) and torch.equal(f_other[0], F1[2])
    assert pix.shape == (3, 5, 6, 2) and ok.all()
    d = (pix.double() - src[:, :, None].double()).norm(dim=-1)
    assert float(d.max()) <= 2.5 and bool((pix[..., 0] < 7).all() & (pix[..., 1] < 6).all() & (pix >= 0).all())
    assert other_image_negatives(F1, src, 0, 2.5, g) is None
    assert other_image_negatives(F1[:1], src[:1], 6, 2.5, g) is None   # one image: no other place to take them from


@pytest.mark.parametrize("other_margin", [None, 0.7])
def test_other_image_negatives_pool_with_the_mined_ones_as_a_per_pair_loop_does(other_margin):
    from defeat.losses.contrastive import other_image_negatives
    F1, F2, src, tgt, neg, g = _other_case()
    m = 1.1
    mo = m if other_margin is None else other_margin
    pv = torch.tensor([[True] * 5, [True, False, True, True, True], [True] * 5])
    nv = torch.ones(3, 5, 2, dtype=torch.bool)
    f_other, opix, ok = other_image_negatives(F1, src, 4, 3.0, g)
    ok = ok.clone()
    ok[2, 3, 1] = False
    t = pixelwise_contrastive(F1, F2, src, tgt, pv, neg, nv, margin=m, other=(f_other, opix, ok),
                              other_margin=other_margin)
    neg_sum, n_neg = 0.0, 0
    for b in range(3):
        for p in range(5):
            if not pv[b, p]:
                continue
            a = F1[b, :, src[b, p, 1], src[b, p, 0]].numpy()
            for j in range(2):   # mined negatives in the support frame of the same sample
                d = np.linalg.norm(a - F2[b, :, neg[b, p, j, 1], neg[b, p, j, 0]].numpy())
                neg_sum, n_neg = neg_sum + 0.5 * max(0.0, m - d) ** 2, n_neg + 1
            for j in range(4):   # other-image negatives in the previous sample's anchor frame
                if ok[b, p, j]:
                    d = np.linalg.norm(a - F1[(b - 1) % 3, :, opix[b, p, j, 1], opix[b, p, j, 0]].numpy())
                    neg_sum, n_neg = neg_sum + 0.5 * max(0.0, mo - d) ** 2, n_neg + 1
    assert t.n_neg.item() == n_neg and t.neg_sum.item() == pytest.approx(neg_sum, abs=1e-12)
    plain = pixelwise_contrastive(F1, F2, src, tgt, pv, neg, nv, margin=m)
    assert t.pos_sum.item() == plain.pos_sum.item() and t.n_pos.item() == plain.n_pos.item()


def test_other_image_negatives_gradients():
    from defeat.losses.contrastive import other_image_negatives
    F1, F2, src, tgt, neg, g = _other_case(seed=6, B=2, H=4, W=5, n=2, P=3)
    pv = torch.ones(2, 3, dtype=torch.bool)
    nv = torch.ones(2, 3, 2, dtype=torch.bool)
    _, opix, ok = other_image_negatives(F1, src, 3, 2.0, g)
    F1.requires_grad_()
    F2.requires_grad_()
    fn = lambda a, b: pixelwise_contrastive(a, b, src, tgt, pv, neg, nv, margin=2.0,
                                            other=(a.roll(1, dims=0), opix, ok), other_margin=1.7).loss
    assert torch.autograd.gradcheck(fn, (F1, F2))


def test_other_image_negatives_punish_a_code_of_position_not_one_of_appearance():
    """A descriptor that is the same function of pixel position in every image matches the other image at the
    anchor's own pixel; one that depends on each image's content does not."""
    from defeat.losses.contrastive import other_image_negatives
    B, n, H, W = 4, 4, 20, 30
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    code = torch.stack([torch.sin(u / 9.0), torch.cos(u / 9.0), torch.sin(v / 7.0), torch.cos(v / 7.0)])
    positional = torch.nn.functional.normalize(code, dim=0)[None].expand(B, -1, -1, -1)
    g = torch.Generator().manual_seed(0)
    appearance = torch.nn.functional.normalize(torch.randn(B, n, H, W, generator=g, dtype=torch.float64), dim=1)
    src = torch.stack([torch.randint(0, W, (B, 50), generator=g), torch.randint(0, H, (B, 50), generator=g)], -1)
    none = torch.zeros(B, 50, 1, 2, dtype=torch.long), torch.zeros(B, 50, 1, dtype=torch.bool)

    def neg_mean(f):
        other = other_image_negatives(f, src, 8, 3.0, torch.Generator().manual_seed(1))
        t = pixelwise_contrastive(f, f, src, src, torch.ones(B, 50, dtype=torch.bool), *none, margin=0.5, other=other)
        return t.neg_sum.item() / t.n_neg.item()

    assert neg_mean(positional) > 0.02          # within 3 px the positional code is closer than the margin
    assert neg_mean(appearance) < 1e-3          # independent unit vectors lie about sqrt(2) apart


def test_integer_lookup_equals_a_loop_and_bilinear_sampling_with_its_gradient():
    """The integer path of the feature look-up (an index_select) against a per-point loop in float64, against
    bilinear sampling at the same pixel centres (values and gradients, repeated points included), and gradcheck."""
    from defeat.losses.contrastive import _features_at

    g = torch.Generator().manual_seed(3)
    B, n, H, W = 2, 3, 5, 7
    feats = torch.randn(B, n, H, W, generator=g, dtype=torch.float64, requires_grad=True)
    pix = torch.stack([torch.randint(0, W, (B, 4, 6), generator=g), torch.randint(0, H, (B, 4, 6), generator=g)], -1)
    pix[0, 0, 1] = pix[0, 0, 0]  # a repeated point accumulates two rows of gradient
    out = _features_at(feats, pix)
    assert out.shape == (B, 4, 6, n)
    for b in range(B):
        for i in range(4):
            for j in range(6):
                u, v = pix[b, i, j].tolist()
                assert torch.equal(out[b, i, j], feats[b, :, v, u])
    w = torch.randn(out.shape, generator=g, dtype=torch.float64)
    (grad,) = torch.autograd.grad((out * w).sum(), feats)
    ref = _features_at(feats, pix.to(torch.float64))  # the bilinear path, at pixel centres
    assert torch.allclose(ref, out, atol=1e-12)
    (grad_ref,) = torch.autograd.grad((ref * w).sum(), feats)
    assert torch.allclose(grad, grad_ref, atol=1e-12)
    assert torch.autograd.gradcheck(lambda f: _features_at(f, pix), (feats,))
    with pytest.raises(ValueError, match="inside"):
        _features_at(feats, pix + torch.tensor([W, 0]))


def test_compiled_hinge_matches_eager_in_value_and_gradient():
    """pixelwise_contrastive(compiled=True) fuses the negatives' hinge; the terms and their gradients must be
    those of the eager computation up to float rounding (mined and other-image negatives both)."""
    from defeat.losses.contrastive import other_image_negatives

    g = torch.Generator().manual_seed(5)
    B, n, H, W, P, N = 2, 8, 12, 20, 30, 6

    def terms(compiled: bool):
        gen = torch.Generator().manual_seed(9)
        f_src = torch.nn.functional.normalize(torch.randn(B, n, H, W, generator=g.manual_seed(1)), dim=1)
        f_tgt = torch.nn.functional.normalize(torch.randn(B, n, H, W, generator=g.manual_seed(2)), dim=1)
        f_src.requires_grad_(), f_tgt.requires_grad_()
        src = torch.stack([torch.randint(0, W, (B, P), generator=gen), torch.randint(0, H, (B, P), generator=gen)], -1)
        tgt = src.float() + torch.rand(B, P, 2, generator=gen)
        neg = torch.stack([torch.randint(0, W, (B, P, N), generator=gen),
                           torch.randint(0, H, (B, P, N), generator=gen)], -1)
        other = other_image_negatives(f_src, src, 5, 6.0, gen)
        t = pixelwise_contrastive(f_src, f_tgt, src, tgt, torch.ones(B, P, dtype=torch.bool), neg,
                                  torch.rand(B, P, N, generator=gen) > 0.2, 1.2, 0.1, other, 0.9,
                                  compiled=compiled)
        return (t.pos_sum, t.neg_sum, t.n_neg), torch.autograd.grad(t.loss, (f_src, f_tgt))

    (v_e, g_e), (v_c, g_c) = terms(False), terms(True)
    for a, b in zip(v_e, v_c):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)
    for a, b in zip(g_e, g_c):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-7)
    assert v_e[1] > 0  # the margin of 1.2 leaves negatives inside it: the hinge is exercised

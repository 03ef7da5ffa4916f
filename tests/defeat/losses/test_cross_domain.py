"""Cross-domain term: aligned correspondences against a float64 reference, occlusion, loss, gradients."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from defeat.losses.cross_domain import aligned_correspondences, cross_domain_contrastive

H, W, F = 24, 32, 30.0


def _K() -> np.ndarray:
    return np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1]], np.float64)


def _T(rx: float, t: tuple[float, float, float]) -> np.ndarray:
    c, s = np.cos(rx), np.sin(rx)
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
    T[:3, 3] = t
    return T


def _bilinear(img: np.ndarray, u: float, v: float) -> float:
    """Explicit four-neighbour interpolation (border pixels clamped), for the reference only."""
    u0, v0 = int(np.floor(u)), int(np.floor(v))
    a, b = u - u0, v - v0
    def at(x, y):
        return img[min(max(y, 0), img.shape[0] - 1), min(max(x, 0), img.shape[1] - 1)]
    return ((1 - a) * (1 - b) * at(u0, v0) + a * (1 - b) * at(u0 + 1, v0)
            + (1 - a) * b * at(u0, v0 + 1) + a * b * at(u0 + 1, v0 + 1))


def _reference(depth_a, depth_b, T_b_a, K, tol):
    """Per-pixel float64 loop: where each pixel of a lands in b, and whether b sees it."""
    pix = np.zeros((H, W, 2))
    valid = np.zeros((H, W), bool)
    Ki = np.linalg.inv(K)
    for v in range(H):
        for u in range(W):
            X = depth_a[v, u] * (Ki @ [u, v, 1.0])
            Xb = T_b_a[:3, :3] @ X + T_b_a[:3, 3]
            q = K @ Xb
            pu, pv = q[0] / q[2], q[1] / q[2]
            pix[v, u] = pu, pv
            inside = Xb[2] > 0 and 0 <= pu <= W - 1 and 0 <= pv <= H - 1
            if inside:
                seen = _bilinear(depth_b, pu, pv)
                valid[v, u] = seen > 0 and abs(Xb[2] - seen) <= tol * seen
    return pix, valid


def _torch(*arrays):
    return [torch.from_numpy(np.asarray(a, np.float64))[None] for a in arrays]


def test_correspondences_match_float64_reference_with_rotation():
    rng = np.random.default_rng(0)
    depth_a = 5.0 + rng.uniform(0, 1, (H, W))
    depth_b = 5.0 + rng.uniform(0, 1, (H, W))
    T = _T(0.05, (0.3, -0.1, 0.2))
    K = _K()
    ref_pix, ref_valid = _reference(depth_a, depth_b, T, K, tol=0.1)
    da, db, Tt, Kt = _torch(depth_a[None], depth_b[None], T, K)
    pix, valid = aligned_correspondences(da, db, Tt, Kt, depth_tol=0.1)
    assert pix.shape == (1, H, W, 2) and valid.shape == (1, 1, H, W)
    np.testing.assert_allclose(pix[0].numpy(), ref_pix, atol=1e-9)
    assert 0 < ref_valid.sum() < H * W  # the random depths make the test decide both ways
    np.testing.assert_array_equal(valid[0, 0].numpy(), ref_valid)


def test_pixels_hidden_behind_an_occluder_in_b_are_not_correspondences():
    # plane at Z = 6 seen by a; b is 0.5 m to the right and sees the same plane, except where a
    # pole 2 m in front of b hides it: the plane's pixels that land there must be dropped.
    K = _K()
    depth_a = np.full((H, W), 6.0)
    depth_b = np.full((H, W), 6.0)
    depth_b[:, 10:14] = 2.0
    T = _T(0.0, (-0.5, 0.0, 0.0))  # camera b at x = +0.5 in a's frame
    da, db, Tt, Kt = _torch(depth_a[None], depth_b[None], T, K)
    pix, valid = aligned_correspondences(da, db, Tt, Kt, depth_tol=0.05)
    u_b = pix[0, ..., 0].numpy()
    hidden = (u_b > 9) & (u_b < 14)       # lands on (or next to) the pole in b
    clear = (u_b >= 0) & (u_b <= W - 1) & ((u_b < 8.5) | (u_b > 14.5))
    v = valid[0, 0].numpy()
    assert not v[hidden].any()
    assert v[clear].all()
    assert not v[u_b > W - 1].any()        # outside b
    _, v_far = aligned_correspondences(da, db, Tt, Kt, depth_tol=0.05, max_depth=5.0)
    assert not v_far.any()                 # every pixel of a is beyond max_depth


def _smooth_field(X: np.ndarray) -> np.ndarray:
    """A unit feature field (n = 4) defined on 3-D points: views that agree on geometry agree on it."""
    f = np.stack([np.sin(X[..., 0]), np.cos(X[..., 1] * 0.7), np.sin(X[..., 2] + X[..., 0] * 0.3), np.ones(X.shape[:-1])], -1)
    return f / np.linalg.norm(f, axis=-1, keepdims=True)


def test_loss_is_near_zero_on_consistent_features_and_not_on_shuffled_ones():
    K = _K()
    depth = np.full((H, W), 6.0)
    T = _T(0.0, (-0.3, 0.0, 0.0))
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u)], -1)
    X_a = rays * depth[..., None]
    X_b_world = rays * depth[..., None] - T[:3, 3]  # b's pixels as points of a's frame (pure translation)
    f_a = torch.from_numpy(_smooth_field(X_a)).permute(2, 0, 1)[None]
    f_b = torch.from_numpy(_smooth_field(X_b_world)).permute(2, 0, 1)[None]
    da, Tt, Kt = _torch(depth[None], T, K)
    pix, valid = aligned_correspondences(da, da.clone(), Tt, Kt)
    g = torch.Generator().manual_seed(0)
    terms = cross_domain_contrastive(f_a, f_b, pix, valid, max_positives=10_000, n_negatives=4, generator=g)
    assert terms.n_pos.item() == valid.sum().item()
    pos_mean = (terms.pos_sum / terms.n_pos).item()
    assert pos_mean < 1e-3  # bilinear interpolation of a smooth field: tiny
    shuffled = f_b.flatten(2)[..., torch.randperm(H * W, generator=torch.Generator().manual_seed(1))].view_as(f_b)
    t2 = cross_domain_contrastive(f_a, shuffled, pix, valid, max_positives=10_000, n_negatives=4,
                                  generator=torch.Generator().manual_seed(0))
    assert (t2.pos_sum / t2.n_pos).item() > 50 * pos_mean
    few = cross_domain_contrastive(f_a, f_b, pix, valid, max_positives=37, n_negatives=4, generator=g)
    assert few.n_pos.item() == 37 and few.n_neg.item() <= 37 * 4


def test_cross_domain_loss_gradcheck():
    h, w = 6, 8
    g0 = torch.Generator().manual_seed(2)
    pix = torch.rand(1, h, w, 2, generator=g0, dtype=torch.float64) * torch.tensor([w - 1.0, h - 1.0], dtype=torch.float64)
    valid = torch.rand(1, 1, h, w, generator=g0) < 0.7
    f_a = torch.randn(1, 3, h, w, dtype=torch.float64, generator=g0, requires_grad=True)
    f_b = torch.randn(1, 3, h, w, dtype=torch.float64, generator=g0, requires_grad=True)

    def loss(a, b):
        g = torch.Generator().manual_seed(5)  # same positives and negatives on every call
        return cross_domain_contrastive(a, b, pix, valid, max_positives=20, n_negatives=3, margin=3.0,
                                        local_radius=(1.0, 3.0), global_min_dist=3.0, generator=g).loss

    assert torch.autograd.gradcheck(loss, (f_a, f_b), eps=1e-6, atol=1e-6)


def test_shape_mismatches_are_reported():
    d = torch.ones(1, 1, H, W)
    with pytest.raises(ValueError, match="depth_a and depth_b"):
        aligned_correspondences(d, torch.ones(1, 1, H, W + 1), torch.eye(4)[None], torch.eye(3)[None])
    with pytest.raises(ValueError, match="do not agree"):
        cross_domain_contrastive(torch.ones(1, 2, H, W), torch.ones(1, 2, H, W), torch.zeros(1, H, W, 2),
                                 torch.ones(1, 1, H, W - 1, dtype=torch.bool))

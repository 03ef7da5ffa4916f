"""Tests of defeat.geometry against independent float64 references and synthetic two-view scenes."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.spatial.transform import Rotation

from defeat.geometry import (axis_angle_to_matrix, backproject, bilinear_sample, correspondence_map,
                             disp_to_depth, invert_transform, pixel_grid, pixels_to_grid, pose_vec_to_mat, project,
                             scale_K)

D64 = torch.float64


def _K(B: int, f: float, cx: float, cy: float, dtype=D64) -> torch.Tensor:
    K = torch.tensor([[f, 0.0, cx], [0.0, f * 1.05, cy], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(B, 3, 3).clone()


def _pose(B: int, seed: int, rot: float = 0.05, trans: float = 0.3) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    aa = rot * torch.randn(B, 3, generator=g, dtype=D64)
    t = trans * torch.randn(B, 3, generator=g, dtype=D64)
    return pose_vec_to_mat(aa, t)


# ---------------------------------------------------------------- depth, rotations, poses

def test_disp_to_depth_maps_unit_interval_to_depth_range():
    disp = torch.tensor([0.0, 0.25, 0.5, 1.0], dtype=D64).view(1, 1, 1, 4)
    scaled, depth = disp_to_depth(disp, 0.1, 100.0)
    assert depth[0, 0, 0, 0].item() == pytest.approx(100.0)
    assert depth[0, 0, 0, 3].item() == pytest.approx(0.1)
    np.testing.assert_allclose((scaled * depth).numpy(), 1.0)
    assert (depth.diff(dim=-1) < 0).all()  # more disparity, nearer
    with pytest.raises(ValueError):
        disp_to_depth(disp, 1.0, 0.5)


def test_axis_angle_matches_scipy_and_matrix_exponential():
    g = torch.Generator().manual_seed(0)
    aa = torch.randn(64, 3, generator=g, dtype=D64) * torch.rand(64, 1, generator=g, dtype=D64) * 3.0
    aa[0] = 0.0
    aa[1] = torch.tensor([1e-9, -2e-9, 3e-9])
    aa[2] = torch.tensor([0.0, 0.0, 1e-5])
    R = axis_angle_to_matrix(aa).numpy()
    np.testing.assert_allclose(R, Rotation.from_rotvec(aa.numpy()).as_matrix(), atol=1e-12)
    for w, Ri in zip(aa.numpy()[:8], R[:8]):
        wx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        np.testing.assert_allclose(Ri, scipy.linalg.expm(wx), atol=1e-12)


def test_axis_angle_gradient_finite_at_zero():
    aa = torch.zeros(2, 3, dtype=D64, requires_grad=True)
    axis_angle_to_matrix(aa).sum().backward()
    assert torch.isfinite(aa.grad).all()
    # d R / d w at 0 is the skew generator: d(sum R)/dw = 0 by antisymmetry
    np.testing.assert_allclose(aa.grad.numpy(), 0.0, atol=1e-12)


def test_pose_vec_to_mat_structure_and_gradcheck():
    aa = torch.tensor([[0.1, -0.2, 0.3], [1e-10, 0.0, 0.0]], dtype=D64, requires_grad=True)
    t = torch.tensor([[1.0, 2.0, 3.0], [-0.5, 0.1, 0.0]], dtype=D64, requires_grad=True)
    T = pose_vec_to_mat(aa, t)
    assert T.shape == (2, 4, 4)
    np.testing.assert_allclose(T[:, 3].detach().numpy(), [[0, 0, 0, 1]] * 2)
    np.testing.assert_allclose(T[:, :3, 3].detach().numpy(), t.detach().numpy())
    R = T[:, :3, :3].detach()
    np.testing.assert_allclose((R @ R.transpose(1, 2)).numpy(), np.eye(3)[None].repeat(2, 0), atol=1e-12)
    assert torch.autograd.gradcheck(pose_vec_to_mat, (aa, t))
    with pytest.raises(ValueError):
        pose_vec_to_mat(aa, t[:, :2])


def test_invert_transform_matches_numpy_inverse_and_gradcheck():
    T = _pose(3, seed=4, rot=0.8, trans=2.0)
    inv = invert_transform(T)
    np.testing.assert_allclose(inv.numpy(), np.linalg.inv(T.numpy()), atol=1e-12)
    aa = (0.3 * torch.randn(2, 3, dtype=D64)).requires_grad_()
    t = torch.randn(2, 3, dtype=D64).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: invert_transform(pose_vec_to_mat(a, b)), (aa, t))
    with pytest.raises(ValueError):
        invert_transform(T[:, :3])


# ---------------------------------------------------------------- intrinsics

def test_scale_K_is_consistent_with_pixel_centre_convention():
    K = _K(1, 50.0, 31.5, 23.5)
    pts = torch.tensor([[[0.3], [-0.2], [2.0]]], dtype=D64)
    pix_full, _ = project(pts, K)
    for s in (0.5, 0.25, 2.0):
        pix_s, _ = project(pts, scale_K(K, s, s))
        np.testing.assert_allclose(pix_s.numpy(), ((pix_full + 0.5) * s - 0.5).numpy(), atol=1e-12)
    # the centre of an even-sized image stays the centre: (W-1)/2 -> (W/2-1)/2
    Kh = scale_K(K, 0.5, 0.5)[0]
    assert Kh[0, 2].item() == pytest.approx(15.5) and Kh[1, 2].item() == pytest.approx(11.5)
    assert scale_K(K[0], 0.5, 0.5).shape == (3, 3)


# ---------------------------------------------------------------- backproject / project

def test_backproject_project_round_trip():
    B, H, W = 2, 5, 7
    g = torch.Generator().manual_seed(1)
    depth = 0.5 + 10 * torch.rand(B, 1, H, W, generator=g, dtype=D64)
    K = _K(B, 8.0, 3.0, 2.0)
    pts = backproject(depth, torch.linalg.inv(K))
    assert pts.shape == (B, 3, H * W)
    np.testing.assert_allclose(pts[:, 2].numpy(), depth.reshape(B, -1).numpy())
    pix, z = project(pts, K)
    np.testing.assert_allclose(pix.numpy(), pixel_grid(B, H, W, dtype=D64).reshape(B, -1, 2).numpy(), atol=1e-10)
    np.testing.assert_allclose(z.numpy(), depth.reshape(B, -1).numpy())
    # through a pose and back again
    T = _pose(B, 2)
    pix2, z2 = project(pts, K, T)
    pts2 = torch.linalg.inv(K) @ torch.cat([pix2.transpose(1, 2), torch.ones(B, 1, H * W, dtype=D64)], 1) * z2[:, None]
    back = torch.linalg.inv(T)[:, :3, :3] @ pts2 + torch.linalg.inv(T)[:, :3, 3:]
    np.testing.assert_allclose(back.numpy(), pts.numpy(), atol=1e-10)


def _reference_correspondences(depth: np.ndarray, T: np.ndarray, K: np.ndarray):
    """Per-pixel float64 loop: lift, move, project, check bounds."""
    H, W = depth.shape
    out = np.zeros((H, W, 2))
    valid = np.zeros((H, W), bool)
    Kinv = np.linalg.inv(K)
    for v in range(H):
        for u in range(W):
            X = depth[v, u] * (Kinv @ np.array([u, v, 1.0]))
            Y = T[:3, :3] @ X + T[:3, 3]
            p = K @ Y
            out[v, u] = p[:2] / p[2]
            valid[v, u] = Y[2] > 0 and 0 <= out[v, u, 0] <= W - 1 and 0 <= out[v, u, 1] <= H - 1
    return out, valid


def test_correspondence_map_matches_per_pixel_loop():
    B, H, W = 2, 4, 6
    g = torch.Generator().manual_seed(3)
    depth = 1.0 + 4 * torch.rand(B, 1, H, W, generator=g, dtype=D64)
    K = _K(B, 5.0, 2.5, 1.5)
    T = _pose(B, 4, rot=0.1, trans=0.5)
    pix, valid = correspondence_map(depth, T, K)
    assert pix.shape == (B, H, W, 2) and valid.shape == (B, 1, H, W) and valid.dtype == torch.bool
    for b in range(B):
        ref, ref_valid = _reference_correspondences(depth[b, 0].numpy(), T[b].numpy(), K[b].numpy())
        np.testing.assert_allclose(pix[b].numpy(), ref, atol=1e-10)
        np.testing.assert_array_equal(valid[b, 0].numpy(), ref_valid)
    assert valid.any() and not valid.all()


def test_correspondence_map_flags_points_behind_camera():
    depth = torch.full((1, 1, 3, 3), 1.0, dtype=D64)
    K = _K(1, 3.0, 1.0, 1.0)
    T = torch.eye(4, dtype=D64)[None].clone()
    T[0, 2, 3] = -2.0  # camera t+k sits 2 m in front of the plane: all points behind it
    _, valid = correspondence_map(depth, T, K)
    assert not valid.any()
    _, valid = correspondence_map(depth, torch.eye(4, dtype=D64)[None], K)
    assert valid.all()


# ---------------------------------------------------------------- sampling

def test_pixels_to_grid_convention():
    pix = torch.tensor([[0.0, 0.0], [9.0, 4.0], [-0.5, -0.5]], dtype=D64)
    grid = pixels_to_grid(pix, H=5, W=10)
    np.testing.assert_allclose(grid.numpy(), [[-0.9, -0.8], [0.9, 0.8], [-1.0, -1.0]], atol=1e-12)


def _bilinear_reference(img: np.ndarray, u: float, v: float) -> np.ndarray:
    C, H, W = img.shape
    u, v = np.clip(u, 0, W - 1), np.clip(v, 0, H - 1)  # border padding
    u0, v0 = int(np.floor(u)), int(np.floor(v))
    u1, v1 = min(u0 + 1, W - 1), min(v0 + 1, H - 1)
    a, b = u - u0, v - v0
    return ((1 - a) * (1 - b) * img[:, v0, u0] + a * (1 - b) * img[:, v0, u1]
            + (1 - a) * b * img[:, v1, u0] + a * b * img[:, v1, u1])


def test_bilinear_sample_matches_reference():
    g = torch.Generator().manual_seed(5)
    img = torch.rand(2, 3, 5, 6, generator=g, dtype=D64)
    pix = torch.rand(2, 4, 3, 2, generator=g, dtype=D64) * torch.tensor([7.0, 6.0], dtype=D64) - 0.5
    pix[0, 0, 0] = torch.tensor([-3.0, 2.0])   # far outside: clamps to the border
    out = bilinear_sample(img, pix)
    assert out.shape == (2, 3, 4, 3)
    for b in range(2):
        for i in range(4):
            for j in range(3):
                ref = _bilinear_reference(img[b].numpy(), *pix[b, i, j].tolist())
                np.testing.assert_allclose(out[b, :, i, j].numpy(), ref, atol=1e-12)
    # integer coordinates reproduce the image exactly
    ident = bilinear_sample(img, pixel_grid(2, 5, 6, dtype=D64))
    np.testing.assert_allclose(ident.numpy(), img.numpy(), atol=1e-12)


# ---------------------------------------------------------------- gradients

def test_gradchecks():
    g = torch.Generator().manual_seed(6)
    B, H, W = 1, 3, 4
    depth = (1.0 + torch.rand(B, 1, H, W, generator=g, dtype=D64)).requires_grad_()
    K = _K(B, 4.0, 1.5, 1.0).requires_grad_()
    Kinv = torch.linalg.inv(K.detach()).requires_grad_()
    T = _pose(B, 7, rot=0.05, trans=0.1).requires_grad_()
    assert torch.autograd.gradcheck(backproject, (depth, Kinv))
    pts = backproject(depth.detach(), Kinv.detach()).requires_grad_()
    assert torch.autograd.gradcheck(lambda p, k, t: project(p, k, t), (pts, K, T))
    assert torch.autograd.gradcheck(lambda d, k, t: correspondence_map(d, t, k)[0], (depth, K, T))
    img = torch.rand(B, 2, H, W, generator=g, dtype=D64, requires_grad=True)
    # keep samples off the integer lattice where bilinear interpolation is not differentiable
    pix = (torch.rand(B, 2, 3, 2, generator=g, dtype=D64) * 1.8 + 0.1).requires_grad_()
    assert torch.autograd.gradcheck(bilinear_sample, (img, pix))


# ---------------------------------------------------------------- synthetic two-view scene

def _texture(X: torch.Tensor) -> torch.Tensor:
    """Smooth RGB texture as a function of 3D position in camera t: (B, 3, N) -> (B, 3, N)."""
    x, y, z = X.unbind(dim=1)
    r = 0.5 + 0.2 * torch.sin(2.0 * x + 1.3 * y) + 0.1 * torch.cos(1.1 * z - 0.7 * x)
    gch = 0.5 + 0.25 * torch.cos(1.7 * y - 0.9 * x + 0.4)
    bch = 0.5 + 0.2 * torch.sin(1.2 * x * 0.8 + 1.5 * y + 0.3 * z)
    return torch.stack([r, gch, bch], dim=1)


def _plane_scene(H=48, W=64, f=60.0, T_tk_t=None, normal=(0.0, -0.25, 1.0), dist=5.0):
    """Target image, depth and support image of a textured plane ``n . X = dist`` (camera t)."""
    K = _K(1, f, (W - 1) / 2, (H - 1) / 2)
    Kinv = torch.linalg.inv(K)
    n = torch.tensor(normal, dtype=D64)
    n = n / n.norm()
    rays = backproject(torch.ones(1, 1, H, W, dtype=D64), Kinv)          # z = 1 rays of camera t
    depth = (dist / (n @ rays[0]))                                       # ray scale = depth (r_z = 1)
    X_t = rays * depth
    I_t = _texture(X_t).reshape(1, 3, H, W)
    # support frame: intersect its rays with the plane, expressed in camera t
    T_t_tk = torch.linalg.inv(T_tk_t)
    R, t = T_t_tk[0, :3, :3], T_t_tk[0, :3, 3]
    dirs = R @ rays[0]                                                   # ray directions in camera t
    s = (dist - n @ t) / (n @ dirs)
    X = dirs * s + t[:, None]
    I_tk = _texture(X[None]).reshape(1, 3, H, W)
    return I_t, depth.reshape(1, 1, H, W), I_tk, K


def test_warp_reproduces_target_on_textured_plane():
    T = pose_vec_to_mat(torch.tensor([[0.02, -0.03, 0.01]], dtype=D64),
                        torch.tensor([[0.25, 0.05, -0.3]], dtype=D64))
    I_t, depth, I_tk, K = _plane_scene(T_tk_t=T)
    pix, valid = correspondence_map(depth, T, K)
    warped = bilinear_sample(I_tk, pix)
    err = (warped - I_t).abs().mean(dim=1, keepdim=True)[valid]
    assert valid.float().mean() > 0.7
    assert err.mean() < 2e-3 and err.max() < 1e-2
    # the identity warp and a wrong pose both do far worse
    assert (I_tk - I_t).abs().mean(dim=1, keepdim=True)[valid].mean() > 20 * err.mean()
    T_bad = T.clone()
    T_bad[0, 0, 3] += 0.2
    pix_bad, _ = correspondence_map(depth, T_bad, K)
    bad = (bilinear_sample(I_tk, pix_bad) - I_t).abs().mean(dim=1, keepdim=True)[valid]
    assert bad.mean() > 10 * err.mean()


def test_warp_float32_matches_float64():
    T = pose_vec_to_mat(torch.tensor([[0.01, 0.02, -0.01]], dtype=D64), torch.tensor([[0.1, 0.0, 0.2]], dtype=D64))
    I_t, depth, I_tk, K = _plane_scene(H=24, W=32, f=30.0, T_tk_t=T)
    pix64, v64 = correspondence_map(depth, T, K)
    pix32, v32 = correspondence_map(depth.float(), T.float(), K.float())
    assert pix32.dtype == torch.float32
    np.testing.assert_allclose(pix32.numpy(), pix64.numpy(), atol=1e-3)
    assert (v32 == v64).float().mean() > 0.99

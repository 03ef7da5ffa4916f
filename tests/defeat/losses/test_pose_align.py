"""Direct pose alignment: its Jacobian against autograd in float64, convergence on a scene whose pose is known,
the flow-difference pull with gradcheck, and the objective's switches."""
import math

import pytest
import torch
import torch.nn.functional as F

from defeat.losses.objective import LossConfig, defeat_objective
from defeat.losses.pose_align import (align_pose, flow_difference, left_update, residuals_and_jacobian,
                                     with_translation_norm)


def _texture(B, H, W, dtype=torch.float64, seed=0):
    """Smooth random texture (sum of random sinusoids): differentiable everywhere, so its bilinear samples too."""
    g = torch.Generator().manual_seed(seed)
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    img = torch.zeros(B, 3, H, W, dtype=dtype)
    for _ in range(12):
        f = torch.rand(B, 3, 2, generator=g, dtype=dtype) * 0.5
        ph = torch.rand(B, 3, 1, 1, generator=g, dtype=dtype) * 6.28
        img = img + 0.08 * torch.sin(f[..., 0, None, None] * u + f[..., 1, None, None] * v + ph)
    return img + 0.5


def _K(B, H, W, dtype=torch.float64):
    K = torch.tensor([[0.6 * W, 0, W / 2 - 0.5], [0, 1.9 * H, H / 2 - 0.5], [0, 0, 1]], dtype=dtype)
    return K.expand(B, 3, 3).clone()


def _pose(rotvec, t, dtype=torch.float64):
    T = torch.eye(4, dtype=dtype).repeat(len(rotvec), 1, 1)
    return left_update(T, torch.cat([torch.tensor(t, dtype=dtype), torch.tensor(rotvec, dtype=dtype)], dim=1))


def _depth(B, H, W, dtype=torch.float64):
    v = torch.arange(H, dtype=dtype)[:, None].expand(H, W)
    u = torch.arange(W, dtype=dtype)[None].expand(H, W)
    return (4.0 + 2.0 * torch.sin(u / 9.0) + 3.0 * v / H).expand(B, 1, H, W).clone()


def _residual(target, source, depth, K, T, delta):
    """The residual written apart from the module: backproject, move by [R(w) v] T, project, sample."""
    B, C, H, W = target.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=target.dtype), torch.arange(W, dtype=target.dtype), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], dim=0).reshape(3, -1)
    X = torch.linalg.solve(K, pix.expand(B, 3, H * W)) * depth.reshape(B, 1, -1)
    w = delta[:, 3:]
    theta = w.norm(dim=1).clamp(min=1e-30)[:, None, None]
    k = w / theta[..., 0]
    Kx = torch.zeros(B, 3, 3, dtype=w.dtype)
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx = Kx - Kx.transpose(1, 2)
    R = torch.eye(3, dtype=w.dtype) + torch.sin(theta) * Kx + (1 - torch.cos(theta)) * Kx @ Kx
    Xs = R @ (T[:, :3, :3] @ X + T[:, :3, 3:]) + delta[:, :3, None]
    p = K @ Xs
    uv = (p[:, :2] / p[:, 2:]).transpose(1, 2).reshape(B, H, W, 2)
    grid = torch.stack([(2 * uv[..., 0] + 1) / W - 1, (2 * uv[..., 1] + 1) / H - 1], dim=-1)
    warped = F.grid_sample(source, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return (warped - target).flatten(2).transpose(1, 2)


def _ramp(B, H, W):
    """An image linear in u and v (each channel its own slopes): bilinear sampling and central differences are then
    exact, so the analytic Jacobian must equal autograd's to rounding."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    a = torch.tensor([[0.02, -0.01, 0.015], [-0.03, 0.02, 0.01]], dtype=torch.float64)
    return (0.5 + a[0, :, None, None] * u + a[1, :, None, None] * v).expand(B, 3, H, W).clone()


def test_jacobian_matches_autograd_float64():
    B, H, W = 2, 12, 20
    target, source = _texture(B, H, W, seed=1), _ramp(B, H, W)
    depth, K = _depth(B, H, W), _K(B, H, W)
    T = _pose([[0.01, -0.03, 0.005], [-0.02, 0.02, 0.0]], [[0.05, 0.0, -0.2], [-0.1, 0.02, 0.3]])
    r, J, valid = residuals_and_jacobian(target, source, depth, K, T)
    delta0 = torch.zeros(B, 6, dtype=torch.float64)
    r_ref = _residual(target, source, depth, K, T, delta0 + 1e-30)
    assert torch.allclose(r, r_ref, atol=1e-12)
    J_ref = torch.autograd.functional.jacobian(lambda d: _residual(target, source, depth, K, T, d), delta0 + 1e-30)
    J_ref = torch.stack([J_ref[b, :, :, b] for b in range(B)])             # (B, N, C, 6)
    # away from the outermost pixels, where the one-sided differences halve the slope
    X = torch.linalg.solve(K, _homogeneous(B, H, W)) * depth.reshape(B, 1, -1)
    p = K @ (T[:, :3, :3] @ X + T[:, :3, 3:])
    u, v = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    inner = valid & (u > 1) & (u < W - 2) & (v > 1) & (v < H - 2)
    assert inner.sum() > 50
    assert torch.allclose(J[inner], J_ref[inner], rtol=1e-7, atol=1e-10)


def _warp_source(source, depth, K, T):
    """A target frame consistent with ``depth`` and ``T``: the source sampled where each target pixel lands."""
    r, _, _ = residuals_and_jacobian(torch.zeros_like(source), source, depth, K, T)
    B, C, H, W = source.shape
    return r.transpose(1, 2).reshape(B, C, H, W)


def _known_scene(seed, translations):
    """A textured frame, a depth, and the target frame that a turn with these translations makes of it."""
    B, H, W = len(translations), 48, 160
    source = _texture(B, H, W, dtype=torch.float32, seed=seed)
    depth, K = _depth(B, H, W, torch.float32), _K(B, H, W, torch.float32)
    T_true = _pose([[0.0, 0.06, 0.0], [0.01, -0.05, 0.0]], translations, torch.float32)
    return _warp_source(source, depth, K, T_true), source, depth, K, T_true


def _angle(A, B):
    return torch.linalg.matrix_norm(A[:, :3, :3] - B[:, :3, :3]) / math.sqrt(2)


def test_align_recovers_a_known_pose():
    target, source, depth, K, T_true = _known_scene(3, [[0.0, 0.0, -0.3], [0.02, 0.0, -0.25]])
    T0 = _pose([[0.0, 0.02, 0.0], [0.0, -0.01, 0.0]], [[0.0, 0.0, -0.2], [0.0, 0.0, -0.2]], torch.float32)
    T, cost0, cost = align_pose(target, source, depth, K, T0, levels=(4, 2, 1), iters=8)
    assert (cost < cost0).all()
    assert (_angle(T, T_true) < 0.1 * _angle(T0, T_true)).all()
    assert ((T[:, :3, 3] - T_true[:, :3, 3]).norm(dim=1) < 0.1 * (T0[:, :3, 3] - T_true[:, :3, 3]).norm(dim=1)).all()


def test_align_keeping_the_norm_recovers_rotation_and_direction():
    target, source, depth, K, T_true = _known_scene(6, [[0.03, 0.0, -0.3], [0.0, 0.02, -0.25]])
    # the right length, the wrong direction and rotation
    T0 = with_translation_norm(_pose([[0.0, 0.02, 0.0], [0.0, -0.01, 0.0]], [[-0.05, 0.0, -0.3], [0.05, 0.0, -0.2]],
                                     torch.float32), T_true)
    T, cost0, cost = align_pose(target, source, depth, K, T0, levels=(4, 2, 1), iters=8, keep_norm=True)
    assert (cost < cost0).all()
    assert torch.allclose(T[:, :3, 3].norm(dim=1), T0[:, :3, 3].norm(dim=1), rtol=1e-5)
    assert (_angle(T, T_true) < 0.1 * _angle(T0, T_true)).all()
    direction = lambda A: torch.nn.functional.normalize(A[:, :3, 3], dim=1)   # noqa: E731
    assert ((direction(T) - direction(T_true)).norm(dim=1) < 0.1 * (direction(T0) - direction(T_true)).norm(dim=1)).all()


def test_with_translation_norm_float64():
    T = _pose([[0.1, 0.0, 0.0]], [[1.0, 2.0, 2.0]])
    ref = _pose([[0.0, 0.2, 0.0]], [[0.0, 0.0, 6.0]])
    out = with_translation_norm(T, ref)
    assert torch.allclose(out[:, :3, 3], torch.tensor([[2.0, 4.0, 4.0]], dtype=torch.float64))
    assert torch.equal(out[:, :3, :3], T[:, :3, :3]) and torch.equal(out[:, 3], T[:, 3])


def test_align_never_raises_the_cost():
    B, H, W = 3, 24, 80
    target, source = _texture(B, H, W, torch.float32, 4), _texture(B, H, W, torch.float32, 5)   # nothing to align
    depth, K = _depth(B, H, W, torch.float32), _K(B, H, W, torch.float32)
    T0 = _pose([[0.0, 0.02, 0.0]] * B, [[0.0, 0.0, -0.2]] * B, torch.float32)
    _, cost0, cost = align_pose(target, source, depth, K, T0, levels=(2, 1), iters=3)
    assert (cost <= cost0).all()


def test_flow_difference_zero_at_reference_and_gradcheck():
    B, H, W = 2, 6, 10
    depth, K = _depth(B, H, W), _K(B, H, W)
    T_ref = _pose([[0.0, 0.03, 0.0], [0.01, 0.0, 0.0]], [[0.0, 0.0, -0.3], [0.1, 0.0, -0.2]])
    assert flow_difference(depth, K, T_ref, T_ref).item() == pytest.approx(0.0, abs=1e-12)
    delta = torch.tensor([[0.01, 0.0, 0.02, 0.0, 0.01, 0.0], [0.0, 0.03, 0.0, 0.02, 0.0, 0.0]],
                         dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d: flow_difference(depth, K, left_update(T_ref, d), T_ref), (delta,))
    # brute force: the mean over pixels of the smooth-L1 of the projections' difference, summed over u and v
    T = left_update(T_ref, delta.detach())
    X = torch.linalg.solve(K, _homogeneous(B, H, W)) * depth.reshape(B, 1, -1)
    proj = lambda M: (lambda p: p[:, :2] / p[:, 2:])(K @ (M[:, :3, :3] @ X + M[:, :3, 3:]))   # noqa: E731
    d = (proj(T) - proj(T_ref)).abs()
    expected = torch.where(d < 1, 0.5 * d ** 2, d - 0.5).sum(dim=1).mean()
    assert flow_difference(depth, K, T, T_ref).item() == pytest.approx(expected.item(), rel=1e-9)


def _homogeneous(B, H, W):
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    return torch.stack([u, v, torch.ones_like(u)]).reshape(3, -1).expand(B, 3, H * W)


def _batch(B=2, H=32, W=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = {k: torch.rand(B, 3, H, W, generator=g) for k in (-1, 0, 1)}
    disps = [(torch.rand(B, 1, H // 2 ** s, W // 2 ** s, generator=g) * 0.5 + 0.2).requires_grad_(True) for s in range(4)]
    poses = {k: _pose([[0.0, 0.01 * k, 0.0]] * B, [[0.0, 0.0, 0.1 * k]] * B, torch.float32).requires_grad_(True)
             for k in (-1, 1)}
    return images, disps, poses, _K(B, H, W, torch.float32)


def test_objective_switches():
    images, disps, poses, K = _batch()
    base = LossConfig(use_features=False)
    plain = defeat_objective(images, disps, poses, K, None, base, torch.Generator().manual_seed(0))
    assert "align_cost_ratio" not in plain and "pose_align" not in plain
    pulled = defeat_objective(images, disps, poses, K, None, LossConfig(use_features=False, pose_align_weight=0.5),
                              torch.Generator().manual_seed(0))
    # the pull alone: the photometric terms are those of PoseNet's poses, the total adds the weighted pull
    assert pulled["photo"].item() == pytest.approx(plain["photo"].item(), rel=1e-6)
    assert pulled["loss"].item() == pytest.approx(plain["loss"].item() + 0.5 * pulled["pose_align"].item(), rel=1e-5)
    assert 0 < pulled["align_cost_ratio"].item() <= 1.0
    free = defeat_objective(images, disps, poses, K, None,
                            LossConfig(use_features=False, pose_align=True, pose_align_keep_norm=False),
                            torch.Generator().manual_seed(0))
    free["loss"].backward()
    # with the aligned (detached) poses in the photometric loss, nothing of it reaches PoseNet
    assert all(p.grad is None or p.grad.abs().max() == 0 for p in poses.values())
    kept = defeat_objective(images, disps, poses, K, None, LossConfig(use_features=False, pose_align=True),
                            torch.Generator().manual_seed(0))
    kept["loss"].backward()
    # ... but with the length kept, the photometric loss still trains PoseNet's translation length
    assert all(p.grad is not None and p.grad[:, :3, 3].abs().max() > 0 for p in poses.values())

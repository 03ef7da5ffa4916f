"""Direct photometric alignment of a pose on the current depth: the pose the photometric loss would settle on.

Why: PoseNet learned the sign of a turn but answers any turn with about the same few degrees (a step, not a measure
of the image's shift), and DispNet trained on such poses stays far from what it reaches on true ones. With the
depth held fixed, the pose that best explains the support frame is a six-parameter least-squares problem that
Gauss-Newton solves in a few iterations, coarse to fine, from PoseNet's answer: a self-supervised teacher (images,
depth and intrinsics only; nothing of the renderer's). The objective can warp with the aligned pose
(``loss.pose_align``) and pull PoseNet towards it (``loss.pose_align_weight``).

Model: for a target pixel p with depth D(p), ``X' = T X(p)``, ``X(p) = D(p) K^-1 [p, 1]``, and the residual of
each channel c is ``r_c = I_s,c(pi(K X')) - I_t,c(p)``. The update perturbs on the left, ``T <- [R(w) v; 0 1] T``
with ``delta = (v, w)``, so ``dX'/d delta = [I | -[X']x]``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..geometry import axis_angle_to_matrix, backproject, bilinear_sample, project, scale_K


def image_gradients(img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, C, H, W) -> central differences d/du and d/dv, one-sided at the borders (same shape)."""
    p = F.pad(img, (1, 1, 1, 1), mode="replicate")
    gx = (p[..., 1:-1, 2:] - p[..., 1:-1, :-2]) / 2
    gy = (p[..., 2:, 1:-1] - p[..., :-2, 1:-1]) / 2
    return gx, gy


def residuals_and_jacobian(target: torch.Tensor, source: torch.Tensor, depth: torch.Tensor, K: torch.Tensor,
                           T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Photometric residuals of warping ``source`` into ``target`` through ``depth`` and ``T``, and their Jacobian.

    Args:
        target, source: (B, C, H, W) images.
        depth: (B, 1, H, W) depth of the target frame.
        K: (B, 3, 3) intrinsics at (H, W).
        T: (B, 4, 4) target camera into source camera.
    Returns:
        r: (B, N, C) residuals, N = H*W; J: (B, N, C, 6) d r / d (v, w); valid: (B, N) bool, in front of the
        source camera and inside it.
    """
    B, C, H, W = target.shape
    X = backproject(depth, torch.linalg.inv(K))                       # (B, 3, N)
    Xs = T[:, :3, :3] @ X + T[:, :3, 3:]                               # (B, 3, N)
    pix, z = project(Xs, K)                                            # (B, N, 2), (B, N)
    u, v = pix[..., 0], pix[..., 1]
    valid = (z > 1e-3) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    gx, gy = image_gradients(source)
    sampled = bilinear_sample(torch.cat([source, gx, gy], dim=1), pix.reshape(B, H, W, 2)).flatten(2)  # (B, 3C, N)
    warped, sgx, sgy = sampled.split(C, dim=1)
    r = (warped - target.flatten(2)).transpose(1, 2)                  # (B, N, C)
    x, y, zc = Xs[:, 0], Xs[:, 1], Xs[:, 2].clamp(min=1e-3)
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    zero = torch.zeros_like(x)
    # d pix / d X' (2 x 3) times d X' / d delta = [I | -[X']x], written out row by row: (B, N, 6) each
    du = torch.stack([fx / zc, zero, -fx * x / zc ** 2, -fx * x * y / zc ** 2, fx * (1 + x ** 2 / zc ** 2),
                      -fx * y / zc], dim=-1)
    dv = torch.stack([zero, fy / zc, -fy * y / zc ** 2, -fy * (1 + y ** 2 / zc ** 2), fy * x * y / zc ** 2,
                      fy * x / zc], dim=-1)
    J = sgx.transpose(1, 2)[..., None] * du[:, :, None] + sgy.transpose(1, 2)[..., None] * dv[:, :, None]
    return r, J, valid


def left_update(T: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """``[R(w) v; 0 1] @ T`` for (B, 6) ``delta = (v, w)``; its derivative at 0 is the Jacobian's model."""
    E = torch.eye(4, dtype=T.dtype, device=T.device).repeat(T.shape[0], 1, 1)
    E[:, :3, :3] = axis_angle_to_matrix(delta[:, 3:])
    E[:, :3, 3] = delta[:, :3]
    return E @ T


def _tangent_basis(t: torch.Tensor) -> torch.Tensor:
    """(B, 3) translations -> (B, 3, 2) orthonormal bases of the plane orthogonal to each."""
    d = t / t.norm(dim=1, keepdim=True).clamp(min=1e-12)
    # the axis least aligned with d, so that the cross product is well conditioned
    axis = torch.eye(3, dtype=t.dtype, device=t.device)[d.abs().argmin(dim=1)]
    a = torch.linalg.cross(d, axis)
    a = a / a.norm(dim=1, keepdim=True)
    return torch.stack([a, torch.linalg.cross(d, a)], dim=-1)


def _robust_cost(r: torch.Tensor, valid: torch.Tensor, huber: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Huber cost per batch element (mean over valid residuals) and the IRLS weight of each residual (B, N, C)."""
    a = r.abs()
    w = torch.where(a <= huber, torch.ones_like(a), huber / a.clamp(min=1e-12)) * valid[..., None]
    rho = torch.where(a <= huber, 0.5 * a ** 2, huber * (a - 0.5 * huber)) * valid[..., None]
    n = (valid.sum(dim=1) * r.shape[-1]).clamp(min=1)
    return rho.sum(dim=(1, 2)) / n, w


def _downsample(target, source, depth, K, factor):
    if factor == 1:
        return target, source, depth, K
    size = (target.shape[-2] // factor, target.shape[-1] // factor)
    shrink = lambda x: F.interpolate(x, size=size, mode="area")     # noqa: E731
    # depth through its inverse: a far pixel beside a near one averages to somewhere between, not far beyond both
    depth_s = 1.0 / shrink(1.0 / depth.clamp(min=1e-3))
    Ks = scale_K(K, size[1] / target.shape[-1], size[0] / target.shape[-2])
    return shrink(target), shrink(source), depth_s, Ks


@torch.no_grad()
def align_pose(target: torch.Tensor, source: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, T0: torch.Tensor,
               levels: tuple[int, ...] = (4, 2), iters: int = 4, huber: float = 0.05,
               damping: float = 1e-3, keep_norm: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Refine ``T0`` by Levenberg-Marquardt on the Huber photometric cost, coarse to fine.

    Each iteration solves ``(H + damping * diag(H)) delta = -g`` per batch element and keeps the step only where it
    lowers that element's cost, so the returned cost never exceeds the starting one at any level.

    ``keep_norm``: five degrees of freedom, the translation's length held at ``T0``'s. Why: with the depth fixed,
    a free translation takes whatever length that depth implies, so a depth trained on such poses has no scale to
    hold on to and drifts (to the far limit, where it is flat); PoseNet's length changes slowly and anchors it.

    Args:
        target, source: (B, C, H, W) images.
        depth: (B, 1, H, W) target depth (detached; only the pose moves).
        K: (B, 3, 3) intrinsics at (H, W).
        T0: (B, 4, 4) starting pose, target camera into source camera.
        levels: downsampling factors, coarse first (1: full resolution).
        iters: iterations per level.
        huber: Huber threshold on a residual (image units).
        damping: Levenberg-Marquardt factor on the diagonal.
    Returns:
        T: (B, 4, 4) aligned pose; cost0, cost: (B,) Huber cost of ``T0`` and of ``T`` at the finest level.
    """
    T = T0.detach().clone()
    cost0 = cost = None
    for factor in levels:
        t, s, d, k = _downsample(target, source, depth, K, factor)
        r, J, valid = residuals_and_jacobian(t, s, d, k, T)
        cost, w = _robust_cost(r, valid, huber)
        if factor == levels[-1]:
            cost0 = _robust_cost(*residuals_and_jacobian(t, s, d, k, T0.detach())[::2], huber)[0]
        for _ in range(iters):
            Jf, wf, rf = J.flatten(1, 2), w.flatten(1, 2), r.flatten(1, 2)   # (B, N*C, 6), (B, N*C), (B, N*C)
            if keep_norm:   # v = basis @ a: moves orthogonal to the translation, then back onto its sphere
                basis = _tangent_basis(T[:, :3, 3])
                Jf = torch.cat([Jf[..., :3] @ basis, Jf[..., 3:]], dim=-1)
            H = Jf.transpose(1, 2) @ (wf[..., None] * Jf)
            g = Jf.transpose(1, 2) @ (wf * rf)[..., None]
            diag = torch.diagonal(H, dim1=1, dim2=2)
            A = H + torch.diag_embed(damping * diag + 1e-9)
            delta = -torch.linalg.solve(A, g)[..., 0]
            delta = torch.where(torch.isfinite(delta), delta, torch.zeros_like(delta))
            if keep_norm:
                delta = torch.cat([(basis @ delta[:, :2, None])[..., 0], delta[:, 2:]], dim=1)
            T_new = left_update(T, delta)
            if keep_norm:
                T_new = with_translation_norm(T_new, T0)
            r_new, J_new, valid_new = residuals_and_jacobian(t, s, d, k, T_new)
            cost_new, w_new = _robust_cost(r_new, valid_new, huber)
            better = cost_new < cost
            T = torch.where(better[:, None, None], T_new, T)
            cost = torch.where(better, cost_new, cost)
            r = torch.where(better[:, None, None], r_new, r)
            J = torch.where(better[:, None, None, None], J_new, J)
            w = torch.where(better[:, None, None], w_new, w)
    return T, cost0, cost


def with_translation_norm(T: torch.Tensor, T_ref: torch.Tensor) -> torch.Tensor:
    """``T`` (B, 4, 4) with its translation rescaled to the length of ``T_ref``'s (differentiable in ``T_ref``)."""
    t = T[:, :3, 3]
    scale = T_ref[:, :3, 3].norm(dim=1, keepdim=True) / t.norm(dim=1, keepdim=True).clamp(min=1e-12)
    top = torch.cat([T[:, :3, :3], (t * scale)[..., None]], dim=2)
    return torch.cat([top, T[:, 3:]], dim=1)


def flow_difference(depth: torch.Tensor, K: torch.Tensor, T: torch.Tensor, T_ref: torch.Tensor) -> torch.Tensor:
    """How far ``T`` moves each target pixel from where ``T_ref`` moves it (px), averaged (``loss.pose_align_weight``).

    Args:
        depth: (B, 1, H, W) target depth (detach it to train the pose only).
        K: (B, 3, 3) intrinsics at (H, W).
        T, T_ref: (B, 4, 4) poses, target camera into source camera; ``T_ref`` is a fixed reference.
    Returns:
        scalar mean over pixels in front of both cameras of the smooth-L1 (beta 1 px) of the two projections'
        difference, summed over u and v.
    """
    X = backproject(depth, torch.linalg.inv(K))
    pix, z = project(X, K, T)
    ref, z_ref = project(X, K, T_ref.detach())
    ok = ((z > 1e-3) & (z_ref > 1e-3)).to(pix.dtype)
    err = F.smooth_l1_loss(pix, ref, reduction="none", beta=1.0).sum(dim=-1)
    return (err * ok).sum() / ok.sum().clamp(min=1)

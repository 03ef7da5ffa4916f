"""Differentiable two-view geometry of DeFeat-Net's correspondence module (paper eq. 1, 4-6, 9-10).

Conventions (docs/architecture.md): OpenCV camera frame (x right, y down, z forward); ``T_a_b`` maps points
of frame b into frame a; pixel centres sit at integer coordinates ``(u, v)`` with ``u`` along the
width; bilinear sampling uses ``grid_sample(align_corners=False, padding_mode="border")`` with the
normalised coordinate ``x = (2u + 1) / W - 1``. ``K`` is always in pixels of the map it is used
with; :func:`scale_K` moves it between resolutions consistently with that pixel convention.

Everything is batched over the leading dimension and differentiable (float32 or float64).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

# Depth below which a projected point counts as "behind or on" the camera plane.
_EPS_Z = 1e-7


def disp_to_depth(disp: torch.Tensor, min_depth: float = 0.1,
                  max_depth: float = 100.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Map a sigmoid disparity to depth (eq. 1): ``D = 1 / (a * sigma + b)``.

    With ``a = 1/min_depth - 1/max_depth`` and ``b = 1/max_depth``, sigma = 0 gives ``max_depth``
    and sigma = 1 gives ``min_depth``.

    Args:
        disp: (B, 1, H, W) network output in [0, 1].
    Returns:
        scaled_disp: (B, 1, H, W) inverse depth ``a * sigma + b`` in [1/max_depth, 1/min_depth].
        depth: (B, 1, H, W) metres (up to the monocular scale ambiguity).
    """
    if not 0 < min_depth < max_depth:
        raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    a = 1.0 / min_depth - 1.0 / max_depth
    b = 1.0 / max_depth
    scaled = a * disp + b
    return scaled, 1.0 / scaled


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula ``R = I + sinc(t) [w]x + (1 - cos t)/t^2 [w]x^2``.

    Small angles use Taylor series so values and gradients stay finite at exactly zero.

    Args:
        aa: (B, 3) axis-angle vectors (axis * angle in radians).
    Returns:
        (B, 3, 3) rotation matrices.
    """
    if aa.ndim != 2 or aa.shape[1] != 3:
        raise ValueError(f"axis-angle must be (B, 3), got {tuple(aa.shape)}")
    theta2 = (aa * aa).sum(dim=1)
    small = theta2 < 1e-8
    # sqrt of a safe value: keeps the unused branch of torch.where free of NaN gradients.
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))

    wx = skew(aa)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand_as(wx)
    return eye + a[:, None, None] * wx + b[:, None, None] * (wx @ wx)


def skew(v: torch.Tensor) -> torch.Tensor:
    """(B, 3) -> (B, 3, 3) cross-product matrices ``[v]x`` with ``[v]x u = v x u``."""
    x, y, z = v.unbind(dim=1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=1).view(-1, 3, 3)


def pose_vec_to_mat(axisangle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """Build ``T = [R t; 0 1]`` from PoseNet's outputs.

    PoseNet(I_t, I_{t+k}) predicts ``T_{t+k}_t``: it maps points of camera t into camera t+k.
    Any translation scaling (paper 0.001, official code 0.01) happens before this call.

    Args:
        axisangle: (B, 3) rotation as axis * angle.
        translation: (B, 3) translation.
    Returns:
        (B, 4, 4) homogeneous transforms, same dtype as the inputs.
    """
    if translation.shape != axisangle.shape:
        raise ValueError(f"axisangle {tuple(axisangle.shape)} and translation "
                         f"{tuple(translation.shape)} must both be (B, 3)")
    R = axis_angle_to_matrix(axisangle)
    top = torch.cat([R, translation[:, :, None]], dim=2)
    bottom = torch.zeros_like(top[:, :1, :])
    bottom[:, 0, 3] = 1.0
    return torch.cat([top, bottom], dim=1)


def invert_transform(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms in closed form, ``[R^T, -R^T t; 0 1]`` (differentiable).

    Args:
        T: (B, 4, 4) rigid transforms (R orthonormal).
    Returns:
        (B, 4, 4) their inverses, same dtype.
    """
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"expected (B, 4, 4) transforms, got {tuple(T.shape)}")
    Rt = T[:, :3, :3].transpose(1, 2)
    t = -Rt @ T[:, :3, 3:]
    return torch.cat([torch.cat([Rt, t], dim=2), T[:, 3:, :]], dim=1)


def scale_K(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Intrinsics of an image resized by factors ``(sx, sy)`` (new size = old size * s).

    With pixel centres at integer coordinates, a point at ``u`` moves to ``(u + 0.5) * sx - 0.5``:
    ``fx' = fx * sx`` and ``cx' = (cx + 0.5) * sx - 0.5`` (likewise for y).

    Args:
        K: (B, 3, 3) or (3, 3) intrinsics.
    Returns:
        Intrinsics of the same shape for the resized image.
    """
    S = torch.tensor([[sx, 0.0, 0.5 * sx - 0.5],
                      [0.0, sy, 0.5 * sy - 0.5],
                      [0.0, 0.0, 1.0]], dtype=K.dtype, device=K.device)
    return S @ K


def pixel_grid(B: int, H: int, W: int, dtype: torch.dtype = torch.float32,
               device: torch.device | str | None = None) -> torch.Tensor:
    """Integer pixel-centre coordinates.

    Returns:
        (B, H, W, 2) with ``[..., 0] = u`` (column) and ``[..., 1] = v`` (row).
    """
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype, device=device),
                          torch.arange(W, dtype=dtype, device=device), indexing="ij")
    return torch.stack([u, v], dim=-1).expand(B, H, W, 2)


def backproject(depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    """Lift every pixel to 3D (eq. 4): ``q = K^-1 [u, v, 1]^T * D(u, v)``.

    Args:
        depth: (B, 1, H, W) depth along the optical axis.
        K_inv: (B, 3, 3) inverse intrinsics of the depth map's resolution.
    Returns:
        (B, 3, H*W) camera-frame points, row-major pixel order.
    """
    B, C, H, W = depth.shape
    if C != 1:
        raise ValueError(f"depth must be (B, 1, H, W), got {tuple(depth.shape)}")
    pix = pixel_grid(B, H, W, dtype=depth.dtype, device=depth.device).reshape(B, H * W, 2)
    pix_h = torch.cat([pix, torch.ones_like(pix[..., :1])], dim=-1).transpose(1, 2)
    rays = K_inv.to(depth.dtype) @ pix_h
    return rays * depth.reshape(B, 1, H * W)


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply (B, 4, 4) transforms to (B, 3, N) points."""
    return T[:, :3, :3] @ points + T[:, :3, 3:]


def project(points: torch.Tensor, K: torch.Tensor,
            T: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Move points into another camera and project them (eq. 5): ``c = pi(K T q)``.

    Args:
        points: (B, 3, N) points in the source camera frame.
        K: (B, 3, 3) intrinsics of the target image.
        T: (B, 4, 4) target-from-source transform, or None for the identity.
    Returns:
        pix: (B, N, 2) sub-pixel coordinates ``(u, v)`` in the target image. Points with
            ``z <= 1e-7`` are divided by 1e-7 (finite but meaningless: check ``z``).
        z: (B, N) depth of each point in the target camera.
    """
    cam = points if T is None else transform_points(T.to(points.dtype), points)
    proj = K.to(points.dtype) @ cam
    z = proj[:, 2]
    pix = proj[:, :2] / z.clamp(min=_EPS_Z)[:, None]
    return pix.transpose(1, 2), cam[:, 2]


def correspondence_map(depth: torch.Tensor, T_tk_t: torch.Tensor,
                       K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each pixel of frame t lands in frame t+k (eq. 4-6).

    Args:
        depth: (B, 1, H, W) depth of frame t.
        T_tk_t: (B, 4, 4) transform mapping camera t into camera t+k.
        K: (B, 3, 3) intrinsics at the depth map's resolution (shared by both frames).
    Returns:
        pix: (B, H, W, 2) coordinates ``(u, v)`` in frame t+k.
        valid: (B, 1, H, W) bool: in front of camera t+k and inside ``[0, W-1] x [0, H-1]``,
            the region where bilinear sampling uses four real neighbours (no border clamping).
    """
    pix, _, valid = correspondence_map_with_depth(depth, T_tk_t, K)
    return pix, valid


def correspondence_map_with_depth(depth: torch.Tensor, T_tk_t: torch.Tensor,
                                  K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`correspondence_map` plus each point's depth in camera t+k, (B, 1, H, W)."""
    B, _, H, W = depth.shape
    points = backproject(depth, torch.linalg.inv(K.to(depth.dtype)))
    pix, z = project(points, K, T_tk_t)
    pix = pix.reshape(B, H, W, 2)
    z = z.reshape(B, 1, H, W)
    u, v = pix[..., 0], pix[..., 1]
    valid = (z[:, 0] > _EPS_Z) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    return pix, z, valid[:, None]


def pixels_to_grid(pix: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Pixel coordinates -> grid_sample coordinates for ``align_corners=False``.

    Args:
        pix: (..., 2) coordinates ``(u, v)`` in an image of size (H, W).
    Returns:
        (..., 2) normalised ``((2u + 1)/W - 1, (2v + 1)/H - 1)``.
    """
    size = torch.tensor([W, H], dtype=pix.dtype, device=pix.device)
    return (2.0 * pix + 1.0) / size - 1.0


def bilinear_sample(img: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
    """Differentiable bilinear sampler ``img<pix>`` (eq. 9-10), border padding.

    Args:
        img: (B, C, H, W) image or feature map to sample from.
        pix: (B, h, w, 2) coordinates ``(u, v)`` in ``img``'s pixels.
    Returns:
        (B, C, h, w) sampled values.
    """
    H, W = img.shape[-2:]
    grid = pixels_to_grid(pix.to(img.dtype), H, W)
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=False)

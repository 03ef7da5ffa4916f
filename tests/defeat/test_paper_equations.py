"""Equations (2) and (13) of the paper against references written differently from the package.

Eq. (2): PoseNet's six outputs become ``T_{t+k}_t`` (axis-angle rotation, scaled translation); checked with
scipy's rotation-vector conversion on the raw decoder output. Eq. (13): the feature-warp loss, checked with
a per-pixel float64 loop (back-projection, rigid motion, projection, bilinear look-up with border clamping,
3x3 SSIM with reflected indices, minimum reprojection chosen on the photometric error).
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from defeat.config import validate
from defeat.geometry import pose_vec_to_mat
from defeat.losses.objective import LossConfig, defeat_objective
from defeat.model import DeFeatModel

SMALL = {"width": 8, "feat_width": 8, "feat_dims": 8, "feat_blocks": [1, 1, 1, 1]}


def test_posenet_output_transform_matches_scipy():
    torch.manual_seed(3)
    cfg = validate({"model": {**SMALL, "pose_trans_scale": 0.05, "pose_rot_scale": 0.2}})
    model = DeFeatModel(cfg).eval()
    raw = []
    model.nets["pose"].decoder[-1].register_forward_hook(lambda m, i, o: raw.append(o.mean(dim=(2, 3))))
    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(2, 3, 64, 96, generator=g), torch.rand(2, 3, 64, 96, generator=g)
    with torch.no_grad():
        T = model.pose(a, b).double().numpy()
    out = raw[0].double().numpy()
    for i in range(2):
        R = Rotation.from_rotvec(0.2 * out[i, :3]).as_matrix()
        np.testing.assert_allclose(T[i, :3, :3], R, atol=1e-6)
        np.testing.assert_allclose(T[i, :3, 3], 0.05 * out[i, 3:], atol=1e-7)
        np.testing.assert_allclose(T[i, 3], [0, 0, 0, 1])


# ---------------------------------------------------------------- eq. (13), brute force

def _bilinear(img: np.ndarray, u: float, v: float) -> np.ndarray:
    """(C, H, W) at (u, v), coordinates clamped to the image (grid_sample's border padding)."""
    _, H, W = img.shape
    u, v = min(max(u, 0.0), W - 1.0), min(max(v, 0.0), H - 1.0)
    x0, y0 = int(np.floor(u)), int(np.floor(v))
    x1, y1 = min(x0 + 1, W - 1), min(y0 + 1, H - 1)
    ax, ay = u - x0, v - y0
    return ((1 - ax) * (1 - ay) * img[:, y0, x0] + ax * (1 - ay) * img[:, y0, x1]
            + (1 - ax) * ay * img[:, y1, x0] + ax * ay * img[:, y1, x1])


def _warp(src: np.ndarray, depth: np.ndarray, T: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Support map ``src`` (C, H, W) resampled into the target frame, one pixel at a time."""
    C, H, W = src.shape
    out = np.zeros_like(src)
    Kinv = np.linalg.inv(K)
    for y in range(H):
        for x in range(W):
            X = depth[y, x] * (Kinv @ np.array([x, y, 1.0]))
            Xk = T[:3, :3] @ X + T[:3, 3]
            p = K @ Xk
            out[:, y, x] = _bilinear(src, p[0] / p[2], p[1] / p[2])
    return out


def _reflect(i: int, n: int) -> int:
    return -i if i < 0 else (2 * (n - 1) - i if i >= n else i)


def _psi(a: np.ndarray, b: np.ndarray, alpha: float) -> np.ndarray:
    """Eq. (11) per pixel: alpha (1 - SSIM)/2 + (1 - alpha) L1, channel mean; 3x3 windows, reflected edges."""
    C, H, W = a.shape
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    out = np.zeros((H, W))
    for y in range(H):
        for x in range(W):
            ys = [_reflect(y + d, H) for d in (-1, 0, 1)]
            xs = [_reflect(x + d, W) for d in (-1, 0, 1)]
            wa, wb = a[:, ys][:, :, xs].reshape(C, 9), b[:, ys][:, :, xs].reshape(C, 9)
            ma, mb = wa.mean(1), wb.mean(1)
            va, vb = (wa ** 2).mean(1) - ma ** 2, (wb ** 2).mean(1) - mb ** 2
            cov = (wa * wb).mean(1) - ma * mb
            s = (2 * ma * mb + c1) * (2 * cov + c2) / ((ma ** 2 + mb ** 2 + c1) * (va + vb + c2))
            dssim = np.clip((1 - s) / 2, 0, 1).mean()
            out[y, x] = alpha * dssim + (1 - alpha) * np.abs(a[:, y, x] - b[:, y, x]).mean()
    return out


def test_feature_warp_loss_matches_per_pixel_reference():
    g = torch.Generator().manual_seed(5)
    B, H, W, n = 1, 6, 8, 4
    K = torch.tensor([[7.0, 0, 3.6], [0, 7.2, 2.4], [0, 0, 1]], dtype=torch.float64)[None]
    images = {k: torch.rand(B, 3, H, W, generator=g, dtype=torch.float64) for k in (-1, 0, 1)}
    feats = {k: torch.nn.functional.normalize(torch.randn(B, n, H, W, generator=g, dtype=torch.float64), dim=1)
             for k in (-1, 0, 1)}
    disp = 0.2 + 0.6 * torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)
    disps = [disp] + [torch.nn.functional.avg_pool2d(disp, 2 ** s, ceil_mode=True) for s in (1, 2, 3)]
    poses = {-1: pose_vec_to_mat(torch.tensor([[0.02, -0.05, 0.01]], dtype=torch.float64),
                                 torch.tensor([[0.05, 0.0, 0.3]], dtype=torch.float64)),
             1: pose_vec_to_mat(torch.tensor([[-0.03, 0.04, 0.0]], dtype=torch.float64),
                                torch.tensor([[-0.04, 0.02, -0.25]], dtype=torch.float64))}
    cfg = LossConfig(automask=False, min_depth=0.5, max_depth=20.0, max_positives=50)
    out = defeat_objective(images, disps, poses, K, feats, cfg, generator=torch.Generator().manual_seed(0))

    # Reference: depth of eq. (1), per-pixel warps of images and features, choice of k on the photometric error.
    sigma = disp[0, 0].numpy()
    depth = 1.0 / ((1 / 0.5 - 1 / 20.0) * sigma + 1 / 20.0)
    Kn = K[0].numpy()
    photo, feat = [], []
    for k in (-1, 1):
        T = poses[k][0].numpy()
        photo.append(_psi(images[0][0].numpy(), _warp(images[k][0].numpy(), depth, T, Kn), cfg.alpha))
        feat.append(_psi(feats[0][0].numpy(), _warp(feats[k][0].numpy(), depth, T, Kn), cfg.alpha))
    choice = np.argmin(np.stack(photo), axis=0)
    ref = np.where(choice == 0, feat[0], feat[1]).mean()
    np.testing.assert_allclose(out["feat_warp"].item(), ref, rtol=1e-9)
    assert abs(feat[0].mean() - feat[1].mean()) > 1e-3  # the choice of k matters on this data

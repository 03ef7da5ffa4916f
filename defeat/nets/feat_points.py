"""FeatNet's descriptors at given points, without its dense map.

A tracker uses FeatNet's map only where its keypoints are, and most of FeatNet's arithmetic is its head:
``last_conv`` (a 3x3 convolution from 10w to 4w channels) over the whole map at 1/2 (or 1/4) resolution.
:func:`descriptors_at` runs the trunk (encoder and pyramid) densely and evaluates the head only at the map
pixels that the bilinear sampling of the keypoints reaches (tap by tap, on rows gathered from the map below);
the full-resolution local branch likewise. It returns what :func:`slam.frontend.keypoints.sample_descriptors`
reads from the dense map, up to rounding.

Inference only (BatchNorm with its running statistics).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .feat_net import FeatNet
from .layers import ConvBlock


def descriptors_at(net: FeatNet, x: torch.Tensor, points: list[torch.Tensor],
                   image_size: tuple[int, int] | None = None) -> list[torch.Tensor]:
    """Descriptors of ``net(x)`` sampled at sub-pixel points, computed at those points only.

    Args:
        net: FeatNet in eval mode.
        x: (B, 3, H, W) network input in [0, 1].
        points: B tensors (M_b, 2) of positions (u, v) in a frame of ``image_size`` (pixel centres at
            integers), the convention of :func:`slam.frontend.keypoints.sample_descriptors`.
        image_size: (h, w) of the frame the points are given in (default: (H, W)).
    Returns:
        B tensors (M_b, n), unit L2 norm: bilinear (border-clamped) samples of the unit descriptor map,
        re-normalised.
    """
    if net.training:
        raise ValueError("descriptors_at: FeatNet must be in eval mode (BatchNorm's running statistics)")
    if len(points) != x.shape[0]:
        raise ValueError(f"descriptors_at: {x.shape[0]} images but {len(points)} point sets")
    skip, fused = net.trunk(x)
    H, W = x.shape[-2:]
    ih, iw = image_size or (H, W)
    b, uy, ux, inverse, w4 = _full_res_taps(points, (H, W), (ih, iw), x.device)
    context = _context_at(net, skip, fused, (H, W), b, uy, ux)             # (P, n)
    local = None if net.local is None else _local_at(net.local, net.local_input(x), b, uy, ux)
    desc = net.join(context, local)                                        # (P, n) unit rows
    out = F.normalize(_weighted_rows(desc, inverse, w4), dim=1)           # (sum M_b, n)
    return list(out.split([len(p) for p in points]))


def _full_res_taps(points: list[torch.Tensor], hw: tuple[int, int], image_hw: tuple[int, int],
                   device: torch.device):
    """The map pixels that bilinear sampling at ``points`` reads: unique (b, y, x), and for each point the
    index of its four taps in them (sum M_b, 4) and their weights (sum M_b, 4)."""
    H, W = hw
    ih, iw = image_hw
    pts = torch.cat([torch.as_tensor(p, dtype=torch.float32) for p in points]).to(device).reshape(-1, 2)
    bi = torch.cat([torch.full((len(p),), i, dtype=torch.long) for i, p in enumerate(points)]).to(device)
    # grid_sample(align_corners=False, padding_mode="border") at x = (2u + 1) / iw - 1: map coordinate, clamped
    X = ((pts[:, 0] + 0.5) * (W / iw) - 0.5).clamp(0, W - 1)
    Y = ((pts[:, 1] + 0.5) * (H / ih) - 0.5).clamp(0, H - 1)
    ys, xs, w4 = _four_taps(Y, H, X, W)
    ub, uy, ux, inverse = _unique_pixels(bi[:, None].expand_as(ys), ys, xs, hw)
    return ub, uy, ux, inverse, w4


def _ac_taps(y: torch.Tensor, x: torch.Tensor, out_hw: tuple[int, int], in_hw: tuple[int, int]):
    """For pixels (y, x) of an (out_h, out_w) map upsampled bilinearly with align_corners=True from
    (in_h, in_w): their four source pixels ((P, 4) y, (P, 4) x) and weights (P, 4)."""
    def src(v, n_out, n_in):
        return v.to(torch.float32) * ((n_in - 1) / (n_out - 1) if n_out > 1 else 0.0)
    return _four_taps(src(y, out_hw[0], in_hw[0]), in_hw[0], src(x, out_hw[1], in_hw[1]), in_hw[1])


def _four_taps(Y: torch.Tensor, h: int, X: torch.Tensor, w: int):
    """Bilinear taps of (P,) map coordinates (Y, X) in [0, h - 1] x [0, w - 1]: (P, 4) rows, (P, 4) columns
    (the next pixel clamped to the map) and (P, 4) weights."""
    y0, x0 = Y.floor(), X.floor()
    fy, fx = Y - y0, X - x0
    y0, x0 = y0.long().clamp(0, h - 1), x0.long().clamp(0, w - 1)
    y1, x1 = (y0 + 1).clamp(max=h - 1), (x0 + 1).clamp(max=w - 1)
    ys = torch.stack([y0, y0, y1, y1], 1)
    xs = torch.stack([x0, x1, x0, x1], 1)
    return ys, xs, torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)


def _upsampled_at(value_at, b: torch.Tensor, y: torch.Tensor, x: torch.Tensor, out_hw, in_hw) -> torch.Tensor:
    """(P, C) values at pixels (b, y, x) of a map upsampled (align_corners=True) from ``in_hw``, where
    ``value_at(b, y, x)`` gives (Q, C) values of the source map at unique source pixels."""
    ys, xs, w = _ac_taps(y, x, out_hw, in_hw)
    ub, uy, ux, inv = _unique_pixels(b[:, None].expand_as(ys), ys, xs, in_hw)
    return _weighted_rows(value_at(ub, uy, ux), inv, w)


def _weighted_rows(src: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(P, C) sums ``sum_k w[:, k] * src[idx[:, k]]`` of rows of ``src`` (Q, C), for (P, K) ``idx`` and ``w``."""
    out = _gather(src, idx[:, 0]) * w[:, :1]
    for k in range(1, idx.shape[1]):
        out.addcmul_(_gather(src, idx[:, k]), w[:, k:k + 1])
    return out


def _context_at(net: FeatNet, skip: torch.Tensor, fused: torch.Tensor, full: tuple[int, int], b, y, x
                ) -> torch.Tensor:
    """(P, n) context path before normalisation at full-resolution pixels (b, y, x) of an (H, W) input,
    ``skip`` (B, w, H/2, W/2) and ``fused`` (B, 10w, H/4, W/4) from :meth:`FeatNet.trunk`."""
    half, quarter = tuple(skip.shape[-2:]), tuple(fused.shape[-2:])
    head = net.last_conv
    kernel = head.conv.weight.flatten(1).T                              # (4w, w): the head's 1x1 convolution
    fused_at = _rows(fused)
    skip_at = _rows(skip)
    if net.fuse_at == "quarter":                                         # out = up(last_conv(fused)) + skip
        block = _block_at(head.block, fused_at, quarter)
        last = lambda qb, qy, qx: block(qb, qy, qx) @ kernel
        out_at = lambda hb, hy, hx: _upsampled_at(last, hb, hy, hx, half, quarter) + skip_at(hb, hy, hx)
    else:                                                                # out = last_conv(up(fused)) + skip
        # Upsampled densely: the 3x3 windows of the needed pixels cover much of the half-resolution map, and one
        # interpolation of the whole map costs less than gathering and weighting four rows for each of those.
        block = _block_at(head.block, _rows(F.interpolate(fused, size=half, mode="bilinear", align_corners=True)), half)
        out_at = lambda hb, hy, hx: block(hb, hy, hx) @ kernel + skip_at(hb, hy, hx)
    proj = net.feature_conv.weight.flatten(1).T                          # (w, n): a 1x1 convolution, no bias
    return _upsampled_at(lambda hb, hy, hx: out_at(hb, hy, hx) @ proj, b, y, x, full, half)


def _rows(t: torch.Tensor):
    """``value_at(b, y, x)`` -> (P, C) rows of a (B, C, H, W) map."""
    flat = t.permute(0, 2, 3, 1).reshape(-1, t.shape[1])                 # a view in channels-last layout
    h, w = t.shape[-2:]
    return lambda b, y, x: _gather(flat, (b * h + y) * w + x)


def _local_at(branch: nn.Sequential, inp: torch.Tensor, b, y, x) -> torch.Tensor:
    """(P, n) the local branch (three 3x3 ConvBlocks and a 1x1 convolution, full resolution) at pixels (b, y, x)
    of its (B, C, H, W) input: each block is evaluated at the union of the windows the next one reads, a
    small part of a full-resolution map. The first block (from one or two channels)
    runs densely: gathered, its rows are too narrow for the products to pay."""
    hw = tuple(inp.shape[-2:])
    first = _rows(branch.block1(inp).contiguous(memory_format=torch.channels_last))
    second = _block_at(branch.block2, first, hw)
    return _conv_block_at(branch.block3, second, b, y, x, hw) @ branch.conv.weight.flatten(1).T


def _block_at(block: ConvBlock, value_at, hw: tuple[int, int]):
    """``value_at(b, y, x)`` of a 3x3 ConvBlock's output, from that of its input."""
    return lambda b, y, x: _conv_block_at(block, value_at, b, y, x, hw)


def _unique_pixels(b: torch.Tensor, y: torch.Tensor, x: torch.Tensor, hw: tuple[int, int]):
    """The distinct pixels (b, y, x) among same-shaped index tensors of an ``hw`` map: (K,) b, y, x and, in
    the shape of the input, the index of each pixel among them."""
    h, w = hw
    key = (b * h + y) * w + x
    n = (int(b.max()) + 1) * h * w if b.numel() else 0
    uniq, inv = _unique(key.reshape(-1), n)
    return uniq // (h * w), uniq // w % h, uniq % w, inv.view(key.shape)


def _unique(key: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.unique(key, return_inverse=True)`` for integer keys in [0, n), through a table of n entries
    instead of a sort (the keys are pixel indices, n a few maps' worth)."""
    seen = torch.zeros(n, dtype=torch.bool, device=key.device)
    seen[key] = True
    uniq = seen.nonzero()[:, 0]
    slot = torch.empty(n, dtype=torch.long, device=key.device)
    slot[uniq] = torch.arange(len(uniq), device=key.device)
    return uniq, slot[key]


def _gather(table: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows ``table[idx]`` of a (K, C) table. Why ``F.embedding``: on the CPU its kernel copies wide rows
    several times faster than ``index_select`` or indexing (docs/experiments.md)."""
    return F.embedding(idx, table)


def _reflect(v: torch.Tensor, n: int) -> torch.Tensor:
    """Index into an axis of length ``n`` that reflection padding reads for index ``v`` in [-1, n]."""
    return torch.where(v < 0, -v, torch.where(v >= n, 2 * (n - 1) - v, v))


def _conv_block_at(block: ConvBlock, value_at, b, y, x, hw: tuple[int, int]) -> torch.Tensor:
    """A stride-1 3x3 :class:`ConvBlock` (reflection pad, conv, BatchNorm, ReLU) at pixels (b, y, x) of an
    ``hw`` map whose values ``value_at(b, y, x)`` gives as (K, C) rows -> (P, C_out).

    The input is evaluated once at the union of the pixels' 3x3 windows, then the kernel is applied tap by
    tap (nine (P, C) x (C, C_out) products; stacking (P, 9 C) patches costs more in memory traffic)."""
    conv: nn.Conv2d = block.layers.conv
    if conv.kernel_size != (3, 3) or conv.stride != (1, 1) or conv.dilation != (1, 1):
        raise ValueError("descriptors_at: the head must be a stride-1, undilated 3x3 ConvBlock")
    h, w = hw
    off = torch.arange(-1, 2, device=y.device)
    ty = _reflect(y[:, None, None] + off[None, :, None], h).expand(-1, 3, 3)
    tx = _reflect(x[:, None, None] + off[None, None, :], w).expand(-1, 3, 3)
    ub, uy, ux, inv = _unique_pixels(b[:, None, None].expand_as(ty), ty, tx, hw)
    table = value_at(ub, uy, ux)                                         # (K, C)
    inv = inv.view(len(b), 9)
    taps = conv.weight.permute(2, 3, 1, 0).reshape(9, conv.in_channels, conv.out_channels)
    z = _gather(table, inv[:, 0]) @ taps[0]
    for t in range(1, 9):
        z.addmm_(_gather(table, inv[:, t]), taps[t])
    bn: nn.BatchNorm2d = block.layers.bn
    z = (z - bn.running_mean) * torch.rsqrt(bn.running_var + bn.eps) * bn.weight + bn.bias
    return z.relu() if "act" in block.layers._modules else z

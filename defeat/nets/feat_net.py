"""FeatNet: residual encoder-decoder with a spatial-pyramid-pooling last encoder stage (paper Sec. 3.1, eq. 3).

Layout of the official DeFeat-Net FeatNet (a PSMNet-style feature extractor), with base width w (official 32):

- ``first_conv``: three 3x3 ConvBlocks at w channels, the first with stride 2 (1/2 resolution);
- ``layer1`` 3 residual blocks at w, ``layer2`` 16 blocks at 2w with stride 2 (1/4), ``layer3`` 3 blocks at 4w,
  ``layer4`` 3 blocks at 4w with dilation 2;
- ``spp_module``: average pools of 32/16/8/4 (at 1/4 resolution), each reduced to w channels by a 1x1
  ConvBlock and upsampled back;
- fusion: [layer2, layer4, 4 SPP branches] (10w channels) upsampled to 1/2, ``last_conv`` (3x3 to 4w, 1x1 to w)
  plus the ``first_conv`` skip, upsampled to full resolution, ``feature_conv`` 1x1 to n, L2-normalised.
  (Option, not official: ``last_conv`` at 1/4 before the upsampling, ``fuse_at="quarter"``.)

Upsampling is bilinear with align_corners=True as in the official code (so its checkpoints behave the same).

Optional local branch (``local_branch``, not in the official code): three 3x3 ConvBlocks at full resolution on
the locally contrast-normalised grey image (:func:`local_contrast`) or on the normalised doubled-angle field of
its gradients (:func:`local_orientation`, ``local_input="orientation"``), projected to n by a 1x1 convolution
(initialised at ``LOCAL_INIT_STD``) and added before the normalisation. Why: the context path reaches full resolution only through
upsampling, and the low-contrast texture that tells a point from its neighbours a few pixels away (road,
walls, night) is small beside the context activations; contrast normalisation also takes out the local gain
and offset that separate day from night. Between day and night the brighter side of an edge often changes
(a window dark by day is lit by night, the far street goes black behind a lit car), and a branch that sees the
grey values learns their polarity; the doubled-angle field keeps an edge's place and direction and drops its
polarity. It can be added to a trained FeatNet (``defeat.train_state grow``).
"""
from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn

from .layers import ConvBlock, ResidualBlock, check_image, scaled_channels, unit_channels

SPP_POOLS = (32, 16, 8, 4)
FUSE_AT = ("half", "quarter")
STAGE_BLOCKS = (3, 16, 3, 3)
LCN_WINDOW = 7      # px: the window of the local mean and standard deviation
LCN_EPS = 1e-3      # intensity floor of the local standard deviation (images in [0, 1]; night texture is faint)
# The branch's projection starts at this std, sized so that the branch's output starts at about a third of a
# trained context path's: started at zero, Adam at the run's learning rate grows it too slowly to matter
# (docs/experiments.md, "A local branch for FeatNet").
LOCAL_INIT_STD = 2.5


def local_contrast(x: torch.Tensor, window: int = LCN_WINDOW, eps: float = LCN_EPS) -> torch.Tensor:
    """(B, 3, H, W) image in [0, 1] -> (B, 1, H, W) grey ``(g - mean) / sqrt(var + eps^2)`` over a square window.

    The window is clipped at the border (its mean and variance over the pixels inside the image).
    """
    g = x.mean(dim=1, keepdim=True)
    mu = _window_mean(g, window)
    var = (_window_mean(g * g, window) - mu * mu).clamp(min=0.0)
    return (g - mu) / torch.sqrt(var + eps ** 2)


def _window_mean(t: torch.Tensor, window: int) -> torch.Tensor:
    """Mean of (B, C, H, W) over each pixel's square window, clipped at the border (the pixels inside the image)."""
    return F.avg_pool2d(t, kernel_size=window, stride=1, padding=window // 2, count_include_pad=False)


SOBEL_X = ((-1.0, 0.0, 1.0), (-2.0, 0.0, 2.0), (-1.0, 0.0, 1.0))


def local_orientation(x: torch.Tensor, window: int = LCN_WINDOW, eps: float = LCN_EPS) -> torch.Tensor:
    """(B, 3, H, W) image in [0, 1] -> (B, 2, H, W) doubled-angle gradient field, locally normalised.

    With the grey image's Sobel gradient (gx, gy) / 8 (replicated border) and ``m = |g|``, the field is
    ``(gx^2 - gy^2, 2 gx gy) / m`` (the gradient's angle doubled, at its magnitude: unchanged when the image is
    inverted), divided by ``sqrt(mean(m^2) + eps^2)`` over a square window clipped at the border (unchanged by a
    gain).
    """
    g = F.pad(x.mean(dim=1, keepdim=True), (1, 1, 1, 1), mode="replicate")
    kx = torch.tensor(SOBEL_X, dtype=x.dtype, device=x.device).view(1, 1, 3, 3) / 8
    gx, gy = F.conv2d(g, kx), F.conv2d(g, kx.transpose(2, 3))
    m2 = gx * gx + gy * gy
    field = torch.cat([gx * gx - gy * gy, 2 * gx * gy], dim=1) / torch.sqrt(m2 + eps ** 4)
    return field / torch.sqrt(_window_mean(m2, window) + eps ** 2)


LOCAL_INPUTS = {"contrast": (local_contrast, 1), "orientation": (local_orientation, 2)}


class PyramidPool(nn.Module):
    """Average pool with a square kernel (stride = kernel), shrunk where the map is too small for it.

    The official code pools with a fixed kernel and fails on maps smaller than it (a 96x320 input gives a 24x80
    map at 1/4 resolution, smaller than 32). Here an axis shorter than the kernel is pooled with half its
    length, and if the result would be a single cell the longer axis is also pooled with half its length:
    BatchNorm in training needs more than one value per channel at batch size 1. Wherever the official kernel
    gives more than one cell (e.g. 1x5 cells at 192x640) the pooling is exactly the official one.
    """

    def __init__(self, kernel_size: int) -> None:
        super().__init__()
        self.kernel_size = kernel_size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        sizes = x.shape[-2:]
        k = [self.kernel_size if n >= self.kernel_size else max(1, n // 2) for n in sizes]
        if all(n // kk == 1 for n, kk in zip(sizes, k)):
            longer = 0 if sizes[0] >= sizes[1] else 1
            k[longer] = max(1, sizes[longer] // 2)
        return F.avg_pool2d(x, kernel_size=k, stride=k)


def _upsample_like(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, size=ref.shape[-2:], mode="bilinear", align_corners=True)


class FeatNet(nn.Module):
    """Dense descriptor network: (B, 3, H, W) -> (B, n, H, W), unit L2 norm along channels.

    Args:
        n_dims: descriptor dimension n.
        width: base channels w (official 32); all stages scale with it.
        blocks: residual blocks in layer1..layer4 (official (3, 16, 3, 3)).
        local_branch: add the full-resolution branch (module docstring).
        local_input: what the branch sees, "contrast" (:func:`local_contrast`) or "orientation"
            (:func:`local_orientation`).
        local_mix: 0: the branch's output is added to the context path's; w > 0: both are unit-normalised
            per pixel first and the branch's weighted w (their relative scale is then fixed).
        fuse_at: "half" (official): ``last_conv`` runs on the fused maps upsampled to 1/2 resolution;
            "quarter": it runs on them at 1/4 and its output is upsampled (the same weights, 4x less arithmetic).
    """

    def __init__(self, n_dims: int = 32, width: int = 32, blocks: tuple[int, int, int, int] = STAGE_BLOCKS,
                 local_branch: bool = False, local_input: str = "contrast", local_mix: float = 0.0,
                 fuse_at: str = "half") -> None:
        super().__init__()
        if n_dims < 1 or width < 1 or len(blocks) != 4 or min(blocks) < 1:
            raise ValueError(f"FeatNet: need n_dims >= 1, width >= 1 and four stage block counts >= 1, "
                             f"got n_dims={n_dims}, width={width}, blocks={blocks}")
        if not local_mix >= 0:
            raise ValueError(f"FeatNet: local_mix must be >= 0, got {local_mix}")
        if local_input not in LOCAL_INPUTS:
            raise ValueError(f"FeatNet: local_input must be one of {sorted(LOCAL_INPUTS)}, got {local_input!r}")
        if fuse_at not in FUSE_AT:
            raise ValueError(f"FeatNet: fuse_at must be one of {FUSE_AT}, got {fuse_at!r}")
        self.local_input, local_ch = LOCAL_INPUTS[local_input]
        self.fuse_at = fuse_at
        self.n_dims, self.width, self.local_mix = n_dims, width, float(local_mix)
        w = width
        c2, c4 = scaled_channels(64, w, 32), scaled_channels(128, w, 32)
        self.first_conv = nn.Sequential(OrderedDict([
            ("block1", ConvBlock(3, w, 3, stride=2)),
            ("block2", ConvBlock(w, w, 3)),
            ("block3", ConvBlock(w, w, 3)),
        ]))
        self._in_ch = w
        self.layer1 = self._make_layer(w, blocks[0])
        self.layer2 = self._make_layer(c2, blocks[1], stride=2)
        self.layer3 = self._make_layer(c4, blocks[2])
        self.layer4 = self._make_layer(c4, blocks[3], dilation=2)
        self.spp_module = nn.ModuleList(
            nn.Sequential(OrderedDict([("pool", PyramidPool(p)), ("block", ConvBlock(c4, w, 1))])) for p in SPP_POOLS)
        fused = c2 + c4 + len(SPP_POOLS) * w
        self.last_conv = nn.Sequential(OrderedDict([
            ("block", ConvBlock(fused, c4, 3)),
            ("conv", nn.Conv2d(c4, w, kernel_size=1, bias=False)),
        ]))
        self.feature_conv = nn.Conv2d(w, n_dims, kernel_size=1, bias=False)
        self.local = None
        if local_branch:
            self.local = nn.Sequential(OrderedDict([
                ("block1", ConvBlock(local_ch, w, 3)), ("block2", ConvBlock(w, w, 3)), ("block3", ConvBlock(w, w, 3)),
                ("conv", nn.Conv2d(w, n_dims, kernel_size=1, bias=False)),
            ]))
            nn.init.normal_(self.local.conv.weight, std=LOCAL_INIT_STD)

    def _make_layer(self, out_ch: int, n_blocks: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
        layers = OrderedDict([("block1", ResidualBlock(self._in_ch, out_ch, stride, dilation))])
        self._in_ch = out_ch
        for i in range(1, n_blocks):
            layers[f"block{i + 1}"] = ResidualBlock(out_ch, out_ch, 1, dilation)
        return nn.Sequential(layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) image in [0, 1], H, W >= 16 -> (B, n, H, W) descriptors with unit L2 norm per pixel."""
        return self.join(*self._paths(x))

    def forward_parts(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """:meth:`forward`'s descriptors and the local branch's output alone, unit-normalised ((B, n, H, W);
        None without the branch)."""
        context, local = self._paths(x)
        return self.join(context, local), None if local is None else unit_channels(local)

    def _paths(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The context path's and the local branch's outputs before they join, (B, n, H, W) each (None: no branch)."""
        skip, fused = self.trunk(x)
        local = None if self.local is None else self.local(self.local_input(x))
        if self.fuse_at == "quarter":
            out = _upsample_like(self.last_conv(fused), skip) + skip
        else:
            out = self.last_conv(_upsample_like(fused, skip)) + skip
        return self.feature_conv(_upsample_like(out, x)), local

    def trunk(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The context path before its head (``last_conv``): the ``first_conv`` skip (B, w, H/2, W/2) and the
        fused encoder and pyramid maps (B, 10w, H/4, W/4)."""
        # Reflection padding of the dilated 3x3 convolutions at 1/4 resolution needs maps of >= 3 pixels.
        check_image(x, "FeatNet input", multiple=1, min_size=16)
        skip = self.first_conv(x)                        # (B, w, H/2, W/2)
        raw = self.layer2(self.layer1(skip))             # (B, 2w, H/4, W/4)
        deep = self.layer4(self.layer3(raw))             # (B, 4w, H/4, W/4)
        pyramid = [_upsample_like(branch(deep), raw) for branch in self.spp_module]
        return skip, torch.cat([raw, deep, *pyramid], dim=1)    # (B, 10w, H/4, W/4)

    def join(self, context: torch.Tensor, local: torch.Tensor | None) -> torch.Tensor:
        """The two paths' outputs joined into unit descriptors along dim 1: (B, n, H, W) maps, or (P, n) rows of
        them (:func:`defeat.nets.feat_points.descriptors_at`)."""
        if local is None:
            return unit_channels(context)
        if self.local_mix > 0:
            return unit_channels(unit_channels(context) + self.local_mix * unit_channels(local))
        return unit_channels(context + local)

"""Small convolution building blocks shared by DispNet, PoseNet and FeatNet.

Attribute names follow the official DeFeat-Net code (``pad``/``conv``/``nonlin``,
``layers.{pad,conv,bn,act}``, ``block1``/``block2``/``downsample``) so that a converter can map
released checkpoints onto these modules by renaming little or nothing.
"""
from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn


def scaled_channels(channels: int, width: int, base: int, minimum: int = 4) -> int:
    """Channel count ``channels * width / base``, never below ``minimum``.

    Used so that one integer ``width`` shrinks a whole network proportionally (a demo model of a few MB).
    """
    return max(minimum, (channels * width) // base)


class Conv3x3(nn.Module):
    """Reflection-padded 3x3 convolution with bias: (B, C_in, H, W) -> (B, C_out, H, W)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        # Reflection padding avoids the dark border that zero padding bakes into disparity maps.
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size=3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(self.pad(x))


class ConvELU(nn.Module):
    """Conv3x3 followed by ELU (the decoder block of DispNet)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = Conv3x3(in_channels, out_channels)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.nonlin(self.conv(x))


class ConvBlock(nn.Module):
    """Reflection pad + conv (no bias) + BatchNorm (+ optional ReLU), as used by FeatNet.

    Padding keeps the spatial size for stride 1: ``dilation`` for dilated kernels, ``k // 2`` otherwise.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 dilation: int = 1, relu: bool = True) -> None:
        super().__init__()
        padding = dilation if dilation > 1 else kernel_size // 2
        layers: OrderedDict[str, nn.Module] = OrderedDict()
        if padding:
            layers["pad"] = nn.ReflectionPad2d(padding)
        layers["conv"] = nn.Conv2d(in_channels, out_channels, kernel_size, stride, dilation=dilation, bias=False)
        layers["bn"] = nn.BatchNorm2d(out_channels)
        if relu:
            layers["act"] = nn.ReLU(inplace=True)
        self.layers = nn.Sequential(layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class ResidualBlock(nn.Module):
    """Two ConvBlocks with an identity (or 1x1 projection) shortcut; no activation after the sum."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        self.block1 = ConvBlock(in_channels, out_channels, 3, stride, dilation, relu=True)
        self.block2 = ConvBlock(out_channels, out_channels, 3, 1, dilation, relu=False)
        needs_projection = stride != 1 or in_channels != out_channels
        self.downsample = ConvBlock(in_channels, out_channels, 1, stride, relu=False) if needs_projection else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        return self.block2(self.block1(x)) + shortcut


def normalise_image(x: torch.Tensor) -> torch.Tensor:
    """Map images in [0, 1] to roughly zero mean / unit variance, as the official DispNet and PoseNet do."""
    return (x - 0.45) / 0.225


def unit_channels(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """(B, C, H, W) -> the same map with unit L2 norm along C: ``F.normalize(x, dim=1, eps=eps)`` up to rounding.

    Why: on the CPU, ``F.normalize``'s norm over the channel axis of an NCHW map (the training layout) is a
    strided reduction, several times the cost, forward and backward, of this sum of squares and reciprocal
    square root (docs/experiments.md). In channels-last layout (the predictor's) the channel axis is contiguous
    and ``F.normalize`` is the faster, so it is kept there.
    """
    if x.dim() == 4 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last):
        return torch.nn.functional.normalize(x, p=2, dim=1, eps=eps)
    return x * torch.rsqrt((x * x).sum(dim=1, keepdim=True).clamp_min(eps * eps))


def check_image(x: torch.Tensor, name: str, multiple: int = 1, min_size: int = 1, channels: int = 3) -> None:
    """Raise ValueError unless ``x`` is a (B, channels, H, W) tensor with H, W multiples of ``multiple``."""
    if not isinstance(x, torch.Tensor) or x.dim() != 4 or x.shape[1] != channels:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name}: expected a (B, {channels}, H, W) image tensor, got {shape}")
    h, w = x.shape[-2:]
    if h % multiple or w % multiple or h < min_size or w < min_size:
        raise ValueError(f"{name}: image size {h}x{w} (HxW) is not supported; height and width must be "
                         f"multiples of {multiple} and at least {min_size} (resize or crop the input)")

"""PoseNet's correlation encoder: each frame described on its own, then compared over a window of displacements.

Why: the paper's PoseNet stacks the two frames as six channels, so a displacement has to be found by filters that
see both frames through a 7x7 window at stride 2. The project's quarter-width PoseNet, trained from scratch,
learned a step rather than a measure: the same rotation for every sideways shift beyond a few pixels, short of
the towns' turns (docs/experiments.md, "PoseNet's turns stop at a few pixels"). A cost volume (as FlowNetC's)
hands the later layers the match score of every displacement in the window, which they can read the shift off.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .resnet import ResNetEncoder

ROWS = 1  # displacements up and down, in cells: the towns' motion is mostly sideways and forward


def local_correlation(fa: torch.Tensor, fb: torch.Tensor, rx: int, ry: int) -> torch.Tensor:
    """Match scores of every displacement within (rx, ry) cells.

    Args:
        fa, fb: (B, C, H, W) feature maps of the two frames.
        rx, ry: largest displacement sideways and up/down.

    Returns:
        (B, (2 ry + 1) (2 rx + 1), H, W): channel k = (dy + ry) (2 rx + 1) + (dx + rx) holds
        mean_c fa[:, c, y, x] fb[:, c, y + dy, x + dx], zero where (y + dy, x + dx) falls outside fb.
    """
    if fa.shape != fb.shape or fa.dim() != 4:
        raise ValueError(f"local_correlation: feature maps {tuple(fa.shape)} and {tuple(fb.shape)} must be equal (B, C, H, W)")
    h, w = fa.shape[-2:]
    padded = F.pad(fb, (rx, rx, ry, ry))
    # one product per displacement (not per pixel): (2 rx + 1) (2 ry + 1) whole-map operations
    return torch.stack([(fa * padded[..., dy:dy + h, dx:dx + w]).mean(1)
                        for dy in range(2 * ry + 1) for dx in range(2 * rx + 1)], 1)


class CorrelationEncoder(nn.Module):
    """PoseNet's encoder with a cost volume in place of the stacked frames.

    Each frame passes the ResNet's stem and first stage on its own (shared weights; stride 4, ``width`` channels);
    the two maps are compared over ``radius`` cells sideways and one up or down (a cell is 4 pixels of the input);
    the scores and the first frame's features are mixed by a 1x1 convolution and go on through the ResNet's
    stages 2-4. ``num_ch_enc[-1]`` is the channel count of the map ``forward`` returns.
    """

    def __init__(self, num_layers: int = 18, width: int = 64, radius: int = 4) -> None:
        super().__init__()
        if not isinstance(radius, int) or radius < 1:
            raise ValueError(f"correlation radius must be a positive integer, got {radius!r}")
        self.radius = radius
        self.resnet = ResNetEncoder(num_layers, width, in_channels=3)
        ch = self.resnet.num_ch_enc[1]
        costs = (2 * radius + 1) * (2 * ROWS + 1)
        self.fuse = nn.Sequential(nn.Conv2d(costs + ch, ch, kernel_size=1, bias=False), nn.BatchNorm2d(ch),
                                  nn.ReLU(inplace=True))
        self.num_ch_enc = self.resnet.num_ch_enc

    def forward(self, img_a: torch.Tensor, img_b: torch.Tensor) -> torch.Tensor:
        """Normalised images (B, 3, H, W) x 2 -> the last feature map (B, num_ch_enc[-1], H / 32, W / 32)."""
        r = self.resnet
        x = r.layer1(r.maxpool(r.relu(r.bn1(r.conv1(torch.cat((img_a, img_b)))))))  # both frames in one call
        fa, fb = x.chunk(2)
        x = self.fuse(torch.cat((local_correlation(fa, fb, self.radius, ROWS), fa), 1))
        return r.layer4(r.layer3(r.layer2(x)))

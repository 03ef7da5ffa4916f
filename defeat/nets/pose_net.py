"""PoseNet: two-image ResNet encoder + 4-layer convolutional decoder (paper Sec. 3.1, eq. 2).

Decoder as in the official DeFeat-Net / monodepth2 pose decoder: 1x1 ``squeeze`` (ReLU), two 3x3
convolutions (ReLU), a 1x1 convolution to 6 numbers, averaged over the image. The six numbers are an
axis-angle rotation and a translation, each multiplied by a small constant so that the untrained network
starts near the identity. The official code multiplies both by 0.01 (as monodepth2); the paper text says
0.001 for the translation. Both factors are configurable.

The official decoder predicts two transforms (12 channels) and its loss uses only the first; a converter
for released checkpoints keeps the first 6 output channels of ``decoder.3``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import check_image, normalise_image, scaled_channels
from .pose_correlation import CorrelationEncoder
from .resnet import ResNetEncoder

SQUEEZE_CHANNELS = 256  # official value for width 64
SYMMETRIES = ("none", "mirror", "reverse", "reverse_mirror")
# Mirroring the image left-right (x -> -x) maps an axis-angle (wx, wy, wz) to (wx, -wy, -wz) (a pseudovector
# under the reflection) and a translation (tx, ty, tz) to (-tx, ty, tz).
MIRROR_SIGNS = (1.0, -1.0, -1.0, -1.0, 1.0, 1.0)


class PoseNet(nn.Module):
    """Relative pose from an image pair.

    Args:
        num_layers: ResNet encoder depth (the paper and official code use 18).
        width: encoder base channels (64 = standard); decoder channels are 256 * width / 64 (at least 16).
        trans_scale: factor on the raw translation output (official code 0.01, paper 0.001).
        rot_scale: factor on the raw axis-angle output (official code and monodepth2: 0.01).
        symmetry: "none" (the paper's PoseNet); "mirror": the output is the average of the network's reading of the
            pair and of the mirrored pair's reading mirrored back, so that a mirrored pair gets the mirrored motion
            (a yaw that does not depend on the side cancels, the forward motion stays); "reverse": half the
            reading of (a, b) minus that of (b, a), so that reversing the pair negates the motion (a reading that
            does not depend on the order cancels, forward motion included); "reverse_mirror": both. The negation
            inverts the rotation exactly and the translation to first order in the rotation.
        correlation: r > 0 describes each frame on its own and compares them over r cells of 4 pixels sideways
            (:class:`CorrelationEncoder`) instead of stacking them as six channels (the paper's; 0).
        downsample: d > 1 averages each image over d x d blocks before the encoder, so that a shift of s pixels
            reaches it as s / d.
    """

    def __init__(self, num_layers: int = 18, width: int = 64, trans_scale: float = 0.01,
                 rot_scale: float = 0.01, symmetry: str = "none", downsample: int = 1,
                 correlation: int = 0) -> None:
        super().__init__()
        if symmetry not in SYMMETRIES:
            raise ValueError(f"PoseNet symmetry must be one of {SYMMETRIES}, got {symmetry!r}")
        if downsample not in (1, 2, 4):
            raise ValueError(f"PoseNet downsample must be 1, 2 or 4, got {downsample!r}")
        self.symmetry, self.downsample = symmetry, int(downsample)
        self.correlation = int(correlation)
        self.encoder = (CorrelationEncoder(num_layers, width, self.correlation) if self.correlation
                        else ResNetEncoder(num_layers, width, in_channels=6))
        self.trans_scale, self.rot_scale = float(trans_scale), float(rot_scale)
        ch = scaled_channels(SQUEEZE_CHANNELS, width, 64, minimum=16)
        self.decoder = nn.ModuleList([
            nn.Conv2d(self.encoder.num_ch_enc[-1], ch, kernel_size=1),  # squeeze
            nn.Conv2d(ch, ch, kernel_size=3, padding=1),                  # pose 0
            nn.Conv2d(ch, ch, kernel_size=3, padding=1),                  # pose 1
            nn.Conv2d(ch, 6, kernel_size=1),                              # pose 2
        ])
        self.relu = nn.ReLU()

    def forward(self, img_a: torch.Tensor, img_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Images (B, 3, H, W) in [0, 1] (H, W multiples of 32) -> (axisangle (B, 3), translation (B, 3)).

        The pair is read as T_b_a: the transform mapping points in camera a's frame into camera b's frame
        (PoseNet(I_t, I_{t+k}) -> T_{t+k}_t, docs/architecture.md). The network learns whatever the loss makes of its
        output; this order is the contract that the geometry and loss code rely on.
        """
        check_image(img_a, "PoseNet img_a", multiple=32, min_size=32)
        check_image(img_b, "PoseNet img_b", multiple=32, min_size=32)
        if img_a.shape != img_b.shape:
            raise ValueError(f"PoseNet: img_a {tuple(img_a.shape)} and img_b {tuple(img_b.shape)} differ in shape")
        if self.downsample > 1:  # the encoder's last map is only averaged, so no stride needs to divide the result
            img_a, img_b = F.avg_pool2d(img_a, self.downsample), F.avg_pool2d(img_b, self.downsample)
        mirror = self.symmetry in ("mirror", "reverse_mirror")
        if mirror:  # every reading in one batched call: the pairs, then the same pairs mirrored
            img_a, img_b = torch.cat((img_a, img_a.flip(-1))), torch.cat((img_b, img_b.flip(-1)))
        if self.symmetry in ("none", "mirror"):
            out = self._read(img_a, img_b)
        else:  # the pairs (a, b), then the same pairs reversed
            forward, reverse = self._read(torch.cat((img_a, img_b)), torch.cat((img_b, img_a))).chunk(2)
            out = (forward - reverse) / 2
        if mirror:
            plain, mirrored = out.chunk(2)
            out = (plain + mirrored * mirrored.new_tensor(MIRROR_SIGNS)) / 2
        return self.rot_scale * out[:, :3], self.trans_scale * out[:, 3:]

    def _read(self, img_a: torch.Tensor, img_b: torch.Tensor) -> torch.Tensor:
        """The network itself: (B, 3, H, W) x 2 -> (B, 6) raw outputs, averaged over the image."""
        if self.correlation:
            out = self.encoder(normalise_image(img_a), normalise_image(img_b))
        else:
            out = self.encoder(normalise_image(torch.cat((img_a, img_b), dim=1)))[-1]
        for i, conv in enumerate(self.decoder):
            out = conv(out)
            if i < len(self.decoder) - 1:
                out = self.relu(out)
        return out.mean(dim=(2, 3))

"""The correlation encoder of PoseNet: its cost volume against a per-pixel loop, gradients, and the PoseNet built on it."""
from __future__ import annotations

import pytest
import torch

from defeat.nets import NetConfig, PoseNet, build_networks
from defeat.nets.pose_correlation import ROWS, CorrelationEncoder, local_correlation
from defeat.nets.resnet import ResNetEncoder


def _maps(seed: int, shape: tuple[int, ...] = (2, 5, 6, 9), dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def _brute_force(fa: torch.Tensor, fb: torch.Tensor, rx: int, ry: int) -> torch.Tensor:
    b, c, h, w = fa.shape
    out = torch.zeros(b, (2 * rx + 1) * (2 * ry + 1), h, w, dtype=fa.dtype)
    for k, (dy, dx) in enumerate((dy, dx) for dy in range(-ry, ry + 1) for dx in range(-rx, rx + 1)):
        for y in range(h):
            for x in range(w):
                if 0 <= y + dy < h and 0 <= x + dx < w:
                    out[:, k, y, x] = sum(fa[:, i, y, x] * fb[:, i, y + dy, x + dx] for i in range(c)) / c
    return out


@pytest.mark.parametrize("rx,ry", [(1, 0), (2, 1), (3, 1)])
def test_local_correlation_against_a_per_pixel_loop(rx: int, ry: int) -> None:
    fa, fb = _maps(0), _maps(1)
    torch.testing.assert_close(local_correlation(fa, fb, rx, ry), _brute_force(fa, fb, rx, ry), rtol=1e-12, atol=1e-12)


def test_local_correlation_peaks_at_the_shift_and_passes_gradcheck() -> None:
    fa = torch.nn.functional.normalize(_maps(2, (1, 8, 4, 12)), dim=1)  # unit vectors: each matches itself best
    fb = torch.roll(fa, shifts=2, dims=-1)  # fb(x + 2) = fa(x)
    cost = local_correlation(fa, fb, 3, 1)
    inside = cost[0, :, :, :9]  # away from the wrapped columns
    assert torch.all(inside.argmax(0) == 1 * 7 + (2 + 3))  # dy = 0, dx = +2
    a, b = _maps(3, (1, 3, 3, 4)).requires_grad_(), _maps(4, (1, 3, 3, 4)).requires_grad_()
    assert torch.autograd.gradcheck(lambda x, y: local_correlation(x, y, 2, 1), (a, b))


def test_local_correlation_rejects_unequal_maps() -> None:
    with pytest.raises(ValueError, match="equal"):
        local_correlation(_maps(0), _maps(1, (2, 5, 6, 8)), 1, 1)


def test_correlation_encoder_shapes_and_radius_check() -> None:
    torch.manual_seed(0)
    enc = CorrelationEncoder(18, 8, radius=4)
    assert enc.fuse[0].in_channels == 9 * (2 * ROWS + 1) + enc.num_ch_enc[1]
    out = enc(torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96))
    assert out.shape == (2, enc.num_ch_enc[-1], 2, 3)
    with pytest.raises(ValueError, match="radius"):
        CorrelationEncoder(18, 8, radius=0)


def test_posenet_with_correlation_is_built_from_the_config_and_keeps_its_symmetry() -> None:
    torch.manual_seed(0)
    pose = build_networks(NetConfig(width=16, use_features=False, pose_correlation=4, pose_symmetry="mirror"))["pose"]
    assert isinstance(pose.encoder, CorrelationEncoder) and pose.encoder.radius == 4
    pose.eval()
    a, b = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    mirror = torch.tensor([1.0, -1.0, -1.0, -1.0, 1.0, 1.0])
    with torch.no_grad():
        p = torch.cat(pose(a, b), 1)
        pm = torch.cat(pose(a.flip(-1), b.flip(-1)), 1)
    torch.testing.assert_close(pm, mirror * p, rtol=1e-4, atol=1e-7)
    assert isinstance(build_networks(NetConfig(width=8, use_features=False))["pose"].encoder, ResNetEncoder)
    assert isinstance(PoseNet(width=8).encoder, ResNetEncoder)

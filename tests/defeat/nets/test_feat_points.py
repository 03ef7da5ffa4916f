"""FeatNet's descriptors at points (defeat.nets.feat_points) against the dense map sampled at those points."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from defeat.nets.feat_net import FeatNet
from defeat.nets.feat_points import _unique, descriptors_at


def _net(**kw) -> FeatNet:
    torch.manual_seed(0)
    net = FeatNet(16, 16, (1, 2, 1, 1), **kw)
    for m in net.modules():  # running statistics and affine terms away from their identity start
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_()
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.normal_()
            m.bias.data.normal_()
    return net.eval()


def _sampled(dense: torch.Tensor, pts: torch.Tensor, image_hw: tuple[int, int]) -> np.ndarray:
    """float64 reference: the (n, h, w) map at points of an image_hw frame, bilinear with the map coordinate
    x = (u + 0.5) w / W - 0.5 clamped to the map (grid_sample's border mode), re-normalised; written as an
    explicit sum over the four neighbours."""
    d = dense.double().numpy()
    n, h, w = d.shape
    p = pts.double().numpy()
    x = np.clip((p[:, 0] + 0.5) * w / image_hw[1] - 0.5, 0, w - 1)
    y = np.clip((p[:, 1] + 0.5) * h / image_hw[0] - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = (x - x0)[:, None], (y - y0)[:, None]
    v = (d[:, y0, x0].T * (1 - ax) * (1 - ay) + d[:, y0, x1].T * ax * (1 - ay)
         + d[:, y1, x0].T * (1 - ax) * ay + d[:, y1, x1].T * ax * ay)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize("kw", [
    dict(fuse_at="half"), dict(fuse_at="quarter"),
    dict(fuse_at="half", local_branch=True), dict(fuse_at="quarter", local_branch=True),
    dict(fuse_at="quarter", local_branch=True, local_mix=0.5),
    dict(fuse_at="quarter", local_branch=True, local_input="orientation"),
])
def test_descriptors_at_equal_the_dense_map_sampled(kw):
    net = _net(**kw)
    x = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    corners = torch.tensor([[0.0, 0.0], [191.0, 127.0], [0.0, 127.0], [191.0, 0.0], [-3.0, 200.0]])
    pts = [torch.cat([corners, torch.rand(60, 2) * torch.tensor([192.0, 128.0])]),  # in a 2x frame
           torch.tensor([[50.5, 60.25], [3.7, 1.2], [100.0, 64.0]])]
    with torch.no_grad():
        dense = net(x)
        got = descriptors_at(net, x, pts, (128, 192))
    for i in range(2):
        assert got[i].shape == (len(pts[i]), 16)
        np.testing.assert_allclose(got[i].double().numpy(), _sampled(dense[i], pts[i], (128, 192)), atol=2e-6)


def test_descriptors_at_in_the_channels_last_layout_and_with_no_points():
    net = _net(fuse_at="quarter", local_branch=True).to(memory_format=torch.channels_last)
    x = torch.rand(2, 3, 64, 96).contiguous(memory_format=torch.channels_last)
    pts = [torch.zeros(0, 2), torch.tensor([[10.0, 20.0], [95.0, 63.0]])]
    with torch.no_grad():
        dense = net(x)
        got = descriptors_at(net, x, pts)
    assert got[0].shape == (0, 16)
    np.testing.assert_allclose(got[1].double().numpy(), _sampled(dense[1], pts[1], (64, 96)), atol=2e-6)
    with torch.no_grad():
        assert [g.shape for g in descriptors_at(net, x, [torch.zeros(0, 2)] * 2)] == [(0, 16), (0, 16)]


def test_descriptors_at_refuses_training_mode_and_a_wrong_point_count():
    net = _net()
    x = torch.rand(1, 3, 64, 96)
    with pytest.raises(ValueError, match="eval mode"):
        descriptors_at(net.train(), x, [torch.zeros(1, 2)])
    with pytest.raises(ValueError, match="1 images but 2 point sets"):
        descriptors_at(net.eval(), x, [torch.zeros(1, 2)] * 2)


def test_unique_matches_torch_unique():
    key = torch.randint(0, 500, (3000,), generator=torch.Generator().manual_seed(2))
    uniq, inv = _unique(key, 500)
    ref_u, ref_inv = torch.unique(key, return_inverse=True)
    assert torch.equal(uniq, ref_u) and torch.equal(inv, ref_inv)


def test_sampling_reference_is_grid_sample():
    """The test's reference agrees with grid_sample (align_corners=False, border), the convention it stands for."""
    d = torch.randn(4, 8, 12, dtype=torch.float64)
    pts = torch.rand(30, 2, dtype=torch.float64) * torch.tensor([24.0, 16.0]) - 1
    g = torch.stack([(2 * pts[:, 0] + 1) / 24 - 1, (2 * pts[:, 1] + 1) / 16 - 1], -1).view(1, 1, -1, 2)
    s = F.normalize(F.grid_sample(d[None], g, align_corners=False, padding_mode="border")[0, :, 0].T, dim=1)
    np.testing.assert_allclose(_sampled(d, pts, (16, 24)), s.numpy(), atol=1e-12)

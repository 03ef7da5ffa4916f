"""Shapes, ranges, gradients and layout of DispNet, PoseNet and FeatNet (small widths keep this fast)."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from defeat.nets import DispNet, FeatNet, NetConfig, PoseNet, build_networks

SMALL = NetConfig(width=16, feat_width=8, feat_dims=16)


def _images(b: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(b, 3, h, w, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("hw", [(64, 64), (64, 96), (96, 160)])
def test_dispnet_four_scales_in_open_unit_interval(hw: tuple[int, int]) -> None:
    torch.manual_seed(0)
    net = DispNet(num_layers=18, width=16)
    h, w = hw
    disps = net(_images(2, h, w))
    assert len(disps) == 4
    for s, d in enumerate(disps):
        assert d.shape == (2, 1, h // 2**s, w // 2**s)
        assert d.dtype == torch.float32
        assert torch.all(d > 0) and torch.all(d < 1)


def test_dispnet_default_width_runs() -> None:
    torch.manual_seed(0)
    disps = DispNet().eval()(_images(1, 64, 64))
    assert [tuple(d.shape[-2:]) for d in disps] == [(64, 64), (32, 32), (16, 16), (8, 8)]


@pytest.mark.parametrize("hw", [(16, 16), (64, 64), (37, 50), (96, 128)])
def test_featnet_unit_norm_descriptors(hw: tuple[int, int]) -> None:
    torch.manual_seed(0)
    net = FeatNet(n_dims=12, width=8)
    f = net(_images(2, *hw))
    assert f.shape == (2, 12, *hw)
    assert (f.norm(dim=1) - 1).abs().max().item() < 1e-5


def test_featnet_default_settings() -> None:
    torch.manual_seed(0)
    f = FeatNet()(_images(1, 64, 64))
    assert f.shape == (1, 32, 64, 64)
    assert (f.norm(dim=1) - 1).abs().max().item() < 1e-5


def test_posenet_shapes_and_linear_output_scales() -> None:
    imgs_a, imgs_b = _images(3, 64, 96, seed=1), _images(3, 64, 96, seed=2)
    outputs = {}
    for trans_scale, rot_scale in [(0.01, 0.01), (0.001, 0.01), (0.01, 0.5)]:
        torch.manual_seed(0)  # identical weights, only the output factors differ
        net = PoseNet(width=16, trans_scale=trans_scale, rot_scale=rot_scale).eval()
        with torch.no_grad():
            outputs[(trans_scale, rot_scale)] = net(imgs_a, imgs_b)
    aa, t = outputs[(0.01, 0.01)]
    assert aa.shape == (3, 3) and t.shape == (3, 3)
    assert t.abs().max() > 0 and aa.abs().max() > 0
    aa_small_t, t_small = outputs[(0.001, 0.01)]
    torch.testing.assert_close(t_small * 10, t, rtol=1e-5, atol=0)
    torch.testing.assert_close(aa_small_t, aa, rtol=0, atol=0)
    aa_big_r, t_same = outputs[(0.01, 0.5)]
    torch.testing.assert_close(aa_big_r, aa * 50, rtol=1e-5, atol=0)
    torch.testing.assert_close(t_same, t, rtol=0, atol=0)


def test_posenet_depends_on_image_order() -> None:
    torch.manual_seed(0)
    net = PoseNet(width=16).eval()
    a, b = _images(1, 64, 64, seed=1), _images(1, 64, 64, seed=2)
    with torch.no_grad():
        assert not torch.allclose(net(a, b)[1], net(b, a)[1])


def test_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    nets = build_networks(SMALL)
    x, y = _images(2, 64, 64, seed=1), _images(2, 64, 64, seed=2)
    g = torch.Generator().manual_seed(3)
    # Random weights on every output so that no parameter sees a gradient that cancels by symmetry.
    loss = sum((d * torch.randn(d.shape, generator=g)).sum() for d in nets["disp"](x))
    aa, t = nets["pose"](x, y)
    loss = loss + (aa * torch.randn(aa.shape, generator=g)).sum() * 100 + (t * torch.randn(t.shape, generator=g)).sum() * 100
    f = nets["feat"](x)
    loss = loss + (f * torch.randn(f.shape, generator=g)).sum()
    loss.backward()
    for name, p in nets.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().max() > 0, name


def test_build_networks_keys_and_determinism() -> None:
    torch.manual_seed(7)
    a = build_networks(SMALL)
    torch.manual_seed(7)
    b = build_networks(SMALL)
    assert set(a.keys()) == {"disp", "pose", "feat"}
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    torch.manual_seed(8)
    c = build_networks(SMALL).state_dict()
    assert not torch.equal(sa["disp.decoder.0.conv.conv.weight"], c["disp.decoder.0.conv.conv.weight"])
    no_feat = build_networks(NetConfig(width=16, use_features=False))
    assert set(no_feat.keys()) == {"disp", "pose"}
    assert no_feat["pose"].trans_scale == 0.01 and no_feat["pose"].rot_scale == 0.01


def test_parameter_names_follow_official_layout() -> None:
    """A converter for the released DeFeat-Net checkpoints relies on these names."""
    disp = DispNet(width=16).state_dict()
    for key in ["encoder.conv1.weight", "encoder.layer4.1.bn2.running_var", "encoder.layer2.0.downsample.0.weight",
                "decoder.0.conv.conv.weight", "decoder.9.conv.conv.bias", "decoder.10.conv.weight",
                "decoder.13.conv.weight"]:
        assert key in disp, key
    assert disp["decoder.10.conv.weight"].shape[:2] == (1, 4)   # dispconv 0 reads 16 * 16 / 64 channels
    assert disp["decoder.13.conv.weight"].shape[:2] == (1, 32)  # dispconv 3 reads 128 * 16 / 64 channels
    pose = PoseNet().state_dict()
    assert pose["encoder.conv1.weight"].shape == (64, 6, 7, 7)
    assert [pose[f"decoder.{i}.weight"].shape for i in range(4)] == [
        (256, 512, 1, 1), (256, 256, 3, 3), (256, 256, 3, 3), (6, 256, 1, 1)]
    feat = FeatNet().state_dict()
    for key in ["first_conv.block1.layers.conv.weight", "layer1.block3.block2.layers.bn.weight",
                "layer2.block1.downsample.layers.conv.weight", "layer2.block16.block2.layers.conv.weight",
                "layer4.block3.block1.layers.conv.weight", "spp_module.3.block.layers.conv.weight",
                "last_conv.block.layers.conv.weight", "last_conv.conv.weight", "feature_conv.weight"]:
        assert key in feat, key
    assert feat["last_conv.block.layers.conv.weight"].shape == (128, 320, 3, 3)
    assert feat["feature_conv.weight"].shape == (32, 32, 1, 1)


@pytest.mark.parametrize("bad", [(1, 3, 60, 64), (1, 3, 64, 100), (1, 1, 64, 64), (3, 64, 64)])
def test_dispnet_rejects_bad_input(bad: tuple[int, ...]) -> None:
    net = DispNet(width=8)
    with pytest.raises(ValueError, match="DispNet input"):
        net(torch.rand(*bad))


def test_posenet_and_featnet_reject_bad_input() -> None:
    pose, feat = PoseNet(width=8), FeatNet(n_dims=4, width=4)
    with pytest.raises(ValueError, match="multiples of 32"):
        pose(torch.rand(1, 3, 64, 70), torch.rand(1, 3, 64, 70))
    with pytest.raises(ValueError, match="differ in shape"):
        pose(torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 96))
    with pytest.raises(ValueError, match="at least 16"):
        feat(torch.rand(1, 3, 12, 64))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        feat(torch.rand(1, 4, 32, 32))
    with pytest.raises(ValueError):
        DispNet(num_layers=101)
    with pytest.raises(ValueError):
        FeatNet(n_dims=0)


def test_local_contrast_against_brute_force_window() -> None:
    """(g - mean) / sqrt(var + eps^2) over each pixel's window clipped to the image, in float64 by loops."""
    import numpy as np

    from defeat.nets.feat_net import local_contrast

    x = torch.rand(1, 3, 9, 11, generator=torch.Generator().manual_seed(0))
    got = local_contrast(x, window=5, eps=1e-3)[0, 0].double().numpy()
    g = x[0].double().mean(0).numpy()
    want = np.zeros_like(g)
    for v in range(g.shape[0]):
        for u in range(g.shape[1]):
            win = g[max(0, v - 2):v + 3, max(0, u - 2):u + 3]
            want[v, u] = (g[v, u] - win.mean()) / np.sqrt(((win - win.mean()) ** 2).mean() + 1e-6)
    assert np.allclose(got, want, atol=1e-4)
    # invariant to a gain and offset of the image (where the window has contrast well above eps)
    assert torch.allclose(local_contrast(0.3 * x + 0.1, 5, 1e-6), local_contrast(x, 5, 1e-6), atol=1e-3)


def test_local_orientation_against_brute_force_and_its_invariances() -> None:
    """The doubled-angle field by float64 loops (Sobel on the replicated border, window clipped to the image);
    unchanged by inverting the image (polarity) and, up to eps, by a gain and offset."""
    import numpy as np

    from defeat.nets.feat_net import local_orientation

    x = torch.rand(1, 3, 9, 11, generator=torch.Generator().manual_seed(1))
    got = local_orientation(x, window=5, eps=1e-3)[0].double().numpy()
    g = np.pad(x[0].double().mean(0).numpy(), 1, mode="edge")
    H, W = 9, 11
    gx, gy = np.zeros((H, W)), np.zeros((H, W))
    for v in range(H):
        for u in range(W):
            p = g[v:v + 3, u:u + 3]
            gx[v, u] = ((p[:, 2] - p[:, 0]) * [1, 2, 1]).sum() / 8
            gy[v, u] = ((p[2, :] - p[0, :]) * [1, 2, 1]).sum() / 8
    m2 = gx ** 2 + gy ** 2
    want = np.zeros((2, H, W))
    for v in range(H):
        for u in range(W):
            rms = np.sqrt(m2[max(0, v - 2):v + 3, max(0, u - 2):u + 3].mean() + 1e-6)
            mag = np.sqrt(m2[v, u] + 1e-12)
            want[:, v, u] = [(gx[v, u] ** 2 - gy[v, u] ** 2) / mag / rms, 2 * gx[v, u] * gy[v, u] / mag / rms]
    assert np.allclose(got, want, atol=1e-4)
    assert torch.allclose(local_orientation(1 - x), local_orientation(x), atol=1e-5)
    assert torch.allclose(local_orientation(0.3 * x + 0.1, 5, 1e-6), local_orientation(x, 5, 1e-6), atol=1e-3)


def test_featnet_orientation_branch_sees_no_polarity() -> None:
    """local_input="orientation": the branch's output is the same for an image and its negative."""
    torch.manual_seed(0)
    net = FeatNet(n_dims=6, width=8, blocks=(1, 1, 1, 1), local_branch=True, local_input="orientation").eval()
    x = _images(2, 32, 48)
    from defeat.nets.feat_net import local_orientation
    with torch.no_grad():
        a, b = net.local(local_orientation(x)), net.local(local_orientation(1 - x))
    assert a.abs().sum() > 0 and torch.allclose(a, b, atol=1e-5)
    assert net(x).shape == (2, 6, 32, 48)
    with pytest.raises(ValueError, match="local_input"):
        FeatNet(n_dims=6, width=8, blocks=(1, 1, 1, 1), local_branch=True, local_input="colour")


def test_featnet_local_branch_adds_to_the_plain_net_and_learns() -> None:
    """With the plain net's weights, the branch's projection (at LOCAL_INIT_STD) is what changes the output;
    with it zeroed the output is the plain net's; gradients reach every part of the branch."""
    torch.manual_seed(0)
    plain = FeatNet(n_dims=6, width=8, blocks=(1, 1, 1, 1)).eval()
    local = FeatNet(n_dims=6, width=8, blocks=(1, 1, 1, 1), local_branch=True).eval()
    missing = local.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("local.") for k in missing)
    x = _images(2, 32, 48)
    assert not torch.allclose(local(x), plain(x))
    with torch.no_grad():
        saved = local.local.conv.weight.clone()
        local.local.conv.weight.zero_()
        assert torch.equal(local(x), plain(x))
        local.local.conv.weight.copy_(saved)
    local.train()
    target = F.normalize(torch.randn(2, 6, 32, 48), dim=1)
    (local(x) - target).pow(2).sum().backward()
    for name, p in local.local.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_featnet_local_mix_fixes_the_two_paths_relative_weight() -> None:
    """local_mix w > 0: the output is normalise(n(context) + w n(branch)); scaling either path's projection leaves
    it unchanged, where the plain sum (w = 0) follows the larger path."""
    from defeat.nets.feat_net import local_contrast
    torch.manual_seed(1)
    summed = FeatNet(n_dims=6, width=8, blocks=(1, 1, 1, 1), local_branch=True).eval()
    mixed = FeatNet(n_dims=6, width=8, blocks=(1, 1, 1, 1), local_branch=True, local_mix=1.5).eval()
    mixed.load_state_dict(summed.state_dict())
    x = _images(2, 32, 48, seed=3)
    with torch.no_grad():
        plain_sum, got = summed(x), mixed(x)
        branch = summed.local(local_contrast(x))
        summed.local = None
        context = summed(x)   # the context path alone, normalised
        want = F.normalize(context + 1.5 * F.normalize(branch, dim=1), dim=1)
        torch.testing.assert_close(got, want)
        mixed.local.conv.weight.mul_(10.0)
        mixed.feature_conv.weight.mul_(0.1)
        torch.testing.assert_close(mixed(x), want)
        assert not torch.allclose(plain_sum, got, atol=1e-3)
    with pytest.raises(ValueError, match="local_mix"):
        FeatNet(n_dims=6, width=8, blocks=(1, 1, 1, 1), local_branch=True, local_mix=-1.0)


def test_featnet_fuse_at_quarter_runs_last_conv_before_the_upsampling() -> None:
    """fuse_at="quarter": the same parameters, ``last_conv`` sees the fused maps at 1/4 resolution (a quarter of
    its arithmetic), and its output, upsampled bilinearly to 1/2, joins the skip; "half" is the official order."""
    seen = {}
    x = _images(2, 64, 96)
    nets = {}
    for at in ("half", "quarter"):
        torch.manual_seed(0)
        net = nets[at] = FeatNet(n_dims=6, width=8, blocks=(1, 1, 1, 1), fuse_at=at).eval()
        net.last_conv.register_forward_hook(lambda m, i, o, at=at: seen.update({at: i[0].shape}))
        out = net(x)
        assert out.shape == (2, 6, 64, 96)
        torch.testing.assert_close(out.norm(dim=1), torch.ones(2, 64, 96))
    assert seen["half"][-2:] == (32, 48) and seen["quarter"][-2:] == (16, 24)
    assert [p.shape for p in nets["half"].parameters()] == [p.shape for p in nets["quarter"].parameters()]
    # The quarter path rebuilt by hand from the half net's own modules (the two nets share their initialisation).
    half = nets["half"]
    with torch.no_grad():
        skip = half.first_conv(x)
        raw = half.layer2(half.layer1(skip))
        deep = half.layer4(half.layer3(raw))
        fused = torch.cat([raw, deep, *(F.interpolate(b(deep), size=raw.shape[-2:], mode="bilinear",
                                                      align_corners=True) for b in half.spp_module)], 1)
        mid = F.interpolate(half.last_conv(fused), size=skip.shape[-2:], mode="bilinear", align_corners=True) + skip
        ref = half.feature_conv(F.interpolate(mid, size=x.shape[-2:], mode="bilinear", align_corners=True))
        ref = ref / ref.norm(dim=1, keepdim=True)
        torch.testing.assert_close(nets["quarter"](x), ref)
    with pytest.raises(ValueError, match="fuse_at"):
        FeatNet(n_dims=6, width=8, blocks=(1, 1, 1, 1), fuse_at="eighth")


def test_build_networks_passes_feat_fuse_at() -> None:
    nets = build_networks(NetConfig(width=16, feat_width=8, feat_dims=16, feat_blocks=(1, 1, 1, 1),
                                    feat_fuse_at="quarter"))
    assert nets["feat"].fuse_at == "quarter"
    assert build_networks(SMALL)["feat"].fuse_at == "half"


def test_featnet_parts_are_the_descriptor_and_the_local_branch_alone() -> None:
    """forward_parts: the descriptor forward gives, and the branch's output on its own input, unit-normalised."""
    from defeat.nets.feat_net import local_contrast

    torch.manual_seed(0)
    net = FeatNet(n_dims=6, width=8, blocks=(1, 1, 1, 1), local_branch=True).eval()
    x = _images(2, 32, 48)
    with torch.no_grad():
        desc, local = net.forward_parts(x)
        raw = net.local(local_contrast(x))
    torch.testing.assert_close(desc, net(x))
    torch.testing.assert_close(local, raw / raw.norm(dim=1, keepdim=True), atol=1e-5, rtol=1e-5)
    assert FeatNet(n_dims=6, width=8, blocks=(1, 1, 1, 1)).eval().forward_parts(x)[1] is None


def _pose6(net: PoseNet, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat(net(a, b), 1).double()


def _symmetric_pair(symmetry: str) -> tuple[PoseNet, PoseNet]:
    """A PoseNet with ``symmetry`` and a plain one with the same weights (eval: BatchNorm as in inference)."""
    torch.manual_seed(0)
    plain = PoseNet(width=16, rot_scale=0.1).eval()
    sym = PoseNet(width=16, rot_scale=0.1, symmetry=symmetry).eval()
    sym.load_state_dict(plain.state_dict())
    return sym, plain


def test_posenet_reverse_symmetry_is_the_odd_part_of_the_plain_reading() -> None:
    sym, plain = _symmetric_pair("reverse")
    a, b = _images(2, 64, 96, seed=1), _images(2, 64, 96, seed=2)
    expected = (_pose6(plain, a, b) - _pose6(plain, b, a)) / 2
    torch.testing.assert_close(_pose6(sym, a, b), expected, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(_pose6(sym, b, a), -_pose6(sym, a, b), rtol=0, atol=1e-7)
    assert _pose6(sym, a, a).abs().max() < 1e-7 < expected.abs().max()


def test_posenet_reverse_mirror_symmetry_against_four_plain_readings() -> None:
    sym, plain = _symmetric_pair("reverse_mirror")
    a, b = _images(2, 64, 96, seed=3), _images(2, 64, 96, seed=4)
    fa, fb = a.flip(-1), b.flip(-1)
    mirror = torch.tensor([1.0, -1.0, -1.0, -1.0, 1.0, 1.0], dtype=torch.float64)
    odd = (_pose6(plain, a, b) - _pose6(plain, b, a)) / 2
    odd_mirrored = (_pose6(plain, fa, fb) - _pose6(plain, fb, fa)) / 2
    torch.testing.assert_close(_pose6(sym, a, b), (odd + mirror * odd_mirrored) / 2, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(_pose6(sym, fa, fb), mirror * _pose6(sym, a, b), rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(_pose6(sym, b, a), -_pose6(sym, a, b), rtol=1e-4, atol=1e-7)


def test_posenet_mirror_symmetry_against_two_plain_readings() -> None:
    """Mirror only: the yaw a frame paired with itself gets cancels, its forward motion does not."""
    sym, plain = _symmetric_pair("mirror")
    a, b = _images(2, 64, 96, seed=8), _images(2, 64, 96, seed=9)
    mirror = torch.tensor([1.0, -1.0, -1.0, -1.0, 1.0, 1.0], dtype=torch.float64)
    expected = (_pose6(plain, a, b) + mirror * _pose6(plain, a.flip(-1), b.flip(-1))) / 2
    torch.testing.assert_close(_pose6(sym, a, b), expected, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(_pose6(sym, a.flip(-1), b.flip(-1)), mirror * _pose6(sym, a, b), rtol=1e-4, atol=1e-7)
    symmetric = torch.cat((a[..., :48], a[..., :48].flip(-1)), -1)  # a left-right symmetric image
    same = _pose6(sym, symmetric, symmetric)
    assert same[:, [1, 2, 3]].abs().max() < 1e-7 < same[:, 5].abs().min()


def test_mirror_signs_are_the_reflection_of_the_pose() -> None:
    """Mirroring x maps T to P T P (P = diag(-1, 1, 1)): in float64, the pose of the mirrored signs."""
    from defeat.geometry import pose_vec_to_mat
    from defeat.nets.pose_net import MIRROR_SIGNS

    g = torch.Generator().manual_seed(5)
    v = torch.randn(4, 6, generator=g, dtype=torch.float64) * torch.tensor([0.3] * 3 + [1.0] * 3, dtype=torch.float64)
    P = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64))
    m = v * torch.tensor(MIRROR_SIGNS, dtype=torch.float64)
    torch.testing.assert_close(pose_vec_to_mat(m[:, :3], m[:, 3:]), P @ pose_vec_to_mat(v[:, :3], v[:, 3:]) @ P)


def test_posenet_symmetry_is_checked_and_built_from_the_config() -> None:
    with pytest.raises(ValueError, match="symmetry"):
        PoseNet(width=8, symmetry="odd")
    nets = build_networks(NetConfig(width=16, use_features=False, pose_symmetry="reverse"))
    assert nets["pose"].symmetry == "reverse"
    assert build_networks(SMALL)["pose"].symmetry == "none"


@pytest.mark.parametrize("d", [2, 4])
def test_posenet_downsample_reads_the_block_means(d: int) -> None:
    """downsample=d is the plain net's reading of each image's d x d block means (computed here by a reshape, in
    float64); the trained size 96x320 is allowed although the means are not a multiple of 32."""
    torch.manual_seed(0)
    plain = PoseNet(width=16, rot_scale=0.1).eval()
    pooled = PoseNet(width=16, rot_scale=0.1, downsample=d).eval()
    pooled.load_state_dict(plain.state_dict())
    a, b = _images(2, 96, 320, seed=6), _images(2, 96, 320, seed=7)

    def block_mean(x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        return x.double().reshape(n, c, h // d, d, w // d, d).mean(dim=(3, 5)).float()

    with torch.no_grad():
        raw = plain._read(block_mean(a), block_mean(b)).double()
    expected = torch.cat((0.1 * raw[:, :3], 0.01 * raw[:, 3:]), 1)
    torch.testing.assert_close(_pose6(pooled, a, b), expected, rtol=1e-4, atol=1e-7)
    assert (_pose6(pooled, a, b) - _pose6(plain, a, b)).abs().max() > 1e-5


def test_posenet_downsample_is_checked_and_built_from_the_config() -> None:
    with pytest.raises(ValueError, match="downsample"):
        PoseNet(width=8, downsample=3)
    assert build_networks(NetConfig(width=16, use_features=False, pose_downsample=2))["pose"].downsample == 2
    assert build_networks(SMALL)["pose"].downsample == 1

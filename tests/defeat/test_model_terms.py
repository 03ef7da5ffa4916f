"""DeFeatModel's forward pass: PoseNet's input order, known-warp positives and the feature-warp warm-up."""
from __future__ import annotations

import pytest
import torch

from defeat.config import validate
from defeat.model import DeFeatModel

SMALL = {"width": 8, "feat_width": 8, "feat_dims": 8, "feat_blocks": [1, 1, 1, 1]}


def _batch(B=2, h=64, w=96):
    g = torch.Generator().manual_seed(0)
    images = torch.rand(B, 3, 3, h, w, generator=g)
    K = torch.tensor([[0.6 * w, 0, w / 2], [0, 0.6 * w, h / 2], [0, 0, 1.0]]).expand(B, 3, 3).contiguous()
    return images, K


def _model(**loss):
    torch.manual_seed(0)
    cfg = validate({"model": SMALL, "loss": {"max_positives": 300, **loss}})
    return DeFeatModel(cfg)


def test_known_warp_term_is_added_and_trains_featnet():
    images, K = _batch()
    m = _model(known_warp_weight=0.5)
    out = m(images, K, generator=torch.Generator().manual_seed(1))
    assert "known_warp" in out and out["known_warp"] > 0
    rest = out["photo"] + out["smooth"] + out["feat_warp"] + out["contrastive"]
    assert out["loss"].item() == pytest.approx((rest + 0.5 * out["known_warp"]).item(), rel=1e-6)
    out["known_warp"].backward()
    feat_grad = sum(p.grad.abs().sum() for p in m.nets["feat"].parameters() if p.grad is not None)
    assert feat_grad > 0
    assert all(p.grad is None for p in m.nets["disp"].parameters())  # the term is FeatNet's alone


def test_depth_falloff_views_use_the_detached_predicted_depth():
    """loss.known_warp_depth_falloff: the night views darken with DispNet's depth, whose gradient the known-warp
    term does not carry (it stays FeatNet's alone); without the option the views are unchanged."""
    images, K = _batch()
    m = _model(known_warp_weight=0.5, known_warp_depth_falloff=True)
    out = m(images, K, generator=torch.Generator().manual_seed(1))
    out["known_warp"].backward()
    assert all(p.grad is None for p in m.nets["disp"].parameters())
    depth = torch.full((2, 1, 64, 96), 2.0)
    depth[..., 48:] = 60.0
    plain = m.warped_views(images[:, 1], torch.Generator().manual_seed(2))[1]
    lit = m.warped_views(images[:, 1], torch.Generator().manual_seed(2), depth)[1]
    assert not torch.equal(plain, lit)


def test_camera_light_divides_the_frames_the_losses_compare_not_the_network_inputs():
    """data.camera_light: the photometric terms see the frames divided by the light; ones change nothing, and the
    networks' inputs (hence DispNet's output) are the frames as they are."""
    images, K = _batch()
    m = _model()
    m.eval()  # batch norm in inference mode: the same inputs give the same outputs
    gen = lambda: torch.Generator().manual_seed(1)
    plain = m(images, K, generator=gen())
    ones = m(images, K, generator=gen(), light=torch.ones(2, 1, 64, 96))
    assert torch.equal(plain["photo"], ones["photo"])
    light = torch.ones(2, 1, 64, 96)
    light[..., 40:, :] = 3.0
    lit = m(images, K, generator=gen(), light=light)
    by_hand = m(images / light[:, None], K, images, generator=gen())   # losses on the divided frames
    assert not torch.equal(lit["photo"], plain["photo"])
    assert torch.equal(lit["photo"], by_hand["photo"]) and torch.equal(lit["loss"], by_hand["loss"])


def test_paper_objective_has_no_known_warp_term():
    images, K = _batch()
    out = _model()(images, K, generator=torch.Generator().manual_seed(1))
    assert "known_warp" not in out and "layout" not in out


def test_layout_penalty_is_added_on_the_target_frames_and_trains_featnet_alone():
    from defeat.losses.layout import layout_penalty
    images, K = _batch(B=3)
    images[:, 1] = 0.8 * images[:1, 1] + 0.2 * images[:, 1]    # three targets alike: they agree at each pixel
    m = _model(layout_weight=0.3)
    out = m(images, K, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        # FeatNet's one call over every frame of the batch (its batch norm sees them all), the targets' rows
        want = layout_penalty(m.nets["feat"](images.flatten(0, 1)).unflatten(0, (3, 3))[:, 1])
    assert out["layout"].item() == pytest.approx(want.item(), rel=1e-5) and want > 0
    rest = out["photo"] + out["smooth"] + out["feat_warp"] + out["contrastive"]
    assert out["loss"].item() == pytest.approx((rest + 0.3 * out["layout"]).item(), rel=1e-6)
    out["layout"].backward()
    assert sum(p.grad.abs().sum() for p in m.nets["feat"].parameters() if p.grad is not None) > 0
    assert all(p.grad is None for p in m.nets["disp"].parameters())


def test_feature_warp_counts_only_after_the_warm_up():
    images, K = _batch()
    m = _model(feat_warp_warmup=10)
    early = m(images, K, generator=torch.Generator().manual_seed(1), step=9)
    late = m(images, K, generator=torch.Generator().manual_seed(1), step=10)
    assert early["feat_warp"] > 0 and torch.allclose(early["feat_warp"], late["feat_warp"])
    assert early["loss"].item() == pytest.approx((early["photo"] + early["smooth"] + early["contrastive"]).item(), rel=1e-6)
    assert late["loss"].item() == pytest.approx((early["loss"] + late["feat_warp"]).item(), rel=1e-6)


def test_posenet_sees_both_pairs_in_temporal_order():
    # monodepth2 / official DeFeat: PoseNet reads (t-1, t) and (t, t+1); T_{t-1}_t is the first one inverted.
    images, K = _batch()
    m = _model()
    seen = []
    m.nets["pose"].register_forward_hook(lambda mod, args, out: seen.append((args, out)))
    captured = {}
    import defeat.model as model_module
    objective = model_module.defeat_objective

    def spy(frames, disps, poses, *rest, **kw):
        captured.update(poses)
        return objective(frames, disps, poses, *rest, **kw)

    model_module.defeat_objective = spy
    try:
        m(images, K, generator=torch.Generator().manual_seed(1))
    finally:
        model_module.defeat_objective = objective
    (src, dst), (aa, t) = seen[0]
    B = images.shape[0]
    assert torch.equal(src[:B], images[:, 0]) and torch.equal(dst[:B], images[:, 1])
    assert torch.equal(src[B:], images[:, 1]) and torch.equal(dst[B:], images[:, 2])
    from defeat.geometry import pose_vec_to_mat
    T = pose_vec_to_mat(aa, t).detach()
    torch.testing.assert_close(captured[1].detach(), T[B:])
    torch.testing.assert_close(captured[-1].detach(), torch.linalg.inv(T[:B]), atol=1e-6, rtol=1e-5)


def test_feature_warp_on_the_local_branch_alone():
    """loss.feat_warp_input=local: L_F compares the branch's unit-normalised output; nothing else changes."""
    from defeat.config import ConfigError

    images, K = _batch()
    local = {**SMALL, "feat_local": True}
    outs = {}
    for name in ("descriptor", "local"):
        torch.manual_seed(0)
        m = DeFeatModel(validate({"model": local, "loss": {"max_positives": 300, "feat_warp_input": name}}))
        outs[name] = m(images, K, generator=torch.Generator().manual_seed(1))
    for k in ("photo", "contrastive"):
        torch.testing.assert_close(outs["local"][k], outs["descriptor"][k])
    assert outs["local"]["feat_warp"] > 0
    assert not torch.allclose(outs["local"]["feat_warp"], outs["descriptor"]["feat_warp"])
    with pytest.raises(ConfigError, match="feat_local"):
        validate({"model": SMALL, "loss": {"feat_warp_input": "local"}})


def test_pose_cycle_term_is_added_and_trains_posenet_alone():
    images, K = _batch()
    m = _model(pose_cycle_weight=0.01)
    out = m(images, K, generator=torch.Generator().manual_seed(1))
    rest = out["photo"] + out["smooth"] + out["feat_warp"] + out["contrastive"]
    assert out["pose_cycle"] > 0
    assert out["loss"].item() == pytest.approx((rest + 0.01 * out["pose_cycle"]).item(), rel=1e-6)
    out["pose_cycle"].backward()
    assert sum(p.grad.abs().sum() for p in m.nets["pose"].parameters() if p.grad is not None) > 0
    assert all(p.grad is None for name in ("disp", "feat") for p in m.nets[name].parameters())


def test_pose_symmetry_reaches_posenet_from_the_config_and_a_bad_value_is_named():
    torch.manual_seed(0)
    m = DeFeatModel(validate({"model": {**SMALL, "pose_symmetry": "reverse"}}))
    assert m.nets["pose"].symmetry == "reverse"
    a, b = _batch()[0][:, 0], _batch()[0][:, 1]
    m.eval()
    with torch.no_grad():
        torch.testing.assert_close(m.pose(a, b) @ m.pose(b, a), torch.eye(4).expand(2, 4, 4), rtol=0, atol=1e-4)
    with pytest.raises(Exception, match="pose_symmetry"):
        validate({"model": {**SMALL, "pose_symmetry": "odd"}})

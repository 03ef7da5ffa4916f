"""The combined DeFeat-Net objective: gradients, switches, and a synthetic scene with known geometry."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from defeat.geometry import backproject, pose_vec_to_mat
from defeat.losses.objective import LossConfig, defeat_objective

KEYS = (-1, 0, 1)


def _random_batch(B=2, H=16, W=24, n=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = {k: torch.rand(B, 3, H, W, generator=g) for k in KEYS}
    disps = [torch.rand(B, 1, H >> s, W >> s, generator=g).requires_grad_() for s in range(4)]
    aa = (0.02 * torch.randn(B, 3, generator=g)).requires_grad_()
    tr = (0.2 * torch.randn(B, 3, generator=g)).requires_grad_()
    K = torch.tensor([[0.8 * W, 0.0, W / 2 - 0.5], [0.0, 0.8 * W, H / 2 - 0.5], [0.0, 0.0, 1.0]]).expand(B, 3, 3)
    feats = {k: F.normalize(torch.randn(B, n, H, W, generator=g), dim=1).requires_grad_() for k in KEYS}
    return images, disps, aa, tr, K, feats


def _poses(aa, tr):
    return {k: pose_vec_to_mat(aa * k, tr * k) for k in (-1, 1)}


def test_objective_outputs_and_gradients_flow():
    images, disps, aa, tr, K, feats = _random_batch()
    cfg = LossConfig(local_radius=(2.0, 6.0), global_min_dist=6.0)
    out = defeat_objective(images, disps, _poses(aa, tr), K, feats, cfg, torch.Generator().manual_seed(0))
    assert set(out) == {"loss", "photo", "smooth", "feat_warp", "contrastive", "automask_frac"}
    assert all(v.shape == () and torch.isfinite(v) for v in out.values())
    assert out["photo"] > 0 and out["smooth"] > 0 and out["feat_warp"] > 0 and out["contrastive"] > 0
    assert 0 < out["automask_frac"] <= 1
    total = out["photo"] + out["smooth"] + out["feat_warp"] + out["contrastive"]
    assert out["loss"].item() == pytest.approx(total.item(), rel=1e-6)
    out["loss"].backward()
    for s, d in enumerate(disps):
        assert d.grad is not None and d.grad.abs().sum() > 0, f"no gradient at scale {s}"
    assert aa.grad.abs().sum() > 0 and tr.grad.abs().sum() > 0
    for k in KEYS:
        assert feats[k].grad.abs().sum() > 0, f"no gradient to features of frame {k}"


def test_objective_is_deterministic_per_generator_seed():
    images, disps, aa, tr, K, feats = _random_batch(seed=1)
    cfg = LossConfig(local_radius=(2.0, 6.0), global_min_dist=6.0, max_positives=50)
    run = lambda seed: defeat_objective(images, disps, _poses(aa, tr), K, feats, cfg,
                                        torch.Generator().manual_seed(seed))
    a, b, c = run(3), run(3), run(4)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert a["contrastive"] != c["contrastive"]


def test_no_feature_mode_is_photo_plus_smooth():
    images, disps, aa, tr, K, feats = _random_batch(seed=2)
    cfg = LossConfig(use_features=False)
    out = defeat_objective(images, disps, _poses(aa, tr), K, None, cfg, torch.Generator().manual_seed(0))
    assert out["feat_warp"] == 0 and out["contrastive"] == 0
    assert out["loss"].item() == pytest.approx((out["photo"] + out["smooth"]).item(), rel=1e-6)
    with_feats = defeat_objective(images, disps, _poses(aa, tr), K, feats, LossConfig(),
                                  torch.Generator().manual_seed(0))
    assert with_feats["photo"].item() == pytest.approx(out["photo"].item(), rel=1e-6)
    with pytest.raises(ValueError):
        defeat_objective(images, disps, _poses(aa, tr), K, None, LossConfig(), None)


def test_feature_warp_reuses_photometric_selection():
    """With the images themselves as 'features', L_F must equal the scale-0 photometric loss:
    same correspondences, same per-pixel choice of k, same automask."""
    images, disps, aa, tr, K, _ = _random_batch(seed=3)
    for cfg in (LossConfig(num_scales=1), LossConfig(num_scales=1, min_reprojection=False),
                LossConfig(num_scales=1, automask=False)):
        out = defeat_objective(images, disps, _poses(aa, tr), K, dict(images), cfg,
                               torch.Generator().manual_seed(5))
        assert out["feat_warp"].item() == pytest.approx(out["photo"].item(), rel=1e-6)
    # automasking removes pixels: without it the same loss is larger
    on = defeat_objective(images, disps, _poses(aa, tr), K, None, LossConfig(use_features=False), None)
    off = defeat_objective(images, disps, _poses(aa, tr), K, None,
                           LossConfig(use_features=False, automask=False), None)
    assert on["photo"] < off["photo"] and off["automask_frac"] == 1


# ---------------------------------------------------------------- synthetic scene

def _texture(X: torch.Tensor) -> torch.Tensor:
    x, y, z = X.unbind(dim=1)
    return torch.stack([0.5 + 0.3 * torch.sin(2.1 * x + 1.2 * y),
                        0.5 + 0.3 * torch.cos(1.6 * y - 0.8 * x + 0.2 * z),
                        0.5 + 0.25 * torch.sin(1.4 * x - 1.9 * y)], dim=1)


def _scene(H=48, W=64, f=50.0, dist=4.0):
    """Three views of a textured tilted plane n.X = dist (camera t) with known T_{t+k}_t."""
    D = torch.float64
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=D)[None]
    n = torch.tensor([0.0, -0.3, 1.0], dtype=D)
    n = n / n.norm()
    rays = backproject(torch.ones(1, 1, H, W, dtype=D), torch.linalg.inv(K))
    depth = dist / (n @ rays[0])
    images = {0: _texture(rays * depth).reshape(1, 3, H, W)}
    poses = {}
    for k in (-1, 1):
        T = pose_vec_to_mat(torch.tensor([[0.0, 0.01 * k, 0.0]], dtype=D),
                            torch.tensor([[0.0, 0.0, -0.25 * k]], dtype=D))  # driving forwards
        poses[k] = T
        T_t_tk = torch.linalg.inv(T)[0]
        dirs = T_t_tk[:3, :3] @ rays[0]
        s = (dist - n @ T_t_tk[:3, 3]) / (n @ dirs)
        images[k] = _texture((dirs * s + T_t_tk[:3, 3:])[None]).reshape(1, 3, H, W)
    sigma = (1.0 / depth - 1.0 / 100.0) / (1.0 / 0.1 - 1.0 / 100.0)
    sigma = sigma.reshape(1, 1, H, W)
    disps = [sigma if s == 0 else F.interpolate(sigma, scale_factor=0.5 ** s, mode="area") for s in range(4)]
    f32 = lambda d: {k: v.float() for k, v in d.items()}
    return f32(images), [d.float() for d in disps], f32(poses), K.float()


def test_perfect_geometry_gives_near_zero_photometric_loss():
    images, disps, poses, K = _scene()
    cfg = LossConfig(use_features=False)
    good = defeat_objective(images, disps, poses, K, None, cfg, torch.Generator().manual_seed(0))
    wrong = dict(poses)
    wrong[1] = poses[1].clone()
    wrong[1][0, 0, 3] += 0.15
    wrong[-1] = poses[-1].clone()
    wrong[-1][0, 1, 3] -= 0.15
    bad = defeat_objective(images, disps, wrong, K, None, cfg, torch.Generator().manual_seed(0))
    assert good["automask_frac"] > 0.9
    assert good["photo"] < 1e-3          # measured 7.8e-5 (float32, 48x64)
    assert bad["photo"] > 20 * good["photo"]  # measured 4.4e-3 even with most pixels automasked
    # features that are a function of the scene point: the warped feature error vanishes too
    feats = {k: F.normalize(images[k] - 0.5, dim=1) for k in KEYS}
    out = defeat_objective(images, disps, poses, K, feats, LossConfig(local_radius=(3.0, 10.0), global_min_dist=10.0),
                           torch.Generator().manual_seed(0))
    assert out["feat_warp"] < 5e-3  # measured 6.5e-4


def _feat_warp_grads(seed: int, **switch) -> dict:
    """L_F alone (other weights 0) and its gradients w.r.t. disparity, pose and descriptors."""
    images, disps, aa, tr, K, feats = _random_batch(seed=seed)
    cfg = LossConfig(local_radius=(2.0, 6.0), global_min_dist=6.0, contrastive_weight=0.0, photo_weight=0.0,
                     smooth_weight=0.0, **switch)
    out = defeat_objective(images, disps, _poses(aa, tr), K, feats, cfg, torch.Generator().manual_seed(0))
    out["loss"].backward()
    zero = lambda g, like: torch.zeros_like(like) if g is None else g.clone()  # noqa: E731
    return {"value": out["feat_warp"].detach(), "disp": zero(disps[0].grad, disps[0]),
            "pose": torch.cat([aa.grad, tr.grad], 1), "feats": torch.stack([zero(feats[k].grad, feats[k]) for k in KEYS])}


def test_feature_warp_can_leave_the_descriptors_to_the_contrastive_terms():
    """feat_warp_trains_features=False: L_F's gradient reaches depth and pose exactly as before, the
    descriptors get none of it (the contrastive term still trains them)."""
    on, off = (_feat_warp_grads(3, feat_warp_trains_features=t) for t in (True, False))
    for k in ("value", "disp", "pose"):
        torch.testing.assert_close(on[k], off[k])
    assert on["feats"].abs().sum() > 0 and off["feats"].abs().sum() == 0


def test_feature_warp_can_leave_depth_to_the_photometric_loss():
    """feat_warp_trains_depth=False: L_F's gradient reaches the pose and the descriptors exactly as before,
    the disparity gets none of it; the loss value is unchanged."""
    on, off = (_feat_warp_grads(5, feat_warp_trains_depth=t) for t in (True, False))
    for k in ("value", "pose", "feats"):
        assert on[k].abs().sum() > 0
        torch.testing.assert_close(on[k], off[k])
    assert on["disp"].abs().sum() > 0 and off["disp"].abs().sum() == 0


def _photo_grads(seed: int, **switch) -> dict:
    """The photometric term alone (no features) and its gradients w.r.t. every disparity scale and the pose."""
    images, disps, aa, tr, K, _ = _random_batch(seed=seed)
    cfg = LossConfig(use_features=False, smooth_weight=0.0, **switch)
    out = defeat_objective(images, disps, _poses(aa, tr), K, None, cfg, torch.Generator().manual_seed(0))
    out["loss"].backward()
    zero = lambda g, like: torch.zeros_like(like) if g is None else g.clone()  # noqa: E731
    return {"value": out["photo"].detach(), "disp": torch.cat([zero(d.grad, d).flatten() for d in disps]),
            "pose": torch.cat([zero(aa.grad, aa), zero(tr.grad, tr)], 1)}


def test_photometric_loss_can_leave_the_pose_to_the_other_terms():
    """photo_trains_pose=False: the same value and disparity gradient, no pose gradient from the automasked loss;
    with the unmasked pose term on, the pose's gradient is that term's alone."""
    on, off = _photo_grads(11), _photo_grads(11, photo_trains_pose=False)
    torch.testing.assert_close(on["value"], off["value"])
    assert on["disp"].abs().sum() > 0
    torch.testing.assert_close(on["disp"], off["disp"])
    assert on["pose"].abs().sum() > 0 and off["pose"].abs().sum() == 0
    both = _photo_grads(11, photo_trains_pose=False, pose_unmasked_weight=1.0)
    alone = _photo_grads(11, photo_weight=0.0, pose_unmasked_weight=1.0)
    assert alone["pose"].abs().sum() > 0
    torch.testing.assert_close(both["pose"], alone["pose"])
    torch.testing.assert_close(both["disp"], off["disp"])


@pytest.mark.parametrize("through_depth", [True, False])
def test_feature_warp_keeps_the_pose_when_the_photometric_loss_leaves_it(through_depth):
    """photo_trains_pose=False changes nothing of L_F: its value and gradients to disparity, pose and descriptors."""
    on = _feat_warp_grads(13, feat_warp_trains_depth=through_depth)
    off = _feat_warp_grads(13, feat_warp_trains_depth=through_depth, photo_trains_pose=False)
    assert on["pose"].abs().sum() > 0
    for k in ("value", "disp", "pose", "feats"):
        torch.testing.assert_close(on[k], off[k])


def test_same_pixel_negative_appends_the_source_pixel_where_the_match_moved():
    from defeat.losses.objective import _with_same_pixel
    g = torch.Generator().manual_seed(1)
    neg = torch.randint(0, 20, (2, 5, 3, 2), generator=g)
    ok = torch.rand(2, 5, 3, generator=g) > 0.3
    src = torch.randint(0, 20, (2, 5, 2), generator=g)
    tgt = src.double() + torch.tensor([[0.0, 0.0], [3.0, 0.0], [2.0, 2.0], [0.0, -5.5], [2.9, 0.1]]).double()
    got_pix, got_ok = _with_same_pixel(neg, ok, src, tgt, 3.0)
    assert got_pix.shape == (2, 5, 4, 2) and got_ok.shape == (2, 5, 4)
    assert torch.equal(got_pix[:, :, :3], neg) and torch.equal(got_ok[:, :, :3], ok)
    for b in range(2):
        for p in range(5):
            assert got_pix[b, p, 3].tolist() == src[b, p].tolist()
            du, dv = (tgt[b, p] - src[b, p]).tolist()
            assert bool(got_ok[b, p, 3]) == ((du * du + dv * dv) ** 0.5 >= 3.0)


def _positional_code(H, W, n=4):
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    code = torch.stack([torch.sin(u / 9.0), torch.cos(u / 9.0), torch.sin(v / 7.0), torch.cos(v / 7.0)][:n])
    return F.normalize(code, dim=0)[None]


def test_same_pixel_negative_penalises_a_code_of_position_and_nothing_without_motion():
    images, disps, poses, K = _scene()
    H, W = images[0].shape[-2:]
    code = {k: _positional_code(H, W) for k in KEYS}
    base = dict(local_radius=(1.0, 10.0), global_min_dist=10.0, automask=False)  # the plane moves 1-3 px

    def contrastive(p, **kw):
        cfg = LossConfig(**base, **kw)
        return defeat_objective(images, disps, p, K, code, cfg, torch.Generator().manual_seed(0))["contrastive"]

    # driving forwards: the same pixel is a near-perfect match for a positional code, now a negative
    assert contrastive(poses, same_pixel_negative=True) > contrastive(poses) + 1e-3
    # no motion: every same-pixel negative is invalid and the loss is unchanged, bit for bit
    still = {k: torch.eye(4)[None] for k in (-1, 1)}
    assert torch.equal(contrastive(still, same_pixel_negative=True), contrastive(still))


def test_positive_margin_reaches_the_video_positives():
    """loss.positive_margin: positives closer than it add nothing, so a margin above every positive distance
    leaves the negatives' mean alone, and 0 is the paper's loss bit for bit."""
    images, disps, poses, K = _scene()
    H, W = images[0].shape[-2:]
    code = {k: _positional_code(H, W) for k in KEYS}

    def contrastive(**kw):
        cfg = LossConfig(local_radius=(1.0, 10.0), global_min_dist=10.0, automask=False, **kw)
        return defeat_objective(images, disps, poses, K, code, cfg, torch.Generator().manual_seed(0))["contrastive"]

    paper = contrastive()
    assert torch.equal(contrastive(positive_margin=0.0), paper)
    spared = contrastive(positive_margin=3.0)   # descriptors are unit vectors: every distance is at most 2
    assert 0 < spared < paper
    assert contrastive(positive_margin=0.05) > spared


def test_other_image_margin_reaches_the_video_negatives_in_another_image():
    """loss.other_image_margin: None is loss.margin bit for bit; a wider one raises only the other-image pairs'
    part (random unit descriptors lie about sqrt(2) apart, beyond 0.5 and inside 1.9), and without other-image
    negatives it changes nothing."""
    images, disps, aa, tr, K, feats = _random_batch()
    poses = _poses(aa, tr)

    def contrastive(**kw):
        cfg = LossConfig(local_radius=(2.0, 6.0), global_min_dist=6.0, automask=False, **kw)
        return defeat_objective(images, disps, poses, K, feats, cfg, torch.Generator().manual_seed(0))["contrastive"]

    plain = contrastive(other_image_negatives=3)
    assert torch.equal(contrastive(other_image_negatives=3, other_image_margin=0.5), plain)
    assert contrastive(other_image_negatives=3, other_image_margin=1.9) > plain + 1e-2
    assert torch.equal(contrastive(other_image_margin=1.9), contrastive())


def test_feature_warp_can_compare_other_maps_than_the_descriptors():
    """warp_feats: L_F is the value it has with those maps as the descriptors; the contrastive term still
    reads the descriptors."""
    images, disps, aa, tr, K, feats = _random_batch(seed=7)
    other = {k: F.normalize(torch.randn_like(f), dim=1) for k, f in feats.items()}
    cfg = LossConfig(local_radius=(2.0, 6.0), global_min_dist=6.0)
    run = lambda f, w=None: defeat_objective(images, disps, _poses(aa, tr), K, f, cfg,  # noqa: E731
                                             torch.Generator().manual_seed(0), warp_feats=w)
    mixed, plain, swapped = run(feats, other), run(feats), run(other)
    torch.testing.assert_close(mixed["feat_warp"], swapped["feat_warp"])
    torch.testing.assert_close(mixed["contrastive"], plain["contrastive"])
    assert not torch.allclose(mixed["feat_warp"], plain["feat_warp"])


def _brute_warp(img: torch.Tensor, depth: torch.Tensor, T: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """float64 reference warp of a (3, H, W) support into the target, one pixel at a time: backproject, transform,
    project, bilinear with the border clamped."""
    C, H, W = img.shape
    out = torch.empty(C, H, W, dtype=torch.float64)
    Ki, R, t = torch.linalg.inv(K), T[:3, :3], T[:3, 3]
    for v in range(H):
        for u in range(W):
            X = R @ (depth[v, u] * (Ki @ torch.tensor([u, v, 1.0], dtype=torch.float64))) + t
            x, y = (K[0, 0] * X[0] / X[2] + K[0, 2]).clamp(0, W - 1), (K[1, 1] * X[1] / X[2] + K[1, 2]).clamp(0, H - 1)
            x0, y0 = min(int(x), W - 2), min(int(y), H - 2)
            a, b = x - x0, y - y0
            out[:, v, u] = ((1 - a) * (1 - b) * img[:, y0, x0] + a * (1 - b) * img[:, y0, x0 + 1]
                            + (1 - a) * b * img[:, y0 + 1, x0] + a * b * img[:, y0 + 1, x0 + 1])
    return out


def test_pose_unmasked_is_the_min_reprojection_error_over_every_pixel():
    """loss.pose_unmasked_weight: "pose_unmasked" is the mean over all pixels of the smaller Psi error of the two
    warped supports (float64 brute-force warp), whether or not the automask drops them, and adds to the loss."""
    from defeat.geometry import disp_to_depth
    from defeat.losses.photometric import psi

    images, disps, aa, tr, K, _ = _random_batch(B=1, H=8, W=12, seed=6)
    base = LossConfig(use_features=False, num_scales=1)
    cfg = LossConfig(use_features=False, num_scales=1, pose_unmasked_weight=0.5)
    poses = _poses(aa, tr)
    plain = defeat_objective(images, disps, poses, K, None, base, torch.Generator().manual_seed(0))
    out = defeat_objective(images, disps, poses, K, None, cfg, torch.Generator().manual_seed(0))
    depth = disp_to_depth(disps[0].detach().double(), base.min_depth, base.max_depth)[1][0, 0]
    errs = [psi(images[0].double(), _brute_warp(images[k][0].double(), depth, poses[k][0].detach().double(),
                                                K[0].double())[None]) for k in (-1, 1)]
    ref = torch.minimum(*errs).mean()
    assert out["pose_unmasked"].item() == pytest.approx(ref.item(), rel=1e-4)
    assert out["automask_frac"] < 1  # the term counts pixels that the automask drops
    assert out["loss"].item() == pytest.approx((plain["loss"] + 0.5 * out["pose_unmasked"]).item(), rel=1e-6)
    assert "pose_unmasked" not in plain


def test_pose_unmasked_trains_the_pose_only_and_gradchecks():
    """The term's gradient reaches the pose and not the disparity; gradcheck in float64 against the pose."""
    images, disps, aa, tr, K, _ = _random_batch(B=1, H=8, W=12, seed=7)
    cfg = LossConfig(use_features=False, photo_weight=0.0, smooth_weight=0.0, pose_unmasked_weight=1.0,
                     num_scales=1)
    out = defeat_objective(images, disps, _poses(aa, tr), K, None, cfg, torch.Generator().manual_seed(0))
    out["loss"].backward()
    assert aa.grad.abs().sum() > 0 and tr.grad.abs().sum() > 0
    assert disps[0].grad is None or disps[0].grad.abs().sum() == 0
    d64 = {k: v.double() for k, v in images.items()}
    disp64 = [disps[0].detach().double()]

    def term(a, t):
        return defeat_objective(d64, disp64, _poses(a, t), K.double(), None, cfg)["pose_unmasked"]

    assert torch.autograd.gradcheck(term, (aa.detach().double().requires_grad_(), tr.detach().double().requires_grad_()))


def test_pose_unmasked_sees_a_pose_that_the_automask_hides():
    """A pose far off (the textured plane's forward motion read as a sideways one): the automask drops most pixels and
    the masked loss is no lower at the truth's side; the unmasked term is lower half way to the true pose."""
    images, disps, poses, K = _scene()
    cfg = LossConfig(use_features=False, pose_unmasked_weight=1.0, num_scales=1)

    def at(alpha):
        wrong = {}
        for k in (-1, 1):
            off = poses[k].clone()
            off[0, 0, 3] += (1 - alpha) * 0.4 * k
            wrong[k] = off
        return defeat_objective(images, disps, wrong, K, None, cfg, torch.Generator().manual_seed(0))

    far, half, right = at(0.0), at(0.5), at(1.0)
    assert far["automask_frac"] < 0.5 < right["automask_frac"]
    assert half["pose_unmasked"] < far["pose_unmasked"] and right["pose_unmasked"] < half["pose_unmasked"]

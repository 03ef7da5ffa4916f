"""DeFeat-Net's training objective: photometric + smoothness + feature warp + pixel-wise contrastive.

Per training sample, a target frame I_t (key 0) and support frames I_{t+k}, k in {-1, +1}.

Choices where the paper is silent (from monodepth2 and the official DeFeat code):

- Multi-scale: every scale's disparity is upsampled (bilinear) to full resolution before warping,
  so all photometric errors are computed at full resolution; photometric and smoothness losses are
  averaged over the ``num_scales`` scales. Smoothness at scale s compares the *native* scale-s
  disparity with the target image area-downsampled to that size and is weighted by
  ``smooth_weight / 2^s``.
- Minimum reprojection (eq. 15) and automasking (eq. 16) are recomputed at every scale for the
  photometric loss. The scale-0 selections (which k per pixel, which pixels survive) are reused for
  the feature-warp loss and for choosing the contrastive positives.
- Automasked pixels contribute zero and every masked loss is normalised by the total pixel count
  ``B*H*W``. Its gradient is identical to monodepth2's/official DeFeat's mean of
  ``min(identity, warped)`` (the identity error has no gradient w.r.t. depth or pose); only the
  reported value differs (it excludes the identity errors).
- Without minimum reprojection (``min_reprojection=False``) the errors of both support frames are
  averaged (monodepth2's ``avg_reprojection``) and every valid pixel is a positive for both frames.
- Feature-warp and contrastive terms use full-resolution (scale 0) features only. They are *not*
  divided by ``num_scales``; the official code adds them inside its scale loop before dividing by
  the number of scales, which is reproduced with ``feat_warp_weight = contrastive_weight = 1/4``.
- Out-of-image correspondences stay in the warp losses (border padding, as monodepth2 and the
  official code do); they are excluded from the contrastive positives.
- Contrastive: at most ``max_positives`` positives per (image, support frame) pair, drawn uniformly
  at random from the admissible pixels; ``n_negatives`` mined negatives per positive; the reported
  value is mean over all positive terms + mean over all negative terms, pooled over both support
  frames (each pixel's positive lives in exactly one frame under minimum reprojection).
- ``automask_frac`` is the fraction of target pixels *kept* by the automask at scale 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..config import LossConfig as LossOptions
from ..config import ModelConfig
from ..geometry import bilinear_sample, correspondence_map, disp_to_depth, pixel_grid
from .contrastive import other_image_negatives, pixelwise_contrastive
from .masking import automask, min_reprojection
from .mining import mine_negatives, sample_positives
from .photometric import warp_error
from .pose_align import align_pose, flow_difference, with_translation_norm
from .smoothness import edge_aware_smoothness

SUPPORT = (-1, 1)


@dataclass(frozen=True)
class LossConfig(LossOptions):
    """What :func:`defeat_objective` takes: the config's ``loss`` section (:class:`defeat.config.LossConfig`,
    whose defaults follow the paper and the official code) and a few values from elsewhere."""

    use_features: bool = ModelConfig.use_features
    min_depth: float = ModelConfig.min_depth
    max_depth: float = ModelConfig.max_depth
    local_radius: tuple[float, float] = (3.0, 25.0)   # local negatives: this far from the true match (px)
    global_min_dist: float = 25.0                      # global negatives: at least this far


def _check_inputs(images, disps, poses, K, feats, cfg) -> None:
    for k in (0, *SUPPORT):
        if k not in images:
            raise ValueError(f"images needs keys -1, 0, 1 (target and support frames); missing {k}")
    B, _, H, W = images[0].shape
    for k in SUPPORT:
        if k not in poses:
            raise ValueError(f"poses needs keys -1 and 1 (T_{{t+k}}_t); missing {k}")
        if poses[k].shape != (B, 4, 4):
            raise ValueError(f"poses[{k}] must be ({B}, 4, 4), got {tuple(poses[k].shape)}")
    if K.shape != (B, 3, 3):
        raise ValueError(f"K must be ({B}, 3, 3) at full resolution, got {tuple(K.shape)}")
    if len(disps) < cfg.num_scales:
        raise ValueError(f"need {cfg.num_scales} disparity scales, got {len(disps)}")
    if disps[0].shape != (B, 1, H, W):
        raise ValueError(f"scale-0 disparity must be ({B}, 1, {H}, {W}), got {tuple(disps[0].shape)}")
    if cfg.use_features:
        if feats is None or any(k not in feats for k in (0, *SUPPORT)):
            raise ValueError("use_features=True needs feats with keys -1, 0, 1")
        if feats[0].shape[0] != B or feats[0].shape[-2:] != (H, W):
            raise ValueError(f"features must be ({B}, n, {H}, {W}), got {tuple(feats[0].shape)}")


def _select(errors: torch.Tensor, index: torch.Tensor | None) -> torch.Tensor:
    """(B, K, H, W) -> (B, 1, H, W): the min-reprojection choice, or the mean over frames."""
    return errors.mean(dim=1, keepdim=True) if index is None else errors.gather(1, index)


def _support_errors(target: torch.Tensor, support: dict[int, torch.Tensor], corr: dict, alpha: float,
                    compiled: bool = False) -> torch.Tensor:
    """(B, C, H, W) target, support maps warped by ``corr`` -> (B, len(SUPPORT), H, W) Psi errors.

    Both support frames go through one batched warp and one Psi call (fewer, larger kernels).
    """
    B = target.shape[0]
    pix = torch.cat([corr[k][0] for k in SUPPORT])
    warped = bilinear_sample(torch.cat([support[k] for k in SUPPORT]), pix)
    err = warp_error(target.repeat(len(SUPPORT), 1, 1, 1), warped, alpha, compiled)   # (len(SUPPORT) * B, 1, H, W)
    return err.view(len(SUPPORT), B, *err.shape[-2:]).transpose(0, 1)


def _warp_scale(images, disp, poses, K, cfg, identity, generator):
    """Photometric error of one scale (disparity already at full resolution)."""
    _, depth = disp_to_depth(disp, cfg.min_depth, cfg.max_depth)
    corr = {k: correspondence_map(depth, poses[k], K) for k in SUPPORT}
    errors = _support_errors(images[0], images, corr, cfg.alpha, cfg.compile)
    index = min_reprojection(errors)[1] if cfg.min_reprojection else None
    reproj = _select(errors, index)
    if identity is None:
        mask = torch.ones_like(reproj, dtype=torch.bool)
    else:
        mask = automask(reproj, identity, generator)
    photo = (reproj * mask).sum() / reproj.numel()
    return photo, corr, index, mask


def _with_same_pixel(neg_pix: torch.Tensor, neg_valid: torch.Tensor, src_pix: torch.Tensor, tgt_pix: torch.Tensor,
                     min_flow: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Mined negatives (B, P, N, 2) / (B, P, N) plus the source pixel itself in the support frame, valid where
    the positive moved at least ``min_flow`` px: a descriptor of position would match there."""
    moved = (tgt_pix.to(torch.float64) - src_pix.to(torch.float64)).norm(dim=-1) >= min_flow
    return torch.cat([neg_pix, src_pix[:, :, None]], dim=2), torch.cat([neg_valid, moved[..., None]], dim=2)


def _contrastive(feats, corr, index, mask, cfg, generator):
    f_t = feats[0]
    B, _, H, W = f_t.shape
    src = pixel_grid(B, H, W, dtype=torch.long, device=f_t.device).reshape(B, H * W, 2)
    sums = torch.zeros(4, dtype=f_t.dtype, device=f_t.device)
    for i, k in enumerate(SUPPORT):
        pix, valid = corr[k]
        admissible = mask & valid
        if index is not None:
            admissible = admissible & (index == i)
        order, pos_valid = sample_positives(admissible.reshape(B, H * W), cfg.max_positives, generator)
        src_pix = src.gather(1, order[..., None].expand(-1, -1, 2))
        tgt_pix = pix.detach().reshape(B, H * W, 2).gather(1, order[..., None].expand(-1, -1, 2))
        neg_pix, neg_valid = mine_negatives(tgt_pix, H, W, cfg.n_negatives, cfg.mining, generator,
                                            cfg.local_radius, cfg.global_min_dist)
        if cfg.same_pixel_negative:
            neg_pix, neg_valid = _with_same_pixel(neg_pix, neg_valid, src_pix, tgt_pix, cfg.local_radius[0])
        other = other_image_negatives(f_t, src_pix, cfg.other_image_negatives, cfg.local_radius[1], generator)
        t = pixelwise_contrastive(f_t, feats[k], src_pix, tgt_pix, pos_valid, neg_pix, neg_valid,
                                  cfg.margin, cfg.positive_margin, other, cfg.other_image_margin, cfg.compile)
        sums = sums + torch.stack([t.pos_sum, t.neg_sum, t.n_pos, t.n_neg])
    return sums[0] / sums[2].clamp(min=1) + sums[1] / sums[3].clamp(min=1)


def pose_unmasked(images: dict[int, torch.Tensor], corr: dict, cfg: LossConfig) -> torch.Tensor:
    """Mean over every target pixel of the min-reprojection Psi error (``loss.pose_unmasked_weight``): no automask.

    ``corr``: the scale-0 correspondences through a detached depth, so that the term trains the pose only. The
    automask keeps a pixel only where the warp beats no warp; on a pair whose pose is far off that is almost
    none, and the masked loss then gives the pose no way back.
    """
    errors = _support_errors(images[0], images, corr, cfg.alpha, cfg.compile)
    return _select(errors, min_reprojection(errors)[1] if cfg.min_reprojection else None).mean()


def defeat_objective(images: dict[int, torch.Tensor], disps: list[torch.Tensor],
                     poses: dict[int, torch.Tensor], K: torch.Tensor,
                     feats: dict[int, torch.Tensor] | None, cfg: LossConfig,
                     generator: torch.Generator | None = None,
                     feat_warp_scale: float = 1.0,
                     warp_feats: dict[int, torch.Tensor] | None = None,
                     teacher: dict[int, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """Total DeFeat-Net loss for one batch (see the module docstring for the fine print).

    Args:
        images: {-1, 0, 1} -> (B, 3, H, W) support, target, support frames in [0, 1].
        disps: sigmoid disparities of the target, scale s = (B, 1, H/2^s, W/2^s), s = 0..num_scales-1.
        poses: {-1, 1} -> (B, 4, 4) ``T_{t+k}_t`` (camera t into camera t+k).
        K: (B, 3, 3) intrinsics at full resolution (H, W).
        feats: {-1, 0, 1} -> (B, n, H, W) L2-normalised features, or None with ``use_features=False``.
        cfg: weights and switches.
        generator: randomness for tie-breaking noise, positive subsampling and negative mining
            (torch's global RNG when None).
        feat_warp_scale: multiplies ``feat_warp_weight`` (the trainer's warm-up: 0 until FeatNet has
            learned something worth warping; the reported "feat_warp" stays unweighted).
        warp_feats: {-1, 0, 1} -> (B, m, H, W) maps for L_F in place of ``feats`` (``loss.feat_warp_input``),
            or None: L_F compares ``feats``.
        teacher: {-1, 1} -> (B, 4, 4) the teacher's ``T_{t+k}_t`` (``loss.pose_teacher``; defeat.pose_teacher),
            NaN where a pair has none, or None. Its rotation and direction, at PoseNet's length, replace PoseNet's
            pose in the photometric loss and the contrastive positives.
    Returns:
        "loss" (weighted total), "photo", "smooth" (lambda applied), "feat_warp", "contrastive"
        (unweighted; zeros when features are off), "automask_frac", "pose_unmasked" (unweighted) when
        ``loss.pose_unmasked_weight`` > 0, "align_cost_ratio" (aligned over PoseNet's photometric cost) with
        ``loss.pose_align`` or ``pose_align_weight``, "pose_align" (unweighted) when that weight is > 0, and with
        ``teacher`` "pose_teacher" (unweighted PoseNet-to-teacher flow difference, px) and "teacher_frac" (the share
        of pairs with a teacher pose); all scalars.
    """
    _check_inputs(images, disps, poses, K, feats, cfg)
    target = images[0]
    H, W = target.shape[-2:]
    identity = None
    if cfg.automask:
        n = len(SUPPORT)
        identity = warp_error(target.repeat(n, 1, 1, 1), torch.cat([images[k] for k in SUPPORT]), cfg.alpha, cfg.compile)
        identity = identity.view(n, target.shape[0], H, W).transpose(0, 1)

    # photo_trains_pose False: the automasked loss trains the depth alone; the correspondences of the other terms keep
    # the pose's gradient (contrastive positives are detached anyway, L_F with a detached depth uses corr_fw)
    photo_poses = poses if cfg.photo_trains_pose else {k: p.detach() for k, p in poses.items()}
    aligned = _aligned_poses(images, disps[0], poses, K, cfg) if cfg.pose_align or cfg.pose_align_weight > 0 else None
    if cfg.pose_align:
        # rotation and direction aligned (detached); with keep_norm the length stays PoseNet's, with its gradient
        photo_poses = ({k: with_translation_norm(T, photo_poses[k]) for k, T in aligned[0].items()}
                       if cfg.pose_align_keep_norm else aligned[0])
    taught = None
    if teacher is not None:
        taught = {k: teacher_pose(teacher[k], poses[k]) for k in SUPPORT}
        photo_poses = {k: torch.where(taught[k][1][:, None, None], taught[k][0] if cfg.photo_trains_pose
                                      else taught[k][0].detach(), photo_poses[k]) for k in SUPPORT}
    photo, smooth = [], []
    for s in range(cfg.num_scales):
        disp = disps[s]
        disp_full = disp if disp.shape[-2:] == (H, W) else F.interpolate(
            disp, size=(H, W), mode="bilinear", align_corners=False)
        p, corr, index, mask = _warp_scale(images, disp_full, photo_poses, K, cfg, identity, generator)
        photo.append(p)
        img_s = target if disp.shape[-2:] == (H, W) else F.interpolate(target, size=disp.shape[-2:], mode="area")
        smooth.append(edge_aware_smoothness(disp, img_s) / 2 ** s)
        if s == 0:
            corr0, index0, mask0 = corr, index, mask
            depth0 = disp_to_depth(disp_full, cfg.min_depth, cfg.max_depth)[1]
            # L_F through the depth needs the pose's gradient too, which corr0 lacks when the photometric loss leaves it
            use_live = cfg.use_features and cfg.feat_warp_trains_depth and not cfg.photo_trains_pose
            corr_lf = {k: correspondence_map(depth0, poses[k], K) for k in SUPPORT} if use_live else corr
            if not cfg.feat_warp_trains_depth or cfg.pose_unmasked_weight > 0:
                # the same correspondences through a detached depth: L_F's gradient reaches the pose only
                corr_fw = {k: correspondence_map(depth0.detach(), poses[k], K) for k in SUPPORT}

    out = {"photo": torch.stack(photo).mean(), "smooth": cfg.smooth_weight * torch.stack(smooth).mean()}
    zero = out["photo"].new_zeros(())
    out["feat_warp"], out["contrastive"] = zero, zero
    if cfg.use_features:
        # feat_warp_trains_features False: L_F steers depth and pose only; the descriptors it compares are
        # shaped by the contrastive terms alone (through L_F they drift towards smooth, positional codes)
        fw = feats if warp_feats is None else warp_feats
        fw = fw if cfg.feat_warp_trains_features else {k: f.detach() for k, f in fw.items()}
        ferrs = _support_errors(fw[0], fw, corr_lf if cfg.feat_warp_trains_depth else corr_fw, cfg.alpha, cfg.compile)
        ferr = _select(ferrs, index0)
        out["feat_warp"] = (ferr * mask0).sum() / ferr.numel()
        out["contrastive"] = _contrastive(feats, corr0, index0, mask0, cfg, generator)
    out["loss"] = (cfg.photo_weight * out["photo"] + out["smooth"]
                   + feat_warp_scale * cfg.feat_warp_weight * out["feat_warp"] + cfg.contrastive_weight * out["contrastive"])
    if cfg.pose_unmasked_weight > 0:
        out["pose_unmasked"] = pose_unmasked(images, corr_fw, cfg)
        out["loss"] = out["loss"] + cfg.pose_unmasked_weight * out["pose_unmasked"]
    if aligned is not None:
        poses_d, depth_d, cost_ratio = aligned
        out["align_cost_ratio"] = cost_ratio
        if cfg.pose_align_weight > 0:
            out["pose_align"] = torch.stack([flow_difference(depth_d, K, poses[k], poses_d[k]) for k in SUPPORT]).mean()
            out["loss"] = out["loss"] + cfg.pose_align_weight * out["pose_align"]
    if taught is not None:
        depth_d = depth0.detach()
        # PoseNet's rotation and direction only: through its length the pull's minimum is no motion at all
        unit = {k: with_translation_norm(poses[k], poses[k].detach()) for k in SUPPORT}
        pulls = [flow_difference(depth_d[ok], K[ok], unit[k][ok], T[ok]) for k, (T, ok) in taught.items() if ok.any()]
        out["pose_teacher"] = torch.stack(pulls).mean() if pulls else zero
        out["teacher_frac"] = torch.stack([ok for _, ok in taught.values()]).float().mean()
        if cfg.pose_teacher_weight > 0:
            out["loss"] = out["loss"] + cfg.pose_teacher_weight * out["pose_teacher"]
    out["automask_frac"] = mask0.float().mean().detach()
    return out


def teacher_pose(T_teacher: torch.Tensor, T_own: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The teacher's rotation and translation direction at the length of PoseNet's translation.

    Args:
        T_teacher: (B, 4, 4) teacher poses (any translation length), NaN where a pair has none.
        T_own: (B, 4, 4) PoseNet's poses; the result's length is differentiable in them.
    Returns:
        (B, 4, 4) poses (``T_own`` where there is no teacher) and (B,) bool: has a teacher pose.
    """
    ok = torch.isfinite(T_teacher).flatten(1).all(dim=1)
    safe = torch.where(ok[:, None, None], T_teacher.to(T_own.dtype), T_own.detach())
    return torch.where(ok[:, None, None], with_translation_norm(safe, T_own), T_own), ok


def _aligned_poses(images, disp0, poses, K, cfg):
    """Both support poses aligned in one batched call: ({k: (B, 4, 4)}, the detached depth, the mean ratio of the
    aligned cost to PoseNet's)."""
    B = images[0].shape[0]
    depth = disp_to_depth(disp0.detach(), cfg.min_depth, cfg.max_depth)[1]
    n = len(SUPPORT)
    T, cost0, cost = align_pose(images[0].repeat(n, 1, 1, 1), torch.cat([images[k] for k in SUPPORT]),
                                depth.repeat(n, 1, 1, 1), K.repeat(n, 1, 1), torch.cat([poses[k] for k in SUPPORT]),
                                tuple(cfg.pose_align_levels), cfg.pose_align_iters, keep_norm=cfg.pose_align_keep_norm)
    ratio = (cost / cost0.clamp(min=1e-12)).mean()
    return {k: T[i * B:(i + 1) * B] for i, k in enumerate(SUPPORT)}, depth, ratio

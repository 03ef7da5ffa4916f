"""DeFeat-Net as one module: the three networks and the forward pass of a training triplet.

Keeping all three networks behind one ``forward`` lets DDP synchronise them in one
all-reduce and lets the checkpoint be a single state dict whose keys keep the
official code's per-network layout under ``disp.``, ``pose.`` and ``feat.``.
"""
from __future__ import annotations

import torch
from torch import nn

from .config import DEFAULTS
from .data.night_style import NightStyle, degraded, night_style
from .geometry import disp_to_depth, invert_transform, pose_vec_to_mat
from .losses.known_warp import WarpRange, known_warp_contrastive, random_similarity, warp_image
from .losses.cross_domain import aligned_correspondences, cross_domain_contrastive
from .losses.layout import layout_penalty
from .losses.pose_cycle import pose_cycle
from .losses.objective import LossConfig, defeat_objective
from .nets import NetConfig, build_networks


def net_config(cfg: dict) -> NetConfig:
    """The networks' part of a resolved training config."""
    m = cfg["model"]
    return NetConfig(num_layers=m["num_layers"], width=m["width"], feat_width=m["feat_width"],
                     feat_dims=m["feat_dims"], pose_trans_scale=m["pose_trans_scale"],
                     pose_rot_scale=m["pose_rot_scale"], use_features=m["use_features"],
                     pretrained=m["pretrained"], feat_blocks=tuple(m["feat_blocks"]),
                     feat_local=m["feat_local"], feat_local_input=m["feat_local_input"],
                     feat_local_mix=m["feat_local_mix"], feat_fuse_at=m["feat_fuse_at"],
                     pose_symmetry=m["pose_symmetry"], pose_downsample=m["pose_downsample"],
                     pose_correlation=m["pose_correlation"])


def loss_config(cfg: dict) -> LossConfig:
    """The losses' part of a resolved training config."""
    return LossConfig(**cfg["loss"], use_features=cfg["model"]["use_features"],
                      min_depth=cfg["model"]["min_depth"], max_depth=cfg["model"]["max_depth"])


VIEW_STREAM = 17  # offsets the known-warp views' generator from the step's (DeFeatModel.warped_views)


class DeFeatModel(nn.Module):
    """DispNet, PoseNet and (optionally) FeatNet trained together."""

    def __init__(self, cfg: dict) -> None:
        super().__init__()
        self.nets = build_networks(net_config(cfg))
        self.loss_cfg = loss_config(cfg)
        self.cross_cfg = dict(cfg.get("cross_domain") or DEFAULTS["cross_domain"])

    @property
    def use_features(self) -> bool:
        return "feat" in self.nets

    def pose(self, src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
        """(B, 3, h, w) x 2 -> (B, 4, 4) ``T_dst_src`` (eq. 2 with the docs/architecture.md convention)."""
        axisangle, translation = self.nets["pose"](src, dst)
        return pose_vec_to_mat(axisangle, translation)

    def forward(self, images: torch.Tensor | None, K: torch.Tensor | None, net_in: torch.Tensor | None = None,
                generator: torch.Generator | None = None,
                cross: dict[str, torch.Tensor] | None = None, step: int | None = None,
                light: torch.Tensor | None = None, teacher: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Loss terms of a batch of triplets.

        Args:
            images: (B, 3, 3, h, w) frames (t-k, t, t+k) in [0, 1], used by the losses.
            K: (B, 3, 3) intrinsics at (h, w).
            net_in: (B, 3, 3, h, w) augmented copies fed to the networks (defaults to ``images``).
            cross: a batch of :meth:`defeat.data.aligned.AlignedPairs.batch` for the cross-domain term
                (its weight is ``cross_domain.weight``), or None. With ``images`` None only this term is
                computed (``train.objective: cross_domain``).
            step: the training step, for ``loss.feat_warp_warmup`` (None: warm-up over).
            light: (B, 1, h, w) divisor of the frames the photometric terms compare (``data.camera_light``: the
                light that moves with the camera), or None.
            teacher: (B, 2, 4, 4) the two-view teacher's ``T_{t-k}_t`` and ``T_{t+k}_t`` (``loss.pose_teacher``;
                NaN where a pair has none), or None.
        Returns:
            the objective's dict ("loss", "photo", "smooth", "feat_warp", "contrastive", ...), with
            "cross_domain" (unweighted) when ``cross`` is given and "known_warp" (unweighted) when
            ``loss.known_warp_weight`` > 0.
        """
        if images is None:
            if cross is None:
                raise ValueError("DeFeatModel.forward needs training triplets, aligned pairs, or both")
            c = self.cross_domain(cross, generator)
            return {"cross_domain": c, "loss": self.cross_cfg["weight"] * c}
        net_in = images if net_in is None else net_in
        B = images.shape[0]
        lit = images if light is None else images / light[:, None]
        frames = {k: lit[:, i] for i, k in enumerate((-1, 0, 1))}
        inputs = {k: net_in[:, i] for i, k in enumerate((-1, 0, 1))}
        disps = self.nets["disp"](inputs[0])
        # Both support poses in one PoseNet call, each pair in temporal order (t-1 -> t, t -> t+1), as
        # monodepth2 and the official code do; T_{t-1}_t is the inverse of the first. Fed (t, t-1)
        # instead, an untrained PoseNet cannot tell the two directions apart, their gradients cancel,
        # and it never learns forward motion (depth and pose then stay degenerate).
        src = torch.cat([inputs[-1], inputs[0]])
        dst = torch.cat([inputs[0], inputs[1]])
        lc = self.loss_cfg
        T = self.pose(src, dst)
        poses = {-1: invert_transform(T[:B]), 1: T[B:]}
        cycle = None
        if lc.pose_cycle_weight > 0:
            net = self.nets["pose"]
            cycle = pose_cycle(T, self.pose(dst, src), net.rot_scale, net.trans_scale)
        feats, warped, warp_feats = None, None, None
        known = self.use_features and lc.known_warp_weight > 0
        if self.use_features:
            # One FeatNet call over all 3B frames (eq. 3), and the B warped views of the targets.
            stack = net_in.flatten(0, 1)
            if known:
                depth = disp_to_depth(disps[0], lc.min_depth, lc.max_depth)[1] if lc.known_warp_depth_falloff else None
                M, views = self.warped_views(images[:, 1], generator, depth)
                stack = torch.cat([stack, views])
            if lc.feat_warp_input == "local":  # the branch's own normalisation only where L_F reads it
                f, local = self.nets["feat"].forward_parts(stack)
                warp_feats = _by_frame(local, B)
            else:
                f = self.nets["feat"](stack)
            feats = _by_frame(f, B)
            warped = f[3 * B:]
        scale = 1.0 if step is None or step >= lc.feat_warp_warmup else 0.0
        out = defeat_objective(frames, disps, poses, K, feats, lc, generator=generator, feat_warp_scale=scale,
                               warp_feats=warp_feats,
                               teacher=None if teacher is None else {-1: teacher[:, 0], 1: teacher[:, 1]})
        if known:
            out["known_warp"] = known_warp_contrastive(
                feats[0], warped, M, lc.max_positives, lc.n_negatives, lc.margin, lc.mining, lc.local_radius,
                lc.global_min_dist, generator, lc.positive_margin, lc.known_warp_fill, lc.other_image_negatives,
                lc.other_image_margin, lc.compile).loss
            out["loss"] = out["loss"] + lc.known_warp_weight * out["known_warp"]
        if self.use_features and lc.layout_weight > 0 and B > 1:
            out["layout"] = layout_penalty(feats[0])
            out["loss"] = out["loss"] + lc.layout_weight * out["layout"]
        if cycle is not None:
            out["pose_cycle"] = cycle
            out["loss"] = out["loss"] + lc.pose_cycle_weight * cycle
        if cross is not None:
            out["cross_domain"] = self.cross_domain(cross, generator)
            out["loss"] = out["loss"] + self.cross_cfg["weight"] * out["cross_domain"]
        return out

    def warped_views(self, images: torch.Tensor, generator: torch.Generator | None,
                     depth: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Random known warps (B, 2, 3) of (B, 3, h, w) frames and the night-style warped views; with their
        depth (B, 1, h, w) the views' light also falls with distance (``loss.known_warp_depth_falloff``)."""
        # The views draw from a generator of their own, seeded from the step's without drawing from it, so that
        # the objective's draws (the automask's tie-breaks) are the same with FeatNet as without: until L_F's
        # warm-up ends the full run's depth and pose are then exactly those of the no-feat ablation.
        seed = generator.initial_seed() if generator is not None else int(torch.randint(2**62, (1,)))
        g = torch.Generator().manual_seed((seed * 31 + VIEW_STREAM) % (2**63 - 1))
        B, _, h, w = images.shape
        lc = self.loss_cfg
        M = random_similarity(B, h, w, g, WarpRange(max_shift=lc.known_warp_max_shift))
        style = degraded(NightStyle(prob=lc.known_warp_night_prob, polarity=lc.known_warp_polarity,
                                     shadows=lc.known_warp_shadows, materials=lc.known_warp_materials),
                         lc.known_warp_degrade)
        fill = lc.known_warp_fill
        warped_depth = None if depth is None else warp_image(depth.detach(), M, fill).clamp(min=lc.min_depth)
        return M, night_style(warp_image(images, M, fill), g, style, warped_depth)

    def cross_domain(self, cross: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """Cross-domain contrastive loss of a batch of aligned pairs (one FeatNet call for both runs)."""
        if not self.use_features:
            raise ValueError("the cross-domain loss trains FeatNet; this model has none (model.use_features=false)")
        c, lc = self.cross_cfg, self.loss_cfg
        B = cross["image_a"].shape[0]
        f = self.nets["feat"](torch.cat([cross["image_a"], cross["image_b"]]))
        pix, valid = aligned_correspondences(cross["depth_a"], cross["depth_b"], cross["T_b_a"], cross["K"],
                                             c["depth_tol"], c["max_depth"])
        terms = cross_domain_contrastive(f[:B], f[B:], pix, valid, c["max_positives"], lc.n_negatives, c["margin"],
                                         lc.mining, lc.local_radius, lc.global_min_dist, generator)
        return terms.loss


def _by_frame(t: torch.Tensor, B: int) -> dict[int, torch.Tensor]:
    """The first 3B rows of a batched network output, frame-major (B, 3, ...), as {-1, 0, 1} -> (B, ...)."""
    return {k: t[: 3 * B].unflatten(0, (B, 3))[:, i] for i, k in enumerate((-1, 0, 1))}

"""Build the three DeFeat-Net networks from one configuration."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torch import nn

from ..config import ModelConfig
from .disp_net import DispNet
from .feat_net import FeatNet
from .pose_net import PoseNet
from .torchvision_weights import load_torchvision_resnet


@dataclass
class NetConfig:
    """Network hyper-parameters.

    num_layers: DispNet ResNet depth (18/34/50). pose_num_layers: PoseNet ResNet depth (paper: 18).
    width: ResNet base channels of both encoders (64 = standard). feat_width / feat_dims: FeatNet base channels
    and descriptor size n. pose_trans_scale / pose_rot_scale: PoseNet output factors (official code: 0.01 both;
    the paper says 0.001 for translation). use_features: build FeatNet. pretrained: local torchvision-format
    ImageNet ResNet file for DispNet's encoder (width 64 only); pose_pretrained: the same for PoseNet, defaulting
    to ``pretrained`` when both encoders have the same depth. None = from scratch. feat_blocks: residual blocks
    in FeatNet's four stages (official (3, 16, 3, 3); fewer make a CPU-sized model). feat_local: FeatNet's
    full-resolution branch, feat_local_input what it sees and feat_local_mix how it joins, feat_fuse_at the
    resolution of the fusing convolution (:class:`FeatNet`). pose_symmetry: what PoseNet's output is odd under;
    pose_downsample: the block size PoseNet averages its input over; pose_correlation: the radius of its cost
    volume, 0 for the stacked frames (:class:`PoseNet`).
    """

    num_layers: int = ModelConfig.num_layers
    width: int = ModelConfig.width
    feat_width: int = ModelConfig.feat_width
    feat_dims: int = ModelConfig.feat_dims
    pose_trans_scale: float = ModelConfig.pose_trans_scale
    pose_rot_scale: float = ModelConfig.pose_rot_scale
    use_features: bool = ModelConfig.use_features
    pretrained: str | Path | None = None
    pose_num_layers: int = 18
    pose_pretrained: str | Path | None = None
    feat_blocks: tuple[int, int, int, int] = ModelConfig.feat_blocks
    feat_local: bool = ModelConfig.feat_local
    feat_local_input: str = ModelConfig.feat_local_input
    feat_local_mix: float = ModelConfig.feat_local_mix
    feat_fuse_at: str = ModelConfig.feat_fuse_at
    pose_symmetry: str = ModelConfig.pose_symmetry
    pose_downsample: int = ModelConfig.pose_downsample
    pose_correlation: int = ModelConfig.pose_correlation


def build_networks(cfg: NetConfig) -> nn.ModuleDict:
    """ModuleDict with "disp" (DispNet), "pose" (PoseNet) and, if cfg.use_features, "feat" (FeatNet).

    Initialisation is deterministic given ``torch.manual_seed``.
    """
    nets = nn.ModuleDict({
        "disp": DispNet(cfg.num_layers, cfg.width),
        "pose": PoseNet(cfg.pose_num_layers, cfg.width, cfg.pose_trans_scale, cfg.pose_rot_scale, cfg.pose_symmetry,
                        cfg.pose_downsample, cfg.pose_correlation),
    })
    if cfg.use_features:
        nets["feat"] = FeatNet(cfg.feat_dims, cfg.feat_width, tuple(cfg.feat_blocks), cfg.feat_local,
                               cfg.feat_local_input, cfg.feat_local_mix, cfg.feat_fuse_at)

    pose_weights = cfg.pose_pretrained
    if pose_weights is None and cfg.pretrained is not None and cfg.pose_num_layers == cfg.num_layers:
        pose_weights = cfg.pretrained
    if cfg.pretrained is not None:
        load_torchvision_resnet(nets["disp"].encoder, cfg.pretrained)
    if pose_weights is not None:
        pose = nets["pose"]
        load_torchvision_resnet(pose.encoder.resnet if pose.correlation else pose.encoder, pose_weights)
    return nets

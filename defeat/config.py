"""Training configuration: one typed schema (:class:`TrainConfig`), YAML files, dotted overrides.

The dataclasses below hold every key, its type and its only default; ``configs/train/*.yaml`` and
``--set key=value`` override them through the project's one loader (:mod:`common.config`), which
refuses an unknown key or a value of the wrong type with the dotted key named. A resolved config is
plain nested data (a ``dict``): what checkpoints and ``metrics.jsonl`` carry.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Literal, Optional

from common.config import ConfigError, defaults, load, merge

__all__ = ["ConfigError", "DEFAULTS", "TrainConfig", "diff_sections", "load_config", "validate"]


@dataclass(frozen=True)
class DataConfig:
    sequences: list[str] = field(default_factory=lambda: ["kitti_07"])  # registry names or folders (configs/sequences.yaml)
    # A monodepth2 split list (DATE/DRIVE FRAME SIDE lines, e.g. eigen_zhou/train_files.txt) over KITTI raw
    # under the data root, instead of `sequences` (set sequences: []); relative paths: from the working
    # folder, else from the data root. Frames are read per batch (defeat.data.split_triplets).
    split: Optional[str] = None
    data_root: Optional[str] = None     # None: --data-root, $DEFEAT_DATA_ROOT, then the registry's default
    size: tuple[int, int] = (96, 320)   # network input (H, W); both divisible by 32
    frame_gap: int = 1                  # k in {-gap, +gap}
    max_frames: Optional[int] = None    # cap per sequence (None: all)
    stride: int = 1                     # use every n-th frame of each sequence
    flip: bool = True                   # horizontal flip augmentation
    color_jitter: float = 0.2           # brightness/contrast/saturation jitter on the network inputs
    # Curriculum: the first warmup_steps batches come only from these sequences (a subset of
    # `sequences`). From scratch, depth and pose bootstrap each other from a flat, motionless start;
    # mixed with night frames that start is far slower, so a run may learn on day frames first.
    warmup_sequences: list[str] = field(default_factory=list)
    warmup_steps: int = 0
    # Night runs (sequence condition "night"): divide the frames the losses compare by the light that moves with
    # the camera (the headlights), estimated from the run's own frames as their per-pixel median brightness
    # (defeat.data.triplets.camera_light). That light stays put in the image while the road moves through it,
    # so without this the photometric loss is lowest where the lit road ahead shows no motion, i.e. far away.
    # The networks still see the frames as they are. Self-supervised: nothing but the run's frames is read.
    camera_light: bool = False


@dataclass(frozen=True)
class ModelConfig:
    num_layers: Literal[18, 34, 50] = 18
    width: int = 64
    feat_width: int = 32
    feat_dims: int = 32
    feat_blocks: tuple[int, int, int, int] = (3, 16, 3, 3)  # residual blocks per FeatNet stage (official layout)
    feat_local: bool = False   # FeatNet's full-resolution branch on the contrast-normalised image (not official)
    # What the local branch sees: "contrast" (the grey image, contrast-normalised) or "orientation" (the
    # gradients' doubled-angle field, which keeps where edges are and how they run but not which side is the
    # brighter: lit windows and headlights flip that between day and night; docs/experiments.md).
    feat_local_input: Literal["contrast", "orientation"] = "contrast"
    # How the branch joins the context path: 0, their raw sum (then normalised); w > 0, each normalised per
    # pixel and the branch weighted w, so that neither can outgrow the other (their raw norms drift apart
    # in training; docs/experiments.md).
    feat_local_mix: float = 0.0
    # Where FeatNet's last 3x3 convolution runs: "half" (official: on the fused 1/4-resolution maps upsampled
    # to 1/2) or "quarter" (on those maps before the upsampling). Its input holds nothing finer than 1/4, and at
    # half resolution it is over half of FeatNet's arithmetic (docs/experiments.md).
    feat_fuse_at: Literal["half", "quarter"] = "half"
    pose_trans_scale: float = 0.01
    pose_rot_scale: float = 0.01
    # "mirror" / "reverse" / "reverse_mirror": PoseNet's output is odd under mirroring (and reversing) the pair by
    # construction (defeat.nets.pose_net). The trained PoseNet's yaw was an even function of the image's sideways
    # shift: it saw that the image moved, not which way (docs/experiments.md, "PoseNet cannot tell which way");
    # "none": the paper's.
    pose_symmetry: Literal["none", "mirror", "reverse", "reverse_mirror"] = "none"
    # PoseNet reads the pair averaged over d x d blocks, so that a shift reaches its first layers d times smaller.
    # Tried because its response to a sideways shift stops growing at a few pixels, short of the towns' turns; it
    # moved where the response stops, not how far it goes (docs/experiments.md, "PoseNet's turns stop at a few
    # pixels"); 1: the paper's full-resolution input.
    pose_downsample: Literal[1, 2, 4] = 1
    # r > 0: PoseNet compares the two frames' own features over r cells of 4 pixels sideways (a cost volume, as
    # FlowNetC's) instead of stacking them: the stacked PoseNet's turn is a step, not a measure of the shift
    # (docs/experiments.md, "PoseNet's turns stop at a few pixels"); 0: the paper's.
    pose_correlation: Literal[0, 2, 4, 6, 8] = 0
    use_features: bool = True
    pretrained: Optional[str] = None
    min_depth: float = 0.1
    max_depth: float = 100.0


@dataclass(frozen=True)
class LossConfig:
    alpha: float = 0.85
    smooth_weight: float = 0.001
    margin: float = 0.5
    # Positives closer than this in descriptor space are left alone (0: the paper's d^2 / 2 on every positive).
    positive_margin: float = 0.0
    n_negatives: int = 10
    max_positives: int = 15000
    mining: Literal["global", "local", "global+local"] = "global+local"
    photo_weight: float = 1.0
    feat_warp_weight: float = 1.0
    contrastive_weight: float = 1.0
    automask: bool = True
    min_reprojection: bool = True
    num_scales: int = 4
    feat_warp_warmup: int = 0           # steps before the feature-warp loss trains depth and pose
    feat_warp_trains_features: bool = True  # False: L_F's gradient reaches DispNet and PoseNet, not FeatNet
    feat_warp_trains_depth: bool = True     # False: L_F's gradient reaches PoseNet (and FeatNet), not DispNet
    # What L_F compares: the descriptor (the paper), or FeatNet's full-resolution local branch alone, unit-normalised
    # (needs model.feat_local). Why: at the model's own depth the context path's layout code is lowest at a shorter
    # translation than the true one, and pulls the pose that way; the local branch does not (docs/experiments.md).
    feat_warp_input: Literal["descriptor", "local"] = "descriptor"
    # Video positives also get the *same pixel* of the support frame as a negative where the implied flow
    # is at least local_radius[0] px: the one place a code of pixel position puts the match (not the paper's).
    same_pixel_negative: bool = False
    # Per positive (video and known-warp), this many more negatives in another frame of the batch within the
    # local radius of the anchor's own pixel: a code of position or of a road scene's usual layout matches
    # there (defeat.losses.contrastive.other_image_negatives); self-supervised, 0: off (the paper's objective).
    other_image_negatives: int = 0
    # Their margin (None: ``margin``). Why one of their own: the trained descriptors fill only a cap of the sphere,
    # and pairs of another image at the anchor's place lie about one margin apart, so the layout code that makes
    # them a little alike is not pushed on where they lie just beyond it (docs/experiments.md).
    other_image_margin: Optional[float] = None
    # Weight of the layout penalty (defeat.losses.layout): the target frames of a batch are different places,
    # and their descriptors at the same pixel should not agree; self-supervised, 0: off (the paper's objective).
    layout_weight: float = 0.0
    # Known-warp positives (defeat.losses.known_warp): contrastive loss between each target frame
    # and a randomly warped, night-styled copy of it; self-supervised, 0: off (the paper's objective).
    known_warp_weight: float = 0.0
    known_warp_night_prob: float = 0.75
    # Scales the night-styled view's blur and sensor noise (sigma and std; 1: defeat.data.night_style's ranges,
    # whose shot noise is several times the rendered night's): the positives' pull on noise-amplified fine detail
    # shrinks the full-resolution branch in favour of the smooth context path.
    known_warp_degrade: float = 1.0
    # What the warped view shows outside the frame: zeros, or the frame mirrored (no black margin to code
    # position against; defeat.losses.known_warp.warp_image).
    known_warp_fill: Literal["zeros", "reflection"] = "zeros"
    known_warp_max_shift: float = 0.25
    # Night-styled views also darken with the inverse square of DispNet's (detached) depth: headlights light
    # what is near (defeat.data.night_style); self-supervised.
    known_warp_depth_falloff: bool = False
    # Chance that a 16-px cell of a night-styled view swaps bright and dark (defeat.data.night_style): light
    # that comes from the scene by night inverts local contrast, which no global tone curve does; self-supervised.
    known_warp_polarity: float = 0.0
    # Chance that a night-styled view is crossed by hard-edged shadows (defeat.data.night_style): edges of the
    # light, not of the place, that day and night do not share; self-supervised.
    known_warp_shadows: float = 0.0
    # Chance that a night-styled view relights each colour cluster (material) of the frame on its own, some small
    # ones as light sources (defeat.data.night_style): by night the brightness order of materials changes and
    # windows light up; self-supervised (clusters of the frame's own colours).
    known_warp_materials: float = 0.0
    # Weight of the pose cycle term (defeat.losses.pose_cycle): PoseNet(b, a) should invert PoseNet(a, b). Fed only
    # the temporal order, PoseNet learned the motion from the look of the scene: a reversed or a mirrored pair got
    # the same rotation, of the wrong sign (docs/experiments.md, "PoseNet reads the scene"); self-supervised,
    # 0: off (the paper's objective).
    pose_cycle_weight: float = 0.0
    # Weight of an unmasked photometric term for PoseNet alone: min-reprojection error over every pixel (no automask),
    # warped through a detached depth. On a badly posed pair every pixel is worse warped than not, so the automask
    # drops them all and the gradient that would correct the pose with them; the training loss is flat from a turn's
    # wrong rotation to half way to the right one (docs/experiments.md, "the automask hides a wrong turn");
    # self-supervised, 0: off (the paper's objective).
    pose_unmasked_weight: float = 0.0
    # False: the automasked photometric loss trains DispNet only (a detached pose), and PoseNet learns from the other
    # terms (pose_unmasked, pose_cycle, L_F). The automask's pose gradient on a wrong turn points away from the right
    # rotation (docs/experiments.md, "the automask hides a wrong turn"); True: the paper's objective.
    photo_trains_pose: bool = True
    # Direct alignment (defeat.losses.pose_align): Gauss-Newton on the photometric error through the detached depth,
    # from PoseNet's pose, coarse to fine. PoseNet answered any turn with about the same few degrees, and DispNet
    # trained on such poses stayed far from what it reached on true ones. pose_align: the photometric loss and the
    # contrastive positives warp with the aligned pose (detached) instead of PoseNet's; pose_align_weight: weight of
    # PoseNet's pull towards it (mean smooth-L1 flow difference, px). Self-supervised; False / 0: off (the paper's).
    pose_align: bool = False
    pose_align_weight: float = 0.0
    pose_align_levels: tuple[int, ...] = (4, 2)
    pose_align_iters: int = 4
    # The aligned translation keeps the length of PoseNet's (five degrees of freedom), and the photometric loss warps
    # with that length differentiable in PoseNet's: the depth's scale stays tied to PoseNet's, which learns slowly.
    # Free (False), the translation takes the length the depth implies and the depth drifts to flat (docs/experiments.md).
    pose_align_keep_norm: bool = True
    # Two-view geometry as the pose the photometric loss and the contrastive positives warp with (defeat.pose_teacher):
    # the rotation and the translation's direction from the essential matrix of the two frames' SIFT matches, the
    # length PoseNet's (differentiable, so the depth's scale stays the networks' own); PoseNet's pose where a pair
    # has too few inliers. PoseNet under-turns on every turn and its direction is off, and DispNet trained
    # on such poses stays far from what it reaches on right ones (docs/experiments.md, "A teacher for PoseNet").
    # pose_teacher_weight: PoseNet's pull towards it (mean smooth-L1 flow difference, px), so that PoseNet itself
    # learns the turns. Self-supervised: the frames and intrinsics only; "none": off (the paper's objective).
    pose_teacher: Literal["none", "essential"] = "none"
    pose_teacher_weight: float = 0.0
    compile: bool = False               # torch.compile Psi and the contrastive hinge (a C++ compiler; else eager)


@dataclass(frozen=True)
class OptimConfig:
    batch_size: int = 4
    lr: float = 1.0e-4
    lr_decay_steps: int = 0             # 0: constant learning rate
    lr_decay: float = 0.1
    weight_decay: float = 0.0
    max_steps: int = 1000
    log_every: int = 1
    ckpt_every: int = 100
    keep_checkpoints: int = 3
    amp: bool = False                   # CUDA only: bfloat16/float16 autocast
    grad_clip: float = 0.0              # 0: off
    # > 0: also keep an exponential moving average of the weights (defeat.ema), saved in every checkpoint
    # and what defeat.export writes by default; 0: none.
    ema_decay: float = 0.0
    # Steps over which the learning rate ramps up from zero when a resumed run's Adam moments start afresh
    # (a state packed with --moments none): bias-corrected, Adam's first steps move every weight by about
    # the full learning rate, whatever its gradient's noise (0: no ramp; a fresh run never ramps).
    restart_warmup: int = 0
    max_bad_steps: int = 20             # consecutive non-finite losses before the run stops
    init_from: Optional[str] = None     # checkpoint whose network weights start the run (fine-tuning)
    # full: the paper's losses (+ cross_domain if weighted) | cross_domain: FeatNet alone on the
    # cross-domain term, DispNet and PoseNet untouched
    objective: Literal["full", "cross_domain"] = "full"


@dataclass(frozen=True)
class CrossDomainConfig:
    """Cross-domain consistency (the paper's proposed future work, section 5): eq. 7-8 between aligned
    frames of two runs of one place, from their ground-truth depth and poses (defeat.losses.cross_domain)."""

    weight: float = 0.0                 # 0: off, the paper's objective
    runs: list[tuple[str, str]] = field(default_factory=list)  # [[run_a, run_b], ...] registry names with poses and depth
    batch_size: int = 2
    max_positives: int = 3000
    margin: float = 0.5
    max_dist: float = 3.0               # pair frames whose camera centres are this close ...
    max_angle_deg: float = 15.0         # ... and whose optical axes are this close
    depth_tol: float = 0.05             # relative depth agreement that marks a correspondence visible
    max_depth: float = 60.0
    within_gap: int = 0                 # > 0: also pair frames this far apart within each run (same condition)


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: OptimConfig = field(default_factory=OptimConfig)
    cross_domain: CrossDomainConfig = field(default_factory=CrossDomainConfig)


# The schema's defaults as plain data (derived, not a second source).
DEFAULTS: dict = defaults(TrainConfig)


def validate(cfg: dict) -> dict:
    """Fill defaults and check keys and types. Returns a new dict."""
    out = merge(TrainConfig, DEFAULTS, cfg)
    h, w = out["data"]["size"]
    if h % 32 or w % 32:
        raise ConfigError(f"config key 'data.size' must be divisible by 32, got {out['data']['size']}")
    d = out["data"]
    if d["split"] is not None and (d["sequences"] or d["warmup_steps"]):
        raise ConfigError("config key 'data.split' trains on the split's frames: set data.sequences: [] "
                          "(and no data.warmup_steps)")
    if d["split"] is not None and d["camera_light"]:
        raise ConfigError("config key 'data.camera_light' estimates each night run's light from its own frames; "
                          "a data.split is read per batch: train on data.sequences instead")
    if d["split"] is None and not d["sequences"] and out["train"]["objective"] != "cross_domain":
        raise ConfigError("config key 'data.sequences' is empty: name the sequences to train on, or a data.split")
    stray = [n for n in d["warmup_sequences"] if n not in d["sequences"]]
    if stray:
        raise ConfigError(f"config key 'data.warmup_sequences' names {stray}, which are not in data.sequences")
    if d["warmup_steps"] < 0 or (d["warmup_steps"] > 0 and not d["warmup_sequences"]):
        raise ConfigError("config key 'data.warmup_steps' must be >= 0, and > 0 needs data.warmup_sequences")
    for key in ("known_warp_polarity", "known_warp_shadows", "known_warp_materials"):
        if not 0.0 <= out["loss"][key] <= 1.0:
            raise ConfigError(f"config key 'loss.{key}' is a chance in [0, 1], got {out['loss'][key]}")
    if out["loss"]["pose_teacher"] != "none" and d["split"] is not None:
        raise ConfigError("config key 'loss.pose_teacher' matches each sequence's frames once, before training; "
                          "a data.split is read per batch: train on data.sequences instead")
    if out["loss"]["pose_teacher_weight"] > 0 and out["loss"]["pose_teacher"] == "none":
        raise ConfigError("config key 'loss.pose_teacher_weight' > 0 pulls PoseNet towards the teacher's poses: "
                          "it needs loss.pose_teacher=essential")
    for key in ("pose_cycle_weight", "pose_unmasked_weight", "pose_teacher_weight"):
        if out["loss"][key] < 0:
            raise ConfigError(f"config key 'loss.{key}' must be >= 0, got {out['loss'][key]}")
    if out["loss"]["layout_weight"] < 0:
        raise ConfigError(f"config key 'loss.layout_weight' must be >= 0, got {out['loss']['layout_weight']}")
    if out["loss"]["other_image_margin"] is not None and not out["loss"]["other_image_margin"] > 0:
        raise ConfigError(f"config key 'loss.other_image_margin' must be > 0 (or null: loss.margin), "
                          f"got {out['loss']['other_image_margin']}")
    if out["loss"]["feat_warp_input"] == "local" and not (out["model"]["use_features"] and out["model"]["feat_local"]):
        raise ConfigError("config key 'loss.feat_warp_input: local' warps FeatNet's local branch: it needs "
                          "model.use_features=true and model.feat_local=true")
    xd = out["cross_domain"]
    if xd["weight"] < 0 or (xd["weight"] > 0 and not xd["runs"]):
        raise ConfigError("config key 'cross_domain.weight' must be >= 0, and > 0 needs cross_domain.runs")
    if out["train"]["objective"] == "cross_domain" and xd["weight"] <= 0:
        raise ConfigError("train.objective=cross_domain trains only the cross-domain term: set cross_domain.weight > 0")
    if xd["weight"] > 0 and not out["model"]["use_features"]:
        raise ConfigError("cross_domain.weight > 0 trains FeatNet: it needs model.use_features=true")
    return out


def load_config(path: str | Path | None, overrides: Iterable[str] = ()) -> dict:
    """Read a YAML config (or the defaults when ``path`` is None), apply overrides, validate."""
    try:
        return validate(load(TrainConfig, path, overrides))
    except ConfigError as exc:
        where = f"{path}: " if path is not None and str(path) not in str(exc) else ""
        raise ConfigError(f"{where}{exc}") from None


def diff_sections(a: dict, b: dict, section: str) -> list[str]:
    """Dotted keys under ``section`` whose values differ between two resolved configs."""
    out = []
    for k in sorted(set(a[section]) | set(b[section])):
        if a[section].get(k) != b[section].get(k):
            out.append(f"{section}.{k}: {a[section].get(k)!r} != {b[section].get(k)!r}")
    return out

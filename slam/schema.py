"""The SLAM run's options, one typed section per stage: the only place their defaults live.

``python -m slam.run`` resolves :class:`SlamConfig` through :func:`slam.config.load_config` (YAML presets in
``configs/slam/`` and ``--set key=value`` override it); the stages take their section as these dataclasses,
and tests build them from the same defaults. ``python -m slam.config`` prints the resolved YAML.
This module imports nothing heavy, so a config is checked before torch, gtsam or pycolmap load.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional, get_args

# The front ends slam.frontend.build.build_source can build.
FrontendKind = Literal["defeat", "orb", "sift", "xfeat"]
EssentialSolver = Literal["colmap", "magsac"]
FRONTEND_KINDS: tuple[str, ...] = get_args(FrontendKind)
Sigmas = tuple[float, float, float, float, float, float]   # rotation (rad) x3, translation (m) x3


@dataclass(frozen=True)
class KeypointConfig:
    """Where the defeat front end samples descriptors from its dense map (slam.frontend.keypoints.detect)."""

    method: Literal["corners", "saliency", "grid"] = "corners"  # corners: Shi-Tomasi on a CLAHE image
    n: int = 1000
    nms_radius: int = 3
    border: int = 8
    quality: float = 0.001
    clahe: bool = True            # contrast-normalise first (night)
    min_keypoints: int = 150      # fewer corners -> fill in with a grid
    grid_step: int = 12
    cells: tuple[int, int] = (4, 8)


@dataclass(frozen=True)
class ClassicalConfig:
    """ORB / SIFT baselines (slam.frontend.classical.ClassicalSource)."""

    n_features: int = 2000
    clahe: bool = False           # plain OpenCV baselines: no contrast normalisation
    cells: tuple[int, int] = (4, 8)
    fast_threshold: int = 12


@dataclass(frozen=True)
class FrontendConfig:
    kind: FrontendKind = "defeat"  # --frontend overrides
    chunk: int = 8                 # frames per batched network call
    prefetch: int = 1              # chunks decoded and run through the networks ahead of tracking (0: serial)
    posenet_prior: Literal["on_failure", "always"] = "on_failure"  # on_failure: PoseNet only when the
    #                                constant-velocity prior fails
    device: Literal["auto", "cpu", "cuda"] = "auto"
    size: Optional[tuple[int, int]] = None  # working (h, w); None: the network input size, or for classical
    max_width: int = 1280          #   front ends without a network the image size capped at this width
    # (h, w) DispNet/FeatNet run at (multiples of 32; PoseNet keeps its trained size); None: the size they
    # were trained at. The shipped models are 96x320; their finer maps at 192x640 track far better on the
    # synthetic loop, at several times the cost (docs/experiments.md). Place recognition runs FeatNet at the
    # trained size (FrameFeatures.place_desc): only there do day and night descriptors agree.
    net_size: Optional[tuple[int, int]] = (192, 640)
    # Where DispNet runs: "net" (at net_size, like FeatNet) or "trained" (at the checkpoint's trained size, its
    # depth upsampled to the working size): a depth network can lose its scale cues above its trained size.
    depth_size: Literal["net", "trained"] = "net"
    learned_depth: bool = False    # classical front ends: use the checkpoint's depth (only where it was trained)
    # defeat: FeatNet's head runs only at the keypoints (defeat.nets.feat_points; the same descriptors up to
    # rounding, no FrameFeatures.dense); false, or keypoints.method "saliency": the dense map.
    point_descriptors: bool = True
    keypoints: KeypointConfig = field(default_factory=KeypointConfig)
    classical: ClassicalConfig = field(default_factory=ClassicalConfig)


@dataclass(frozen=True)
class TrackerConfig:
    """Frame-to-keyframe tracking (slam.tracking)."""

    ratio: float = 0.9             # Lowe ratio
    mutual: bool = True
    guided: bool = True            # restrict candidates around the prior-predicted position
    radius: float = 40.0           # px at working resolution
    pnp_max_error: float = 2.0     # px
    essential_max_error: float = 1.0  # px
    min_inliers: int = 25
    min_keypoints: int = 30
    prefer_essential_ratio: float = 1.5
    max_depth: float = 80.0
    lost_after: int = 3            # failed frames before a new segment starts
    extra_edges: int = 1           # covisibility edges from each new keyframe to earlier ones
    init_min_parallax_px: float = 15.0  # monocular initialisation
    init_min_points: int = 60
    init_max_frames: int = 30
    min_triangulation_deg: float = 0.5   # monocular: new keyframe depths from matches with this parallax ...
    weak_triangulation_deg: float = 0.5  # ... or, where that leaves fewer than min_depth_points, down to this
    min_depth_points: int = 150
    densify_min_deg: float = 2.0   # monocular: tracked frames triangulate the keyframe's depth-less matches
    # Essential-matrix RANSAC samples at most (pycolmap's default, 100000, is too slow per frame).
    ransac_max_trials: int = 20000
    # "colmap": pycolmap's LO-RANSAC; "magsac": OpenCV's MAGSAC++ (slam.geometry_est.pose_essential)
    essential_solver: EssentialSolver = "colmap"
    max_rotation_change_deg: float = 10.0  # a pose this far in rotation from the prior's is rejected


@dataclass(frozen=True)
class KeyframeCriteria:
    """A new keyframe is made when any one threshold is crossed (slam.tracking.keyframes.need_keyframe).

    Attributes:
        max_parallax_px: median image motion of the inlier matches since the keyframe.
        min_inlier_ratio: inliers over the keyframe's usable keypoints (the overlap left).
        min_inliers: fewer inliers than this -> renew while tracking still works.
        max_distance_ratio: translation since the keyframe over the median scene depth.
        max_frames: at most this many frames between keyframes.
    """

    max_parallax_px: float = 80.0
    min_inlier_ratio: float = 0.1
    min_inliers: int = 35
    max_distance_ratio: float = 0.25
    max_frames: int = 20


@dataclass(frozen=True)
class LocalBAConfig:
    """Sliding-window bundle adjustment at each new keyframe (slam.optim.local_ba, gtsam)."""

    enabled: bool = True
    window: int = 8                # keyframes adjusted together, newest included ...
    fixed: int = 4                 # ... of which the oldest this many are held (gauge and scale)
    iterations: int = 10
    sigma_px: float = 1.0
    huber_px: float = 2.0          # robust kernel threshold
    max_error_px: float = 4.0      # an observation off by more after the adjustment leaves its track
    max_depth: float = 80.0


@dataclass(frozen=True)
class TrackLinkingConfig:
    """Before global_ba: match keyframes min_gap..max_gap apart and join their tracks (slam.optim.track_linking).
    On in kitti_sift.yaml and kitti.yaml (ORB, stricter)."""

    enabled: bool = False
    min_gap: int = 2               # keyframe pairs this many apart ...
    max_gap: int = 12              # ... up to this many are matched
    radius: float = 15.0           # px around the position the poses and depth predict
    ratio: float = 0.9             # Lowe ratio
    max_epipolar_px: float = 1.5   # Sampson distance under the current poses
    max_reproj_px: float = 4.0     # distance to the predicted position
    min_overlap: int = 30          # pairs where fewer keypoints are predicted in view are skipped


@dataclass(frozen=True)
class GlobalBAConfig:
    """Final adjustment of all live keyframes and tracks with the pose graph's closures (slam.optim.global_ba)."""

    enabled: bool = True
    iterations: int = 15
    held: int = 2                  # live keyframes held at their pose-graph poses (>= 2: monocular scale) ...
    held_at: float = 0.0           # ... from this far into the run (fraction of the keyframes; 0: the first)
    min_shared: int = 20           # keyframe pairs observing this many common tracks drop their pose-graph edge
    max_keyframes: int = 400       # longer runs keep the pose-graph result (cost grows with the track count)
    refine_focal: bool = False     # also estimate the focal length (self-calibration); keyframes get the new K
    focal_passes: int = 1          # with refine_focal: whole runs, each from the last one's focal

    def applies(self, n_keyframes: int) -> bool:
        """Whether a run of ``n_keyframes`` live keyframes gets the adjustment (more than the held ones,
        at most ``max_keyframes``)."""
        return self.enabled and self.held < n_keyframes <= self.max_keyframes


@dataclass(frozen=True)
class RotationFactorConfig:
    """Final adjustment: relative rotations of consecutive keyframes from the essential matrix of all
    their matches (slam.optim.rotation_factors); on in kitti_sift.yaml, with global_ba.held_at 0.4."""

    enabled: bool = False
    from_pass: int = 2             # with global_ba.focal_passes: first pass (1-based) that gets the factors
    sigma_deg: float = 0.02        # rotation noise per axis
    ratio: float = 0.8             # Lowe ratio of the matches
    ransac_px: float = 0.5         # essential-matrix RANSAC threshold
    min_inliers: int = 30          # pairs with fewer are left without a factor


@dataclass(frozen=True)
class BackendConfig:
    """The pose graph (slam.backend.pose_graph) and the session merge (slam.backend.merge)."""

    robust: Literal["cauchy", "huber", "none"] = "cauchy"
    robust_param: float = 1.0
    prior_sigmas: Sigmas = (0.05, 0.05, 0.05, 0.5, 0.5, 0.5)           # PoseNet / motion-model links
    reference_prior_sigmas: Sigmas = (0.5, 0.5, 0.5, 5.0, 5.0, 5.0)    # soft anchor of the first keyframe (--reference)
    # Frames keep their place between their keyframe and the next when the final solve changes that
    # distance (on in kitti_sift.yaml).
    rescale_non_keyframes: bool = False
    loop_sigma_scale: float = 2.0  # closures: sigmas of a tracking edge with the same inliers, times this
    session_merge: bool = True     # --reference: solve the run alone, then bring it over by a Sim(3) fitted to its closures
    merge_min_spread: float = 0.1  # ... the scale is fitted only if the closures spread over this fraction of the run
    merge_robust_param: float = 3.0  # ... closures' kernel width there (a right 6-dof closure is ~2.4 sigma off)
    merge_live_sigma_scale: float = 4.0  # ... the live run's edges loosened this much (night edges are overconfident)
    # The final solve in Sim(3) where loop closures measured a change of unit (slam.backend.sim3_graph): a
    # closure then corrects the scale the run drifted instead of bending the loop at it (docs/experiments.md,
    # "Sim(3) loop closures"). Runs without a reference; a run without such a closure is solved in SE(3).
    sim3_loops: bool = True
    sim3_odometry_scale_sigma: float = 0.02  # ... log-scale change a tracking edge allows
    sim3_loop_scale_sigma: float = 0.05      # ... log-scale error of a closure's measured scale
    # ... and a prior edge (across a tracking loss): looser than tracking, but at 1.0 a segment's unit floated
    sim3_prior_scale_sigma: float = 0.1


@dataclass(frozen=True)
class PlaceConfig:
    """Loop and cross-session closures: retrieval and verification (slam.backend.place)."""

    enabled: bool = True
    exclude_recent: int = 15       # keyframes this close in id are neighbours, not a loop
    top_k: int = 5                 # candidates verified per query
    min_score: float = 0.5
    # Rank retrieved keyframes with each session's mean descriptor taken out (slam.backend.place.PlaceDatabase)
    centre_sessions: bool = False
    min_inliers: int = 25          # PnP inliers of a closure ...
    min_inlier_ratio: float = 0.3  # ... and inliers over matches (random matches reach a few %)
    ratio: float = 1.0             # mutual nearest neighbours only: day/night descriptors rarely pass Lowe's test
    guided: int = 4                # --reference: also verify the reference keyframes up to this many past the last match ...
    guided_window: int = 10        # ... while that match is at most this many live keyframes old (0 / 0: retrieval only)
    # Closures to the reference session (--reference; relocalisation too), retrieved by appearance: their own
    # gates, because between conditions the false matches of other places are fewer than within one
    # (docs/experiments.md, "Gates for closures between sessions"). The defaults are the loop's.
    cross_min_inliers: int = 25
    cross_min_inlier_ratio: float = 0.3
    guided_min_inliers: int = 60   # those need this many inliers and this ratio: set just above what night/day
    guided_min_inlier_ratio: float = 0.18  # pairs of different places reached (docs/experiments.md)
    max_error_px: float = 6.0      # PnP inlier threshold at working size: 3 px of the 96x320 place-descriptor map


@dataclass(frozen=True)
class MappingConfig:
    """Keyframe fusion into the Open3D map (slam.io.mapping.fuse_keyframes)."""

    voxel: float = 0.1
    trunc: Optional[float] = None  # None: 4 voxels
    max_depth: float = 30.0


@dataclass(frozen=True)
class ValidityConfig:
    """When a run's result is not a trajectory (slam.run metrics.json "valid")."""

    # Fewer frames tracked by geometry than this (the rest predicted by PoseNet or the motion model, or
    # lost): "valid": false and exit status 3, outputs still written. Garbage input (all-black frames)
    # tracks none; a weak model on a hard run may track well under half and still be worth scoring.
    min_tracked_fraction: float = 0.25


@dataclass(frozen=True)
class SlamConfig:
    seed: int = 0                  # RANSAC seeds and cv2.setRNGSeed
    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    keyframe: KeyframeCriteria = field(default_factory=KeyframeCriteria)
    local_ba: LocalBAConfig = field(default_factory=LocalBAConfig)
    track_linking: TrackLinkingConfig = field(default_factory=TrackLinkingConfig)
    global_ba: GlobalBAConfig = field(default_factory=GlobalBAConfig)
    rotation_factors: RotationFactorConfig = field(default_factory=RotationFactorConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    place: PlaceConfig = field(default_factory=PlaceConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    validity: ValidityConfig = field(default_factory=ValidityConfig)

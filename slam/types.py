"""Plain data passed between the SLAM front end, back end, place recognition and mapping.

Everything is at the *working resolution* (h, w) the front end runs at; poses are
float64 4x4 ``T_a_b`` (docs/architecture.md).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np


@dataclass
class FrameFeatures:
    """What a front end extracts from one frame.

    Attributes:
        keypoints: (M, 2) float32 sub-pixel positions (u, v) at working resolution.
        descriptors: (M, D) float32 unit-norm (kind "float") or (M, B) uint8 packed bits (kind "binary").
        kind: "float" or "binary".
        depth: (h, w) float32 learned depth in metres (network scale), or None.
        dense: (n, h, w) float32 dense descriptor map, or None.
        global_desc: (G,) float32 unit-norm place descriptor, or None.
        kp_depth: (M,) float32 depth of each keypoint (sampled from ``depth`` or triangulated), NaN
            where unknown; None when nothing is known yet (monocular before initialisation).
        place_desc: (M, D) descriptors of the same keypoints for place recognition, when they differ
            from the tracking ones (FeatNet run at its trained size while tracking uses a larger
            input: the cross-condition training holds at the trained size only); None: ``descriptors``.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    kind: str = "float"
    depth: Optional[np.ndarray] = None
    dense: Optional[np.ndarray] = None
    global_desc: Optional[np.ndarray] = None
    kp_depth: Optional[np.ndarray] = None
    place_desc: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        if self.kind not in ("float", "binary"):
            raise ValueError(f"FrameFeatures.kind must be 'float' or 'binary', got {self.kind!r}")
        self.keypoints = np.asarray(self.keypoints, dtype=np.float32).reshape(-1, 2)
        if self.descriptors.shape[0] != self.keypoints.shape[0]:
            raise ValueError(f"{self.keypoints.shape[0]} keypoints but {self.descriptors.shape[0]} descriptors")
        if self.place_desc is not None and self.place_desc.shape[0] != self.keypoints.shape[0]:
            raise ValueError(f"{self.keypoints.shape[0]} keypoints but {self.place_desc.shape[0]} place descriptors")

    @property
    def place_descriptors(self) -> np.ndarray:
        """(M, D) the descriptors place recognition matches: ``place_desc`` if set, else ``descriptors``."""
        return self.descriptors if self.place_desc is None else self.place_desc

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


@dataclass
class Keyframe:
    """A frame kept by the tracker; the unit the pose graph, place database and map work on.

    Attributes:
        kf_id: unique id within its session (0, 1, ...).
        frame_index: index of the frame in its sequence.
        session: name of the run it belongs to ("" for the live one).
        T_world_cam: (4, 4) float64 pose.
        feats: its :class:`FrameFeatures`.
        image: (h, w, 3) uint8 RGB at working resolution (for mapping).
        K: (3, 3) float64 intrinsics at working resolution.
        timestamp: seconds.
        segment: tracking segment it belongs to (a new one starts after each tracking loss).
        landmarks: (M,) int64 track id of each keypoint for the local bundle adjustment (-1: none),
            or None before the tracker assigns them (slam.optim.local_ba).
    """

    kf_id: int
    frame_index: int
    session: str
    T_world_cam: np.ndarray
    feats: FrameFeatures
    image: np.ndarray
    K: np.ndarray
    timestamp: float = 0.0
    segment: int = 0
    landmarks: Optional[np.ndarray] = None


@dataclass
class TrackResult:
    """The tracker's verdict on one frame.

    Attributes:
        frame_index: index in the sequence.
        T_world_cam: (4, 4) float64 pose estimate at the time of tracking.
        ref_kf: id of the keyframe it was tracked against.
        T_ref_cam: (4, 4) pose relative to that keyframe (kept so the back end can move it along).
        method: "pnp", "essential", "prior" (geometry failed; pose from the prior), "init"
            (monocular initialisation pending) or "skipped" (frame unreadable).
        n_matches, n_inliers: correspondence counts of the chosen model.
        is_keyframe: whether the frame became a keyframe.
        lost: True when geometry failed (the pose came from the prior or motion model).
        reason: why a keyframe was made / why tracking failed.
    """

    frame_index: int
    T_world_cam: np.ndarray
    ref_kf: int
    T_ref_cam: np.ndarray
    method: str
    n_matches: int = 0
    n_inliers: int = 0
    is_keyframe: bool = False
    lost: bool = False
    reason: str = ""
    extra: dict = field(default_factory=dict)


@dataclass
class PoseEstimate:
    """A frame's pose against a keyframe from matched keypoints (slam.tracking.estimate).

    Attributes:
        T: (4, 4) ``T_cur_ref``.
        matches: (M, 2) int64 keypoint pairs (index in the keyframe, index in the frame).
        inliers: (M,) bool, the chosen model's inliers among ``matches``.
        n_inliers: their count (an initialisation's stand-in estimate has no matches but a count).
        method: "pnp" or "essential".
        rmse: reprojection RMSE of the inliers with depth (px).
        depth: median keyframe depth of the inliers (1.0 without depth).
        parallax: median image motion of the inliers (px).
    """

    T: np.ndarray
    matches: np.ndarray
    inliers: np.ndarray
    n_inliers: int
    method: str
    rmse: float
    depth: float
    parallax: float


@dataclass
class Edge:
    """A relative-pose measurement for the pose graph, ``T_i_j`` mapping keyframe j into keyframe i.

    ``kind`` "odometry" (two-view geometry, with the inlier count, reprojection RMSE and median depth
    its noise model is built from) or "prior" (PoseNet or the motion model, across a tracking loss).
    """

    kind: str
    i: int
    j: int
    T_i_j: np.ndarray
    n_inliers: int = 0
    rmse_px: float = float("nan")
    depth_median: float = float("nan")

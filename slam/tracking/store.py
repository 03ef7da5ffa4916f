"""The one owner of a session's keyframes and of their landmark ids.

The tracker adds keyframes and joins their landmark tracks here (track linking's long-range joins come back
as data, :meth:`KeyframeStore.relink`); the back end takes the new ones
(:meth:`KeyframeStore.take_new`) and sends optimised poses back (:meth:`KeyframeStore.set_poses`); bundle
adjustments come back as data (:meth:`KeyframeStore.apply`), the session merge's unit as a factor
(:meth:`KeyframeStore.rescale_depth`).
"""
from __future__ import annotations

from typing import Iterator, Union

import numpy as np

from ..geometry_est import inv_pose, nearest_rotation
from ..optim.adjustment import Adjustment, apply_to
from ..optim.local_ba import associate
from ..optim.track_linking import TrackLinks
from ..types import FrameFeatures, Keyframe


class KeyframeStore:
    """Keyframes of one session by id (ids increase by one from ``first_id``), with camera ``K`` (3, 3)."""

    def __init__(self, K: np.ndarray, session: str = "", first_id: int = 0) -> None:
        self.K = np.asarray(K, np.float64)
        self.session = session
        self.keyframes: dict[int, Keyframe] = {}
        self.next_id = int(first_id)
        self.next_landmark = 0
        self.rigid_window: list[int] = []   # ids of the last bundle-adjusted window (moved as one block)
        self._new: list[Keyframe] = []

    def __len__(self) -> int:
        return len(self.keyframes)

    def __iter__(self) -> Iterator[Keyframe]:
        return iter(self.keyframes.values())

    def add(self, index: int, image: np.ndarray, feats: FrameFeatures, T_world: np.ndarray, timestamp: float,
            segment: int) -> Keyframe:
        """A new keyframe of frame ``index`` at pose ``T_world`` (its rotation made exact)."""
        T_world = np.array(T_world, np.float64)
        T_world[:3, :3] = nearest_rotation(T_world[:3, :3])
        kf = Keyframe(kf_id=self.next_id, frame_index=index, session=self.session, T_world_cam=T_world,
                      feats=feats, image=image, K=self.K.copy(), timestamp=float(timestamp), segment=segment)
        self.next_id += 1
        self.keyframes[kf.kf_id] = kf
        self._new.append(kf)
        return kf

    def take_new(self) -> list[Keyframe]:
        """The keyframes added since the last call."""
        out, self._new = self._new, []
        return out

    def segment(self, segment: int, before: int | None = None) -> list[Keyframe]:
        """Keyframes of ``segment`` by id (only those with an id below ``before`` when given)."""
        kfs = (k for k in self.keyframes.values() if k.segment == segment and (before is None or k.kf_id < before))
        return sorted(kfs, key=lambda k: k.kf_id)

    def join(self, a: Keyframe, b: Keyframe, pairs: np.ndarray) -> None:
        """Join the landmark tracks of the matched keypoints ``pairs`` (K, 2) (slam.optim.local_ba.associate)."""
        self.next_landmark = associate(a, b, pairs, self.next_landmark)

    def set_poses(self, poses: dict[int, np.ndarray], keep_window_rigid: bool = True) -> None:
        """Adopt optimised keyframe poses.

        While tracking (``keep_window_rigid``), the keyframes of the last bundle-adjusted window move as one
        rigid block with the oldest of them: their relative poses (which agree with their keypoint depths) are
        the adjustment's, the pose graph only says where the block is. The final solve sets every pose as given.
        """
        win = [k for k in self.rigid_window if k in self.keyframes and k in poses] if keep_window_rigid else []
        if win:
            anchor = self.keyframes[win[0]]
            C = np.asarray(poses[win[0]], np.float64) @ inv_pose(anchor.T_world_cam)
        for kf_id, T in poses.items():
            if kf_id in self.keyframes and kf_id not in win:
                self.keyframes[kf_id].T_world_cam = np.asarray(T, np.float64)
        for kf_id in win:  # repeated products drift off SO(3): project back
            T = C @ self.keyframes[kf_id].T_world_cam
            T[:3, :3] = nearest_rotation(T[:3, :3])
            self.keyframes[kf_id].T_world_cam = T

    def relink(self, links: TrackLinks) -> None:
        """Adopt joined landmark tracks (slam.optim.track_linking.link_tracks); later tracks get fresh ids."""
        for kf_id, lm in links.landmarks.items():
            self.keyframes[kf_id].landmarks = lm
        self.next_landmark = max(self.next_landmark, links.next_id)

    def apply(self, adj: Adjustment) -> None:
        """Adopt a bundle adjustment (slam.optim.adjustment): poses, keypoint depths, track outliers, intrinsics."""
        apply_to(adj, self.keyframes)

    def rescale_depth(self, s: Union[float, dict[int, float]]) -> None:
        """Keypoint depths and depth maps in another unit: ``s`` times (the session merge's live -> reference),
        or per keyframe id (a Sim(3) solve's units; keyframes not named keep theirs)."""
        per = s if isinstance(s, dict) else {k: float(s) for k in self.keyframes}
        for k, f in per.items():
            kf = self.keyframes.get(k)
            if kf is None or f == 1.0:
                continue
            if kf.feats.kp_depth is not None:
                kf.feats.kp_depth = (np.asarray(kf.feats.kp_depth, np.float32) * f).astype(np.float32)
            if kf.feats.depth is not None:
                kf.feats.depth = (np.asarray(kf.feats.depth, np.float32) * f).astype(np.float32)

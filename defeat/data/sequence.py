"""The one in-memory view of a recorded or rendered image sequence.

Every reader (synthetic world, KITTI odometry, KITTI raw, RobotCar) returns a
:class:`Sequence`; training and SLAM consume nothing else. Conventions follow
docs/architecture.md: poses are float64 ``T_world_cam`` of the camera whose images these
are, in the OpenCV camera frame; ``K`` is in pixels of the full-resolution image.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from .errors import DatasetError
from .image_io import read_image


@dataclass
class Sequence:
    """A monocular image sequence with calibration and optional ground truth.

    Attributes:
        name: registry name or folder name.
        root: folder the frames were read from.
        image_paths: one file per frame, in time order.
        K: (3, 3) float64 intrinsics of the full-resolution images.
        size: (H, W) of the full-resolution images.
        timestamps: (N,) float64 seconds.
        poses: (N, 4, 4) float64 ground-truth ``T_world_cam``, or None.
        depth_loader: frame index -> (H, W) float32 metres (0 = no measurement), or None.
        condition: "day", "night" or "unknown".
        meta: free-form facts about the source (for reports).
    """

    name: str
    root: Path
    image_paths: list[Path]
    K: np.ndarray
    size: tuple[int, int]
    timestamps: np.ndarray
    poses: Optional[np.ndarray] = None
    depth_loader: Optional[Callable[[int], np.ndarray]] = None
    condition: str = "unknown"
    image_loader: Callable[[Path], np.ndarray] = read_image
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.image_paths)
        if n == 0:
            raise DatasetError(self.root, "sequence has no frames",
                               "check the folder holds the image files the reader expects")
        # contiguous: readers often pass a view of a 3x4 projection matrix, which OpenCV misreads
        self.K = np.ascontiguousarray(self.K, dtype=np.float64)
        if self.K.shape != (3, 3) or not np.isfinite(self.K).all() or self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise DatasetError(self.root, f"invalid intrinsics K={self.K.tolist()}",
                               "the calibration must give positive focal lengths")
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64)
        if self.timestamps.shape != (n,):
            raise DatasetError(self.root, f"{self.timestamps.shape[0]} timestamps for {n} images",
                               "timestamps and image files must correspond one to one")
        if self.poses is not None:
            self.poses = np.asarray(self.poses, dtype=np.float64)
            if self.poses.shape != (n, 4, 4):
                raise DatasetError(self.root, f"{self.poses.shape[0]} ground-truth poses for {n} images",
                                   "poses and image files must correspond one to one")

    def __len__(self) -> int:
        return len(self.image_paths)

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` as (H, W, 3) float32 RGB in [0, 1]."""
        return self.image_loader(self.image_paths[i])

    def depth(self, i: int) -> Optional[np.ndarray]:
        """Ground-truth depth of frame ``i`` as (H, W) float32 metres, 0 where unknown; None if absent."""
        return None if self.depth_loader is None else self.depth_loader(i)

    @property
    def has_poses(self) -> bool:
        return self.poses is not None

    def subset(self, indices: "list[int] | np.ndarray") -> "Sequence":
        """A new sequence holding only ``indices`` (e.g. every 5th frame)."""
        idx = [int(i) for i in indices]
        base_loader = self.depth_loader
        return Sequence(
            name=self.name, root=self.root, image_paths=[self.image_paths[i] for i in idx],
            K=self.K.copy(), size=self.size, timestamps=self.timestamps[idx],
            poses=None if self.poses is None else self.poses[idx],
            depth_loader=None if base_loader is None else (lambda j: base_loader(idx[j])),
            condition=self.condition, image_loader=self.image_loader, meta=dict(self.meta),
        )


def scale_intrinsics(K: np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> np.ndarray:
    """Rescale ``K`` (3, 3) from images of size ``from_hw`` to images of size ``to_hw``.

    Uses the pixel-edge convention (a pixel centre at ``u`` maps to
    ``(u + 0.5) * s - 0.5``), the one ``cv2.resize`` and ``grid_sample`` with
    ``align_corners=False`` follow. This is the only place intrinsics are resized.
    """
    sy = to_hw[0] / from_hw[0]
    sx = to_hw[1] / from_hw[1]
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 1] *= sy
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out

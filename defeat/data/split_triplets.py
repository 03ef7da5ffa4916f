"""Training triplets from a monodepth2 split list over KITTI raw (the Eigen-Zhou setting).

A split line ``DATE/DATE_drive_XXXX_sync FRAME SIDE`` names a target frame: image ``FRAME`` (the file
number, ``0000000123.png``) of camera 2 (``l``) or 3 (``r``); its support frames are ``FRAME -+ gap`` of the
same camera, as monodepth2 reads them. Eigen-Zhou lists about 40 000 targets, far more than fit in memory
at network size, so frames are decoded when a batch asks for them (:class:`TripletSet` caches whole
sequences instead).
"""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Sequence as Seq

import torch

from .errors import DatasetError
from .kitti_raw import SplitEntry, read_kitti_raw
from .sequence import Sequence, scale_intrinsics
from .triplets import maybe_flip, resize_image

HOW = "give --data-root the KITTI raw root (DATE/DATE_drive_XXXX_sync/image_02/data/...), as monodepth2's --data_path"


def kitti_raw_root(data_root: str | Path) -> Path:
    """The KITTI raw root under ``data_root``: itself, or its ``kitti_raw`` folder (this project's layout)."""
    root = Path(data_root)
    return root / "kitti_raw" if (root / "kitti_raw").is_dir() else root


class SplitTriplets:
    """The (t-k, t, t+k) triplets whose targets a split lists, read on demand.

    Args:
        entries: the split's lines (:func:`defeat.data.kitti_raw.read_split`).
        root: the KITTI raw root.
        size: (h, w) network input size.
        frame_gap: k.

    Targets whose support frames are not in the drive are left out (``skipped`` counts them); a split
    that leaves no triplet, or names a drive that is not there, is an error naming the path.
    """

    def __init__(self, entries: Seq[SplitEntry], root: str | Path, size: tuple[int, int], frame_gap: int = 1) -> None:
        self.size = (int(size[0]), int(size[1]))
        self.gap = int(frame_gap)
        self.sequences: list[Sequence] = []
        self.K: list[torch.Tensor] = []
        self.index: list[tuple[int, int]] = []   # (sequence, position of the target frame in it)
        self._frames: list[tuple[int, int, int]] = []  # positions of (t-k, t, t+k) in their sequence
        self.skipped = 0
        by_drive: dict[tuple[str, int], list[SplitEntry]] = defaultdict(list)
        for e in entries:
            by_drive[(e.folder, e.camera)].append(e)
        for (folder, camera), group in sorted(by_drive.items()):
            frames = [e.frame for e in group]
            seq = read_kitti_raw(root, group[0].date, group[0].drive, camera)
            pos = {int(f): i for i, f in enumerate(seq.meta["frame_ids"])}
            s = len(self.sequences)
            for f in frames:
                if all(f + d in pos for d in (-self.gap, 0, self.gap)):
                    self.index.append((s, pos[f]))
                    self._frames.append((pos[f - self.gap], pos[f], pos[f + self.gap]))
                else:
                    self.skipped += 1
            self.sequences.append(seq)
            self.K.append(torch.from_numpy(scale_intrinsics(seq.K, seq.size, self.size)).float())
        if not self.index:
            raise DatasetError(Path(root), f"none of the split's {len(entries)} targets has frames -+{self.gap} "
                               "in its drive", HOW)

    def __len__(self) -> int:
        return len(self.index)

    def _frame(self, s: int, pos: int) -> torch.Tensor:
        return torch.from_numpy(resize_image(self.sequences[s].image(pos), self.size)).permute(2, 0, 1)

    def batch(self, ids: Seq[int], flip: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Stack triplets ``ids`` as :meth:`TripletSet.batch` does ("images" (B, 3, 3, h, w), "K" (B, 3, 3))."""
        imgs, Ks = [], []
        for b, i in enumerate(ids):
            s = self.index[i][0]
            trip = torch.stack([self._frame(s, p) for p in self._frames[i]])
            trip, K = maybe_flip(trip, self.K[s], flip is not None and bool(flip[b]))
            imgs.append(trip)
            Ks.append(K)
        return {"images": torch.stack(imgs), "K": torch.stack(Ks)}

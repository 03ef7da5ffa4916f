"""Aligned frame pairs of two runs of the same place (day / night), for the cross-domain loss.

Both runs need ground-truth poses in one world frame and depth for every frame: the synthetic
world's day and night renders of one town have both. Each frame of run a is paired with the frame
of run b nearest to it (camera centres at most ``max_dist`` apart, viewing directions at most
``max_angle_deg``); frames without such a partner are left out. With ``within_gap`` > 0, frames
``gap`` apart within each run are paired too (same condition, so the features stay discriminative
within one condition while they learn to agree across two). Frames are decoded and resized once and
kept in memory, as :class:`~defeat.data.triplets.TripletSet` does.
"""
from __future__ import annotations

from typing import Sequence as Seq

import cv2
import numpy as np
import torch

from .errors import DatasetError
from .sequence import Sequence, scale_intrinsics
from .triplets import resize_image


def nearest_partners(poses_a: np.ndarray, poses_b: np.ndarray, max_dist: float, max_angle_deg: float
                     ) -> list[tuple[int, int]]:
    """``(i, j)`` for each camera i of (N, 4, 4) ``poses_a`` with its nearest admissible camera j of ``poses_b``.

    Admissible: optical axes at most ``max_angle_deg`` apart; nearest by centre distance, which must
    be at most ``max_dist``.
    """
    centre_d = np.linalg.norm(poses_a[:, None, :3, 3] - poses_b[None, :, :3, 3], axis=-1)   # (Na, Nb)
    cos = np.einsum("ik,jk->ij", poses_a[:, :3, 2], poses_b[:, :3, 2])                      # optical axes
    d = np.where(cos >= np.cos(np.radians(max_angle_deg)), centre_d, np.inf)
    j = d.argmin(axis=1)
    keep = d[np.arange(len(d)), j] <= max_dist
    return [(int(i), int(j[i])) for i in np.flatnonzero(keep)]


def _frames(seq: Sequence, idx: list[int], size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    imgs = np.stack([resize_image(seq.image(i), size) for i in idx])
    # nearest: averaging depth across an occlusion boundary would invent surfaces
    deps = np.stack([cv2.resize(seq.depth(i), (size[1], size[0]), interpolation=cv2.INTER_NEAREST) for i in idx])
    return torch.from_numpy(imgs).permute(0, 3, 1, 2).contiguous(), torch.from_numpy(deps)[:, None].float()


class AlignedPairs:
    """Frame pairs of runs a and b with depth and relative pose, cached at network resolution.

    Args:
        runs: ``[(run_a, run_b), ...]``: sequences with poses and depth; pairs never mix two tuples.
        size: (h, w) network input size.
        max_dist: largest camera-centre distance of a pair (the poses' units).
        max_angle_deg: largest angle between the pair's optical axes.
        within_gap: also pair frames ``(i, i + within_gap)`` of each run (0: cross-run pairs only).
    """

    def __init__(self, runs: Seq[tuple[Sequence, Sequence]], size: tuple[int, int], max_dist: float = 3.0,
                 max_angle_deg: float = 15.0, within_gap: int = 0) -> None:
        self.size = (int(size[0]), int(size[1]))
        self.items: list[dict[str, torch.Tensor]] = []
        for a, b in runs:
            for seq in (a, b):
                if seq.poses is None or seq.depth_loader is None:
                    raise DatasetError(seq.root, f"sequence {seq.name} has no {'poses' if seq.poses is None else 'depth'}",
                                       "cross-domain pairs need ground-truth poses and depth for both runs "
                                       "(the synthetic world's day and night renders of one town)")
            if tuple(a.size) != tuple(b.size) or not np.allclose(a.K, b.K):
                raise DatasetError(b.root, f"runs {a.name} and {b.name} have different cameras",
                                   "pair runs recorded with the same camera and image size")
            pairs = nearest_partners(a.poses, b.poses, max_dist, max_angle_deg)
            if not pairs:
                raise DatasetError(b.root, f"no frame of {b.name} lies within {max_dist} and {max_angle_deg} deg "
                                           f"of a frame of {a.name}", "pair two runs of the same route")
            self._add(a, b, pairs)
            if within_gap > 0:
                for seq in (a, b):
                    self._add(seq, seq, [(i, i + within_gap) for i in range(len(seq) - within_gap)])

    def _add(self, a: Sequence, b: Sequence, pairs: list[tuple[int, int]]) -> None:
        ia, ib = [p[0] for p in pairs], [p[1] for p in pairs]
        img_a, dep_a = _frames(a, ia, self.size)
        img_b, dep_b = _frames(b, ib, self.size)
        T = np.stack([np.linalg.inv(b.poses[j]) @ a.poses[i] for i, j in pairs])
        K = torch.from_numpy(scale_intrinsics(a.K, a.size, self.size)).float()
        for n in range(len(pairs)):
            self.items.append({"image_a": img_a[n], "image_b": img_b[n], "depth_a": dep_a[n], "depth_b": dep_b[n],
                               "T_b_a": torch.from_numpy(T[n]).float(), "K": K})

    def __len__(self) -> int:
        return len(self.items)

    def batch(self, ids: Seq[int], swap: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Stack pairs ``ids``; ``swap[b]`` true exchanges a and b (night -> day as well as day -> night).

        Returns:
            "image_a", "image_b" (B, 3, h, w); "depth_a", "depth_b" (B, 1, h, w); "T_b_a" (B, 4, 4); "K" (B, 3, 3).
        """
        out: dict[str, list[torch.Tensor]] = {k: [] for k in ("image_a", "image_b", "depth_a", "depth_b", "T_b_a", "K")}
        for n, i in enumerate(ids):
            it = self.items[i]
            if swap is not None and bool(swap[n]):
                it = {"image_a": it["image_b"], "image_b": it["image_a"], "depth_a": it["depth_b"],
                      "depth_b": it["depth_a"], "T_b_a": torch.linalg.inv(it["T_b_a"]), "K": it["K"]}
            for k in out:
                out[k].append(it[k])
        return {k: torch.stack(v) for k, v in out.items()}

"""Every frame's pose from its keyframe's: after the back end moves the keyframes, each frame keeps its pose
relative to the keyframe it was tracked against (optionally with its segment's change of scale)."""
from __future__ import annotations

from typing import Optional

import numpy as np


def segment_scales(kf_poses_before: dict[int, np.ndarray], kf_poses_after: dict[int, np.ndarray],
                   segment_of: Optional[dict[int, int]] = None) -> dict[int, float]:
    """Per keyframe id, the factor by which optimisation changed its distance to the next keyframe (by id).

    A keyframe without a next one in its tracking segment (``segment_of``: id -> segment; the last one,
    or the last before a tracking loss, whose jump to the next segment says nothing about its frames'
    scale) takes its predecessor's factor. Keyframes that did not move apart before (under 1e-9), and
    a segment's only keyframe, take the median factor of the others, 1 if there are none."""
    ids = sorted(k for k in kf_poses_after if k in kf_poses_before)
    seg = (lambda k: segment_of.get(k, 0)) if segment_of else (lambda k: 0)  # noqa: E731
    dist = lambda poses, a, b: float(np.linalg.norm(poses[b][:3, 3] - poses[a][:3, 3]))  # noqa: E731
    ratios = {a: dist(kf_poses_after, a, b) / dist(kf_poses_before, a, b) for a, b in zip(ids[:-1], ids[1:])
              if seg(a) == seg(b) and dist(kf_poses_before, a, b) > 1e-9}
    fallback = float(np.median(list(ratios.values()))) if ratios else 1.0
    out = {}
    for n, k in enumerate(ids):
        prev = ids[n - 1] if n else None
        if k in ratios:
            out[k] = ratios[k]
        elif prev in ratios and seg(prev) == seg(k) and (n + 1 == len(ids) or seg(ids[n + 1]) != seg(k)):
            out[k] = ratios[prev]  # the end of a segment
        else:
            out[k] = fallback
    return out


def interpolate_non_keyframes(kf_poses_before: dict[int, np.ndarray], kf_poses_after: dict[int, np.ndarray],
                              frame_to_kf: list[tuple[int, np.ndarray]],
                              scales: Optional[dict[int, float]] = None) -> list[np.ndarray]:
    """Move every frame with its keyframe after optimisation: rigidly, or with its offset scaled by ``scales``.

    Args:
        kf_poses_before: keyframe ``T_world_kf`` before optimisation (used only to check the ids agree).
        kf_poses_after: keyframe ``T_world_kf`` after optimisation.
        frame_to_kf: per frame, ``(kf_id, T_kf_frame)`` (the frame's pose relative to its keyframe).
        scales: per keyframe id, a factor for the translation of ``T_kf_frame`` (:func:`segment_scales`:
            a frame keeps its place between its keyframe and the next when the optimisation changes
            their distance), or None for none.

    Returns:
        per frame, ``T_world_frame = T_world_kf(after) @ T_kf_frame`` (its translation scaled) as (4, 4) float64.
    """
    out = []
    for f, (kf_id, T_kf_frame) in enumerate(frame_to_kf):
        if kf_id not in kf_poses_after:
            raise ValueError(f"interpolate_non_keyframes: frame {f} refers to keyframe {kf_id}, "
                             f"which has no optimised pose")
        if kf_poses_before and kf_id not in kf_poses_before:
            raise ValueError(f"interpolate_non_keyframes: frame {f} refers to keyframe {kf_id}, "
                             f"which had no pose before optimisation")
        T = np.array(T_kf_frame, np.float64)
        if scales is not None:
            T[:3, 3] *= scales[kf_id]
        out.append(np.asarray(kf_poses_after[kf_id], np.float64) @ T)
    return out

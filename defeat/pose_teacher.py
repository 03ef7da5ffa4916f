"""Two-view geometry as PoseNet's teacher (``loss.pose_teacher: essential``).

PoseNet regresses a turn as a fixed step, whatever the turn, and its translation's direction is off; with those
poses DispNet's depth stays far from what the same network reaches when the photometric loss warps with the right
rotation and direction (docs/experiments.md, "A teacher for PoseNet"). The rotation and the direction of the
translation of two frames of a video are what the essential matrix of their matched keypoints gives, and for the
small motions between neighbouring frames it gives them far more precisely than PoseNet. That needs the images
and the intrinsics only: it is self-supervised, like the losses, and reads nothing of the renderer. The length of
the translation, which the essential matrix does not fix, stays PoseNet's, so the depth's scale is the networks'
own.

The teacher is computed once per training sequence (SIFT keypoints on the contrast-equalised frames at their
stored resolution, ratio-tested nearest neighbours, MAGSAC++ with a fixed seed) and cached on disk, keyed by
the frames it read and its options.

    python -m defeat.pose_teacher --sequence NAME|PATH [--data-root D] [--gap K]

prints how many pairs got a pose and, where the sequence has ground truth (read only to score), how far the
teacher's rotation and direction are from it.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from common.cli import guarded, positive_int

from .checkpoint import save_atomic
from .data.sequence import Sequence

TEACHER_VERSION = 2


@dataclass(frozen=True)
class TeacherConfig:
    """How the essential-matrix teacher matches two frames."""

    max_keypoints: int = 3000
    ratio: float = 0.8          # Lowe's ratio test
    threshold_px: float = 1.0   # MAGSAC++ threshold at the frames' stored resolution
    min_inliers: int = 30       # fewer: the pair has no teacher pose (PoseNet's is used)
    clahe_clip: float = 2.0     # contrast equalisation before detection: night frames are dark
    seed: int = 0


def detectors(cfg: TeacherConfig) -> tuple[cv2.SIFT, cv2.CLAHE]:
    """The SIFT detector and the contrast equaliser that :func:`_keypoints` takes."""
    return cv2.SIFT_create(nfeatures=cfg.max_keypoints), cv2.createCLAHE(clipLimit=cfg.clahe_clip, tileGridSize=(8, 8))


def _keypoints(img: np.ndarray, sift: cv2.SIFT, clahe: cv2.CLAHE) -> tuple[np.ndarray, np.ndarray | None]:
    """(H, W, 3) float RGB in [0, 1] -> keypoint positions (N, 2) float64 and SIFT descriptors (N, 128) or None."""
    grey = cv2.cvtColor(np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    kp, desc = sift.detectAndCompute(clahe.apply(grey), None)
    return np.array([k.pt for k in kp], np.float64).reshape(-1, 2), desc


def pair_pose(feat0: tuple[np.ndarray, np.ndarray | None], feat1: tuple[np.ndarray, np.ndarray | None],
              K: np.ndarray, cfg: TeacherConfig) -> tuple[np.ndarray, int]:
    """``T_1_0`` (4, 4) float64 with a unit translation from the keypoints of two frames, and its inlier count.

    Returns a matrix of NaN and 0 inliers where the pair has fewer than ``cfg.min_inliers`` inliers.
    """
    none = np.full((4, 4), np.nan), 0
    (p0, d0), (p1, d1) = feat0, feat1
    if d0 is None or d1 is None or len(p0) < 2 or len(p1) < 2:
        return none
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < cfg.ratio * m[1].distance]
    if len(good) < max(cfg.min_inliers, 5):
        return none
    a = p0[[m.queryIdx for m in good]]
    b = p1[[m.trainIdx for m in good]]
    params = cv2.UsacParams()
    params.randomGeneratorState = cfg.seed
    params.threshold, params.confidence, params.maxIterations = cfg.threshold_px, 0.9999, 10000
    params.score, params.loMethod, params.final_polisher = cv2.SCORE_METHOD_MAGSAC, cv2.LOCAL_OPTIM_SIGMA, cv2.MAGSAC
    # contiguous: OpenCV misreads a strided view (a sequence's K is often one of its 3x4 projection matrix)
    K = np.ascontiguousarray(K, dtype=np.float64)
    no_dist = np.zeros(5)
    try:
        E, mask = cv2.findEssentialMat(a, b, K, K, no_dist, no_dist, params)
    except cv2.error:  # a degenerate configuration gives no model
        return none
    if E is None or E.shape != (3, 3) or mask is None:
        return none
    # cheirality over all distances: the default 50 baselines drops most points of a slow, distant motion
    n, R, t, _, _ = cv2.recoverPose(E, a, b, K, distanceThresh=1e6, mask=mask.copy())
    if n < cfg.min_inliers:
        return none
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t[:, 0] / np.linalg.norm(t)
    return T, int(n)


def sequence_teacher(seq: Sequence, gap: int, cfg: TeacherConfig = TeacherConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Teacher poses of every frame pair ``(t, t + gap)`` of a sequence.

    Returns:
        T (N - gap, 4, 4) float64: ``T_{t+gap}_t`` with a unit translation (NaN where the pair has none),
        inliers (N - gap,) int64.
    """
    sift, clahe = detectors(cfg)
    feats = [_keypoints(seq.image(i), sift, clahe) for i in range(len(seq))]
    out = [pair_pose(feats[t], feats[t + gap], seq.K, cfg) for t in range(len(seq) - gap)]
    T = np.stack([o[0] for o in out]) if out else np.zeros((0, 4, 4))
    return T, np.array([o[1] for o in out], np.int64)


def _key(seq: Sequence, gap: int, cfg: TeacherConfig) -> str:
    """A digest of what the teacher of ``seq`` depends on: its frames, intrinsics, the gap and the options."""
    h = hashlib.sha1(json.dumps({"v": TEACHER_VERSION, "gap": gap, "cfg": asdict(cfg), "name": seq.name,
                                 "K": np.asarray(seq.K, np.float64).round(6).tolist()}, sort_keys=True).encode())
    for p in seq.image_paths:
        st = Path(p).stat()
        h.update(f"{Path(p).name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def cached_teacher(seq: Sequence, gap: int, cache_dir: Path, cfg: TeacherConfig = TeacherConfig()
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`sequence_teacher` as float32 tensors, read from ``cache_dir`` when computed before (atomic write)."""
    path = Path(cache_dir) / f"{seq.name}_{_key(seq, gap, cfg)}.pt"
    if path.is_file():
        d = torch.load(path, weights_only=True)
        if d["T"].shape == (len(seq) - gap, 4, 4):
            return d["T"], d["inliers"]
    T, inliers = sequence_teacher(seq, gap, cfg)
    d = {"T": torch.from_numpy(T).float(), "inliers": torch.from_numpy(inliers)}
    path.parent.mkdir(parents=True, exist_ok=True)
    save_atomic(d, path)
    return d["T"], d["inliers"]


def teacher_errors(T: np.ndarray, poses: np.ndarray, gap: int) -> tuple[np.ndarray, np.ndarray]:
    """Rotation error (degrees) and cosine of the translation directions of the teacher's poses ``T`` (M, 4, 4)
    against ground-truth ``T_world_cam`` poses (N, 4, 4), over the pairs that have a teacher pose."""
    ok = np.isfinite(T).all(axis=(1, 2))
    idx = np.flatnonzero(ok)
    truth = np.linalg.inv(poses[idx + gap]) @ poses[idx]
    R = np.einsum("nji,njk->nik", truth[:, :3, :3], T[idx, :3, :3])
    rot = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    t_true = truth[:, :3, 3] / np.linalg.norm(truth[:, :3, 3], axis=1, keepdims=True).clip(min=1e-12)
    return rot, np.einsum("ni,ni->n", t_true, T[idx, :3, 3])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m defeat.pose_teacher", description=__doc__.split("\n")[0])
    p.add_argument("--sequence", required=True, help="registry name or folder")
    p.add_argument("--data-root", default=None)
    p.add_argument("--gap", type=positive_int, default=1, help="frame gap of the pairs (data.frame_gap)")
    args = p.parse_args(argv)

    def run() -> int:
        from .data.registry import open_sequence

        seq = open_sequence(args.sequence, data_root=args.data_root)
        T, inliers = sequence_teacher(seq, args.gap)
        ok = np.isfinite(T).all(axis=(1, 2))
        print(f"{seq.name}: {int(ok.sum())} of {len(T)} pairs with a teacher pose, median "
              f"{int(np.median(inliers[ok])) if ok.any() else 0} inliers")
        if seq.poses is not None and ok.any():
            rot, cos = teacher_errors(T, seq.poses, args.gap)
            print(f"against the ground truth: rotation error median {np.median(rot):.3f} deg, 90th percentile "
                  f"{np.percentile(rot, 90):.3f} deg; direction cosine median {np.median(cos):.4f}, "
                  f"10th percentile {np.percentile(cos, 10):.4f}")
        return 0

    return guarded(run)


if __name__ == "__main__":
    sys.exit(main())

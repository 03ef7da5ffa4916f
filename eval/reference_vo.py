"""The yardstick of the SLAM issue: a plain frame-to-frame essential-matrix VO on a KITTI odometry
sequence, its step lengths taken from the ground truth.

Each frame is matched to the previous one (OpenCV SIFT or ORB, Lowe ratio), the relative pose comes
from the 5-point essential matrix in RANSAC (``cv2.findEssentialMat`` + ``cv2.recoverPose``), and
the unit translation is scaled to the ground-truth step length. The SLAM system has to beat this
without any ground-truth scale. It is written here, apart from ``slam``, so that the comparison does
not share code with what it judges.

    python -m eval.reference_vo --sequence-dir ../shared/data/kitti_odometry/sequences/07 \\
        --poses ../shared/data/kitti_odometry/poses/07.txt --features sift --frames 160

``--focal-scale`` multiplies the calibration's focal length: the check behind ``global_ba.refine_focal``.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import EvalInputError
from .trajectory.decompose import decompose, with_reference_step_lengths
from .trajectory.io import read_kitti


@dataclass
class ReferenceVOConfig:
    features: str = "sift"      # "sift" | "orb"
    n_features: int = 3000
    ratio: float = 0.8          # Lowe ratio
    ransac_px: float = 1.0      # essential-matrix inlier threshold; 1 px reproduces the numbers (docs/experiments.md)
    confidence: float = 0.999
    focal_scale: float = 1.0


def read_p0(calib: Path) -> np.ndarray:
    """(3, 3) intrinsics of the left grey camera from a KITTI odometry ``calib.txt`` (its ``P0:`` row)."""
    if not calib.is_file():
        raise EvalInputError(calib, "calibration file not found",
                             "a KITTI odometry sequence folder holds calib.txt next to image_0/")
    for line in calib.read_text().splitlines():
        if line.startswith("P0:"):
            vals = line.split()[1:]
            if len(vals) != 12:
                raise EvalInputError(calib, f"P0 has {len(vals)} numbers, expected 12 (a 3x4 projection matrix)")
            return np.asarray(vals, np.float64).reshape(3, 4)[:, :3]
    raise EvalInputError(calib, "no 'P0:' row", "KITTI odometry calib.txt lists P0..P3 as 'P0: 12 numbers'")


def _detector(cfg: ReferenceVOConfig):
    if cfg.features == "sift":
        return cv2.SIFT_create(cfg.n_features), cv2.NORM_L2
    if cfg.features == "orb":
        return cv2.ORB_create(cfg.n_features), cv2.NORM_HAMMING
    raise ValueError(f"features must be 'sift' or 'orb', got {cfg.features!r}")


def relative_pose(kp_a: np.ndarray, kp_b: np.ndarray, K: np.ndarray, cfg: ReferenceVOConfig) -> np.ndarray | None:
    """(4, 4) ``T_a_b`` with a unit translation from matched pixels (M, 2) of frames a and b, or None."""
    if len(kp_a) < 8:
        return None
    E, mask = cv2.findEssentialMat(kp_a, kp_b, K, cv2.RANSAC, cfg.confidence, cfg.ransac_px)
    if E is None or E.shape != (3, 3):
        return None
    _, R, t, _ = cv2.recoverPose(E, kp_a, kp_b, K, mask=mask)
    T_b_a = np.eye(4)
    T_b_a[:3, :3], T_b_a[:3, 3] = R, t.ravel()
    return np.linalg.inv(T_b_a)


def run(images: list[np.ndarray], K: np.ndarray, cfg: ReferenceVOConfig) -> np.ndarray:
    """(N, 4, 4) ``T_world_cam`` with unit steps (the first frame is the world); a step whose
    geometry fails repeats the previous one."""
    det, norm = _detector(cfg)
    feats = [det.detectAndCompute(im, None) for im in images]
    bf = cv2.BFMatcher(norm)
    poses, step = [np.eye(4)], np.eye(4)
    for (ka, da), (kb, db) in zip(feats[:-1], feats[1:]):
        T = None
        if da is not None and db is not None and len(da) >= 2 and len(db) >= 2:
            pairs = [p for p in bf.knnMatch(da, db, k=2) if len(p) == 2 and p[0].distance < cfg.ratio * p[1].distance]
            a = np.float64([ka[p[0].queryIdx].pt for p in pairs]).reshape(-1, 2)
            b = np.float64([kb[p[0].trainIdx].pt for p in pairs]).reshape(-1, 2)
            T = relative_pose(a, b, K, cfg)
        step = step if T is None else T
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def load_sequence(seq_dir: Path, frames: int | None) -> tuple[list[np.ndarray], np.ndarray]:
    """Grey images ``image_0/*.png`` (the first ``frames``) and the intrinsics of a KITTI odometry folder."""
    paths = sorted((seq_dir / "image_0").glob("*.png"))
    if not paths:
        raise EvalInputError(seq_dir / "image_0", "no PNG images",
                             "point --sequence-dir at a KITTI odometry sequence (image_0/000000.png ...)")
    paths = paths[:frames] if frames else paths
    images = []
    for p in paths:
        im = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if im is None:
            raise EvalInputError(p, "unreadable image (corrupt or not a PNG)")
        images.append(im)
    return images, read_p0(seq_dir / "calib.txt")


def evaluate_reference(seq_dir: Path, poses_file: Path, cfg: ReferenceVOConfig, frames: int | None = None) -> dict:
    """Run the reference VO and score it with the ground-truth step lengths (ATE after Sim(3))."""
    images, K = load_sequence(Path(seq_dir), frames)
    K[:2, :2] *= cfg.focal_scale
    gt, _ = read_kitti(poses_file)
    if len(gt) < len(images):
        raise EvalInputError(poses_file, f"{len(gt)} poses for {len(images)} images")
    gt = gt[:len(images)]
    est = with_reference_step_lengths(gt, run(images, K, cfg))
    parts = decompose(gt, est)
    return {"ate_sim3_gt_step_lengths": parts["as_is"], "ate_sim3_reference_rotations": parts["reference_rotations"],
            "ate_sim3_reference_translations": parts["reference_translations"], "frames": len(images),
            "focal_px": float(K[0, 0]), "config": asdict(cfg), "trajectory": est}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.reference_vo", description=__doc__.split("\n\n")[0])
    p.add_argument("--sequence-dir", required=True, type=Path, help="KITTI odometry sequence folder (image_0/, calib.txt)")
    p.add_argument("--poses", required=True, type=Path, help="its ground-truth poses (KITTI format)")
    p.add_argument("--features", choices=("sift", "orb"), default="sift")
    p.add_argument("--frames", type=int, default=None, help="first this many frames (default: all)")
    p.add_argument("--ransac-px", type=float, default=ReferenceVOConfig.ransac_px, help="RANSAC inlier threshold, px")
    p.add_argument("--focal-scale", type=float, default=1.0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    cfg = ReferenceVOConfig(features=args.features, focal_scale=args.focal_scale, ransac_px=args.ransac_px)
    try:
        res = evaluate_reference(args.sequence_dir, args.poses, cfg, args.frames)
    except EvalInputError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    res.pop("trajectory")
    print(json.dumps(res, indent=2) if args.json else
          f"{args.features}: ATE (Sim3) with ground-truth step lengths {res['ate_sim3_gt_step_lengths']:.4f} m "
          f"over {res['frames']} frames (f = {res['focal_px']:.2f} px)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

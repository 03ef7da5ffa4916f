"""Same place or another? Geometrically consistent matches of real day/night RobotCar pairs.

    python -m slam.pair_check [--checkpoint C] --pairs-dir DIR [--frontend defeat|orb|sift|xfeat]
                              [--config YAML] [--set KEY=VALUE ...] [--threshold PX] [--out FILE.json]

DIR holds ``anchor_i.png`` (day), ``positive_i.png`` (night, the same place) and ``negative_i.png``
(another place) for i = 0, 1, ... (``../shared/data/day_night_pairs``: real Oxford RobotCar frames).
For each i the anchor is matched against the positive and against the negative the way a SLAM run
matches a night keyframe against a day one: frames resized to the run's working size
(``slam.pipeline.working_size``: ``frontend.size``, else the network input ``frontend.net_size``,
else the image), features from the front end's ``extract`` and ``describe_places``, mutual nearest
neighbours of the place descriptors with the Lowe ratio ``place.ratio`` (``slam.frontend.matching.match``).
Those matches then face a fundamental matrix (no depth or calibration needed): MAGSAC++
(``cv2.findFundamentalMat``: MAGSAC score, sigma-consensus local optimisation and polishing, as the
``cv2.USAC_MAGSAC`` flag does) with the inlier threshold ``--threshold`` px at the working size,
confidence 0.999, at most 10000 iterations and the random state ``seed`` of the config (0 gives the
flag's fixed state). Random matches also fit some F, so the count alone says little: the
same-place / other-place inlier ratio does (``inliers_same / max(inliers_other, 1)``).

Prints one line per pair; with --out also writes the counts and the options that made them as JSON.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from defeat import __version__
from defeat.data.errors import DatasetError
from defeat.data.sequence import Sequence

from .config import load_config
from .frontend.build import FRONTENDS, build_source, default_checkpoint, load_predictor
from .frontend.classical import FeatureSource
from .frontend.matching import match
from .pipeline import _load_chunk, _u8, working_size
from .types import FrameFeatures, Keyframe

ROLES = ("anchor", "positive", "negative")
MAGSAC_CONFIDENCE = 0.999
MAGSAC_MAX_ITERS = 10000


def pair_sequence(pairs_dir: Path) -> tuple[Sequence, list[int]]:
    """The pair images as one :class:`Sequence` (anchor_i, positive_i, negative_i, ... in order) and the i's.

    The pairs carry no calibration: K is a placeholder (focal = width) that nothing here uses.
    """
    pairs_dir = Path(pairs_dir)
    if not pairs_dir.is_dir():
        raise DatasetError(pairs_dir, "pairs folder not found",
                           "pass --pairs-dir a folder of anchor_i.png / positive_i.png / negative_i.png")
    tails = (p.stem.split("_", 1)[1] for p in pairs_dir.glob("anchor_*.png"))
    ids = sorted(int(t) for t in tails if t.isdigit())
    if not ids:
        raise DatasetError(pairs_dir, "no anchor_i.png images", "expected anchor_i, positive_i, negative_i PNGs")
    paths = [pairs_dir / f"{role}_{i}.png" for i in ids for role in ROLES]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise DatasetError(missing[0], "image of a pair missing",
                           "each anchor_i.png needs positive_i.png and negative_i.png")
    img = cv2.imread(str(paths[0]), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(paths[0], "image failed to decode")
    h, w = img.shape[:2]
    K = np.array([[w, 0.0, w / 2.0], [0.0, w, h / 2.0], [0.0, 0.0, 1.0]])
    return Sequence(name=pairs_dir.name, root=pairs_dir, image_paths=paths, K=K, size=(h, w),
                    timestamps=np.arange(len(paths), dtype=np.float64)), ids


def fundamental_inliers(pts_a: np.ndarray, pts_b: np.ndarray, threshold: float, seed: int = 0) -> int:
    """MAGSAC++ fundamental-matrix inliers of matched points ``pts_a``, ``pts_b`` (K, 2) (0 under 8 matches)."""
    if len(pts_a) < 8:
        return 0
    p = cv2.UsacParams()
    p.randomGeneratorState = int(seed)
    p.threshold, p.confidence, p.maxIterations = float(threshold), MAGSAC_CONFIDENCE, MAGSAC_MAX_ITERS
    p.score, p.loMethod, p.final_polisher = cv2.SCORE_METHOD_MAGSAC, cv2.LOCAL_OPTIM_SIGMA, cv2.MAGSAC
    try:
        _, mask = cv2.findFundamentalMat(np.float64(pts_a), np.float64(pts_b), p)
    except cv2.error:  # degenerate configurations (all matches on a line) give no model
        return 0
    return 0 if mask is None else int(mask.sum())


def extract(source: FeatureSource, images: list[np.ndarray]) -> list[FrameFeatures]:
    """Front-end features of working-size (h, w, 3) float images, with the place descriptors a
    keyframe gets (``describe_places`` works on keyframes, so each image becomes one)."""
    feats = source.extract(images)
    kfs = [Keyframe(k, k, "pairs", np.eye(4), f, _u8(img), np.eye(3))
           for k, (f, img) in enumerate(zip(feats, images))]
    source.describe_places(kfs)
    return [kf.feats for kf in kfs]


def consistent_matches(fa: FrameFeatures, fb: FrameFeatures, ratio: float, threshold: float, seed: int) -> dict:
    """``{"matches", "inliers"}`` of image a against image b: place-descriptor matches, then F inliers."""
    m = match(fa.place_descriptors, fb.place_descriptors, fa.kind, ratio=ratio)
    inl = fundamental_inliers(fa.keypoints[m[:, 0]], fb.keypoints[m[:, 1]], threshold, seed)
    return {"matches": int(len(m)), "inliers": inl}


def check_pairs(seq: Sequence, ids: list[int], source: FeatureSource, cfg: dict, hw: tuple[int, int],
                threshold: float) -> list[dict]:
    """Per pair i: keypoints of the three images, same-place and other-place counts and their ratio."""
    loaded = _load_chunk(seq, list(range(len(seq))), hw)
    bad = [warn for _, img, warn in loaded if img is None]
    if bad:
        raise DatasetError(seq.root, bad[0])
    feats = extract(source, [img for _, img, _ in loaded])
    ratio, seed = float(cfg["place"]["ratio"]), int(cfg["seed"])
    out = []
    for k, i in enumerate(ids):
        fa, fp, fn = feats[3 * k:3 * k + 3]
        same = consistent_matches(fa, fp, ratio, threshold, seed)
        other = consistent_matches(fa, fn, ratio, threshold, seed)
        out.append({"pair": i, "keypoints": {r: len(f) for r, f in zip(ROLES, (fa, fp, fn))},
                    "same_place": same, "other_place": other,
                    "inlier_ratio": same["inliers"] / max(other["inliers"], 1)})
    return out


def run(args: argparse.Namespace) -> dict:
    cfg = load_config(args.config, args.overrides)
    checkpoint = args.checkpoint or (str(default_checkpoint()) if default_checkpoint() else None)
    predictor = None
    if args.frontend == "defeat":
        if checkpoint is None:
            raise ValueError("the defeat front end needs --checkpoint (no defeat/assets/demo*.pt found)")
        predictor = load_predictor(checkpoint, cfg["frontend"]["device"], cfg["frontend"]["net_size"],
                                   cfg["frontend"]["depth_size"])
    source = build_source(args.frontend, cfg["frontend"], predictor)
    seq, ids = pair_sequence(Path(args.pairs_dir))
    hw = working_size(seq, cfg, predictor)
    pairs = check_pairs(seq, ids, source, cfg, hw, args.threshold)
    return {"frontend": args.frontend, "checkpoint": checkpoint if predictor is not None else None,
            "pairs_dir": str(Path(args.pairs_dir).resolve()), "working_size": list(hw),
            "image_size": list(seq.size), "pairs": pairs,
            "matching": {"ratio": float(cfg["place"]["ratio"]), "mutual": True, "descriptors": "place"},
            "magsac": {"threshold_px": args.threshold, "confidence": MAGSAC_CONFIDENCE,
                       "max_iters": MAGSAC_MAX_ITERS, "seed": int(cfg["seed"])},
            "keypoints": cfg["frontend"]["keypoints"] if args.frontend == "defeat" else cfg["frontend"]["classical"],
            "version": __version__}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m slam.pair_check", description=__doc__.split("\n")[0])
    p.add_argument("--pairs-dir", required=True, help="folder of anchor_i / positive_i / negative_i PNGs")
    p.add_argument("--checkpoint", default=None,
                   help="DeFeat checkpoint (default defeat/assets/demo_xdomain.pt, else demo.pt)")
    p.add_argument("--frontend", choices=list(FRONTENDS), default="defeat")
    p.add_argument("--config", default=None, help="YAML preset over the defaults of slam.schema (configs/slam/*.yaml; python -m slam.config prints the resolved config)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a SLAM config value, e.g. --set frontend.net_size=[512,512] (repeatable)")
    p.add_argument("--threshold", type=float, default=1.0, help="MAGSAC inlier threshold, px at the working size")
    p.add_argument("--out", default=None, help="JSON file to write")
    return p


def main(argv: Optional[list[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        rec = run(args)
    except (DatasetError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # CheckpointError / ConfigError: a message, not a traceback
        if type(e).__name__ in ("CheckpointError", "ConfigError"):
            print(f"error: {e}", file=sys.stderr)
            return 2
        raise
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(rec, indent=2))
    for p in rec["pairs"]:
        s, o = p["same_place"], p["other_place"]
        print(f"pair {p['pair']} [{rec['frontend']}, {rec['working_size'][0]}x{rec['working_size'][1]}]: "
              f"same place {s['inliers']} inliers of {s['matches']} matches, other place {o['inliers']} of "
              f"{o['matches']}, ratio {p['inlier_ratio']:.2f}")
    if args.out:
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

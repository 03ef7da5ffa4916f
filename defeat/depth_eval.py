"""The paper's depth tables in one command: predict with a checkpoint and score against LiDAR.

    python -m defeat.depth_eval --protocol kitti_eigen --checkpoint C --data-root D [--split FILE]
    python -m defeat.depth_eval --protocol robotcar_day|robotcar_night --checkpoint C --data-root D
                                [--sequence NAME] [--max-frames N]
                                [--out FILE.json] [--max-depth M] [--device auto]

- ``kitti_eigen`` (Table 1): the 697 frames of the Eigen test split (``splits/eigen/test_files.txt`` under the
  data root, or ``--split``) from KITTI raw; ground truth is each frame's velodyne scan projected into its
  camera (:func:`defeat.data.kitti_raw.velodyne_depth`, monodepth2's ``generate_depth_map``).
- ``robotcar_day`` / ``robotcar_night`` (Table 3): every frame of the registry run (``robotcar_day`` /
  ``robotcar_night`` or ``--sequence``) that has LiDAR depth (the reader accumulates the front LMS scans
  along the pose track, as the SDK's ``build_pointcloud``).

Depth is predicted at the checkpoint's trained size and scored at the ground truth's size with
``eval.depth``'s protocol settings (crop, range, median scaling; ``eval.depth.PROTOCOLS``); ``--max-depth``
overrides the cap (the RobotCar literature reports 40 m and 60 m). Prints the paper's columns and writes
FILE.json with the per-image figures, the settings, the checkpoint and the package version. A scorer of
predictions already on disk is ``python -m eval.depth --pred DIR --gt DIR --protocol P``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np
import torch

from common.cli import atomic_write_text, guarded, positive_float, positive_int
from eval.depth import METRICS, PROTOCOLS, aggregate_depth_metrics, compute_depth_metrics

from . import __version__
from .checkpoint import file_sha256
from .data.errors import DatasetError
from .data.image_io import read_image
from .data.kitti_raw import GET_DATA, drive_folder, read_raw_calibration, read_split, read_velodyne, velodyne_depth
from .data.registry import open_sequence, resolve_data_root
from .data.split_triplets import kitti_raw_root
from .predict import DeFeatPredictor

EIGEN_TEST = Path("splits") / "eigen" / "test_files.txt"
BATCH = 8
# One frame's inputs: (name, RGB image (H, W, 3) in [0, 1], a loader of its (H', W') ground-truth depth).
Frame = tuple[str, np.ndarray, Callable[[], np.ndarray]]


def eigen_frames(split: Path, root: Path) -> Iterator[Frame]:
    """The frames of a monodepth2 split list over KITTI raw under ``root``, with velodyne ground truth."""
    calib = {}
    for e in read_split(split):
        drive = drive_folder(root, e.date, e.drive)
        image = drive / f"image_{e.camera:02d}" / "data" / f"{e.frame:010d}.png"
        velo = drive / "velodyne_points" / "data" / f"{e.frame:010d}.bin"
        if not image.is_file():
            raise DatasetError(image, "frame of the split not found", GET_DATA)
        key = (e.date, e.camera)
        if key not in calib:
            calib[key] = read_raw_calibration(root / e.date, e.camera).P_velo_to_image
        rgb = read_image(image)
        yield (f"{e.folder.replace('/', '_')}_{e.frame:010d}_{e.side}", rgb,
               lambda velo=velo, P=calib[key], hw=rgb.shape[:2]: velodyne_depth(read_velodyne(velo), P, hw))


def sequence_frames(name: str, root: Path, max_frames: int | None) -> Iterator[Frame]:
    """The frames of a registry sequence with ground-truth depth (RobotCar: LiDAR along the pose track)."""
    seq = open_sequence(name, root)
    if seq.depth_loader is None:
        raise DatasetError(seq.root, f"sequence {name!r} has no ground-truth depth",
                           "RobotCar depth needs the run's lms_front/ scans and its gps/ins.csv or vo/vo.csv poses")
    idx = range(len(seq)) if max_frames is None else np.linspace(0, len(seq) - 1, min(max_frames, len(seq))).round()
    for i in sorted({int(i) for i in idx}):
        yield f"{seq.name}_{i:06d}", seq.image(i), lambda i=i: seq.depth(i)


def predict_depth(pred: DeFeatPredictor, images: list[np.ndarray]) -> list[np.ndarray]:
    """DispNet depth (h, w) of each (H, W, 3) image at the predictor's input size, one batched call."""
    h, w = pred.input_size
    x = torch.from_numpy(np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in images]))
    depth, _ = pred.depth_and_features(x.permute(0, 3, 1, 2).contiguous())
    return [d[0].numpy().astype(np.float64) for d in depth]


def score(pred: DeFeatPredictor, frames: Iterator[Frame], settings: dict) -> tuple[dict, list[dict]]:
    """Predict and score every frame (batches of BATCH); frames with no ground truth in range are skipped."""
    per, skipped, batch = [], [], []

    def flush() -> None:
        for (name, _, gt), d in zip(batch, predict_depth(pred, [b[1] for b in batch])):
            try:
                per.append({"frame": name, **compute_depth_metrics(d, gt(), **settings)})
            except ValueError as exc:   # no LiDAR return inside the crop and range
                skipped.append({"frame": name, "reason": str(exc)})
        batch.clear()

    for frame in frames:
        batch.append(frame)
        if len(batch) == BATCH:
            flush()
    if batch:
        flush()
    if not per:
        raise ValueError("no frame had ground-truth depth inside the protocol's crop and range")
    return aggregate_depth_metrics(per), per + skipped


def run(args: argparse.Namespace) -> dict:
    settings = dict(PROTOCOLS[args.protocol])
    if args.max_depth is not None:
        settings["max_depth"] = args.max_depth
    root = resolve_data_root(args.data_root)
    pred = DeFeatPredictor.from_checkpoint(args.checkpoint, args.device)
    if args.protocol == "kitti_eigen":
        split = Path(args.split) if args.split else root / EIGEN_TEST
        frames, source = eigen_frames(split, kitti_raw_root(root)), str(split)
    else:
        source = args.sequence or args.protocol
        frames = sequence_frames(source, root, args.max_frames)
    with torch.inference_mode():
        table, per = score(pred, frames, settings)
    ck = Path(args.checkpoint)
    return {"protocol": args.protocol, "settings": settings, "frames_from": source, **table,
            "checkpoint": str(ck), "checkpoint_sha256": file_sha256(ck),
            "size": list(pred.input_size), "version": __version__, "config": pred.cfg, "per_image": per}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m defeat.depth_eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--protocol", required=True, choices=sorted(PROTOCOLS))
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data-root", default=None, help="holds kitti_raw/ (or is it) and splits/ (kitti_eigen), or robotcar/")
    p.add_argument("--split", default=None, help=f"kitti_eigen: split list (default DATA_ROOT/{EIGEN_TEST})")
    p.add_argument("--sequence", default=None, help="robotcar_*: registry name or run folder (default: the protocol's)")
    p.add_argument("--max-frames", type=positive_int, default=None, help="robotcar_*: evenly spaced frames")
    p.add_argument("--max-depth", type=positive_float, default=None, help="metres: overrides the protocol's cap")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--out", default=None, help="JSON of the figures, per image, settings and provenance")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return guarded(lambda: _main(args))


def _main(args: argparse.Namespace) -> int:
    if args.protocol == "kitti_eigen" and (args.sequence or args.max_frames):
        raise ValueError("--sequence and --max-frames are for the robotcar protocols; kitti_eigen reads --split")
    r = run(args)
    print(f"{r['protocol']} ({r['n_images']} images, cap {r['settings']['max_depth']:g} m, crop "
          f"{r['settings']['crop']}): " + "  ".join(f"{k} {r[k]:.3f}" for k in METRICS))
    if args.out:
        atomic_write_text(Path(args.out), json.dumps(r, indent=1))
    return 0

if __name__ == "__main__":
    sys.exit(main())

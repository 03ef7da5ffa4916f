"""Monocular depth metrics (Eigen et al. 2014), as monodepth2 / DeFeat-Net report them.

Per image: keep ground-truth pixels in (min_depth, max_depth) and inside the
crop; for monocular predictions scale by median(gt) / median(pred) over those
pixels; clip the prediction to [min_depth, max_depth]; then

    abs_rel  = mean |d - d*| / d*          sq_rel = mean (d - d*)^2 / d*
    rmse     = sqrt mean (d - d*)^2        rmse_log = sqrt mean (log d - log d*)^2
    a_k      = mean [max(d / d*, d* / d) < 1.25^k],  k = 1, 2, 3

(d prediction, d* ground truth). A data set's figure is the mean of the
per-image figures. CLI: `python -m eval.depth --pred DIR --gt DIR [...]`.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path
from typing import Iterable

import numpy as np

from common.cli import guarded, nonneg_float, positive_float

from .errors import EvalInputError

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
# Crop boxes as fractions of (height, height, width, width): top, bottom, left, right.
CROPS = {
    # Garg et al. 2016, used by monodepth2 for the Eigen split.
    "garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
    # Eigen et al. 2014.
    "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
}


# Named evaluation settings: crop, depth range, median scaling. kitti_eigen is monodepth2's evaluation of the
# Eigen test split (Garg crop, 80 m); the RobotCar day and night tests of the literature cap at 40 m or 60 m
# (no crop); 40 m here, --max-depth 60 for the other figure. The DeFeat-Net paper states neither cap.
PROTOCOLS = {
    "kitti_eigen": {"crop": "garg", "min_depth": 1e-3, "max_depth": 80.0, "median_scaling": True},
    "robotcar_day": {"crop": None, "min_depth": 1e-3, "max_depth": 40.0, "median_scaling": True},
    "robotcar_night": {"crop": None, "min_depth": 1e-3, "max_depth": 40.0, "median_scaling": True},
}


def crop_mask(shape: tuple[int, int], crop: str | None) -> np.ndarray:
    """Boolean `(H, W)` mask of the crop box (all True for None)."""
    h, w = shape
    mask = np.zeros((h, w), bool)
    if crop is None:
        mask[:] = True
        return mask
    if crop not in CROPS:
        raise ValueError(f"unknown crop {crop!r}; expected one of {', '.join(CROPS)} or None")
    t, b, l, r = CROPS[crop]
    mask[int(t * h):int(b * h), int(l * w):int(r * w)] = True
    return mask


def _resize(pred: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    return cv2.resize(pred.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR
                      ).astype(np.float64)


def compute_depth_metrics(pred: np.ndarray, gt: np.ndarray, median_scaling: bool = True,
                          crop: str | None = "eigen", min_depth: float = 1e-3, max_depth: float = 80.0
                          ) -> dict:
    """Metrics of one predicted depth map `pred` (h, w) against `gt` (H, W), metres.

    `pred` is resized (bilinear) to the ground truth's size when they differ.
    Ground truth <= min_depth (e.g. 0 for no LiDAR return) or >= max_depth is
    ignored. Returns the METRICS plus `scale` (the median ratio applied, 1.0
    without median scaling) and `n_pixels`.
    """
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    if gt.ndim != 2 or pred.ndim != 2:
        raise ValueError(f"depth maps must be (H, W), got pred {pred.shape} and gt {gt.shape}")
    if pred.shape != gt.shape:
        pred = _resize(pred, gt.shape)
    mask = (gt > min_depth) & (gt < max_depth) & crop_mask(gt.shape, crop)
    if not mask.any():
        raise ValueError(f"no valid ground-truth pixels in ({min_depth}, {max_depth}) m inside crop {crop}")
    g, p = gt[mask], pred[mask]
    if not np.all(np.isfinite(p)):
        raise ValueError("prediction holds non-finite depths at valid ground-truth pixels")
    scale = 1.0
    if median_scaling:
        med = np.median(p)
        if med <= 0:
            raise ValueError(f"median predicted depth is {med}; cannot median-scale")
        scale = float(np.median(g) / med)
        p = p * scale
    p = np.clip(p, min_depth, max_depth)
    ratio = np.maximum(g / p, p / g)
    diff = p - g
    out = dict(abs_rel=np.mean(np.abs(diff) / g), sq_rel=np.mean(diff ** 2 / g),
               rmse=np.sqrt(np.mean(diff ** 2)), rmse_log=np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2)),
               a1=np.mean(ratio < 1.25), a2=np.mean(ratio < 1.25 ** 2), a3=np.mean(ratio < 1.25 ** 3))
    out = {k: float(v) for k, v in out.items()}
    out.update(scale=scale, n_pixels=int(mask.sum()))
    return out


def aggregate_depth_metrics(per_image: list[dict]) -> dict:
    """Mean of each metric over images, with the scale ratios' median and std (as monodepth2 prints)."""
    if not per_image:
        raise ValueError("no images to aggregate")
    out = {k: float(np.mean([m[k] for m in per_image])) for k in METRICS}
    scales = np.array([m["scale"] for m in per_image])
    # monodepth2 reports the spread of the ratios relative to their median.
    out.update(n_images=len(per_image), scale_median=float(np.median(scales)),
               scale_std=float(np.std(scales / np.median(scales))))
    return out


def evaluate_depth(preds: Iterable[np.ndarray], gts: Iterable[np.ndarray], **kwargs) -> dict:
    """Aggregate metrics over pairs of `(H, W)` maps; kwargs go to compute_depth_metrics."""
    per = [compute_depth_metrics(p, g, **kwargs) for p, g in zip(preds, gts, strict=True)]
    return aggregate_depth_metrics(per)


def read_depth(path: str | Path, png_scale: float = 256.0) -> np.ndarray:
    """Read a depth map `(H, W)` in metres: .npy (metres) or 16-bit PNG (value / png_scale, 0 = none)."""
    path = Path(path)
    if path.suffix == ".npy":
        try:
            d = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:  # truncated, empty, pickled or not an .npy at all
            raise EvalInputError(path, f"not a readable .npy array ({type(e).__name__}: {e})",
                                 "write depth with numpy.save as a float (H, W) array") from None
        if not isinstance(d, np.ndarray) or not (np.issubdtype(d.dtype, np.floating) or np.issubdtype(d.dtype, np.integer)):
            raise EvalInputError(path, f"holds {getattr(d, 'dtype', type(d))}, not numbers",
                                 "write depth as a float (H, W) array")
        d = np.squeeze(d)
        if d.ndim != 2:
            raise EvalInputError(path, f"depth array has shape {d.shape}, expected (H, W)")
        return d.astype(np.float64)
    if path.suffix == ".png":
        import cv2

        d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
        if d is None:
            raise EvalInputError(path, "cannot read PNG")
        if d.dtype != np.uint16 or d.ndim != 2:
            raise EvalInputError(path, f"PNG is {d.dtype} with shape {d.shape}, expected single-channel 16-bit",
                                 "store depth as uint16 PNG, metres * png_scale (KITTI: 256)")
        return d.astype(np.float64) / png_scale
    raise EvalInputError(path, f"unsupported depth file type {path.suffix!r}", "use .npy or 16-bit .png")


def _depth_files(folder: Path) -> dict[str, Path]:
    if not folder.is_dir():
        raise EvalInputError(folder, "depth folder not found")
    found = [p for p in sorted(folder.iterdir()) if p.suffix in (".npy", ".png")]
    files = {p.stem: p for p in found}
    if not files:
        raise EvalInputError(folder, "no .npy or .png depth maps in folder")
    if len(files) != len(found):  # NAME.npy beside NAME.png: which one is meant?
        twice = sorted(s for s, n in Counter(p.stem for p in found).items() if n > 1)
        raise EvalInputError(folder, f"{len(twice)} depth maps exist as both .npy and .png, e.g. {twice[0]!r}",
                             "keep one file per frame")
    return files


def evaluate_depth_folders(pred_dir: str | Path, gt_dir: str | Path, png_scale: float = 256.0,
                           pred_png_scale: float | None = None, **kwargs) -> dict:
    """Score every ground-truth map in `gt_dir` against the prediction of the same file stem."""
    preds, gts = _depth_files(Path(pred_dir)), _depth_files(Path(gt_dir))
    missing = sorted(set(gts) - set(preds))
    if missing:
        raise EvalInputError(pred_dir, f"no prediction for {len(missing)} ground-truth maps, e.g. {missing[0]!r}",
                             "predictions must share the ground truth's file names (stem)")
    per = []
    for stem, gpath in gts.items():
        pred, gt = read_depth(preds[stem], pred_png_scale or png_scale), read_depth(gpath, png_scale)
        try:
            per.append(compute_depth_metrics(pred, gt, **kwargs))
        except ValueError as err:
            raise EvalInputError(preds[stem], f"{err} (against {gpath})") from None
    return aggregate_depth_metrics(per)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.depth", description="Eigen depth metrics over folders.")
    p.add_argument("--pred", required=True, help="folder of predicted depth (.npy metres or 16-bit .png)")
    p.add_argument("--gt", required=True, help="folder of ground-truth depth, same file stems")
    p.add_argument("--png-scale", type=positive_float, default=256.0, help="PNG value per metre, > 0 (KITTI: 256)")
    p.add_argument("--pred-png-scale", type=positive_float, default=None,
                   help="PNG scale of predictions if different (> 0)")
    p.add_argument("--protocol", choices=sorted(PROTOCOLS), default=None,
                   help="a named setting (crop, depth range, median scaling: PROTOCOLS); explicit flags override it")
    p.add_argument("--crop", choices=("eigen", "garg", "none"), default=None, help="default eigen")
    p.add_argument("--no-median-scaling", action="store_true", help="predictions are metric (stereo, known scale)")
    p.add_argument("--min-depth", type=nonneg_float, default=None, help="metres, >= 0 (default 0.001)")
    p.add_argument("--max-depth", type=positive_float, default=None, help="metres, > --min-depth (default 80)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    return guarded(lambda: _main(a))


def settings(protocol: str | None, crop: str | None = None, min_depth: float | None = None,
             max_depth: float | None = None, no_median_scaling: bool = False) -> dict:
    """compute_depth_metrics' keyword arguments: the protocol's (or the plain defaults), explicit values over them."""
    out = dict(PROTOCOLS[protocol]) if protocol else {"crop": "eigen", "min_depth": 1e-3, "max_depth": 80.0,
                                                        "median_scaling": True}
    if crop is not None:
        out["crop"] = None if crop == "none" else crop
    if min_depth is not None:
        out["min_depth"] = min_depth
    if max_depth is not None:
        out["max_depth"] = max_depth
    if no_median_scaling:
        out["median_scaling"] = False
    if out["max_depth"] <= out["min_depth"]:
        raise ValueError(f"--max-depth {out['max_depth']:g} must be greater than --min-depth {out['min_depth']:g}")
    return out


def _main(a: argparse.Namespace) -> int:
    kw = settings(a.protocol, a.crop, a.min_depth, a.max_depth, a.no_median_scaling)
    res = evaluate_depth_folders(a.pred, a.gt, a.png_scale, a.pred_png_scale, **kw)
    res["settings"] = {"protocol": a.protocol, **kw}
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print(" ".join(f"{k:>9s}" for k in METRICS))
        print(" ".join(f"{res[k]:9.4f}" for k in METRICS))
        print(f"{res['n_images']} images; scale median {res['scale_median']:.4f}, std {res['scale_std']:.4f}; "
              f"crop {kw['crop']}, depth {kw['min_depth']:g}-{kw['max_depth']:g} m"
              + (f" ({a.protocol})" if a.protocol else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())

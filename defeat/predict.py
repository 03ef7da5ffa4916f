"""Inference API and CLI: depth, dense descriptors and relative pose from a trained checkpoint.

    python -m defeat.predict --checkpoint C --images DIR --out DIR [--device auto]

writes ``OUT/depth_color/*.png`` (magma on inverse depth), ``OUT/depth16/*.png``
(uint16, depth in metres times ``DEPTH_PNG_SCALE``), ``OUT/features/*.png`` (the
descriptors projected linearly to RGB, one projection for all images) and
``OUT/predict.json`` (scale, checkpoint, config, version).

The outputs are written into a temporary sibling of OUT and renamed into place when every image
is done. OUT must be new, empty, or an earlier defeat.predict output (which is replaced); a folder
holding anything else is refused before the networks run. Non-finite network outputs stop the run.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from common.cli import check_writable_dir, foreign_entries, guarded, positive_int, refuse_foreign, replace_dir, staged_dir

from . import __version__
from .checkpoint import load_checkpoint, load_model_state
from .config import validate
from .data.errors import DatasetError
from .data.image_io import read_image
from .device import pick_device
from .geometry import disp_to_depth
from .model import DeFeatModel
from .nets.feat_points import descriptors_at
from .visualize import colorize_depth, colorize_features, feature_projection

DEPTH_PNG_SCALE = 256.0  # KITTI depth convention: depth_m = png / 256
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
OUTPUT_ENTRIES = ("depth_color", "depth16", "features", "features_npy")  # beside predict.json


def _finite(name: str, t: torch.Tensor, source: str) -> torch.Tensor:
    """``t``, or ValueError when it holds NaN or inf (damaged weights or input): such maps would
    otherwise pass downstream as plausible depth ("far") or descriptors ("no match")."""
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{source}: the network's {name} holds NaN or infinite values")
    return t


def _dense(t: torch.Tensor) -> torch.Tensor:
    """A network output on the CPU in the default (NCHW-contiguous) layout its callers index and export."""
    return t.cpu().contiguous()


def _net_size(size: tuple[int, int] | None, what: str) -> tuple[int, int] | None:
    """``size`` as (h, w) ints, or ValueError unless both are positive multiples of 32 (the encoders' stride)."""
    if size is None:
        return None
    h, w = (int(v) for v in size)
    if h <= 0 or w <= 0 or h % 32 or w % 32:
        raise ValueError(f"{what} must be two positive multiples of 32 (the encoder's stride), got {size}")
    return h, w


class DeFeatPredictor:
    """Load the networks once; answer batched queries at the network resolution.

    Depth is in the network's units: a monocular model knows depth only up to one
    global scale (docs/architecture.md), so callers that need metres must supply the scale.
    """

    def __init__(self, cfg: dict, model: DeFeatModel, device: torch.device, source: str = "") -> None:
        self.cfg = cfg
        # Channels-last (NHWC) weights and inputs: oneDNN's convolutions need no layout reorder between
        # layers, so inference is faster on the CPU (docs/experiments.md); the outputs are the same.
        self.model = model.to(device, memory_format=torch.channels_last).eval()
        self.device = device
        self.source = source
        self._run_size: tuple[int, int] | None = None
        self._depth_size: tuple[int, int] | None = None

    @classmethod
    def from_config(cls, cfg: dict, seed: int = 0, device: str = "cpu") -> "DeFeatPredictor":
        """Randomly initialised networks (for tests and for timing)."""
        cfg = validate(cfg)
        torch.manual_seed(seed)
        return cls(cfg, DeFeatModel(cfg), pick_device(device), source="random-init")

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "auto") -> "DeFeatPredictor":
        dev = pick_device(device)
        ck = load_checkpoint(path, map_location="cpu")
        model = DeFeatModel(ck["config"])
        load_model_state(model, ck["model"], path)
        return cls(ck["config"], model, dev, source=str(path))

    @property
    def trained_size(self) -> tuple[int, int]:
        """(h, w) the networks were trained at (the checkpoint's ``data.size``)."""
        h, w = self.cfg["data"]["size"]
        return int(h), int(w)

    @property
    def input_size(self) -> tuple[int, int]:
        """(h, w) DispNet and FeatNet run at: the trained size unless :meth:`set_input_size` chose another."""
        return self._run_size or self.trained_size

    def set_input_size(self, size: tuple[int, int] | None) -> None:
        """Run DispNet and FeatNet at ``size`` (h, w), both multiples of 32; None: the trained size.

        Both are fully convolutional, so a larger input gives a finer descriptor map (more exact
        matches) at about (h w) / (trained h w) times the cost. PoseNet stays at the trained size:
        its pose comes from image motion in pixels, which a new size would rescale.
        """
        self._run_size = _net_size(size, "network input size")

    @property
    def depth_size(self) -> tuple[int, int]:
        """(h, w) DispNet runs at: :attr:`input_size` unless :meth:`set_depth_size` chose another."""
        return self._depth_size or self.input_size

    def set_depth_size(self, size: tuple[int, int] | None) -> None:
        """Run DispNet at ``size`` (h, w), multiples of 32, apart from FeatNet; None: at :attr:`input_size`.

        Why: a depth network trained at one size reads scale from the image's structure at that size, and
        above it its depth can be much worse while FeatNet's finer map still matches better
        (docs/experiments.md).
        """
        self._depth_size = _net_size(size, "depth network size")

    @property
    def has_features(self) -> bool:
        return self.model.use_features

    @property
    def feat_dims(self) -> int:
        return int(self.cfg["model"]["feat_dims"]) if self.has_features else 0

    def _prepare(self, images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (B, 3, H, W), got {tuple(images.shape)}")
        x = images.to(self.device, torch.float32)
        if tuple(x.shape[-2:]) != tuple(size):
            x = F.interpolate(x, size=tuple(size), mode="area")
        return x.contiguous(memory_format=torch.channels_last)

    @torch.inference_mode()
    def depth_and_features(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(B, 3, H, W) in [0, 1] -> depth (B, 1, h', w') at :attr:`depth_size` and unit descriptors
        (B, n, h, w) at :attr:`input_size`, or None."""
        x = self._prepare(images, self.input_size)
        feats = self.model.nets["feat"](x) if self.has_features else None
        depth = self._depth(x if self.depth_size == self.input_size else self._prepare(images, self.depth_size))
        return depth, None if feats is None else _dense(_finite("descriptors", feats, self.source))

    @torch.inference_mode()
    def depth(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> DispNet's depth (B, 1, h, w) at :attr:`depth_size`."""
        return self._depth(self._prepare(images, self.depth_size))

    def _depth(self, x: torch.Tensor) -> torch.Tensor:
        """Depth of an input already prepared at :attr:`depth_size`."""
        m = self.cfg["model"]
        _, depth = disp_to_depth(self.model.nets["disp"](x)[0], m["min_depth"], m["max_depth"])
        return _dense(_finite("depth", depth, self.source))

    @torch.inference_mode()
    def descriptors_at(self, images: torch.Tensor, points: list[np.ndarray],
                       image_size: tuple[int, int] | None = None) -> list[np.ndarray]:
        """FeatNet's descriptors at :attr:`input_size` sampled at sub-pixel points, without the dense map.

        Args:
            images: (B, 3, H, W) in [0, 1].
            points: B arrays (M_b, 2) of positions (u, v) in a frame of ``image_size`` (default (H, W)).
        Returns:
            B float32 arrays (M_b, n), unit norm: what
            :func:`slam.frontend.keypoints.sample_descriptors` reads from :meth:`features`' map, up to rounding
            (:func:`defeat.nets.feat_points.descriptors_at`).
        """
        if not self.has_features:
            raise ValueError(f"checkpoint {self.source!r} has no FeatNet (model.use_features: false)")
        size = tuple(image_size) if image_size is not None else tuple(images.shape[-2:])
        pts = [torch.from_numpy(np.ascontiguousarray(p, np.float32)).reshape(-1, 2) for p in points]
        desc = descriptors_at(self.model.nets["feat"], self._prepare(images, self.input_size), pts, size)
        return [_finite("descriptors", d, self.source).cpu().numpy().astype(np.float32) for d in desc]

    @torch.inference_mode()
    def features(self, images: torch.Tensor, size: tuple[int, int] | None = None) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> FeatNet's unit descriptors (B, n, h, w) at ``size`` (default: :attr:`input_size`)."""
        if not self.has_features:
            raise ValueError(f"checkpoint {self.source!r} has no FeatNet (model.use_features: false)")
        feats = self.model.nets["feat"](self._prepare(images, tuple(size or self.input_size)))
        return _dense(_finite("descriptors", feats, self.source))

    @torch.inference_mode()
    def relative_pose(self, src: torch.Tensor, dst: torch.Tensor) -> np.ndarray:
        """PoseNet prior: (B, 3, H, W) x 2 -> (B, 4, 4) float64 ``T_dst_src``."""
        T = self.model.pose(self._prepare(src, self.trained_size), self._prepare(dst, self.trained_size))
        return _finite("relative pose", T, self.source).double().cpu().numpy()


def list_images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        problem = "is a file, not an image folder" if folder.exists() else "image folder not found"
        raise DatasetError(folder, problem, "pass --images a folder of PNG/JPEG frames")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise DatasetError(folder, "no images (expected .png/.jpg files)")
    twice = sorted(s for s, n in Counter(f.stem for f in files).items() if n > 1)
    if twice:  # the outputs are named by stem: one would overwrite the other
        raise DatasetError(folder, f"{len(twice)} image names occur with two suffixes, e.g. {twice[0]!r}",
                           "keep one file per frame name")
    return files


def foreign_outputs(out: Path) -> list[str]:
    """Entries of ``out`` that are not an earlier defeat.predict output ([]: safe to replace)."""
    return foreign_entries(out, "predict.json", OUTPUT_ENTRIES)


def check_out(out: Path) -> None:
    """Before the networks run: ``out`` must be writable and new, empty or an earlier output."""
    check_writable_dir(out)
    refuse_foreign(out, foreign_outputs(out), "defeat.predict")


def write_outputs(pred: DeFeatPredictor, files: list[Path], out: Path, batch: int = 8,
                  save_features: bool = False) -> dict:
    """Run the networks over ``files`` in batches and write the three kinds of picture
    (and, with ``save_features``, the descriptor maps as float16 ``features_npy/NAME.npy``) into a
    staging folder that replaces ``out`` when all are written (see :func:`check_out`)."""
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    check_out(out)
    with staged_dir(out) as tmp:
        record = _write_into(pred, files, tmp, batch, save_features)
        replace_dir(tmp, out, lambda: foreign_outputs(out), "defeat.predict")
    return record


def _write_into(pred: DeFeatPredictor, files: list[Path], out: Path, batch: int, save_features: bool) -> dict:
    subs = ("depth_color", "depth16") + (("features",) if pred.has_features else ()) \
        + (("features_npy",) if save_features and pred.has_features else ())
    for sub in subs:
        (out / sub).mkdir(parents=True, exist_ok=True)
    projection = None
    for start in range(0, len(files), batch):
        chunk = files[start:start + batch]
        imgs = torch.from_numpy(np.stack([cv2.resize(read_image(f), pred.input_size[::-1],
                                                     interpolation=cv2.INTER_AREA) for f in chunk]))
        depth, feats = pred.depth_and_features(imgs.permute(0, 3, 1, 2))
        for i, f in enumerate(chunk):
            d = depth[i, 0].numpy()
            _imwrite(out / "depth_color" / f"{f.stem}.png", cv2.cvtColor(colorize_depth(d), cv2.COLOR_RGB2BGR))
            d16 = np.clip(np.round(d * DEPTH_PNG_SCALE), 0, 65535).astype(np.uint16)
            _imwrite(out / "depth16" / f"{f.stem}.png", d16)
            if feats is not None:
                fm = feats[i].numpy()
                projection = projection or feature_projection(fm)
                rgb = colorize_features(fm, projection)
                _imwrite(out / "features" / f"{f.stem}.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                if save_features:
                    np.save(out / "features_npy" / f"{f.stem}.npy", fm.astype(np.float16))
    record = {"generator": "defeat.predict", "version": __version__, "checkpoint": pred.source, "images": len(files),
              "size": list(pred.input_size), "depth16_scale": DEPTH_PNG_SCALE,
              "depth16_meaning": "depth = png_value / depth16_scale, in the network's (monocular, up-to-scale) units",
              "features": pred.has_features, "config": pred.cfg}
    (out / "predict.json").write_text(json.dumps(record, indent=2))
    return record


def _imwrite(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):  # cv2 reports a failed write only through its return value
        raise OSError(f"could not write {path}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m defeat.predict", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--images", required=True, help="folder of frames")
    p.add_argument("--out", required=True)
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--batch", type=positive_int, default=8, help="images per network call (>= 1)")
    p.add_argument("--save-features", action="store_true",
                   help="also write the descriptor maps as float16 (n, h, w) features_npy/NAME.npy")
    args = p.parse_args(argv)
    return guarded(lambda: _main(args))


def _main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    files = list_images(Path(args.images))
    check_out(out)
    pred = DeFeatPredictor.from_checkpoint(args.checkpoint, args.device)
    rec = write_outputs(pred, files, out, args.batch, args.save_features)
    feats = ", features/" + (", features_npy/" if args.save_features else "") if rec["features"] else ""
    print(f"wrote depth_color/, depth16/ (depth = png / {DEPTH_PNG_SCALE:g}){feats} and predict.json "
          f"for {rec['images']} images to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

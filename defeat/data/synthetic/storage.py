"""Generating, caching and reading rendered sequences in a KITTI-odometry-like layout.

``DIR/image_2/000000.png`` (8-bit RGB), ``DIR/depth/000000.png`` (16-bit, metres * 256,
0 = no surface), ``DIR/poses.txt`` (12 numbers per row: T_world_cam, row-major 3 x 4),
``DIR/calib.txt`` (``P2:`` = [K | 0]), ``DIR/times.txt`` (seconds) and ``DIR/meta.json``.
A generation writes into a temporary sibling folder and renames it into place, so an
interrupted run never leaves a half-written cache behind. It replaces only an earlier render (a
folder whose meta.json names this generator and which holds nothing else): a folder with any
other content, or a file, is refused before rendering.
"""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common.cli import check_writable_dir, foreign_entries, refuse_foreign, replace_dir, staged_dir

from ..errors import DatasetError
from ..sequence import Sequence
from .render import develop, lighting_for, make_scene, render_frame
from .route import CAMERA_HEIGHT, FPS
from .world import camera_path, town_of

GENERATOR = "defeat.data.synthetic"
GENERATOR_VERSION = "1.0"
RENDER_ENTRIES = ("image_2", "depth", "poses.txt", "calib.txt", "times.txt")  # beside meta.json
CONDITIONS = ("day", "night")
_DEFAULTS = {
    # The night run drives the same loop, starting further on and off the day's lane line.
    "day": {"speed_mps": 10.0, "start_offset_m": 0.0, "lateral_offset_m": 0.0,
            "glare": False, "motion_blur": 0.0, "noise": 1.0},
    "night": {"speed_mps": 9.5, "start_offset_m": 6.0, "lateral_offset_m": 0.6,
              "glare": True, "motion_blur": 0.0, "noise": 1.0},
}


def intrinsics(size: tuple[int, int]) -> np.ndarray:
    """KITTI-like K (3, 3) for an image of ``size`` (H, W): f = 0.58 W, square pixels, centred."""
    H, W = size
    f = 0.58 * W
    return np.array([[f, 0.0, W / 2.0], [0.0, f, H / 2.0], [0.0, 0.0, 1.0]])


def resolve_options(condition: str, options: dict[str, Any]) -> dict[str, Any]:
    """Condition defaults overridden by ``options``; ValueError on unknown names or values."""
    if condition not in CONDITIONS:
        raise ValueError(f"condition must be one of {CONDITIONS}, got {condition!r}")
    out = dict(_DEFAULTS[condition])
    unknown = set(options) - set(out)
    if unknown:
        raise ValueError(f"unknown synthetic option(s) {sorted(unknown)}; known: {sorted(out)}")
    for k, v in options.items():
        out[k] = type(out[k])(v)
    finite = all(np.isfinite(v) for v in out.values() if isinstance(v, float))
    if not finite or out["speed_mps"] <= 0 or not 0.0 <= out["motion_blur"] <= 1.0 or out["noise"] < 0:
        raise ValueError(f"need finite options with speed_mps > 0, 0 <= motion_blur <= 1, noise >= 0; got {out}")
    return out


def _check_args(frames: int, size: tuple[int, int], seed: int = 0) -> tuple[int, tuple[int, int]]:
    H, W = (int(x) for x in size)
    if int(frames) < 1 or H < 8 or W < 8:
        raise ValueError(f"need frames >= 1 and size >= (8, 8); got frames={frames}, size={size}")
    if int(seed) < 0:  # numpy's generators take no negative seeds
        raise ValueError(f"need seed >= 0, got {seed}")
    return int(frames), (H, W)


def foreign_files(out_dir: Path) -> list[str]:
    """Entries of ``out_dir`` that are not part of an earlier render ([]: safe to replace)."""
    return foreign_entries(out_dir, "meta.json", RENDER_ENTRIES, generator=GENERATOR)


def check_out(out_dir: Path) -> None:
    """Before rendering: ``out_dir`` must be writable and new, empty or an earlier render."""
    check_writable_dir(out_dir)
    refuse_foreign(Path(out_dir), foreign_files(out_dir), GENERATOR)


def _meta(frames: int, condition: str, seed: int, size: tuple[int, int], opts: dict) -> dict:
    return {"generator": GENERATOR, "version": GENERATOR_VERSION, "seed": int(seed),
            "condition": condition, "frames": frames, "size": list(size), "fps": FPS,
            "camera_height_m": CAMERA_HEIGHT, "options": opts,
            "world_frame": "gravity-aligned, y down; origin = first camera of the default run (zero offsets)"}


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")


def generate(out_dir: Path, frames: int = 300, condition: str = "day", seed: int = 0,
             size: tuple[int, int] = (192, 640), *, progress: bool = False, **options: Any) -> Path:
    """Render ``frames`` frames of the town of ``seed`` under ``condition`` into ``out_dir``.

    Options (defaults depend on the condition, see ``_DEFAULTS``): ``speed_mps``,
    ``start_offset_m`` (metres further along the loop), ``lateral_offset_m`` (metres to
    the left of the lane centre), ``glare``, ``motion_blur`` (fraction of the frame
    interval the shutter is open; renders 3 sub-frames) and ``noise`` (sensor noise scale).
    An existing ``out_dir`` is replaced if it is empty or an earlier render; anything else is
    refused (``UsageError``, a ValueError) before rendering. Returns ``out_dir``.
    """
    frames, size = _check_args(frames, size, seed)
    opts = resolve_options(condition, options)
    out_dir = Path(out_dir)
    check_out(out_dir)
    with staged_dir(out_dir) as tmp:
        _render_into(tmp, frames, condition, int(seed), size, opts, progress)
        replace_dir(tmp, out_dir, lambda: foreign_files(out_dir), GENERATOR)
    return out_dir


def _render_into(root: Path, frames: int, condition: str, seed: int, size: tuple[int, int],
                 opts: dict, progress: bool) -> None:
    (root / "image_2").mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir()
    town = town_of(seed)
    scene = make_scene(town)
    K = intrinsics(size)
    light = lighting_for(condition, opts["glare"], opts["noise"])
    motion_seed = seed * 2 + CONDITIONS.index(condition)
    path_args = (seed, frames, opts["speed_mps"], opts["start_offset_m"], opts["lateral_offset_m"], motion_seed)
    T_town, T_world = camera_path(*path_args)
    blur = opts["motion_blur"]
    sub = [camera_path(*path_args, time_shift=f * blur / FPS)[0] for f in (0.5, 1.0)] if blur > 0 else []
    it = range(frames)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc=f"synthetic {condition} seed {seed}", unit="frame")
    for i in it:
        radiance, depth = render_frame(scene, town, T_town[i], K, size, light)
        if sub:  # shutter open over [t, t + blur / FPS]: average three instants
            radiance = (radiance + sum(render_frame(scene, town, S[i], K, size, light)[0] for S in sub)) / 3
        rng = np.random.default_rng([seed, CONDITIONS.index(condition), i, 17])
        rgb = develop(radiance, light, rng)
        _write_png(root / "image_2" / f"{i:06d}.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        d16 = np.clip(np.round(depth.astype(np.float64) * 256.0), 0, 65535).astype(np.uint16)
        _write_png(root / "depth" / f"{i:06d}.png", d16)
    rows = T_world[:, :3, :].reshape(frames, 12)
    (root / "poses.txt").write_text("".join(" ".join(f"{x:.12e}" for x in r) + "\n" for r in rows))
    P2 = np.concatenate([K, np.zeros((3, 1))], 1).reshape(-1)
    (root / "calib.txt").write_text("P2: " + " ".join(f"{x:.12e}" for x in P2) + "\n")
    (root / "times.txt").write_text("".join(f"{i / FPS:.6e}\n" for i in range(frames)))
    meta = _meta(frames, condition, seed, size, opts)
    (root / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")


def cache_name(frames: int, condition: str, seed: int, size: tuple[int, int], opts: dict) -> str:
    """Folder name encoding every parameter (options through a short hash)."""
    digest = hashlib.sha1(json.dumps(opts, sort_keys=True).encode()).hexdigest()[:8]
    return f"synth_v{GENERATOR_VERSION}_{condition}_s{seed}_{size[0]}x{size[1]}_n{frames}_{digest}"


def ensure_synthetic(cache_root: Path, frames: int = 300, condition: str = "day", seed: int = 0,
                     size: tuple[int, int] = (192, 640), *, progress: bool = False, **options: Any) -> Path:
    """The cached sequence folder for these parameters, generating it on first use."""
    frames, size = _check_args(frames, size, seed)
    opts = resolve_options(condition, options)
    out = Path(cache_root) / cache_name(frames, condition, int(seed), size, opts)
    expected = json.loads(json.dumps(_meta(frames, condition, int(seed), size, opts)))
    try:
        if json.loads((out / "meta.json").read_text()) == expected and \
                (out / "image_2" / f"{frames - 1:06d}.png").is_file() and \
                (out / "depth" / f"{frames - 1:06d}.png").is_file():
            return out
    except (OSError, ValueError):
        pass
    return generate(out, frames, condition, int(seed), size, progress=progress, **options)


def _read_matrix(path: Path, rows: int | None, cols: int, what: str) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(path, f"{what} file not found", "regenerate with python -m defeat.data.synthetic")
    try:
        lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
        arr = np.array([[float(x) for x in ln] for ln in lines], np.float64)
    except ValueError as e:
        raise DatasetError(path, f"{what} holds non-numbers ({e})", "regenerate the sequence") from None
    if arr.ndim != 2 or arr.shape[1] != cols or (rows is not None and arr.shape[0] != rows):
        got = [len(ln) for ln in lines]
        raise DatasetError(path, f"{what}: expected {rows} rows of {cols} numbers, got rows of lengths "
                           f"{sorted(set(got))} ({len(got)} rows)", "the file is truncated; regenerate the sequence")
    return arr


def _depth_loader(paths: list[Path]):
    def load(i: int) -> np.ndarray:
        p = paths[i]
        raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED) if p.is_file() else None
        if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
            raise DatasetError(p, f"depth of frame {i} missing or not a 16-bit single-channel PNG",
                               "regenerate the sequence")
        return raw.astype(np.float32) / 256.0
    return load


def read_synthetic(path: Path) -> Sequence:
    """Read a generated folder into a :class:`Sequence` (poses T_world_cam, depth in metres)."""
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(root, "synthetic sequence folder not found",
                           "generate it with ensure_synthetic() or python -m defeat.data.synthetic --out DIR")
    meta_p = root / "meta.json"
    try:
        meta = json.loads(meta_p.read_text())
        n, size, condition = int(meta["frames"]), tuple(int(x) for x in meta["size"]), str(meta["condition"])
    except FileNotFoundError:
        raise DatasetError(meta_p, "meta.json not found", "is this a synthetic sequence folder?") from None
    except (ValueError, KeyError, TypeError) as e:
        raise DatasetError(meta_p, f"malformed meta.json ({e!r})", "regenerate the sequence") from None
    poses = _read_matrix(root / "poses.txt", n, 12, "poses").reshape(n, 3, 4)
    poses = np.concatenate([poses, np.tile([[[0, 0, 0, 1.0]]], (n, 1, 1))], 1)
    times = _read_matrix(root / "times.txt", n, 1, "timestamps")[:, 0]
    calib_p = root / "calib.txt"
    p2 = [ln.split()[1:] for ln in (calib_p.read_text().splitlines() if calib_p.is_file() else [])
          if ln.startswith("P2:")]
    if len(p2) != 1 or len(p2[0]) != 12:
        raise DatasetError(calib_p, "expected one 'P2:' line of 12 numbers", "regenerate the sequence")
    K = np.array([float(x) for x in p2[0]]).reshape(3, 4)[:, :3]
    images = [root / "image_2" / f"{i:06d}.png" for i in range(n)]
    depths = [root / "depth" / f"{i:06d}.png" for i in range(n)]
    for kind, files in (("image", images), ("depth", depths)):
        missing = [f for f in files if not f.is_file()]
        if missing:
            raise DatasetError(missing[0], f"{kind} file missing ({len(missing)} of {n} absent)",
                               "the generation was incomplete; regenerate the sequence")
    return Sequence(name=root.name, root=root, image_paths=images, K=K, size=size, timestamps=times,
                    poses=poses, depth_loader=_depth_loader(depths), condition=condition, meta=meta)


def timed_generate(*args: Any, **kwargs: Any) -> tuple[Path, float]:
    """``generate`` plus its wall time in seconds (for the CLI)."""
    t0 = time.perf_counter()
    out = generate(*args, **kwargs)
    return out, time.perf_counter() - t0

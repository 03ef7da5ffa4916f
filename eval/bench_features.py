"""SAND-protocol AUC of FeatNet's dense descriptors against ORB and SIFT at the same points.

Pairs come from the synthetic world, whose day and night runs share one world frame:
day-to-day is frame t against t+2 of the day run, day-to-night a day frame against the
night frame nearest to it in position. Ground-truth matches come from rendered depth and
pose (`correspondences_from_depth`, with an occlusion check against the second depth map).

Every method is scored on the same rows and negatives: a point one method cannot describe
(ORB and SIFT drop points near the border) is dropped for all of them. Points live at the
ground truth's (render) resolution, where the classical descriptors are computed; FeatNet's
maps, at the network resolution, are sampled at the same points rescaled. Beside them stands
"position", the points' own pixel coordinates as descriptors: what knowing where a point is, and
nothing of what it looks like, scores on the same pairs.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .bench_runner import SyntheticGT
from .features import (correspondences_from_depth, hamming_distance, l2_distance, sample_descriptors,
                       sample_negatives, sand_from_distances, top1_rate)

# "position" is a reference, not a descriptor: a point's own pixel coordinates (u, v). Where the paired
# views barely move (the day and night runs pass a place at nearly the same pose) it scores high by
# global AUC alone, so a learned descriptor's figures mean something only above it.
METHODS = ("featnet", "position", "orb", "sift")
LOCAL_RADIUS = 25.0  # px at the render resolution (the SAND protocol's local window)
# The top-1 test: a frame's worth of candidates (about the keypoints the SLAM front end keeps), shared by the
# source points of a pair; those within FRAME_EXCLUDE_PX of a point's true match are not its competitors.
FRAME_CANDIDATES = 1000
FRAME_EXCLUDE_PX = 4.0


@dataclass
class Pair:
    kind: str            # "day-day" | "day-night"
    a: tuple[str, int]   # (condition, frame) of image 1
    b: tuple[str, int]


def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def choose_pairs(day: SyntheticGT, night: SyntheticGT, n_pairs: int, gap: int = 2,
                 max_rot_deg: float = 20.0) -> list[Pair]:
    """``n_pairs`` evenly spaced day frames t, each paired with t+gap and with its nearest night frame."""
    n = len(day.poses)
    ts = np.unique(np.linspace(0, n - 1 - gap, n_pairs).round().astype(int))
    centres_n = night.poses[:, :3, 3]
    pairs = [Pair("day-day", ("day", int(t)), ("day", int(t) + gap)) for t in ts]
    for t in ts:
        d = np.linalg.norm(centres_n - day.poses[t, :3, 3], axis=1)
        j = int(np.argmin(d))
        R = night.poses[j, :3, :3].T @ day.poses[t, :3, :3]
        if rotation_deg(R) <= max_rot_deg:  # same place, roughly the same view direction
            pairs.append(Pair("day-night", ("day", int(t)), ("night", j)))
    return pairs


def _gray_u8(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise OSError(f"cannot read image {path}")
    return img


def classical_descriptors(method: str, gray: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Descriptors at ``pts`` (P, 2) (u, v), upright, at one scale: (P, D) and a valid mask (P,).

    ORB gives packed binary (P, 32) uint8, SIFT float (P, 128). Rows the extractor dropped are zero.
    """
    h, w = gray.shape
    if method == "orb":
        ext, size, shape, dtype = cv2.ORB_create(edgeThreshold=31, patchSize=31), 31.0, 32, np.uint8
    elif method == "sift":
        # SIFT's window scales with the keypoint size: 16 px at 640 wide, proportionally otherwise.
        ext, size, shape, dtype = cv2.SIFT_create(), 16.0 * w / 640.0, 128, np.float32
    else:
        raise ValueError(f"unknown classical descriptor {method!r}")
    kps = [cv2.KeyPoint(float(u), float(v), size, 0.0, 0.0, 0, int(i)) for i, (u, v) in enumerate(pts)]
    kept, desc = ext.compute(gray, kps)
    out = np.zeros((len(pts), shape), dtype)
    valid = np.zeros(len(pts), bool)
    if desc is not None and len(kept):
        ids = np.array([k.class_id for k in kept])
        out[ids], valid[ids] = desc, True
    return out, valid


def _to_map(pts: np.ndarray, full: tuple[int, int], fmap: tuple[int, int]) -> np.ndarray:
    """Pixel coordinates at ``full`` (H, W) -> the same points at ``fmap`` (h, w) (pixel centres kept)."""
    sx, sy = fmap[1] / full[1], fmap[0] / full[0]
    return np.stack([(pts[..., 0] + 0.5) * sx - 0.5, (pts[..., 1] + 0.5) * sy - 0.5], -1)


def pair_distances(pair: Pair, gts: dict[str, SyntheticGT], featmaps: dict[tuple[str, int], np.ndarray],
                   n_points: int, n_neg: int, seed: int) -> dict[str, dict[str, np.ndarray]] | None:
    """Positive (M,) and negative (M, J) distances per method and negative kind for one pair, or None."""
    ga, gb = gts[pair.a[0]], gts[pair.b[0]]
    ia, ib = pair.a[1], pair.b[1]
    T_b_a = np.linalg.inv(gb.poses[ib]) @ ga.poses[ia]
    src, dst = correspondences_from_depth(ga.depth(ia), ga.K, T_b_a, gb.depth(ib))
    if len(src) == 0:
        return None
    rng = np.random.default_rng(seed)
    keep = rng.choice(len(src), size=min(n_points, len(src)), replace=False)
    src, dst = src[keep], dst[keep]
    hw = gb.size
    negs = {"global": sample_negatives(dst, hw, n_neg, None, seed=seed + 1),
            "local": sample_negatives(dst, hw, n_neg, LOCAL_RADIUS, seed=seed + 2)}
    M, J = len(dst), n_neg
    frame = np.stack([rng.integers(0, hw[1], FRAME_CANDIDATES), rng.integers(0, hw[0], FRAME_CANDIDATES)], -1)
    pts_b = np.concatenate([dst, negs["global"].reshape(-1, 2), negs["local"].reshape(-1, 2), frame.astype(float)])
    nan_b = np.isnan(pts_b).any(1)
    pts_b_safe = np.where(nan_b[:, None], 0.0, pts_b)
    gray_a, gray_b = _gray_u8(ga.image_path(ia)), _gray_u8(gb.image_path(ib))
    desc_a, desc_b, valid_a, valid_b = {}, {}, np.ones(M, bool), ~nan_b
    for m in ("orb", "sift"):
        desc_a[m], va = classical_descriptors(m, gray_a, src)
        desc_b[m], vb = classical_descriptors(m, gray_b, pts_b_safe)
        valid_a &= va
        valid_b &= vb
    Fa, Fb = featmaps[pair.a].astype(np.float32), featmaps[pair.b].astype(np.float32)
    desc_a["featnet"] = sample_descriptors(Fa, _to_map(src, ga.size, Fa.shape[1:]))
    desc_b["featnet"] = sample_descriptors(Fb, _to_map(pts_b_safe, hw, Fb.shape[1:]))
    desc_a["position"], desc_b["position"] = src.astype(np.float64), pts_b_safe
    rows = valid_a & valid_b[:M]
    if not rows.any():
        return None
    out: dict[str, dict[str, np.ndarray]] = {}
    for m in METHODS:
        dist = hamming_distance if m == "orb" else l2_distance
        a, b = desc_a[m][rows], desc_b[m]
        res = {"pos": dist(a, b[:M][rows])}
        for name, off in (("global", M), ("local", M + M * J)):
            nb = b[off:off + M * J].reshape(M, J, -1)[rows]
            d = dist(a[:, None, :], nb)
            d[~valid_b[off:off + M * J].reshape(M, J)[rows]] = np.nan  # undescribable negative: left out
            res[name] = d
        off = M + 2 * M * J
        d = _all_pairs(dist, a, b[off:])
        near = np.linalg.norm(frame[None, :, :] - dst[rows][:, None, :], axis=-1) < FRAME_EXCLUDE_PX
        d[near | ~valid_b[None, off:]] = np.nan
        res["frame"] = d
        out[m] = res
    return out


def _all_pairs(dist, a: np.ndarray, b: np.ndarray, rows: int = 32) -> np.ndarray:
    """(M, K) distances of every descriptor of ``a`` (M, D) to every one of ``b`` (K, D), a block of rows at a
    time (the broadcast of a whole pair, SIFT's 128 dimensions as float64, would take half a gigabyte)."""
    if len(a) == 0:
        return np.zeros((0, len(b)))
    return np.concatenate([dist(a[i:i + rows, None, :], b[None]) for i in range(0, len(a), rows)])


def score_pairs(pairs: list[Pair], gts: dict[str, SyntheticGT], featmaps: dict[tuple[str, int], np.ndarray],
                n_points: int, n_neg: int, seed: int = 0) -> dict:
    """Pooled SAND AUC (global and local) per pair kind and method over all ``pairs``."""
    pooled: dict[str, dict[str, dict[str, list]]] = {}
    counts: dict[str, int] = {}
    for k, pair in enumerate(pairs):
        dists = pair_distances(pair, gts, featmaps, n_points, n_neg, seed + 10 * k)
        if dists is None:
            continue
        counts[pair.kind] = counts.get(pair.kind, 0) + 1
        for m, r in dists.items():
            slot = pooled.setdefault(pair.kind, {}).setdefault(m, {"pos": [], "global": [], "local": [], "frame": []})
            for key in slot:
                slot[key].append(r[key])
    out: dict = {}
    for kind, per in pooled.items():
        out[kind] = {"pairs": counts[kind]}
        for m, slot in per.items():
            pos = np.concatenate(slot["pos"])
            rec = {"points": int(len(pos)), "mu_pos": float(pos.mean())}
            for name in ("global", "local"):
                _, mu_neg, auc = sand_from_distances(pos, np.concatenate(slot[name]))
                rec[f"auc_{name}"], rec[f"mu_neg_{name}"] = auc, mu_neg
            rec["top1_frame"] = top1_rate(pos, np.concatenate(slot["frame"]))
            out[kind][m] = rec
    return out


def section_features(ctx) -> dict:
    """SAND AUC, FeatNet's positional-code diagnostics (day, night) and the RobotCar day/night pair
    check per front end; each part fails on its own (``{"error": ...}`` in its place)."""
    from .bench_sections import guarded  # bench_sections imports this module's callers: import on use

    res = guarded(sand_section, ctx)
    res["diagnostics"] = {c: guarded(diagnose_run, ctx, c) for c in ("day", "night")}
    res["day_night_pairs"] = {fe: guarded(pair_check_run, ctx, fe)
                              for fe in (f.strip() for f in ctx.cfg.pair_frontends.split(",")) if fe}
    return res


def sand_section(ctx) -> dict:
    """Render (or reuse) the day and night runs, predict FeatNet maps for the paired frames, score."""
    from .bench_sections import predict_depth  # the bench's one way of running defeat.predict

    ck = ctx.need_checkpoint()
    gts = {c: SyntheticGT.read(ctx.synthetic(c)) for c in ("day", "night")}
    pairs = choose_pairs(gts["day"], gts["night"], ctx.cfg.feature_pairs)
    frames = sorted({p.a for p in pairs} | {p.b for p in pairs})
    images = ctx.work / "features" / "images"
    images.mkdir(parents=True, exist_ok=True)
    for old in images.iterdir():
        old.unlink()
    for cond, i in frames:  # one predict call for every frame: links, nothing copied
        (images / f"{cond}_{i:06d}.png").symlink_to(gts[cond].image_path(i).resolve())
    pred = predict_depth(ctx, ck, images, ctx.work / "features" / "predict", features=True)
    featdir = pred / "features_npy"
    if not featdir.is_dir():
        raise ValueError(f"{ck}: defeat.predict wrote no features_npy/ (a checkpoint without FeatNet?)")
    featmaps = {(c, i): np.load(featdir / f"{c}_{i:06d}.npy") for c, i in frames}
    res = score_pairs(pairs, gts, featmaps, ctx.cfg.feature_points, ctx.cfg.feature_negatives, ctx.cfg.seed)
    res["protocol"] = {"local_radius_px": LOCAL_RADIUS, "negatives": ctx.cfg.feature_negatives,
                       "frame_candidates": FRAME_CANDIDATES, "frame_exclude_px": FRAME_EXCLUDE_PX,
                       "points_per_pair": ctx.cfg.feature_points, "render_size": list(gts["day"].size),
                       "day_day_gap": 2}
    return res


# Keys of defeat.diagnose's JSON the bench keeps (the rest, config included, stays in its file).
DIAGNOSE_KEYS = ("positional_share", "descriptor_spread", "true_match_rate", "true_match_points", "min_flow_px",
                 "warp_scales", "feat_warp_curve", "feat_warp_argmin_scale", "photo_warp_curve",
                 "photo_warp_argmin_scale", "frames", "pairs", "size", "checkpoint")


def diagnose_run(ctx, condition: str) -> dict:
    """``python -m defeat.diagnose`` on the bench's rendered ``condition`` run; its JSON, trimmed."""
    ck = ctx.need_checkpoint()
    out = ctx.work / "features" / f"diagnose_{condition}.json"
    out.unlink(missing_ok=True)  # never read a previous run's file
    args = ["--checkpoint", ck, "--sequence", ctx.synthetic(condition), "--frames", ctx.cfg.diag_frames,
            "--out", out]
    if ctx.cfg.diag_size:
        args += ["--size", "x".join(str(v) for v in ctx.cfg.diag_size)]
    ctx.runner.module("defeat.diagnose", args, log=f"diagnose_{condition}")
    rec = json.loads(out.read_text())
    return {k: rec.get(k) for k in DIAGNOSE_KEYS} | {"json": str(out)}


def pair_check_run(ctx, frontend: str) -> dict:
    """``python -m slam.pair_check`` on the real RobotCar day/night pairs of the data root, one front end."""
    pairs_dir = ctx.data_root / "day_night_pairs"
    out = ctx.work / "features" / f"pair_check_{frontend}.json"
    out.unlink(missing_ok=True)
    args = ["--pairs-dir", pairs_dir, "--frontend", frontend, "--out", out]
    if frontend == "defeat":
        args += ["--checkpoint", ctx.need_checkpoint()]
    ctx.runner.module("slam.pair_check", args, log=f"pair_check_{frontend}")
    rec = json.loads(out.read_text())
    return {k: rec.get(k) for k in ("pairs", "working_size", "matching", "magsac", "checkpoint")}

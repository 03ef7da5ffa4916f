"""Has FeatNet learned appearance, or a code of pixel position? Diagnostics of one checkpoint.

    python -m defeat.diagnose --checkpoint C --sequence NAME [--data-root D] [--frames N] [--size HxW]
                              [--device auto] --out FILE.json

On a sequence with ground-truth depth and poses (the synthetic towns: ``synthetic_day``,
``synthetic_night`` or a rendered folder), FeatNet runs on N evenly spaced frames t and on
each t+1, at the checkpoint's trained size (or ``--size``; K is scaled with the frames).
Writes FILE.json with:

- ``positional_share``: fraction of the descriptor variance of the N frames that pixel position
  explains (near 1: a positional code);
- ``true_match_rate``: over ground-truth matches t -> t+1 (rendered depth and poses, occlusion
  check) that moved more than 5 px at the network size, how often the true match is closer in
  descriptor space than the same pixel of frame t+1;
- ``feat_warp_curve``: the feature-warp loss L_F (paper eq. 13, Psi of ``losses.photometric``)
  between frame t's features and frame t+1's warped by the ground-truth depth and the pose
  T_{t+1}_t with its translation times s, for each s of ``warp_scales``, and its argmin
  (a model that learned appearance: near 1; a positional code: 0); ``photo_warp_curve``, the
  same on the RGB images, is the control (its minimum must be at 1 for any model);
- ``descriptor_spread``: half the mean squared distance between two of the N frames' descriptors drawn at
  random (``eval.feature_diagnostics.descriptor_spread``; near 0: all in a narrow cone about one direction);
- ``depth_spearman`` and ``depth_abs_rel``: rank correlation of DispNet's depth with the rendered depth
  and its median-scaled abs_rel (depth under 80 m; the sky excluded), the mean over the N frames;
  ``depth_by_range``: the same abs_rel within bands of true depth (``edges_m``; each frame median-scaled as a
  whole), with each band's share of the scored pixels, so a model that is right in the middle distance and wrong
  up close shows it; ``pose_translation_cos``: cosine between PoseNet's translation for (t, t+1) and the true
  one, mean over the pairs (both at the trained size). A run whose depth and pose never bootstrapped shows Spearman and
  cosine near 0; ``pose_rotation_gain`` and ``pose_cycle_ratio`` (:mod:`defeat.pose_scores`): whether PoseNet
  follows a turn's rotation, and whether a pair read in reverse gets the inverse motion;
- ``patch_reference``: the same two feature scores of a descriptor nobody trained, the normalised 7x7 grey
  patch (:mod:`defeat.patch_reference`), on the same frames and matches: what plain local appearance reaches;
- the checkpoint, its config and the package version.

A checkpoint without FeatNet (the no-feat ablation) gets the depth and pose scores only (``features``: false).
`eval.feature_diagnostics` holds the bench's reference implementation of the two feature scores; this module
computes them on torch tensors pooled over the pairs, and the tests hold the two equal; depth is scored with
``eval.depth``'s protocol.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from eval.depth import compute_depth_metrics
from eval.feature_diagnostics import descriptor_spread

from . import __version__
from .checkpoint import CheckpointError, file_sha256
from .config import ConfigError
from .data.errors import DatasetError
from .data.registry import open_sequence
from .data.sequence import Sequence, scale_intrinsics
from .geometry import bilinear_sample, correspondence_map, correspondence_map_with_depth, pixel_grid
from .losses.photometric import psi
from .patch_reference import PATCH_RADIUS, patch_descriptors, streamed_positional_share
from .pose_scores import pose_scores
from .predict import DeFeatPredictor

WARP_SCALES = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0)
MIN_FLOW_PX = 5.0        # at the network size: below it the same pixel nearly is the true match
OCCLUSION_TOL = 0.05     # relative depth agreement of a match with frame t+1's depth (as eval.features)
BATCH = 8
MAX_EVAL_DEPTH = 80.0    # metres: depth scores leave out the sky and the far end (as eval.depth --max-depth 80)
DEPTH_BANDS = (0.0, 5.0, 10.0, 20.0, 40.0, MAX_EVAL_DEPTH)  # metres: bands of true depth for depth_by_range


# -- the two scores ----------------------------------------------------------------------------
def positional_share(desc: np.ndarray) -> float:
    """Between-pixel over total variance of descriptor maps ``desc`` (N, n, H, W), in [0, 1].

    ``N * sum_p ||mean_t F_t(p) - mu||^2 / sum_{t,p} ||F_t(p) - mu||^2``, mu the global mean
    descriptor; 0 when every descriptor is the same.
    """
    F = np.asarray(desc, dtype=np.float64)
    if F.ndim != 4 or F.shape[0] < 2:
        raise ValueError(f"need descriptor maps (N, n, H, W) of N >= 2 frames, got {F.shape}")
    centred = F - F.mean(axis=(0, 2, 3), keepdims=True)
    total = float(np.einsum("tchw,tchw->", centred, centred))
    if total <= 0.0:
        return 0.0
    per_pixel = centred.mean(axis=0)
    return F.shape[0] * float(np.einsum("chw,chw->", per_pixel, per_pixel)) / total


def gt_matches(depth_a: torch.Tensor, depth_b: torch.Tensor, K: torch.Tensor, T_b_a: torch.Tensor,
               occlusion_tol: float = OCCLUSION_TOL) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-truth matches of every pixel of frame a with depth, seen unoccluded in frame b.

    Args:
        depth_a, depth_b: (H, W) metres, 0 = no measurement.
        K: (3, 3) intrinsics at (H, W).
        T_b_a: (4, 4) maps camera a into camera b.
    Returns:
        src, dst: (P, 2) float64 pixel coordinates (u, v) in a and b. Kept: inside b, in front of it,
        and |z_b - depth_b[nearest pixel]| <= occlusion_tol * depth_b (nearest, not bilinear: an
        interpolated depth across an edge would invent a surface).
    """
    H, W = depth_a.shape
    pix, z, valid = correspondence_map_with_depth(depth_a.double()[None, None], T_b_a.double()[None],
                                                  K.double()[None])
    pix, z, valid = pix[0].reshape(-1, 2), z.reshape(-1), valid.reshape(-1) & (depth_a.reshape(-1) > 0)
    ui = pix[:, 0].round().clamp(0, W - 1).long()
    vi = pix[:, 1].round().clamp(0, H - 1).long()
    d_b = depth_b.double()[vi, ui]
    keep = valid & (d_b > 0) & ((z - d_b).abs() <= occlusion_tol * d_b)
    src = pixel_grid(1, H, W, dtype=torch.float64).reshape(-1, 2)
    return src[keep], pix[keep]


def _sample(f: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Bilinear descriptors (P, n) of a map ``f`` (n, H, W) at ``pts`` (P, 2) (u, v), border padding."""
    return bilinear_sample(f[None], pts[None, None].to(f.dtype))[0, :, 0].T


def true_match_counts(f_a: torch.Tensor, f_b: torch.Tensor, src: torch.Tensor, dst: torch.Tensor,
                      min_flow: float = MIN_FLOW_PX) -> tuple[int, int]:
    """(wins, considered): matches with ``|dst - src| > min_flow`` px where ``||f_a(src) - f_b(dst)||``
    is strictly below ``||f_a(src) - f_b(src)||``. f_a, f_b: (n, H, W); src, dst: (P, 2) (u, v)."""
    moved = (dst - src).norm(dim=1) > min_flow
    src, dst = src[moved], dst[moved]
    if len(src) == 0:
        return 0, 0
    d_a = _sample(f_a, src)
    wins = (d_a - _sample(f_b, dst)).norm(dim=1) < (d_a - _sample(f_b, src)).norm(dim=1)
    return int(wins.sum()), int(len(src))


# -- the warp curves ---------------------------------------------------------------------------
def scaled_translation(T: torch.Tensor, scales: tuple[float, ...]) -> torch.Tensor:
    """(S, 4, 4) copies of the transform ``T`` (4, 4) with its translation times each scale."""
    out = T.expand(len(scales), 4, 4).clone()
    out[:, :3, 3] *= torch.tensor(scales, dtype=T.dtype)[:, None]
    return out


def warp_errors(target: torch.Tensor, support: torch.Tensor, depth: torch.Tensor, K: torch.Tensor,
                T_s_t: torch.Tensor, scales: tuple[float, ...], alpha: float) -> tuple[torch.Tensor, int]:
    """Summed Psi of ``target`` against ``support`` warped into it, one sum per translation scale.

    Args:
        target, support: (C, H, W) feature maps or images of frames t and t+1.
        depth: (H, W) ground-truth depth of frame t (0: none); K: (3, 3) at (H, W).
        T_s_t: (4, 4) maps camera t into camera t+1.
    Returns:
        (S,) sums of the per-pixel error and the pixel count they cover: pixels with depth whose
        correspondence lies inside frame t+1 at *every* scale, so the curve compares one pixel set.
    """
    S = len(scales)
    d = depth.to(target.dtype)[None, None].expand(S, 1, *depth.shape)
    Ts = scaled_translation(T_s_t.double(), scales).to(target.dtype)
    pix, valid = correspondence_map(d, Ts, K.to(target.dtype)[None].expand(S, 3, 3))
    warped = bilinear_sample(support[None].expand(S, *support.shape), pix)
    err = psi(target[None].expand(S, *target.shape), warped, alpha)  # (S, 1, H, W)
    mask = valid.all(dim=0, keepdim=True) & (depth > 0)[None, None]
    return (err * mask).sum(dim=(1, 2, 3)), int(mask.sum())


# -- frames and the run ------------------------------------------------------------------------
def choose_frames(n_seq: int, n: int) -> np.ndarray:
    """``n`` evenly spaced frame indices t with t+1 inside a sequence of ``n_seq`` frames."""
    if n_seq < 3 or n < 2:
        raise ValueError(f"need a sequence of at least 3 frames and --frames >= 2 (got {n_seq} frames, --frames {n})")
    return np.unique(np.linspace(0, n_seq - 2, n).round().astype(int))


def load_frames(seq: Sequence, idx: list[int], size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Images (B, 3, h, w) float32 in [0, 1] (area-resized, as defeat.predict does) and ground-truth
    depth (B, h, w) float32 metres (nearest-resized: no depths blended across an edge)."""
    imgs, depths = [], []
    for i in idx:
        img, depth = seq.image(i), seq.depth(i)
        imgs.append(cv2.resize(img, size[::-1], interpolation=cv2.INTER_AREA) if img.shape[:2] != size else img)
        depths.append(cv2.resize(depth, size[::-1], interpolation=cv2.INTER_NEAREST_EXACT)
                      if depth.shape != size else depth)
    return torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).contiguous(), torch.from_numpy(np.stack(depths))


def _features(pred: DeFeatPredictor, images: torch.Tensor) -> torch.Tensor:
    return torch.cat([pred.features(images[i:i + BATCH]) for i in range(0, len(images), BATCH)]).float()


def frame_pairs(n_seq: int, n_frames: int) -> tuple[list[int], list[int], dict[int, int]]:
    """The pairs (t, t+1) scored on a sequence of ``n_seq`` frames: their first frames ``ts`` (:func:`choose_frames`),
    every frame to load ``idx`` (sorted) and each frame's row in the loaded batch ``pos``."""
    ts = choose_frames(n_seq, n_frames).tolist()
    idx = sorted(set(ts) | {t + 1 for t in ts})
    return ts, idx, {i: k for k, i in enumerate(idx)}


def relative_pose(seq: Sequence, t: int) -> torch.Tensor:
    """T_b_a (4, 4) float64 of the pair a = t, b = t+1 from the sequence's ground-truth poses."""
    return torch.from_numpy(np.linalg.inv(seq.poses[t + 1]) @ seq.poses[t])


def pair_matches(depths: torch.Tensor, K: torch.Tensor, seq: Sequence, ts: list[int], pos: dict[int, int]
                 ) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """:func:`gt_matches` (src, dst) of each pair (t, t + 1) of ``ts``, from the frames' ``depths`` (B, h, w)."""
    return [gt_matches(depths[pos[t]], depths[pos[t + 1]], K, relative_pose(seq, t)) for t in ts]


def match_scores(feats: torch.Tensor, depths: torch.Tensor, K: torch.Tensor, seq: Sequence, ts: list[int],
                 pos: dict[int, int], gt: list[tuple[torch.Tensor, torch.Tensor]] | None = None) -> dict:
    """The two feature diagnostics of any dense descriptor ``feats`` (B, n, h, w) of the frames ``pos`` (with
    ground-truth ``depths`` (B, h, w), K (3, 3) at that size): its positional share over the first frames of
    the pairs, and how often the true match beats the same pixel (flow > MIN_FLOW_PX), pooled over the pairs.
    ``gt``: the pairs' :func:`pair_matches`, when already computed."""
    wins = n = 0
    for t, (src, dst) in zip(ts, gt if gt is not None else pair_matches(depths, K, seq, ts, pos)):
        w, c = true_match_counts(feats[pos[t]], feats[pos[t + 1]], src, dst)
        wins, n = wins + w, n + c
    first = feats[[pos[t] for t in ts]].numpy()
    return {"positional_share": positional_share(first), "descriptor_spread": descriptor_spread(first),
            "true_match_rate": wins / n if n else None, "true_match_points": n}


def warp_sums(feats: torch.Tensor, images: torch.Tensor, depths: torch.Tensor, K: torch.Tensor,
              T_b_a: torch.Tensor, alpha: float) -> dict:
    """The poolable warp-error sums of one frame pair a = t, b = t+1 (``feats`` (2, n, h, w), ``images``
    (2, 3, h, w), ``depths`` (2, h, w), K (3, 3), T_b_a (4, 4)) over WARP_SCALES, and the pixels they cover."""
    f_err, pixels = warp_errors(feats[0], feats[1], depths[0], K, T_b_a, WARP_SCALES, alpha)
    p_err, _ = warp_errors(images[0], images[1], depths[0], K, T_b_a, WARP_SCALES, alpha)
    return {"feat": f_err.double(), "photo": p_err.double(), "pixels": pixels}


def average_ranks(x: np.ndarray) -> np.ndarray:
    """0-based ranks of a 1-D sample, tied values sharing the mean of their ranks."""
    values, counts = np.unique(x, return_counts=True)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return (starts + (counts - 1) / 2.0)[np.searchsorted(values, x)]


def rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation of two 1-D samples, ties at their mean rank (0 if either is constant:
    a flat depth map must not inherit the order of the pixels it was read in)."""
    ra = average_ranks(np.asarray(a, np.float64))
    rb = average_ranks(np.asarray(b, np.float64))
    ra -= ra.mean()
    rb -= rb.mean()
    den = np.sqrt((ra * ra).sum() * (rb * rb).sum())
    return float((ra * rb).sum() / den) if den > 0 else 0.0


def depth_scores(pred_depth: np.ndarray, gt_depth: np.ndarray, max_depth: float = MAX_EVAL_DEPTH) -> tuple[float, float]:
    """(Spearman, median-scaled abs_rel) of one (h, w) depth map against the ground truth.

    abs_rel follows the bench's protocol (:func:`eval.depth.compute_depth_metrics`, no crop: the prediction
    is clipped to the evaluated range after median scaling), so the two report the same figure.
    """
    m = (gt_depth > 0) & (gt_depth < max_depth) & np.isfinite(pred_depth)
    rho = rank_correlation(pred_depth[m], gt_depth[m])
    safe = np.where(np.isfinite(pred_depth), pred_depth, 1.0)  # non-finite pixels lie outside the scored set
    rel = compute_depth_metrics(np.where(m, safe, 1.0), np.where(m, gt_depth, 0.0), crop=None,
                                max_depth=max_depth)["abs_rel"]
    return rho, rel


def depth_range_sums(pred_depth: np.ndarray, gt_depth: np.ndarray, edges: tuple[float, ...] = DEPTH_BANDS
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Per band of true depth ``[edges[i], edges[i + 1])``: scored pixels (n_bands,) and the sum of their abs_rel
    (n_bands,), the prediction median-scaled over the whole frame and clipped as :func:`depth_scores` does
    (pixels at or beyond the last edge, or without depth, are left out)."""
    max_depth = float(edges[-1])
    m = (gt_depth > 1e-3) & (gt_depth < max_depth) & np.isfinite(pred_depth)
    g, p = gt_depth[m].astype(np.float64), pred_depth[m].astype(np.float64)
    if g.size == 0:
        return np.zeros(len(edges) - 1), np.zeros(len(edges) - 1)
    p = np.clip(p * (np.median(g) / np.median(p)), 1e-3, max_depth)
    band = np.searchsorted(np.asarray(edges, np.float64), g, side="right") - 1
    n = np.bincount(band, minlength=len(edges) - 1)[: len(edges) - 1]
    rel = np.bincount(band, weights=np.abs(p - g) / g, minlength=len(edges) - 1)[: len(edges) - 1]
    return n.astype(np.float64), rel


def _by_range(pred_depths: list[np.ndarray], gt_depths: list[np.ndarray]) -> dict:
    """:func:`depth_range_sums` pooled over frames: each band's share of the pixels and its mean abs_rel."""
    sums = [depth_range_sums(p, g) for p, g in zip(pred_depths, gt_depths)]
    n, rel = sum(s[0] for s in sums), sum(s[1] for s in sums)
    return {"edges_m": list(DEPTH_BANDS), "share": (n / max(n.sum(), 1)).tolist(),
            "abs_rel": [float(r / c) if c else None for r, c in zip(rel, n)]}


def geometry_scores(pred: DeFeatPredictor, images: torch.Tensor, depths: torch.Tensor, pairs: list[tuple[int, int]],
                    T_true: list[np.ndarray]) -> dict:
    """Depth (``depth_spearman``, ``depth_abs_rel``, ``depth_by_range``) of ``images`` and PoseNet's translation
    direction (``pose_translation_cos``) for each (a, b) of ``pairs`` against ``T_true`` (T_b_a)."""
    depth = torch.cat([pred.depth_and_features(images[i:i + BATCH])[0] for i in range(0, len(images), BATCH)])
    pd, gd = [d[0].float().numpy() for d in depth], [g.numpy() for g in depths]
    scores = np.array([depth_scores(p, g) for p, g in zip(pd, gd)])
    a, b = zip(*pairs)
    T = pred.relative_pose(images[list(a)], images[list(b)])
    T_rev = pred.relative_pose(images[list(b)], images[list(a)])
    t, tg = T[:, :3, 3], np.stack([x[:3, 3] for x in T_true])
    cos = (t * tg).sum(1) / np.maximum(np.linalg.norm(t, axis=1) * np.linalg.norm(tg, axis=1), 1e-12)
    return {"depth_spearman": float(scores[:, 0].mean()), "depth_abs_rel": float(scores[:, 1].mean()),
            "depth_by_range": _by_range(pd, gd), "pose_translation_cos": float(cos.mean()),
            **pose_scores(T, T_rev, np.stack(T_true))}


def diagnose(pred: DeFeatPredictor, seq: Sequence, n_frames: int, size: tuple[int, int]) -> dict:
    """All diagnostics of ``pred`` on ``seq`` at network size ``size`` (h, w) (see the module docstring).

    Counts and error sums are pooled over the pairs (every match and pixel weighs the same).
    """
    if seq.poses is None or seq.depth_loader is None:
        raise DatasetError(seq.root, f"sequence {seq.name!r} has no ground-truth depth and poses",
                           "use a synthetic sequence (synthetic_day, synthetic_night or a rendered folder)")
    ts, idx, pos = frame_pairs(len(seq), n_frames)
    if not pred.has_features:  # the no-feat ablation: depth and pose only
        images, depths = load_frames(seq, idx, pred.trained_size)
        return {"frames": ts, "pairs": len(ts), "features": False, **_geometry(pred, images, depths, seq, ts, pos)}
    images, depths = load_frames(seq, idx, size)
    feats = _features(pred, images)
    K = torch.from_numpy(scale_intrinsics(seq.K, seq.size, size))
    alpha = float(pred.cfg["loss"]["alpha"])
    sums = [warp_sums(feats[[pos[t], pos[t + 1]]], images[[pos[t], pos[t + 1]]], depths[[pos[t], pos[t + 1]]], K,
                      relative_pose(seq, t), alpha) for t in ts]
    # Depth and pose are scored at the trained size: a --size for FeatNet may be too small for DispNet.
    same = tuple(size) == tuple(pred.trained_size)
    g_images, g_depths = (images, depths) if same else load_frames(seq, idx, pred.trained_size)
    geometry = _geometry(pred, g_images, g_depths, seq, ts, pos)
    total = {k: sum(s[k] for s in sums) for k in sums[0]}
    f_curve = (total["feat"] / max(total["pixels"], 1)).tolist()
    p_curve = (total["photo"] / max(total["pixels"], 1)).tolist()
    gt = pair_matches(depths, K, seq, ts, pos)
    return {**match_scores(feats, depths, K, seq, ts, pos, gt), "patch_reference": _patch_scores(images, ts, pos, gt),
            "warp_scales": list(WARP_SCALES), "feat_warp_curve": f_curve,
            "feat_warp_argmin_scale": WARP_SCALES[int(np.argmin(f_curve))],
            "photo_warp_curve": p_curve, "photo_warp_argmin_scale": WARP_SCALES[int(np.argmin(p_curve))],
            "warp_pixels": total["pixels"], "frames": ts, "pairs": len(ts), "size": list(size),
            "K": K.tolist(), "min_flow_px": MIN_FLOW_PX, "occlusion_tol": OCCLUSION_TOL, "alpha": alpha, **geometry}


def _patch_scores(images: torch.Tensor, ts: list[int], pos: dict[int, int],
                  gt: list[tuple[torch.Tensor, torch.Tensor]]) -> dict:
    """:func:`match_scores` of the normalised grey patch (:mod:`defeat.patch_reference`), its maps made a pair at
    a time (those of all frames at once would take hundreds of MB) and its share accumulated."""
    share = streamed_positional_share(patch_descriptors(images[pos[t]:pos[t] + 1])[0] for t in ts)
    wins = n = 0
    for t, (src, dst) in zip(ts, gt):
        f = patch_descriptors(images[[pos[t], pos[t + 1]]])
        w, c = true_match_counts(f[0], f[1], src, dst)
        wins, n = wins + w, n + c
    side = 2 * PATCH_RADIUS + 1
    return {"descriptor": f"normalised {side}x{side} grey patch", "positional_share": share,
            "true_match_rate": wins / n if n else None}


def _geometry(pred: DeFeatPredictor, images: torch.Tensor, depths: torch.Tensor, seq: Sequence, ts: list[int],
              pos: dict[int, int]) -> dict:
    """:func:`geometry_scores` of the pairs (t, t + 1), the networks at their trained size."""
    run_size = pred.input_size
    pred.set_input_size(None)
    try:
        return geometry_scores(pred, images, depths, [(pos[t], pos[t + 1]) for t in ts],
                               [relative_pose(seq, t).numpy() for t in ts])
    finally:
        pred.set_input_size(run_size)


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 96x320, got {text!r}") from None
    return h, w


def run(args: argparse.Namespace) -> dict:
    """Load, diagnose and write ``args.out``; returns the record."""
    pred = DeFeatPredictor.from_checkpoint(args.checkpoint, args.device)
    size = tuple(args.size or pred.trained_size)
    pred.set_input_size(size)
    seq = open_sequence(args.sequence, args.data_root)
    record = diagnose(pred, seq, args.frames, size)
    record.update(sequence=str(args.sequence), sequence_root=str(seq.root), condition=seq.condition,
                  checkpoint=str(Path(args.checkpoint).resolve()), checkpoint_sha256=file_sha256(args.checkpoint),
                  trained_size=list(pred.trained_size), version=__version__, config=pred.cfg)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=2))
    return record


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m defeat.diagnose", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--sequence", required=True, help="a sequence with ground-truth depth and poses "
                                                     "(synthetic_day, synthetic_night, or a rendered folder)")
    p.add_argument("--data-root", default=None)
    p.add_argument("--frames", type=int, default=20, help="evenly spaced frames t (each paired with t+1)")
    p.add_argument("--size", type=_size, default=None, help="network input HxW (default: the trained size)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--out", required=True, help="JSON file to write")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        r = run(args)
    except (CheckpointError, ConfigError, DatasetError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    geometry = (f"depth Spearman {r['depth_spearman']:.3f}, abs_rel {r['depth_abs_rel']:.3f}; PoseNet translation "
                f"cosine {r['pose_translation_cos']:.3f}; wrote {args.out}")
    br = r["depth_by_range"]
    bands = ", ".join(f"{lo:g}-{hi:g} m {'n/a' if a is None else f'{a:.3f}'} ({w:.0%})"
                      for lo, hi, a, w in zip(br["edges_m"], br["edges_m"][1:], br["abs_rel"], br["share"]))
    if r.get("features") is False:
        print(f"{r['sequence']} ({r['pairs']} pairs, no FeatNet): {geometry}\n  abs_rel by true depth: {bands}")
        return 0
    tmr = "n/a" if r["true_match_rate"] is None else f"{r['true_match_rate']:.3f}"
    print(f"{r['sequence']} ({r['pairs']} pairs, {r['size'][0]}x{r['size'][1]}): positional share "
          f"{r['positional_share']:.3f}, true match beats same pixel {tmr} of {r['true_match_points']}, "
          f"spread {r['descriptor_spread']:.3f}, "
          f"L_F argmin s = {r['feat_warp_argmin_scale']:g} (L_P {r['photo_warp_argmin_scale']:g}); {geometry}")
    ref = r["patch_reference"]
    ref_tmr = "n/a" if ref["true_match_rate"] is None else f"{ref['true_match_rate']:.3f}"
    print(f"  reference, {ref['descriptor']} (not trained): positional share {ref['positional_share']:.3f}, "
          f"true match beats same pixel {ref_tmr}")
    print(f"  abs_rel by true depth (share of pixels): {bands}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

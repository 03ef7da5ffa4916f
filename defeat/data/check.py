"""``python -m defeat.data check``: what a sequence holds, or exactly what is missing and how to get it.

``check`` decodes every frame and lists each that fails to decode or differs in size (exit 1).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from common.cli import guarded

from .errors import DatasetError
from .registry import list_sequences, open_sequence, resolve_data_root
from .sequence import Sequence


def bad_frames(seq: Sequence) -> list[dict]:
    """Decode every frame (decoding is otherwise lazy); one ``{frame, path, problem}`` for each that
    fails to decode or differs in size from the sequence's resolution. Why every frame: a truncated
    or resized frame in the middle would otherwise surface only deep into a training or SLAM run."""
    out = []
    want = tuple(int(x) for x in seq.size)
    for i, path in enumerate(seq.image_paths):
        try:
            img = seq.image(i)
        except (DatasetError, OSError, ValueError, cv2.error) as e:
            out.append({"frame": i, "path": str(path), "problem": getattr(e, "problem", str(e))})
            continue
        if tuple(img.shape[:2]) != want:
            out.append({"frame": i, "path": str(path),
                        "problem": f"{img.shape[1]}x{img.shape[0]}, expected {want[1]}x{want[0]}"})
    return out


def validate(seq: Sequence) -> None:
    """Decode every frame and check its size.

    Raises:
        DatasetError naming the first file that fails to decode or has the wrong size, and how many do.
    """
    bad = bad_frames(seq)
    if bad:
        first = bad[0]
        raise DatasetError(first["path"], f"{len(bad)} of {len(seq)} frames fail to decode or differ in size; "
                           f"first: frame {first['frame']}: {first['problem']}",
                           "re-extract or re-download those frames (all frames of a sequence must have one resolution)")


def summarize(seq: Sequence) -> dict:
    """Facts about an opened sequence, for people (``format_report``) and machines (``--json``)."""
    K = seq.K
    span = float(seq.timestamps[-1] - seq.timestamps[0]) if len(seq) > 1 else 0.0
    out = {
        "ok": True, "sequence": seq.name, "root": str(seq.root), "frames": len(seq),
        "height": int(seq.size[0]), "width": int(seq.size[1]),
        "intrinsics": {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])},
        "ground_truth": {"poses": seq.has_poses, "depth": seq.depth_loader is not None},
        "condition": seq.condition, "duration_s": span,
    }
    if seq.has_poses:
        centres = seq.poses[:, :3, 3]
        out["path_length_m"] = float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum())
    for key in ("dataset", "camera", "poses_file", "pose_source", "lidar", "undistorted", "dropped_frames"):
        if key in seq.meta:
            out[key] = seq.meta[key]
    return out


def check(name: str, data_root: Optional[str | Path] = None, decode: bool = True) -> dict:
    """Open ``name`` and report; never raises for a data problem (``ok`` is False instead)."""
    root = resolve_data_root(data_root)
    try:
        seq = open_sequence(name, root)
    except DatasetError as e:
        return {"ok": False, "sequence": name, "data_root": str(root), "problem": e.problem,
                "looked_at": str(e.path), "how_to_get": e.hint}
    bad = bad_frames(seq) if decode else []
    if bad:
        return {"ok": False, "sequence": name, "data_root": str(root), "frames": len(seq),
                "problem": f"{len(bad)} of {len(seq)} frames fail to decode or differ in size",
                "looked_at": bad[0]["path"], "bad_frames": bad,
                "how_to_get": "re-extract or re-download those frames (all frames of a sequence share one resolution)"}
    out = summarize(seq)
    out["data_root"] = str(root)
    return out


def format_report(rep: dict, max_frames: int = 20) -> str:
    if not rep["ok"]:
        text = (f"{rep['sequence']}: MISSING OR BROKEN\n  problem:    {rep['problem']}\n"
                f"  looked at:  {rep['looked_at']}\n  data root:  {rep['data_root']}\n"
                f"  how to fix: {rep['how_to_get'] or '-'}")
        bad = rep.get("bad_frames", [])
        lines = [f"    frame {b['frame']}: {b['path']}: {b['problem']}" for b in bad[:max_frames]]
        if len(bad) > max_frames:
            lines.append(f"    ... and {len(bad) - max_frames} more (--json lists all)")
        return "\n".join([text] + (["  bad frames:"] + lines if lines else []))
    k = rep["intrinsics"]
    gt = [g for g, present in rep["ground_truth"].items() if present]
    lines = [f"{rep['sequence']}: OK ({rep['root']})",
             f"  frames:       {rep['frames']} ({rep['duration_s']:.1f} s)",
             f"  resolution:   {rep['width']}x{rep['height']}",
             f"  intrinsics:   fx={k['fx']:.4f} fy={k['fy']:.4f} cx={k['cx']:.4f} cy={k['cy']:.4f}",
             f"  ground truth: {', '.join(gt) if gt else 'none'}"
             + (f" (path {rep['path_length_m']:.1f} m)" if "path_length_m" in rep else ""),
             f"  condition:    {rep['condition']}"]
    return "\n".join(lines)


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m defeat.data", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p_check = sub.add_parser("check", help="report what a sequence holds or what is missing")
    p_check.add_argument("--sequence", required=True, help="registered name or folder")
    p_check.add_argument("--data-root", default=None,
                         help="dataset folder (default: $DEFEAT_DATA_ROOT, then data_root of configs/sequences.yaml)")
    p_check.add_argument("--json", action="store_true", help="print one JSON object")
    p_check.add_argument("--no-decode", action="store_true", help="skip decoding every frame")
    sub.add_parser("list", help="list registered sequence names")
    args = parser.parse_args(argv)
    return guarded(lambda: _main(args))


def _main(args: argparse.Namespace) -> int:
    if args.command == "list":
        print("\n".join(list_sequences()))
        return 0
    rep = check(args.sequence, args.data_root, decode=not args.no_decode)
    print(json.dumps(rep, indent=2) if args.json else format_report(rep))
    return 0 if rep["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())

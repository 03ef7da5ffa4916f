"""CLI: `python -m eval.trajectory --gt G --est E [--format ...] [--align ...] [--json] [--plot out.png]`."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from common.cli import check_out_file, guarded, nonneg_float, positive_float

from .align import ALIGN_MODES
from .decompose import decompose
from .evaluate import FORMATS, METRIC_KEYS, evaluate_files
from .plot import plot_trajectories


PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.trajectory",
                                description="ATE, RPE and KITTI drift of an estimated trajectory.")
    p.add_argument("--gt", required=True, help="ground-truth file (KITTI, TUM or EuRoC csv)")
    p.add_argument("--est", required=True, help="estimated trajectory file")
    p.add_argument("--format", choices=FORMATS, default="auto",
                   help="file format (default: from the extension / column count)")
    p.add_argument("--align", choices=ALIGN_MODES, default="sim3", help="alignment (default sim3)")
    p.add_argument("--delta", type=positive_float, default=1.0,
                   help="RPE step, > 0 (default 1; a whole number with --delta-unit frames)")
    p.add_argument("--delta-unit", choices=("frames", "m"), default="frames", help="unit of --delta")
    p.add_argument("--max-diff", type=nonneg_float, default=0.01, help="max timestamp difference, seconds (>= 0)")
    p.add_argument("--allow-duplicate-stamps", action="store_true",
                   help="keep TUM/EuRoC rows that repeat a timestamp (each matched on its own, as evo does); "
                        "refused by default")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--plot", default=None, help="write a PNG of the trajectories here")
    p.add_argument("--decompose", action="store_true",
                   help="also the ATE with the step lengths, rotations or translations taken from the ground truth "
                        "(eval.trajectory.decompose: which part of the error dominates)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return guarded(lambda: _main(args))


def _main(args: argparse.Namespace) -> int:
    if args.delta_unit == "frames" and args.delta != int(args.delta):
        raise ValueError(f"--delta {args.delta:g} with --delta-unit frames: give a whole number of frames")
    if args.plot:  # before any work
        check_out_file(args.plot, "--plot")
        if Path(args.plot).suffix.lower() not in PLOT_SUFFIXES:
            raise ValueError(f"--plot {args.plot}: give a file ending in {', '.join(PLOT_SUFFIXES)}")
    res = evaluate_files(args.gt, args.est, args.format, args.align, args.delta, args.delta_unit,
                         args.max_diff, args.allow_duplicate_stamps)
    if args.plot:
        plot_trajectories(res.gt, res.est_aligned, args.plot, title=f"{Path(args.est).name} ({args.align})",
                          errors=res.ate)
    out = {k: res.metrics[k] for k in METRIC_KEYS}
    if args.decompose:
        # the matched pairs evaluate_files already read; each variant is aligned again, and the
        # alignment changes neither the relative rotations nor the step directions it rebuilds from
        parts = decompose(res.gt, res.est_aligned, args.align)
        out.update({f"ate_rmse_{k}": v for k, v in parts.items() if k != "as_is"})
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            print(f"{k:37s} {'n/a' if v is None else (f'{v:.6g}' if isinstance(v, float) else v)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

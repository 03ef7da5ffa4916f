"""CLI: `python -m eval.trajectory --gt G --est E [--format ...] [--align ...] [--json] [--plot out.png]`."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..errors import EvalInputError
from .align import ALIGN_MODES
from .decompose import decompose
from .evaluate import FORMATS, METRIC_KEYS, evaluate_files
from .plot import plot_trajectories


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.trajectory",
                                description="ATE, RPE and KITTI drift of an estimated trajectory.")
    p.add_argument("--gt", required=True, help="ground-truth file (KITTI, TUM or EuRoC csv)")
    p.add_argument("--est", required=True, help="estimated trajectory file")
    p.add_argument("--format", choices=FORMATS, default="auto",
                   help="file format (default: from the extension / column count)")
    p.add_argument("--align", choices=ALIGN_MODES, default="sim3", help="alignment (default sim3)")
    p.add_argument("--delta", type=float, default=1.0, help="RPE step (default 1)")
    p.add_argument("--delta-unit", choices=("frames", "m"), default="frames", help="unit of --delta")
    p.add_argument("--max-diff", type=float, default=0.01, help="max timestamp difference, seconds")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--plot", default=None, help="write a PNG of the trajectories here")
    p.add_argument("--decompose", action="store_true",
                   help="also the ATE with the step lengths, rotations or translations taken from the ground truth "
                        "(eval.trajectory.decompose: which part of the error dominates)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        res = evaluate_files(args.gt, args.est, args.format, args.align, args.delta, args.delta_unit,
                             args.max_diff)
    except EvalInputError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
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

"""Command line: ``python -m defeat.data.synthetic --out DIR --frames N --condition day|night --seed S``."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.cli import finite_float, guarded, nonneg_int, positive_int, size_hw

from .storage import CONDITIONS, check_out, timed_generate


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m defeat.data.synthetic", description=__doc__)
    ap.add_argument("--out", type=Path, required=True,
                    help="folder to write: new, empty, or an earlier render (replaced); anything else is refused")
    ap.add_argument("--frames", type=positive_int, default=300)
    ap.add_argument("--condition", choices=CONDITIONS, default="day")
    ap.add_argument("--seed", type=nonneg_int, default=0)
    ap.add_argument("--size", type=size_hw, default=(192, 640), help="HxW, e.g. 192x640 (both >= 8)")
    ap.add_argument("--start-offset-m", type=finite_float, default=None, help="start further along the loop")
    ap.add_argument("--lateral-offset-m", type=finite_float, default=None,
                    help="drive this far left of the lane centre")
    ap.add_argument("--motion-blur", type=finite_float, default=None,
                    help="shutter fraction of the frame interval, in [0, 1]")
    ap.add_argument("--no-glare", action="store_true", help="switch off night glare")
    args = ap.parse_args(argv)
    return guarded(lambda: _main(args))


def _main(args: argparse.Namespace) -> int:
    opts = {k: v for k, v in (("start_offset_m", args.start_offset_m), ("lateral_offset_m", args.lateral_offset_m),
                              ("motion_blur", args.motion_blur)) if v is not None}
    if args.no_glare:
        opts["glare"] = False
    check_out(args.out)
    out, secs = timed_generate(args.out, args.frames, args.condition, args.seed, args.size, progress=True, **opts)
    print(f"wrote {args.frames} {args.condition} frames ({args.size[0]}x{args.size[1]}, seed {args.seed}) "
          f"to {out} in {secs:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

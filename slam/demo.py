"""The main job on the embedded default: a synthetic day run, then the night run relocalised in it.

    python -m slam.demo [--out runs/slam_demo] [--checkpoint defeat/assets/demo_xdomain.pt] [--max-frames N] [--no-rerun]

Renders the synthetic town by day and by night on first use (cached), maps the day run,
then tracks the night run against the saved day session so that it lands in the day
run's frame through verified cross-session closures.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from common.cli import positive_int

from . import run


def _render(name: str, data_root: str | None) -> str:
    from defeat.data.registry import open_sequence

    return open_sequence(name, data_root).name


def _render_both(data_root: str | None) -> None:
    """Render (or find cached) the day and the night world at once: the renderer is mostly one
    numpy thread, so on a cold cache two processes shorten the wait (docs/experiments.md)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("spawn")) as pool:
        for f in [pool.submit(_render, name, data_root) for name in ("synthetic_day", "synthetic_night")]:
            f.result()  # a DatasetError from a worker is raised here, naming the path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m slam.demo", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/slam_demo", help="output folder (day/ and night/ inside)")
    p.add_argument("--checkpoint", default=None, help="DeFeat checkpoint (default: the committed demo model)")
    p.add_argument("--max-frames", type=positive_int, default=None, help="frames per run (default: all 300)")
    p.add_argument("--data-root", default=None)
    p.add_argument("--no-rerun", action="store_true", help="no rerun recordings (day/run.rrd, night/run.rrd)")
    args = p.parse_args(argv)
    out = Path(args.out)
    common = ["--frontend", "defeat", "--map"] + (["--rerun"] if _want_recordings(args.no_rerun) else [])
    for flag, value in (("--checkpoint", args.checkpoint), ("--max-frames", args.max_frames),
                        ("--data-root", args.data_root)):
        if value is not None:
            common += [flag, str(value)]
    t0 = time.perf_counter()
    _render_both(args.data_root)
    print("== 1/2: synthetic_day (reference map) ==", flush=True)
    rc = run.main(["--sequence", "synthetic_day", "--out", str(out / "day"), *common])
    if rc:
        return rc
    print("\n== 2/2: synthetic_night, relocalised against the day run ==", flush=True)
    rc = run.main(["--sequence", "synthetic_night", "--out", str(out / "night"),
                   "--reference", str(out / "day"), *common])
    if rc:
        return rc
    night = json.loads((out / "night" / "metrics.json").read_text())
    print(f"\ndemo finished in {time.perf_counter() - t0:.0f} s. Night run: "
          f"ATE (Sim3) {night.get('ate_sim3', float('nan')):.3f} m, "
          f"{night['cross_session_closures']} cross-session and {night['loop_closures']} loop closures.")
    print(f"trajectory: {out / 'night' / 'trajectory.kitti.txt'} (and .tum.txt)\n"
          f"plot:       {out / 'night' / 'trajectory.png'}\n"
          f"metrics:    {out / 'night' / 'metrics.json'}\n"
          f"map:        {out / 'night' / 'map.ply'} (day map: {out / 'day' / 'map.ply'})")
    if (out / "night" / "run.rrd").is_file():
        print(f"3D view:    python -m slam.view {out / 'night'} (and {out / 'day'})")
    return 0


def _want_recordings(refused: bool) -> bool:
    """The demo records both runs for the viewer when the view extra is installed (a note otherwise)."""
    if refused:
        return False
    try:
        import rerun  # noqa: F401
    except ImportError:
        print('note: no rerun recordings (pip install -e ".[view]" for python -m slam.view)', flush=True)
        return False
    return True


if __name__ == "__main__":
    sys.exit(main())

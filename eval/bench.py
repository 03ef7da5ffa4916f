"""One benchmark run on one machine: speed, accuracy, the "no feat" ablation and features in one table.

    python -m eval.bench [--quick] [--json] [--out DIR] [--checkpoint C] [--checkpoint-nofeat C]
                         [--data-root DIR] [--data-cache DIR] [--sections a,b,...] [--set KEY=VALUE]

Sections (all but multisession by default):
  speed     bare DeFeat forward frames/s (``defeat.profile``) against SLAM end-to-end frames/s at the
            same resolution (``slam.run`` metrics.json), and one training step against the bare
            forward+backward of the three networks;
  long      per-frame cost at two frames of a long synthetic drive at the network size (must not grow);
  accuracy  ATE (Sim(3)) and RPE on kitti_07, synthetic_day and synthetic_night for the defeat, orb,
            sift and xfeat front ends (xfeat: the ``[xfeat]`` extra) and PoseNet alone (``defeat.profile vo``);
  ablation  full vs "no feat" checkpoint: depth abs_rel / a1 by day and by night (median scaling, no crop,
            1e-3..80 m) and ATE by night;
  features  SAND AUC (global, local) of FeatNet, ORB and SIFT descriptors, day-to-day and day-to-night;
            FeatNet's positional-code diagnostics by day and night (``defeat.diagnose``: positional share
            of the descriptor variance, true match beating the same pixel, the L_F argmin scale) and
            F-matrix inliers of real RobotCar day/night pairs, same vs other place (``slam.pair_check``);
  multisession (only when asked, it is the slowest: ``--sections multisession``) per RANSAC seed
            (``slam_seeds``), the synthetic night run alone and against that seed's day run: ATE, closures.

`eval` imports neither `defeat` nor `slam`: everything runs through their CLIs and their files.
Writes DIR/bench.json (results, config, git commit, version, machine, date), DIR/bench.md (the
Markdown table) and DIR/logs/ (one log per CLI run); prints the table (or the JSON with --json).
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

from .bench_features import section_features
from .bench_report import build_rows, format_markdown, format_table, provenance_line
from .bench_runner import REPO, Runner
from .bench_sections import (FRONTENDS, BenchConfig, BenchContext, guarded, section_ablation, section_accuracy,
                             section_long, section_multisession, section_profile, section_speed)

SECTIONS = ("speed", "long", "accuracy", "ablation", "features", "multisession")
DEFAULT_SECTIONS = SECTIONS[:-1]  # multisession is nine 300-frame runs: asked for by name
DEFAULT_CHECKPOINT = REPO / "defeat" / "assets" / "demo.pt"
DEFAULT_CHECKPOINT_NOFEAT = REPO / "defeat" / "assets" / "demo_nofeat.pt"
DEFAULT_DATA_ROOT = REPO / ".." / "shared" / "data"


def git_info() -> dict | None:
    """Commit and whether the tree has local changes (read-only git calls), or None outside a checkout."""
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=10)
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                                capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if commit.returncode != 0:
        return None
    return {"commit": commit.stdout.strip(), "dirty": bool(status.stdout.strip())}


def package_version() -> str:
    try:
        return metadata.version("defeat-slam")
    except metadata.PackageNotFoundError:
        return "unknown"


def machine_info() -> dict:
    return {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
            "python": platform.python_version(), "omp_num_threads": os.environ.get("OMP_NUM_THREADS")}


def run_sections(ctx: BenchContext, wanted: tuple[str, ...]) -> tuple[dict, dict]:
    """Run the wanted sections in dependency order; returns (results, seconds per section)."""
    res, secs = {}, {}

    def timed(name, fn, *args):
        t0 = time.perf_counter()
        res[name] = guarded(fn, *args)
        secs[name] = time.perf_counter() - t0
        print(f"[bench] {name}: {secs[name]:.0f} s" + (f" ({res[name]['error'][:120]})" if "error" in res[name]
                                                        else ""), file=sys.stderr, flush=True)

    profile = None
    if "speed" in wanted or "long" in wanted:
        timed("profile", section_profile, ctx)
        profile = res.pop("profile")
    if "accuracy" in wanted:
        timed("accuracy", section_accuracy, ctx)
    elif "speed" in wanted:  # the speed section needs only the defeat runs' frames/s
        timed("accuracy", section_accuracy, dataclasses.replace(ctx, frontends=("defeat",)))
    if "speed" in wanted:
        res["speed"] = profile if "error" in profile else section_speed(ctx, profile, res["accuracy"])
        secs["speed"] = secs.pop("profile")
    if "accuracy" not in wanted:
        res.pop("accuracy", None)
    if "long" in wanted:
        size = None if profile is None or "error" in profile else profile.get("size")
        timed("long", section_long, ctx, size)
    if "ablation" in wanted:
        timed("ablation", section_ablation, ctx)
    if "features" in wanted:
        timed("features", section_features, ctx)
    if "multisession" in wanted:
        timed("multisession", section_multisession, ctx)
    return res, secs


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.bench", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer frames and pairs (about 10 minutes on 2 cores)")
    p.add_argument("--json", action="store_true", help="print the result JSON instead of the table")
    p.add_argument("--out", default="runs/bench", help="output folder (default runs/bench)")
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="full DeFeat checkpoint")
    p.add_argument("--checkpoint-nofeat", default=str(DEFAULT_CHECKPOINT_NOFEAT), help='"no feat" ablation checkpoint')
    p.add_argument("--data-root", default=str(DEFAULT_DATA_ROOT), help="real data root (kitti_07)")
    p.add_argument("--data-cache", default=None, help="rendered synthetic worlds (default OUT/../bench_data)")
    p.add_argument("--sections", default=",".join(DEFAULT_SECTIONS),
                   help=f"comma list of {', '.join(SECTIONS)} (default: all but multisession)")
    p.add_argument("--frontends", default=",".join(FRONTENDS), help=f"accuracy front ends ({','.join(FRONTENDS)})")
    p.add_argument("--long-frontend", choices=[f for f in FRONTENDS if f != "posenet"], default=None,
                   help="front end of the long drive (default defeat with a checkpoint, else orb)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="change one size of the run, e.g. --set synth_frames=100 --set long_probes=100,1000")
    p.add_argument("--timeout", type=float, default=3600.0, help="seconds any one CLI run may take")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    wanted = tuple(s.strip() for s in a.sections.split(",") if s.strip())
    frontends = tuple(s.strip() for s in a.frontends.split(",") if s.strip())
    bad = [s for s in wanted if s not in SECTIONS] + [f for f in frontends if f not in FRONTENDS]
    if bad or not wanted:
        print(f"error: unknown section/front end {bad} (sections: {', '.join(SECTIONS)}; "
              f"front ends: {', '.join(FRONTENDS)})", file=sys.stderr)
        return 2
    out = Path(a.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    try:
        cfg = BenchConfig.preset(a.quick).with_overrides(a.overrides)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    ctx = BenchContext(cfg=cfg, runner=Runner(out / "logs", timeout=a.timeout), out=out,
                       data_root=Path(a.data_root).resolve(),
                       cache=Path(a.data_cache).resolve() if a.data_cache else out.parent / "bench_data",
                       checkpoint=Path(a.checkpoint).resolve(), checkpoint_nofeat=Path(a.checkpoint_nofeat).resolve(),
                       frontends=frontends, long_frontend=a.long_frontend)
    t0 = time.perf_counter()
    started = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    sections, seconds = run_sections(ctx, wanted)
    meta = {"version": package_version(), "git": git_info(), "machine": machine_info(), "date": started,
            "seconds": time.perf_counter() - t0, "section_seconds": seconds,
            "config": {**dataclasses.asdict(cfg), "sections": list(wanted), "frontends": list(frontends),
                       "checkpoint": str(ctx.checkpoint), "checkpoint_nofeat": str(ctx.checkpoint_nofeat),
                       "data_root": str(ctx.data_root), "data_cache": str(ctx.cache),
                       "long_frontend": a.long_frontend,
                       "command": ["python", "-m", "eval.bench", *(sys.argv[1:] if argv is None else argv)]}}
    rows = build_rows(sections)
    record = {**meta, "rows": rows, "sections": sections, "runs": ctx.runner.history}
    (out / "bench.json").write_text(json.dumps(record, indent=2, default=str))
    (out / "bench.md").write_text(format_markdown(rows, meta))
    if a.json:
        print(json.dumps(record, indent=2, default=str))
    else:
        print(provenance_line(meta))
        print(format_table(rows))
        print(f"wrote {out / 'bench.json'} and {out / 'bench.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

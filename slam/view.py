"""Open a run's rerun recording: ``python -m slam.view RUN_DIR [--no-spawn] [--png FILE]``.

``RUN_DIR`` is a ``slam.run`` output folder. With ``run.rrd`` there (``slam.run --rerun``, the demo's runs)
the viewer opens it; otherwise a recording is first built from the folder's files (the trajectory, the
keyframes and, after ``--map``, ``map_points.ply``) and saved as ``RUN_DIR/run.rrd``. ``--no-spawn`` only
writes or names the recording (for a machine without a display: copy it and run ``rerun run.rrd``);
``--png FILE`` also draws a still, top-down picture of it (slam.io.recording_figure) and does not spawn.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from common.cli import UsageError, atomic_write, existing_dir, guarded

RECORDING = "run.rrd"


def recording_from_folder(run_dir: Path, path: Path) -> dict[str, int]:
    """A recording of a run folder's saved outputs (no images: those live only in a run's memory)."""
    from eval.trajectory import read_tum

    from .io.recording import import_rerun, log_camera, log_path_and_keyframes

    rr = import_rerun()
    files = {n: run_dir / n for n in ("trajectory.tum.txt", "keyframes.tum.txt", "metrics.json")}
    missing = [str(p) for p in files.values() if not p.is_file()]
    if missing:
        raise UsageError(f"{run_dir} is not a slam.run output folder: {', '.join(missing)} missing")
    stamps, poses = read_tum(files["trajectory.tum.txt"])
    _, kf_poses = read_tum(files["keyframes.tum.txt"])
    name = str(json.loads(files["metrics.json"].read_text()).get("sequence", run_dir.name))
    rec = rr.RecordingStream("defeat_slam", recording_id=name)
    rec.save(str(path))
    log_path_and_keyframes(rr, rec, poses[:, :3, 3], kf_poses[:, :3, 3])
    counts = {"frames": len(poses), "keyframes": len(kf_poses), "map_points": 0}
    ply = run_dir / "map_points.ply"
    if ply.is_file():
        import open3d as o3d

        pts = np.asarray(o3d.io.read_point_cloud(str(ply)).points)
        rec.log("world/map", rr.Points3D(pts, radii=0.05), static=True)
        counts["map_points"] = len(pts)
    for i, (t, T) in enumerate(zip(stamps, poses)):
        log_camera(rr, rec, i, t, T)
    rec.flush()
    return counts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m slam.view", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=existing_dir, help="a slam.run output folder")
    p.add_argument("--no-spawn", action="store_true", help="write or name the recording, do not open the viewer")
    p.add_argument("--png", type=Path, default=None, help="also draw a top-down picture of the recording (no viewer)")
    a = p.parse_args(argv)
    return guarded(lambda: _main(a.run_dir, a.no_spawn or a.png is not None, a.png))


def _main(run_dir: Path, no_spawn: bool, png: Path | None = None) -> int:
    path = run_dir / RECORDING
    if not path.is_file():
        counts: dict = {}
        atomic_write(path, lambda tmp: counts.update(recording_from_folder(run_dir, tmp)))
        print(f"wrote {path} ({counts['frames']} frames, {counts['keyframes']} keyframes, "
              f"{counts['map_points']} map points)")
    if png is not None:
        from .io.recording_figure import draw_overview

        atomic_write(png, lambda tmp: draw_overview(path, tmp, title=_title(run_dir)))
        print(f"wrote {png}")
    if no_spawn:
        print(path)
        return 0
    return subprocess.call([sys.executable, "-m", "rerun", str(path)])


def _title(run_dir: Path) -> str:
    """"synthetic_night [defeat], ATE 5.96 m, 66 cross-session closures" from the run's metrics.json."""
    try:
        m = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        return run_dir.name
    ate = f", ATE (Sim3) {m['ate_sim3']:.2f} m" if isinstance(m.get("ate_sim3"), (int, float)) else ""
    cross = f", {m['cross_session_closures']} cross-session closures" if m.get("cross_session_closures") else ""
    return f"{m.get('sequence', run_dir.name)} [{m.get('frontend', '?')}]{ate}{cross}"


if __name__ == "__main__":
    sys.exit(main())

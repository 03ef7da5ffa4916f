"""Run the SLAM system on a sequence and write trajectories, metrics, plot, saved session and map.

    python -m slam.run --sequence NAME [--data-root DIR] [--checkpoint C] [--frontend defeat|orb|sift]
                       [--reference RUN_DIR] [--map] [--out DIR] [--config configs/slam/PRESET.yaml]
                       [--set key=value ...] [--max-frames N] [--rerun]

Outputs in --out (default runs/slam/<sequence>): trajectory.kitti.txt, trajectory.tum.txt (every
frame, T_world_cam), keyframes.tum.txt, metrics.json, trajectory.png (with ground truth),
session.npz/session.json (for a later --reference), map.ply / map_points.ply with --map and the rerun
recording run.rrd with --rerun.

Scale: with learned depth the trajectory is in the network's units; the classical front ends
without a checkpoint run monocular VO whose unit is the length of the first baseline. Metrics
against ground truth are reported after Sim(3) alignment (scale recovered) and SE(3) alignment.

Validity: metrics.json says per frame whether its pose was tracked (geometry), only predicted
(PoseNet / motion model after geometry failed) or lost, and over which frames each metric was
computed. A run with fewer than ``validity.min_tracked_fraction`` of its frames tracked, or with a
non-finite pose, is written with ``"valid": false`` and its reason, and exits with status 3
(garbage in, such as all-black frames, must not read as a result).

Outputs: --out is checked before the run (a file, an unwritable place, or a folder holding files
named like these outputs that an earlier slam.run did not write is refused); files are written
into a temporary folder and renamed into place, other files in --out are left alone.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np

from common.cli import UsageError, check_writable_dir, guarded, positive_int, publish_files, staged_dir
from defeat import __version__

from .schema import FRONTEND_KINDS
from .types import Keyframe

log = logging.getLogger("slam.run")
GENERATOR = "slam.run"
OUTPUT_FILES = ("trajectory.kitti.txt", "trajectory.tum.txt", "keyframes.tum.txt", "metrics.json", "trajectory.png",
                "session.npz", "session.json", "map.ply", "map_points.ply", "run.rrd")
EXIT_INVALID = 3  # the run finished but its result is not a trajectory (metrics.json "valid": false)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m slam.run", description=__doc__.split("\n")[0])
    p.add_argument("--sequence", default="synthetic_night", help="registry name or folder (default synthetic_night)")
    p.add_argument("--data-root", default=None, help="data root (default: $DEFEAT_DATA_ROOT or configs/sequences.yaml)")
    p.add_argument("--checkpoint", default=None, help="trained DeFeat checkpoint (default defeat/assets/demo_xdomain.pt, else demo.pt)")
    p.add_argument("--frontend", choices=FRONTEND_KINDS, default=None,
                   help="front end (default: the config's frontend.kind)")
    p.add_argument("--reference", default=None, help="output folder of an earlier run to localise against")
    p.add_argument("--map", action="store_true", help="fuse keyframe depth into map.ply (needs learned depth)")
    p.add_argument("--rerun", action="store_true",
                   help="also write a rerun recording, OUT/run.rrd (python -m slam.view OUT opens it; needs the view extra)")
    p.add_argument("--out", default=None, help="output folder (default runs/slam/<sequence>)")
    p.add_argument("--config", default=None, help="YAML preset over the defaults of slam.schema (configs/slam/*.yaml; python -m slam.config prints the resolved config)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set tracker.ratio=0.8 (repeatable)")
    p.add_argument("--max-frames", type=positive_int, default=None, help="process only the first N frames (>= 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _evaluate(gt: np.ndarray, est: np.ndarray) -> dict:
    """Sim(3) and SE(3) evaluations (eval's TrajectoryResult: metrics plus the aligned estimate for the plot)."""
    from eval.trajectory import evaluate_detailed

    return {align: evaluate_detailed(gt, est, align=align, delta=1, delta_unit="frames") for align in ("sim3", "se3")}


def _metrics(gt: np.ndarray, est: np.ndarray) -> dict:
    return {align: r.metrics for align, r in _evaluate(gt, est).items()}


def check_out(out: Path, reference: Optional[str] = None) -> None:
    """Before the run: ``out`` must be a writable folder whose files named like the outputs, if any,
    were written by an earlier slam.run (its metrics.json says so); not the ``--reference`` folder."""
    check_writable_dir(out)
    if reference and Path(reference).resolve() == out.resolve():
        raise UsageError(f"--out {out} is the --reference folder: the run would replace the session it "
                         "localises against; choose another --out")
    clash = [n for n in OUTPUT_FILES if (out / n).exists()]
    folders = [n for n in clash if (out / n).is_dir()]
    if folders:
        raise UsageError(f"--out {out}: {folders[0]} is a folder; slam.run writes a file of that name")
    if clash and not _written_by_us(out / "metrics.json"):
        raise UsageError(f"--out {out} holds {', '.join(clash[:4])} not written by an earlier slam.run "
                         "(no slam.run metrics.json): they would be overwritten; choose another --out")


def _written_by_us(metrics: Path) -> bool:
    try:
        m = json.loads(metrics.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(m, dict) and (m.get("generator") == GENERATOR or {"sequence", "frontend", "frames"} <= set(m))


def validity(res, min_tracked_fraction: float) -> dict:
    """``valid``, its ``reason`` and the per-frame facts behind it (see the module docstring)."""
    n = len(res.poses)
    status = list(res.status) if len(res.status) == n else ["lost"] * n  # no verdict: nothing is claimed
    counts = {k: status.count(k) for k in ("tracked", "predicted", "lost")}
    frac = counts["tracked"] / max(n, 1)
    bad_poses = int((~np.isfinite(res.poses).all(axis=(1, 2))).sum())
    reason = None
    if bad_poses:
        reason = f"{bad_poses} of {n} poses are not finite"
    elif frac < min_tracked_fraction:
        reason = (f"only {counts['tracked']} of {n} frames tracked ({frac:.0%} < validity.min_tracked_fraction "
                  f"{min_tracked_fraction:.0%}); {counts['predicted']} predicted, {counts['lost']} lost")
    return {"valid": reason is None, "invalid_reason": reason, "finite": bad_poses == 0,
            "frame_status": counts, "tracked_fraction": frac,
            "frames_predicted": [i for i, s in enumerate(status) if s == "predicted"],
            "frames_lost": [i for i, s in enumerate(status) if s == "lost"]}


def write_outputs(out: Path, seq, res, cfg: dict, frontend: str, checkpoint: Optional[str], reference: Optional[str],
                  make_map: bool, checkpoint_sha256: Optional[str] = None, recording: bool = False) -> dict:
    """Write every output file (staged, then renamed into ``out``); returns the metrics dict (also in metrics.json).
    ``recording``: also the rerun recording ``run.rrd`` (slam.io.recording)."""
    with staged_dir(out) as tmp:
        metrics = _write_into(tmp, out, seq, res, cfg, frontend, checkpoint, reference, make_map, checkpoint_sha256,
                              recording)
        publish_files(tmp, out)
    return metrics


def _write_into(tmp: Path, out: Path, seq, res, cfg: dict, frontend: str, checkpoint: Optional[str],
                reference: Optional[str], make_map: bool, checkpoint_sha256: Optional[str], recording: bool) -> dict:
    """:func:`write_outputs` into the staging folder ``tmp``; paths in metrics.json name ``out``."""
    from eval.trajectory import write_kitti, write_tum

    from .io import session as ses

    n = len(res.poses)
    paths = {"trajectory_kitti": tmp / "trajectory.kitti.txt", "trajectory_tum": tmp / "trajectory.tum.txt",
             "keyframes_tum": tmp / "keyframes.tum.txt", "metrics": tmp / "metrics.json"}
    check = validity(res, float(cfg["validity"]["min_tracked_fraction"]))
    write_kitti(paths["trajectory_kitti"], res.poses)
    write_tum(paths["trajectory_tum"], res.timestamps, res.poses)
    kf_ts = np.array([kf.timestamp for kf in res.keyframes])
    write_tum(paths["keyframes_tum"], kf_ts, np.stack([res.kf_poses[kf.kf_id] for kf in res.keyframes]))
    metrics = {
        "valid": check["valid"], "invalid_reason": check["invalid_reason"], "generator": GENERATOR,
        "frame_status": check["frame_status"], "tracked_fraction": check["tracked_fraction"],
        "metrics_over": f"all {n} frames (tracked, predicted and lost alike); ate_sim3_tracked_only: the "
                        f"{check['frame_status']['tracked']} tracked frames",
        "sequence": seq.name, "frontend": frontend, "frames": n, "keyframes": len(res.keyframes),
        "fps": res.fps, "seconds": res.seconds, "loop_closures": res.n_loops,
        "cross_session_closures": res.n_cross_session, "tracking_failures": int(res.lost.sum()),
        "reinitialisations": res.n_reinit, "skipped_frames": res.skipped, "relocalised": res.relocalised,
        "merge_scale": res.merge_scale,
        "pose_methods": {m: res.methods.count(m) for m in sorted(set(res.methods))},
        "keyframe_reasons": _reason_counts(res.keyframe_reasons), "final_adjustment": res.final_adjustment,
        "working_size": list(res.working_size), "frame_seconds": [round(t, 5) for t in res.frame_seconds],
        "checkpoint": checkpoint, "reference": reference,
        "scale": _scale_note(frontend, res), "version": __version__, "config": cfg,
        "frames_predicted": check["frames_predicted"], "frames_lost": check["frames_lost"],
    }
    if seq.poses is not None:
        _score(seq, res, check, frontend, metrics, paths, tmp / "trajectory.png")
    ses.save_run(tmp, res.keyframes, res.kf_poses,
                 {"sequence": seq.name, "frontend": frontend, "checkpoint": checkpoint, "condition": seq.condition,
                  "working_size": list(res.working_size), "checkpoint_sha256": checkpoint_sha256 or checkpoint_digest(checkpoint)})
    paths["session"] = tmp / ses.JSON
    if make_map:
        paths.update(_write_map(tmp, res, cfg, frontend, metrics))
    if recording:
        from .io.recording import write_recording

        gt = seq.poses[: len(res.poses)] if seq.poses is not None else None
        t0 = time.perf_counter()
        try:
            metrics["recording"] = write_recording(tmp / "run.rrd", res, res.closures, gt, name=str(seq.name))
            paths["recording"] = tmp / "run.rrd"
        except Exception as exc:  # noqa: BLE001 - the viewer's file must never cost the run its outputs
            log.warning("the rerun recording failed (%s: %s); the run's other outputs are written", type(exc).__name__, exc)
            metrics["recording"] = {"error": f"{type(exc).__name__}: {exc}"}
            (tmp / "run.rrd").unlink(missing_ok=True)
        metrics["recording"]["seconds"] = time.perf_counter() - t0  # beside the run's own "seconds"
    metrics["outputs"] = {k: str(out / Path(v).name) for k, v in paths.items()}
    paths["metrics"].write_text(json.dumps(metrics, indent=2, default=_json_default))
    return metrics


def _score(seq, res, check: dict, frontend: str, metrics: dict, paths: dict, plot: Path) -> None:
    """Trajectory metrics against the ground truth into ``metrics`` and the plot (when the path allows)."""
    from eval.trajectory import plot_trajectories

    n = len(res.poses)
    if not check["finite"]:
        metrics.update(ate_sim3=None, ate_se3=None, eval_error=check["invalid_reason"])
        return
    gt = seq.poses[:n]
    try:
        detailed = _evaluate(gt, res.poses)
        m = {align: r.metrics for align, r in detailed.items()}
        m_fe = _metrics(gt, res.poses_frontend)
        m_pg = _metrics(gt, res.poses_graph)
    except ValueError as e:  # e.g. a degenerate (straight, too short) path cannot be Sim(3)-aligned
        log.warning("no trajectory metrics: %s", e)
        metrics.update(ate_sim3=None, ate_se3=None, eval_error=str(e), ate_sim3_tracked_only=_tracked_ate(gt, res))
        return
    metrics["ate_sim3_tracked_only"] = _tracked_ate(gt, res)
    metrics.update(ate_sim3=m["sim3"]["ate_rmse"], ate_se3=m["se3"]["ate_rmse"],
                   rpe_trans=m["sim3"]["rpe_trans_rmse"], rpe_rot_deg=m["sim3"]["rpe_rot_deg_rmse"],
                   kitti_t_err_pct=m["sim3"]["kitti_t_err_pct"],
                   kitti_r_err_deg_per_100m=m["sim3"]["kitti_r_err_deg_per_100m"],
                   ate_sim3_frontend_only=m_fe["sim3"]["ate_rmse"], ate_sim3_pose_graph=m_pg["sim3"]["ate_rmse"],
                   eval=m)
    paths["plot"] = plot
    aligned = detailed["sim3"]  # the plot shows what the ATE measured
    plot_trajectories(aligned.gt, aligned.est_aligned, plot, errors=aligned.ate,
                      title=f"{seq.name} [{frontend}] ATE(Sim3) {m['sim3']['ate_rmse']:.3f} m"
                            + ("" if check["valid"] else " - INVALID RUN"))


def _write_map(tmp: Path, res, cfg: dict, frontend: str, metrics: dict) -> dict:
    """The fused keyframe map's files in ``tmp`` ({} for a front end without learned depth, or when fusion gives
    no surface: then ``metrics["map"]`` says why and the run's other outputs are written all the same)."""
    if all(kf.feats.depth is None for kf in res.keyframes):
        log.warning("--map: the %s front end has no learned depth (no checkpoint); no map written", frontend)
        return {}
    from .io import mapping

    mc = cfg["mapping"]
    try:
        mesh, pcd = mapping.fuse_keyframes(res.keyframes, res.kf_poses, mc["voxel"], mc["trunc"], mc["max_depth"])
    except mapping.EmptyMapError as exc:
        log.warning("--map: %s. No map written; the trajectory and metrics are.", exc)
        metrics["map"] = {"error": str(exc)}
        return {}
    return {f"map_{k}": v for k, v in mapping.save_map(tmp, mesh, pcd).items()}


def _tracked_ate(gt: np.ndarray, res) -> Optional[float]:
    """ATE (Sim(3)) over the tracked frames alone (None with fewer than 3 or a degenerate path)."""
    from eval.trajectory import evaluate

    ids = [i for i, s in enumerate(res.status) if s == "tracked"]
    if len(ids) < 3 or not np.isfinite(res.poses[ids]).all():
        return None
    try:
        return evaluate(gt[ids], res.poses[ids], align="sim3")["ate_rmse"]
    except ValueError:
        return None


def checkpoint_digest(checkpoint: Optional[str]) -> Optional[str]:
    """First 16 hex digits of the checkpoint's SHA-256 (None without one): a reference saved with
    other weights has incomparable descriptors, which would silently give no closures."""
    import hashlib

    if not checkpoint or not Path(checkpoint).is_file():
        return None
    return hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest()[:16]


def _reason_counts(reasons: list[str]) -> dict[str, int]:
    """Keyframe reasons by criterion ("parallax 85.1px" -> "parallax")."""
    out: dict[str, int] = {}
    for r in reasons:
        key = r.split(" ")[1] if r.split(" ")[0].isdigit() else r.split(" ")[0] if r else "?"
        out[key] = out.get(key, 0) + 1
    return out


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _scale_note(frontend: str, res) -> str:
    """What one unit of length in the outputs is."""
    if res.merge_scale is not None:
        return f"the reference run's units (this run's own times {res.merge_scale:.4g})"
    if frontend == "defeat" or res.keyframes[0].feats.depth is not None:
        return "network depth units"
    return "monocular: first baseline = 1 unit"


def main(argv: Optional[list[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    return guarded(lambda: _main(args))


def _main(args) -> int:
    import torch

    from defeat.data.registry import open_sequence
    from .config import load_config
    from .frontend.build import build_source, default_checkpoint, load_predictor
    from .pipeline import run_self_calibrated

    cfg = load_config(args.config, args.overrides)
    if args.rerun:  # refused before any work when the viewer extra is missing
        from .io.recording import import_rerun

        import_rerun()
    frontend = args.frontend or cfg["frontend"]["kind"]
    cfg["frontend"]["kind"] = frontend
    torch.manual_seed(int(cfg["seed"]))
    out = Path(args.out) if args.out else None
    if out is not None:  # checked before anything is read or computed
        check_out(out, args.reference)
    seq = open_sequence(args.sequence, args.data_root)
    if out is None:
        out = Path("runs") / "slam" / Path(str(seq.name)).name
        check_out(out, args.reference)
    checkpoint = args.checkpoint or (str(default_checkpoint()) if default_checkpoint() else None)
    predictor = None
    digest = None
    if checkpoint and (frontend == "defeat" or cfg["frontend"]["learned_depth"]):
        digest = checkpoint_digest(checkpoint)  # of the weights loaded now, not of a file replaced meanwhile
        predictor = load_predictor(checkpoint, cfg["frontend"]["device"], cfg["frontend"]["net_size"],
                                   cfg["frontend"]["depth_size"])
    elif frontend == "defeat":
        raise ValueError("the defeat front end needs a trained checkpoint and none was given "
                         "(defeat/assets/demo_xdomain.pt and demo.pt do not exist): train one with "
                         "`python -m defeat.train --config configs/train/kitti07.yaml` and pass --checkpoint PATH, "
                         "or run a classical front end with --frontend orb|sift")
    source = build_source(frontend, cfg["frontend"], predictor)
    reference = load_reference(args.reference, frontend, source.kind, digest) if args.reference else None
    res = run_self_calibrated(seq, cfg, source, predictor, reference, args.max_frames, progress=not args.quiet)
    metrics = write_outputs(out, seq, res, cfg, frontend, checkpoint if predictor is not None else None,
                            args.reference, args.map, checkpoint_sha256=digest, recording=args.rerun)
    _print_summary(seq.name, frontend, metrics)
    if not metrics["valid"]:
        print(f"INVALID RUN: {metrics['invalid_reason']} (metrics.json \"valid\": false; "
              f"the outputs are written for inspection, not as a result)", file=sys.stderr)
        return EXIT_INVALID
    return 0


def load_reference(folder: str, frontend: str, kind: str, digest: Optional[str]) -> list[Keyframe]:
    """The keyframes of the saved run ``folder``, each at its optimised pose (where the run's solve left it; the
    loaded keyframe's own pose is the one it had when saved); refused unless made by the same front end (and
    weights)."""
    from .io import session as ses
    from .pipeline import REFERENCE_ID_OFFSET

    expect = {"frontend": frontend, "descriptor_kind": kind}
    if frontend == "defeat":  # learned descriptors: only comparable with the same weights
        expect["checkpoint_sha256"] = digest
    kfs, poses, _meta = ses.load_run(Path(folder), expect=expect, id_offset=REFERENCE_ID_OFFSET)
    return [dataclasses.replace(kf, T_world_cam=np.asarray(poses[kf.kf_id], np.float64)) for kf in kfs]


def _print_summary(name: str, frontend: str, metrics: dict) -> None:
    st = metrics["frame_status"]
    print(f"{name} [{frontend}]: {metrics['frames']} frames ({st['tracked']} tracked, {st['predicted']} "
          f"predicted, {st['lost']} lost), {metrics['keyframes']} keyframes, "
          f"{metrics['fps']:.1f} fps, {metrics['tracking_failures']} tracking failures, "
          f"{metrics['loop_closures']} loop / {metrics['cross_session_closures']} cross-session closures")
    if metrics.get("ate_sim3") is not None:
        print(f"{'' if metrics['valid'] else '(invalid run) '}ATE (Sim3) {metrics['ate_sim3']:.3f} m, ATE (SE3) {metrics['ate_se3']:.3f} m, "
              f"front end only (Sim3) {metrics['ate_sim3_frontend_only']:.3f} m, "
              f"after the pose graph (Sim3) {metrics['ate_sim3_pose_graph']:.3f} m")
    for k, v in metrics["outputs"].items():
        print(f"  {k:18s} {v}")


if __name__ == "__main__":
    sys.exit(main())

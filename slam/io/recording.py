"""A rerun recording of a finished run: open it with ``python -m slam.view RUN_DIR`` (or ``rerun FILE.rrd``).

Written after the run from what it produced, so tracking never waits for it. Everything is in the ground
truth's frame when the sequence has poses (the estimate mapped onto it by the same Sim(3) the ATE uses),
else in the run's own (camera x right, y down, z forward; the first keyframe at the origin). Entities:

- ``world/trajectory`` (the estimated path), ``world/ground_truth``, ``world/keyframes`` (their centres),
  ``world/map`` (keyframe keypoints with depth, back-projected), ``world/closures/loop`` and
  ``world/closures/cross_session`` (segments between the keyframes they join; a cross-session closure ends at
  a keyframe of the reference run, whose centres are ``world/reference/keyframes``): static;
- ``world/camera``: each frame's pose on the ``frame`` and ``time`` timelines, with its intrinsics
  (``Pinhole``); at keyframes also ``world/camera/image`` and, with learned depth, ``world/camera/depth``.

Needs the optional ``view`` extra (``pip install -e ".[view]"``, rerun-sdk, MIT / Apache-2.0).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from ..geometry_est import backproject

DEPTH_STEPS = 500.0   # 16-bit depth images: steps per unit (1/500 unit resolution, at most 131 units)
GET_RERUN = 'install the viewer extra: pip install -e ".[view]" (rerun-sdk)'


def import_rerun():
    try:
        import rerun as rr
    except ImportError:
        raise RuntimeError(f"a rerun recording needs the rerun-sdk package; {GET_RERUN}") from None
    return rr


def ground_truth_alignment(est: np.ndarray, gt: Optional[np.ndarray]):
    """The Sim(3) (eval.trajectory.align.Sim3) mapping the estimate onto the ground truth, as the ATE fits
    it (over the frames where both are finite), or None."""
    from eval.trajectory import align_poses

    if gt is None:
        return None
    ok = np.isfinite(est).all(axis=(1, 2)) & np.isfinite(gt[: len(est)]).all(axis=(1, 2))
    if ok.sum() < 3:
        return None
    try:
        return align_poses(gt[: len(est)][ok], est[ok], "sim3")[1]
    except ValueError:  # a degenerate (straight, too short) path
        return None


def log_path_and_keyframes(rr, rec, centres: np.ndarray, kf_centres: np.ndarray) -> None:
    """Static ``world/trajectory`` (N, 3) and ``world/keyframes`` (K, 3)."""
    rec.log("world/trajectory", rr.LineStrips3D([centres], colors=[[40, 120, 255]]), static=True)
    rec.log("world/keyframes", rr.Points3D(np.asarray(kf_centres).reshape(-1, 3), radii=0.2, colors=[[255, 160, 0]]),
            static=True)


def log_camera(rr, rec, i: int, t: float, T: np.ndarray) -> None:
    """``world/camera`` at frame ``i``, time ``t`` (s): the pose ``T`` (4, 4) when finite."""
    rec.set_time("frame", sequence=i)
    rec.set_time("time", duration=float(t))
    if np.isfinite(T).all():
        rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))


def _points(sim, p: np.ndarray) -> np.ndarray:
    return p if sim is None else sim.scale * p @ sim.R.T + sim.t


def _poses(sim, T: np.ndarray) -> np.ndarray:
    return T if sim is None else sim.apply(T)


def keyframe_points(kf, T_world: np.ndarray) -> np.ndarray:
    """(M, 3) world points of the keyframe's keypoints that have a depth."""
    z = kf.feats.kp_depth
    if z is None:
        return np.zeros((0, 3))
    ok = np.isfinite(z) & (z > 0)
    Xc = backproject(kf.feats.keypoints[ok].astype(np.float64), z[ok].astype(np.float64), kf.K)
    return Xc @ T_world[:3, :3].T + T_world[:3, 3]


def write_recording(path: str | Path, res, closures: list[tuple[str, int, int]], gt: Optional[np.ndarray] = None,
                    name: str = "run") -> dict[str, int]:
    """Write the recording of ``res`` (slam.pipeline.RunResult) to ``path``; returns the count of what it logged.

    Args:
        closures: ``(kind, keyframe i, keyframe j)`` with kind "loop" or "cross_session".
        gt: (N, 4, 4) ground-truth ``T_world_cam`` of the run's frames, or None.
    """
    rr = import_rerun()
    sim = ground_truth_alignment(res.poses, gt)
    rec = rr.RecordingStream("defeat_slam", recording_id=name)
    rec.save(str(path))
    poses = _poses(sim, res.poses)
    kf_T = {k: _poses(sim, T[None])[0] for k, T in res.kf_poses.items()}
    ref_T = {k: _poses(sim, T[None])[0] for k, T in res.ref_kf_poses.items()}
    counts = _log_static(rr, rec, poses, kf_T, ref_T, res, closures, gt)
    counts.update(_log_frames(rr, rec, poses, kf_T, res))
    rec.flush()
    return counts


def _log_static(rr, rec, poses, kf_T, ref_T, res, closures, gt) -> dict[str, int]:
    centres = poses[np.isfinite(poses).all(axis=(1, 2)), :3, 3]
    log_path_and_keyframes(rr, rec, centres, np.array([T[:3, 3] for T in kf_T.values()]))
    counts = {"frames": len(poses), "keyframes": len(kf_T)}
    if gt is not None:
        rec.log("world/ground_truth", rr.LineStrips3D([gt[: len(poses), :3, 3]], colors=[[120, 120, 120]]), static=True)
        counts["ground_truth"] = len(poses)
    pts = [keyframe_points(kf, kf_T[kf.kf_id]) for kf in res.keyframes if kf.kf_id in kf_T]
    pts = np.concatenate(pts) if pts else np.zeros((0, 3))
    rec.log("world/map", rr.Points3D(pts, radii=0.05), static=True)
    counts["map_points"] = len(pts)
    if ref_T:
        rec.log("world/reference/keyframes", rr.Points3D(np.array([T[:3, 3] for T in ref_T.values()]), radii=0.15,
                                                         colors=[[150, 150, 255]]), static=True)
        counts["reference_keyframes"] = len(ref_T)
    # a loop joins two keyframes of this run; a cross-session closure one of this run to one of the reference
    for kind, colour, far in (("loop", [0, 200, 0], kf_T), ("cross_session", [220, 0, 220], ref_T)):
        segs = [np.stack([kf_T[i][:3, 3], far[j][:3, 3]]) for k, i, j in closures if k == kind and i in kf_T and j in far]
        rec.log(f"world/closures/{kind}", rr.LineStrips3D(segs, colors=[colour]), static=True)
        counts[kind] = len(segs)
    return counts


def _depth_u16(depth: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(h, w) uint16 depth image in 1 / DEPTH_STEPS units at the camera's size (0: none)."""
    import cv2

    d = np.asarray(depth, np.float32).squeeze()
    if d.shape != tuple(hw):
        d = cv2.resize(d, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    return np.clip(np.round(d * DEPTH_STEPS), 0, 65535).astype(np.uint16)


def _log_frames(rr, rec, poses, kf_T, res) -> dict[str, int]:
    h, w = res.working_size
    rec.log("world/camera", rr.Pinhole(image_from_camera=res.K, resolution=[w, h]), static=True)
    at_frame = {kf.frame_index: kf for kf in res.keyframes}
    n_images = 0
    for i, T in enumerate(poses):
        log_camera(rr, rec, i, res.timestamps[i], T)
        kf = at_frame.get(i)
        if kf is not None and kf.image is not None:
            # JPEG and 16-bit depth: a 300-frame run's recording stays tens of MB, not hundreds
            rec.log("world/camera/image", rr.Image(kf.image).compress(jpeg_quality=90))
            n_images += 1
            if kf.feats.depth is not None:
                rec.log("world/camera/depth", rr.DepthImage(_depth_u16(kf.feats.depth, (h, w)), meter=DEPTH_STEPS))
    return {"images": n_images}

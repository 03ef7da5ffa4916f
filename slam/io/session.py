"""Saved runs: a day run's keyframes, written once and loaded as the ``--reference`` of a night run.

``run_dir/session.npz`` holds the arrays (``np.savez_compressed``; read with ``allow_pickle=False``,
so a session file cannot execute code) and ``run_dir/session.json`` the facts needed to decide
whether a saved run can be used with the current front end (sequence, front end, feature dims,
config, format version). Per-keyframe arrays are stored under ``kf{i:05d}_{name}`` keys, so
keyframes may have different numbers of keypoints; absent optional arrays are simply absent keys.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import numpy as np

from defeat.data.errors import DatasetError
from slam.types import FrameFeatures, Keyframe

FORMAT = "defeat-slam-session"
VERSION = 1
NPZ, JSON = "session.npz", "session.json"
_PER_KF_OPTIONAL = ("depth", "dense", "global_desc", "kp_depth", "place_desc")


def _pool_dense(dense: np.ndarray, stride: int) -> np.ndarray:
    """Average-pool an (n, h, w) descriptor map by ``stride`` and re-normalise: (n, h // s, w // s)."""
    n, h, w = dense.shape
    hs, ws = h // stride, w // stride
    d = dense[:, :hs * stride, :ws * stride].reshape(n, hs, stride, ws, stride).mean(axis=(2, 4))
    return d / np.maximum(np.linalg.norm(d, axis=0, keepdims=True), 1e-12)


def feature_meta(keyframes: list[Keyframe]) -> dict[str, Any]:
    """The feature facts a loader compares: descriptor kind / dim, dense dim, global dim."""
    f = keyframes[0].feats
    return {"descriptor_kind": f.kind,
            "descriptor_dim": int(f.descriptors.shape[1]),
            "dense_dim": None if f.dense is None else int(f.dense.shape[0]),
            "global_dim": None if f.global_desc is None else int(np.asarray(f.global_desc).shape[0])}


def save_run(run_dir: Path, keyframes: list[Keyframe], poses: dict[int, np.ndarray], meta: dict,
             depth_dtype: str = "float16", dense_stride: Optional[int] = None) -> None:
    """Write ``run_dir/session.npz`` and ``run_dir/session.json``.

    Args:
        run_dir: output folder (created).
        keyframes: the run's keyframes (all of one front end: same descriptor kind and dims).
        poses: ``kf_id -> T_world_cam`` (4, 4) after optimisation; one per keyframe.
        meta: free facts to keep, e.g. ``{"sequence": ..., "frontend": ..., "config": {...}}`` (JSON-able).
        depth_dtype: "float16" (half the size; ~1e-3 relative error) or "float32" (exact).
        dense_stride: keep dense descriptor maps average-pooled by this stride (None: do not keep them).
    """
    if not keyframes:
        raise ValueError(f"save_run({run_dir}): no keyframes to save")
    if depth_dtype not in ("float16", "float32"):
        raise ValueError(f"save_run: depth_dtype must be 'float16' or 'float32', got {depth_dtype!r}")
    fm = feature_meta(keyframes)
    arrays: dict[str, np.ndarray] = {}
    for i, kf in enumerate(keyframes):
        f = kf.feats
        if f.kind != fm["descriptor_kind"] or f.descriptors.shape[1] != fm["descriptor_dim"]:
            raise ValueError(f"save_run: keyframe {kf.kf_id} has {f.kind} descriptors of dim {f.descriptors.shape[1]}, "
                             f"keyframe {keyframes[0].kf_id} has {fm['descriptor_kind']} of dim {fm['descriptor_dim']}")
        if kf.kf_id not in poses:
            raise ValueError(f"save_run: no optimised pose for keyframe {kf.kf_id}")
        p = f"kf{i:05d}_"
        arrays[p + "keypoints"] = np.asarray(f.keypoints, np.float32)
        arrays[p + "descriptors"] = np.asarray(f.descriptors)
        arrays[p + "image"] = np.asarray(kf.image, np.uint8)
        if f.depth is not None:
            arrays[p + "depth"] = np.asarray(f.depth).astype(depth_dtype)
        if f.dense is not None and dense_stride is not None:
            arrays[p + "dense"] = _pool_dense(np.asarray(f.dense, np.float32), int(dense_stride)).astype(np.float16)
        if f.global_desc is not None:
            arrays[p + "global_desc"] = np.asarray(f.global_desc, np.float32)
        if f.kp_depth is not None:
            arrays[p + "kp_depth"] = np.asarray(f.kp_depth, np.float32)
        if f.place_desc is not None:
            arrays[p + "place_desc"] = np.asarray(f.place_desc)
    arrays.update(
        kf_id=np.array([kf.kf_id for kf in keyframes], np.int64),
        frame_index=np.array([kf.frame_index for kf in keyframes], np.int64),
        timestamp=np.array([kf.timestamp for kf in keyframes], np.float64),
        segment=np.array([kf.segment for kf in keyframes], np.int64),
        session=np.array([kf.session for kf in keyframes], dtype=str),
        T_world_cam=np.stack([np.asarray(kf.T_world_cam, np.float64) for kf in keyframes]),
        pose=np.stack([np.asarray(poses[kf.kf_id], np.float64) for kf in keyframes]),
        K=np.stack([np.asarray(kf.K, np.float64) for kf in keyframes]),
    )
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(run_dir / NPZ, **arrays)
    full = {**meta, **fm, "format": FORMAT, "version": VERSION, "n_keyframes": len(keyframes),
            "depth_dtype": depth_dtype, "dense_stride": dense_stride,
            "working_size": list(np.asarray(keyframes[0].image).shape[:2])}
    (run_dir / JSON).write_text(json.dumps(full, indent=2, default=str))


def _read_meta(run_dir: Path) -> dict:
    jpath, npath = run_dir / JSON, run_dir / NPZ
    for path in (jpath, npath):
        if not path.is_file():
            raise DatasetError(path, "no saved SLAM session here",
                               "point --reference at the output folder of an earlier slam run "
                               f"(it holds {NPZ} and {JSON})")
    try:
        meta = json.loads(jpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(jpath, f"not valid JSON ({e})", "the session was not written completely; save it again")
    if not isinstance(meta, dict):
        raise DatasetError(jpath, f"holds a JSON {type(meta).__name__}, not a session record", "save the run again")
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise DatasetError(jpath, f"session format {meta.get('format')!r} version {meta.get('version')!r}, "
                                  f"expected {FORMAT!r} version {VERSION}", "re-run the reference sequence to save it again")
    return meta


def load_run(run_dir: Path, expect: Optional[dict] = None, id_offset: int = 0
             ) -> tuple[list[Keyframe], dict[int, np.ndarray], dict]:
    """Read a run written by :func:`save_run`.

    Args:
        run_dir: folder holding ``session.npz`` and ``session.json``.
        expect: facts the saved run must share with the current one, e.g.
            ``{"frontend": "defeat", "descriptor_kind": "float", "descriptor_dim": 64, "global_dim": 320}``;
            any difference raises a :class:`DatasetError` naming the key.
        id_offset: added to every ``kf_id`` (keyframe ids are unique only within a session; the
            pose graph and place database need them unique across the sessions they hold).

    Returns:
        (keyframes, ``kf_id -> optimised T_world_cam``, meta). Keyframe ``T_world_cam`` is the pose
        stored on the keyframe when it was saved; the dict holds the optimised one.
    """
    run_dir = Path(run_dir)
    meta = _read_meta(run_dir)
    for key, want in (expect or {}).items():
        if meta.get(key) != want:
            raise DatasetError(run_dir / JSON, f"saved run has {key}={meta.get(key)!r}, the current run has {want!r}",
                               "use a reference saved with the same front end and checkpoint, or re-run it")
    npath = run_dir / NPZ
    try:
        with np.load(npath, allow_pickle=False) as z:
            arr = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - a truncated zip raises BadZipFile, EOFError or zlib.error
        raise DatasetError(npath, f"cannot read the session arrays ({type(e).__name__}: {e})",
                           "the file is damaged or truncated: save the reference run again") from None
    try:
        return _keyframes(arr, meta, id_offset, npath)
    except (KeyError, ValueError, TypeError, IndexError) as e:
        raise DatasetError(npath, f"session arrays incomplete or inconsistent ({type(e).__name__}: {e})",
                           "save the reference run again") from None


def _keyframes(arr: dict[str, np.ndarray], meta: dict, id_offset: int, npath: Path
               ) -> tuple[list[Keyframe], dict[int, np.ndarray], dict]:
    """The keyframes and optimised poses of :func:`load_run` from the arrays of ``npath``."""
    n = int(meta["n_keyframes"])
    if arr["kf_id"].shape != (n,):
        raise DatasetError(npath, f"holds {arr['kf_id'].shape[0]} keyframes, {JSON} says {n}", "save the run again")
    if not (np.isfinite(arr["pose"]).all() and np.isfinite(arr["T_world_cam"]).all()):
        raise DatasetError(npath, "holds non-finite keyframe poses", "save the reference run again")
    keyframes, poses = [], {}
    for i in range(n):
        p = f"kf{i:05d}_"
        opt = {name: arr.get(p + name) for name in _PER_KF_OPTIONAL}
        feats = FrameFeatures(arr[p + "keypoints"], arr[p + "descriptors"], kind=meta["descriptor_kind"],
                              depth=None if opt["depth"] is None else opt["depth"].astype(np.float32),
                              dense=None if opt["dense"] is None else opt["dense"].astype(np.float32),
                              global_desc=opt["global_desc"], kp_depth=opt["kp_depth"], place_desc=opt["place_desc"])
        kf_id = int(arr["kf_id"][i]) + int(id_offset)
        keyframes.append(Keyframe(kf_id=kf_id, frame_index=int(arr["frame_index"][i]), session=str(arr["session"][i]),
                                  T_world_cam=arr["T_world_cam"][i], feats=feats, image=arr[p + "image"],
                                  K=arr["K"][i], timestamp=float(arr["timestamp"][i]), segment=int(arr["segment"][i])))
        poses[kf_id] = arr["pose"][i]
    return keyframes, poses, meta

"""The SLAM loop: frames -> front end -> tracker -> pose graph (+ place recognition) -> trajectory.

With a reference run, cross-session closures are verified while the run goes (retrieved by
appearance, then also along the reference's sequence from the last match) but only used at the
end, when the run solved alone is merged into the reference by a Sim(3) (slam.backend.merge). A merged run
keeps that result; only runs that were not merged get the final bundle adjustment (slam.backend.final_solve).

The pose graph and the closures of a run live in slam.backend.run_graph. Kept apart from the CLI (slam.run)
so tests and benchmarks can call :func:`run_sequence` directly.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Optional

import cv2
import numpy as np
import torch

from defeat.data.errors import DatasetError
from defeat.data.sequence import Sequence, scale_intrinsics

from .backend.final_solve import solve_run
from .backend.run_graph import RunGraph
from .frontend.classical import FeatureSource
from .frontend.prefetch import prefetched
from .schema import KeyframeCriteria, LocalBAConfig, TrackerConfig
from .tracking import Tracker
from .types import Keyframe, TrackResult

log = logging.getLogger(__name__)
REFERENCE_ID_OFFSET = 1_000_000  # reference keyframes' ids in the pose graph (unique across sessions)


@dataclass
class RunResult:
    """Everything a run produced (poses are ``T_world_cam``)."""

    poses: np.ndarray                    # (N, 4, 4) every processed frame, after the final optimisation
    poses_frontend: np.ndarray           # (N, 4, 4) as tracked, before the back end moved keyframes
    poses_graph: np.ndarray              # (N, 4, 4) after the pose graph, before the global adjustment
    timestamps: np.ndarray               # (N,)
    keyframes: list[Keyframe]
    kf_poses: dict[int, np.ndarray]
    methods: list[str]
    lost: np.ndarray                     # (N,) bool: pose from the prior (geometry failed) or frame skipped
    skipped: list[str] = field(default_factory=list)
    n_loops: int = 0
    n_cross_session: int = 0
    n_reinit: int = 0
    fps: float = 0.0
    seconds: float = 0.0
    working_size: tuple[int, int] = (0, 0)
    K: np.ndarray = field(default_factory=lambda: np.eye(3))
    relocalised: bool = False
    merge_scale: Optional[float] = None  # live -> reference unit of the session merge (None: not merged)
    frame_seconds: list[float] = field(default_factory=list)  # wall time per frame (chunked network time shared)
    keyframe_reasons: list[str] = field(default_factory=list)  # why each keyframe was made
    final_adjustment: dict = field(default_factory=dict)  # statistics of track linking and the global adjustment
    status: list[str] = field(default_factory=list)  # (N,) per frame: "tracked", "predicted" or "lost" (frame_status)
    closures: list[tuple[str, int, int]] = field(default_factory=list)  # (kind, keyframe i, keyframe j), loops and cross-session
    # the reference's keyframe poses (its world, which a merged run shares), by id: the far ends of the
    # cross-session closures; empty without a reference or when the merge failed
    ref_kf_poses: dict[int, np.ndarray] = field(default_factory=dict)


def frame_status(r: TrackResult) -> str:
    """What a frame's pose rests on: "tracked" (geometry estimated it, or it is the run's first keyframe,
    the origin), "predicted" (geometry failed: PoseNet or the motion model gave it) or "lost" (no
    estimate at all: an unreadable frame, no textured frame yet, a monocular initialisation that never
    completed). Why: a run on garbage (all-black frames) is all predictions, and its trajectory would
    otherwise be scored like a tracked one."""
    if r.method in ("pnp", "essential"):
        return "tracked"
    if r.method == "init":
        return "tracked" if r.is_keyframe else "lost"
    if r.method == "prior" and not r.extra.get("no_pose"):
        return "predicted"
    return "lost"


def working_size(seq: Sequence, cfg: dict, predictor=None) -> tuple[int, int]:
    """(h, w) the system runs at: config ``frontend.size``, else the network's, else the image capped in width."""
    if cfg["frontend"]["size"] is not None:
        h, w = cfg["frontend"]["size"]
        return int(h), int(w)
    if predictor is not None:
        return tuple(predictor.input_size)
    H, W = seq.size
    mw = int(cfg["frontend"]["max_width"])
    if W <= mw:
        return int(H), int(W)
    return int(round(H * mw / W)), mw


def make_tracker(cfg: dict, K: np.ndarray, hw: tuple[int, int], session: str = "",
                 T_world_first: Optional[np.ndarray] = None) -> Tracker:
    """The tracker of a resolved config: its ``tracker``, ``keyframe`` and ``local_ba`` sections and seed."""
    return Tracker(K, hw, TrackerConfig(**cfg["tracker"]), session=session, T_world_first=T_world_first,
                   keyframe=KeyframeCriteria(**cfg["keyframe"]), local_ba=LocalBAConfig(**cfg["local_ba"]),
                   seed=int(cfg["seed"]))


def _load_chunk(seq: Sequence, idx: list[int], hw: tuple[int, int]) -> list[tuple[int, Optional[np.ndarray], str]]:
    """(index, (h, w, 3) float32 image or None, warning) for each frame of the chunk."""
    out = []
    for i in idx:
        try:
            img = seq.image(i)
            if img.ndim != 3 or img.shape[2] != 3 or not np.isfinite(img).all():
                raise DatasetError(seq.image_paths[i], f"frame {i} decoded to shape {img.shape} / non-finite values",
                                   "expected an (H, W, 3) image")
            img = cv2.resize(img, (hw[1], hw[0]), interpolation=cv2.INTER_AREA) if img.shape[:2] != hw else img
            out.append((i, np.ascontiguousarray(img, np.float32), ""))
        except (DatasetError, OSError, cv2.error) as e:
            out.append((i, None, f"frame {i} ({seq.image_paths[i]}) skipped: {e}"))
    return out


def run_self_calibrated(seq: Sequence, cfg: dict, source: FeatureSource, predictor=None,
                        reference: Optional[list[Keyframe]] = None, max_frames: Optional[int] = None,
                        progress: bool = True, session: Optional[str] = None) -> RunResult:
    """:func:`run_sequence`, repeated ``global_ba.focal_passes`` times when ``global_ba.refine_focal`` is on:
    each pass tracks with the focal length the previous pass's final adjustment estimated.

    Why: the final adjustment can correct the focal length, but the tracking, the triangulated
    depths and the local adjustments of that run were made with the old one. On KITTI 07 (SIFT,
    kitti_sift.yaml) a second pass helped on every seed and a third did not, while the focal length
    kept falling (docs/experiments.md).
    ``final_adjustment["focal_passes"]`` lists the focal length (px, working size) each pass started from
    and the one it ended with; ``seconds`` and ``fps`` count all passes.
    """
    gba = cfg["global_ba"]
    passes = max(1, int(gba["focal_passes"])) if gba["refine_focal"] else 1
    focal, seconds = [], 0.0
    for p in range(passes):
        res = run_sequence(seq, pass_config(cfg, p + 1), source, predictor, reference, max_frames, progress, session)
        seconds += res.seconds
        st = res.final_adjustment.get("global_ba") or {}
        if "focal_after" not in st:  # the adjustment did not run: nothing to start the next pass from
            break
        focal.append([st["focal_before"], st["focal_after"]])
        if p + 1 < passes:
            s = st["focal_after"] / st["focal_before"]
            K = seq.K.copy()
            K[0, 0] *= s
            K[1, 1] *= s
            seq = replace(seq, K=K)
            log.info("self-calibration pass %d of %d: focal length %.2f -> %.2f px (working size), tracking again",
                     p + 1, passes, st["focal_before"], st["focal_after"])
    if focal:
        res.final_adjustment["focal_passes"] = focal
    res.seconds, res.fps = seconds, len(res.poses) / max(seconds, 1e-9)
    return res


def pass_config(cfg: dict, p: int) -> dict:
    """The config of self-calibration pass ``p`` (1-based): ``rotation_factors`` off before its ``from_pass``."""
    rot = cfg["rotation_factors"]
    if not rot["enabled"] or p >= int(rot["from_pass"]):
        return cfg
    return {**cfg, "rotation_factors": {**rot, "enabled": False}}


def run_sequence(seq: Sequence, cfg: dict, source: FeatureSource, predictor=None,
                 reference: Optional[list[Keyframe]] = None, max_frames: Optional[int] = None,
                 progress: bool = True, session: Optional[str] = None) -> RunResult:
    """Track ``seq`` with ``source`` and optimise the keyframe pose graph.

    Args:
        seq: the sequence (full-resolution K; frames are resized to the working size here).
        cfg: the resolved SLAM config (slam.config.load_config).
        source: the front end.
        predictor: the networks, if any (decides the working size).
        reference: the keyframes of a saved run at their optimised poses, ids already offset
            (slam.run.load_reference); they are fixed and serve as cross-session closure candidates.
        max_frames: process only the first N frames.
        session: name of this session (default: the sequence name).
    """
    seed = int(cfg["seed"])
    cv2.setRNGSeed(seed)
    n = len(seq) if max_frames is None else min(len(seq), int(max_frames))
    if n <= 0:
        raise ValueError(f"nothing to do: sequence {seq.name} has {len(seq)} frames, max_frames={max_frames}")
    hw = working_size(seq, cfg, predictor)
    K = scale_intrinsics(seq.K, seq.size, hw)
    session = session or seq.name
    if reference and reference[0].session == session:
        session = session + "#live"
    bk = RunGraph(cfg, K, reference)
    chunk = max(1, int(cfg["frontend"]["chunk"]))
    t0 = time.perf_counter()
    # the networks get every core; matching, RANSAC and the graph work on small matrices where a
    # second intra-op thread only adds synchronisation (matching many times slower on a busy machine)
    net_threads = torch.get_num_threads()
    with _threads(1):
        return _FrameLoop(seq, cfg, source, bk, reference, n, hw, K, session, chunk, net_threads).run(progress, t0)


class _FrameLoop:
    """The frame loop and final solve of :func:`run_sequence` (torch at one thread outside the networks)."""

    def __init__(self, seq: Sequence, cfg: dict, source: FeatureSource, bk: RunGraph, reference, n: int,
                 hw: tuple[int, int], K: np.ndarray, session: str, chunk: int, net_threads: int) -> None:
        self.seq, self.cfg, self.source, self.bk, self.reference = seq, cfg, source, bk, reference
        self.n, self.hw, self.K, self.session, self.chunk, self.net_threads = n, hw, K, session, chunk, net_threads
        self.ahead = int(cfg["frontend"]["prefetch"])
        self.tracker: Optional[Tracker] = None
        self.skipped: list[str] = []
        self.relocalised = False
        self.frame_seconds: list[float] = []

    def prepare(self, start: int):
        """Decode, resize and extract one chunk (in the prefetch worker when ``frontend.prefetch`` > 0)."""
        loaded = _load_chunk(self.seq, list(range(start, min(self.n, start + self.chunk))), self.hw)
        good = [(i, img) for i, img, _ in loaded if img is not None]
        # Prefetching, tracking keeps one core and the network the rest (torch's intra-op thread count is
        # per thread once set); serially, the network gets every core.
        with _threads(max(1, self.net_threads - 1) if self.ahead else self.net_threads):
            feats = dict(zip([i for i, _ in good], self.source.extract([img for _, img in good]))) if good else {}
        return loaded, good, feats

    def priors(self, good: list) -> dict:
        """PoseNet priors of a chunk's frames: computed now (``always``) or on demand (``on_failure``)."""
        src, tr, mode = self.source, self.tracker, self.cfg["frontend"]["posenet_prior"]
        if src.has_prior and mode == "always" and tr is not None and tr.ref is not None and good:
            with _threads(1 if self.ahead else self.net_threads):  # never re-thread torch while the worker runs a network
                P = src.prior(tr.ref.image, [img for _, img in good])
            return {i: (tr.ref.kf_id, P[k]) for k, (i, _) in enumerate(good)}
        if src.has_prior and mode == "on_failure":
            return {i: _lazy_prior(src, lambda: self.tracker, img) for i, img in good}
        return {}

    def start_tracker(self, i: int, img: Optional[np.ndarray], feats: dict) -> Tracker:
        """The session's tracker, at the pose relocalised in the reference when there is one."""
        T0 = np.eye(4)
        if img is not None and self.reference is not None:
            probe = Keyframe(-1, i, self.session, np.eye(4), feats[i], _u8(img), self.K)
            self.source.describe_places([probe])
            T_reloc = self.bk.relocalise(probe)
            if T_reloc is not None:
                T0, self.relocalised = T_reloc, True
        return make_tracker(self.cfg, self.K, self.hw, self.session, T0)

    def frame(self, i: int, img: Optional[np.ndarray], warn: str, feats: dict, priors: dict) -> None:
        if self.tracker is None:
            self.tracker = self.start_tracker(i, img, feats)
        if img is None:
            log.warning(warn)
            self.skipped.append(warn)
            self.tracker.skip(i, warn)
        else:
            self.tracker.track(i, _u8(img), feats[i], float(self.seq.timestamps[i]), prior=priors.get(i))
        _drain(self.tracker, self.bk, self.source, soft_anchor=self.reference is not None)

    def run(self, progress: bool, t0: float) -> RunResult:
        from tqdm import tqdm

        bar = tqdm(total=self.n, desc=f"slam {self.seq.name} [{self.source.name}]", unit="frame",
                   disable=not progress, dynamic_ncols=True)
        t_waited = time.perf_counter()
        for loaded, good, feats in prefetched(self.prepare, range(0, self.n, self.chunk), self.ahead):
            t_chunk = time.perf_counter()
            waited = t_chunk - t_waited  # serial: the whole extraction; prefetched: only what tracking did not hide
            priors = self.priors(good)
            # per-frame share of the caller's wall time outside tracking (waiting for the chunk, priors), so
            # that the frame times add up to the run's time in both modes
            shared = (waited + time.perf_counter() - t_chunk) / max(len(loaded), 1)
            for i, img, warn in loaded:
                t_frame = time.perf_counter()
                self.frame(i, img, warn, feats, priors)
                self.frame_seconds.append(shared + time.perf_counter() - t_frame)
                bar.update(1)
            tr = self.tracker
            bar.set_postfix(fps=f"{bar.n / max(time.perf_counter() - t0, 1e-9):.1f}",
                            kf=len(tr.keyframes) if tr else 0, lost=tr.n_failures if tr else 0)
            t_waited = time.perf_counter()
        bar.close()
        return self.result(t0)

    def result(self, t0: float) -> RunResult:
        tracker, n = self.tracker, self.n
        if tracker is None or not tracker.keyframes:
            raise ValueError(f"sequence {self.seq.name}: no frame of the first {n} had enough keypoints "
                             f"(>= {self.cfg['tracker']['min_keypoints']}) to start tracking (blank or unreadable frames?)")
        frontend_poses = np.stack([r.T_world_cam for r in tracker.results])
        final = solve_run(tracker, self.bk, self.cfg, self.K)
        seconds = time.perf_counter() - t0
        return RunResult(
            poses=final.poses, poses_frontend=frontend_poses, poses_graph=final.poses_graph,
            timestamps=np.asarray(self.seq.timestamps[:n], np.float64),
            keyframes=sorted(tracker.keyframes.values(), key=lambda k: k.kf_id), kf_poses=final.kf_poses,
            methods=[r.method for r in tracker.results], lost=np.array([r.lost for r in tracker.results]),
            skipped=self.skipped, n_loops=self.bk.graph.n_loops, n_cross_session=len(self.bk.cross),
            n_reinit=tracker.n_reinit, fps=n / seconds, seconds=seconds, working_size=self.hw,
            K=np.asarray(min(tracker.keyframes.values(), key=lambda k: k.kf_id).K),  # global_ba.refine_focal may refine it
            relocalised=self.relocalised, merge_scale=final.merge_scale, frame_seconds=self.frame_seconds,
            keyframe_reasons=[r.reason for r in tracker.results if r.is_keyframe],
            final_adjustment=final.final_adjustment, status=[frame_status(r) for r in tracker.results],
            closures=self.bk.graph.closures() + [("cross_session", c.live_id, c.ref_id) for c in self.bk.cross],
            ref_kf_poses=dict(self.bk.ref_poses) if final.merge_scale is not None else {})


class _threads:
    """Context: torch runs with ``n`` intra-op threads inside, the previous count after."""

    def __init__(self, n: int) -> None:
        self.n = int(n)

    def __enter__(self) -> None:
        self.prev = torch.get_num_threads()
        if self.prev != self.n:
            torch.set_num_threads(self.n)

    def __exit__(self, *exc) -> None:
        if torch.get_num_threads() != self.prev:
            torch.set_num_threads(self.prev)


def _lazy_prior(source: FeatureSource, get_tracker, img: np.ndarray):
    """A zero-argument callable: PoseNet ``(ref kf_id, T_cur_ref)`` against the tracker's reference at call time."""
    def call():
        tr = get_tracker()
        if tr is None or tr.ref is None:
            return None
        return tr.ref.kf_id, source.prior(tr.ref.image, [img])[0]
    return call


def _u8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _drain(tracker: Tracker, bk: RunGraph, source: FeatureSource, soft_anchor: bool) -> None:
    """Hand the tracker's new keyframes and edges to the back end; adopt the iSAM2 estimate."""
    kfs, edges = tracker.take_new()
    if not kfs and not edges:
        return
    source.describe_places(kfs)
    for kf in kfs:
        bk.add_keyframe(kf, soft_anchor)
    for e in edges:
        bk.add_edge(e)
    for kf in kfs:
        bk.detect_closures(kf)
    try:
        bk.graph.update()
    except RuntimeError as e:  # gtsam: indeterminate iSAM2 step; the damped batch solve copes
        log.warning("iSAM2 step failed (%s); falling back to a batch solve", str(e).strip().splitlines()[0])
        try:
            bk.graph.optimize()
        except RuntimeError:
            log.warning("batch solve failed too; keyframes keep their tracked poses for now")
            return
    tracker.set_keyframe_poses(bk.graph.estimate())

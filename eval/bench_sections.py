"""The bench's measurements: speed, long-drive cost, trajectory accuracy and the "no feat" ablation.

Each section is a function ``(ctx) -> dict`` of plain JSON data; a failed measurement is recorded
as ``{"error": "..."}`` in its place so one broken cell never hides the rest of the table.
"""
from __future__ import annotations

import importlib.util
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .bench_runner import REPO, Runner, StepError, SyntheticGT, ensure_synthetic, parse_json_stdout
from .reference_vo import ReferenceVOConfig, evaluate_reference

RECORDED = "synthetic_night"  # its defeat run also writes a rerun recording when the [view] extra is installed
FRONTENDS = ("defeat", "orb", "sift", "xfeat", "posenet")  # xfeat: slam.run needs the [xfeat] extra
# Names slam.run might give per-frame wall times (the bench reads whichever it finds).
FRAME_TIME_KEYS = ("frame_seconds", "frame_times", "per_frame_seconds")
# the SLAM config each (sequence, front end) runs with in the accuracy section: the ones the README's
# KITTI numbers come from; everything else runs on the defaults (slam.schema)
SLAM_CONFIGS = {("kitti_07", "sift"): "kitti_sift.yaml", ("kitti_07", "orb"): "kitti.yaml"}
SLAM_CONFIG_DIR = REPO / "configs" / "slam"
FRAME_TIME_FILES = ("frame_times.txt", "frame_seconds.txt", "timings.txt")


@dataclass
class BenchConfig:
    """Sizes of one bench run (``--quick`` shrinks them)."""

    quick: bool = False
    synth_frames: int = 300               # per condition, as configs/sequences.yaml renders them
    synth_size: tuple[int, int] = (192, 640)
    kitti_frames: int | None = None       # None: all frames of the shared excerpt
    long_frames: int = 1100
    long_probes: tuple[int, int] = (200, 850)  # early probe; first frame the late one (same place, later lap) may be
    long_window: int = 10                 # frames either side of a probe (median)
    feature_pairs: int = 20               # per pair kind
    feature_points: int = 2000            # ground-truth matches sampled per pair
    feature_negatives: int = 20
    diag_frames: int = 40                 # defeat.diagnose: evenly spaced frames t (each with t+1) per condition
    diag_size: tuple[int, ...] = ()       # its network size; (): the checkpoint's trained size
    pair_frontends: str = "defeat,sift,orb,xfeat"  # slam.pair_check front ends on the RobotCar day/night pairs
    profile_repeats: int = 5
    profile_warmup: int = 2
    profile_batch: int = 8                # frames per network call, as slam.run's frontend.chunk
    seed: int = 0                         # the synthetic town's seed (7: the held-out town no model trains on)
    ablation_slam: bool = True            # ablation: also the night SLAM run with each model's depth
    slam_seeds: tuple[int, ...] = (0, 1, 2)  # multisession: RANSAC seeds (one day, night, night+day run each)

    @classmethod
    def preset(cls, quick: bool) -> "BenchConfig":
        if not quick:
            return cls()
        return cls(quick=True, synth_frames=40, kitti_frames=40, long_frames=360, long_probes=(20, 200),
                   feature_pairs=4, feature_points=800, diag_frames=12, profile_repeats=3, profile_warmup=1)


    def with_overrides(self, items: list[str]) -> "BenchConfig":
        """A copy with ``key=value`` items applied (``synth_size=96x320``, ``long_probes=100,1000``)."""
        changes = {}
        for item in items:
            key, _, raw = item.partition("=")
            key = key.strip()
            if key not in self.__dataclass_fields__ or not raw:
                raise ValueError(f"bench setting {item!r}: expected KEY=VALUE with KEY one of "
                                 f"{', '.join(self.__dataclass_fields__)}")
            current = getattr(self, key)
            try:
                if isinstance(current, tuple):
                    changes[key] = tuple(int(v) for v in raw.replace("x", ",").split(","))
                elif isinstance(current, bool):
                    changes[key] = raw.lower() in ("1", "true", "yes")
                elif current is None or isinstance(current, int):
                    changes[key] = None if raw.lower() == "none" else int(raw)
                else:
                    changes[key] = type(current)(raw)
            except ValueError:
                raise ValueError(f"bench setting {item!r}: {raw!r} is not a valid {key}") from None
        return replace(self, **changes)


@dataclass
class BenchContext:
    cfg: BenchConfig
    runner: Runner
    out: Path
    data_root: Path
    cache: Path
    checkpoint: Path
    checkpoint_nofeat: Path
    frontends: tuple[str, ...] = FRONTENDS
    long_frontend: str | None = None
    results: dict = field(default_factory=dict)

    @property
    def work(self) -> Path:
        return self.out / "work"

    def has_checkpoint(self, nofeat: bool = False) -> bool:
        return (self.checkpoint_nofeat if nofeat else self.checkpoint).is_file()

    def need_checkpoint(self, nofeat: bool = False) -> Path:
        path = self.checkpoint_nofeat if nofeat else self.checkpoint
        if not path.is_file():
            opt = "--checkpoint-nofeat" if nofeat else "--checkpoint"
            raise StepError(f"checkpoint {path} not found (train one with python -m defeat.train and pass {opt})")
        return path

    def synthetic(self, condition: str, frames: int | None = None, size: tuple[int, int] | None = None) -> Path:
        return ensure_synthetic(self.runner, self.cache, condition, frames or self.cfg.synth_frames,
                                tuple(size or self.cfg.synth_size), self.cfg.seed)


def guarded(fn, *args, **kwargs) -> dict:
    """``fn(*args)``, or ``{"error": message}`` when a step of it failed."""
    try:
        return fn(*args, **kwargs)
    except (StepError, ValueError, OSError, KeyError) as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


# -- slam.run ----------------------------------------------------------------------------------
def slam_run(ctx: BenchContext, sequence: str, frontend: str, out: Path, checkpoint: Path | None,
             max_frames: int | None = None, learned_depth: bool = False, log: str = "",
             extra: tuple = ()) -> dict:
    """One ``python -m slam.run``; returns its metrics.json plus per-frame times when it wrote them.

    Classical front ends run as plain OpenCV baselines (``learned_depth=false``) unless asked otherwise.
    """
    args = ["--sequence", sequence, "--frontend", frontend, "--out", out, "--quiet",
            "--data-root", ctx.data_root]
    if checkpoint is not None:
        args += ["--checkpoint", checkpoint]
    if max_frames:
        args += ["--max-frames", max_frames]
    if frontend != "defeat":
        args += ["--set", f"frontend.learned_depth={'true' if learned_depth else 'false'}"]
    ctx.runner.module("slam.run", args + list(extra), log=log or f"slam_{out.name}")
    metrics = json.loads((out / "metrics.json").read_text())
    metrics.pop("config", None)
    metrics["frame_seconds"] = read_frame_times(out, metrics)
    return metrics


def read_frame_times(run_dir: Path, metrics: dict) -> list[float] | None:
    """Per-frame wall seconds written by slam.run (metrics.json key or a one-number-a-line file), or None."""
    for key in FRAME_TIME_KEYS:
        if isinstance(metrics.get(key), list):
            return [float(v) for v in metrics[key]]
    for name in FRAME_TIME_FILES:
        p = run_dir / name
        if p.is_file():
            return [float(ln.split()[-1]) for ln in p.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    return None


def _accuracy_entry(m: dict) -> dict:
    keep = ("ate_sim3", "ate_se3", "rpe_trans", "rpe_rot_deg", "fps", "seconds", "frames", "keyframes",
            "tracking_failures", "loop_closures", "working_size", "checkpoint")
    out = {k: m.get(k) for k in keep}
    if "recording" in m:
        out["recording_s"] = m["recording"].get("seconds")
    return out


# -- sections ----------------------------------------------------------------------------------
def section_profile(ctx: BenchContext, size: list[int] | None = None) -> dict:
    """Bare network speed and training-step cost (``python -m defeat.profile --json``); with ``size``
    (h, w), the forward passes alone at that size (no training step)."""
    ck = ctx.need_checkpoint()
    args = ["--checkpoint", ck, "--json", "--repeats", ctx.cfg.profile_repeats,
            "--warmup", ctx.cfg.profile_warmup, "--batch", ctx.cfg.profile_batch]
    if size is not None:
        args += ["--size", f"{size[0]}x{size[1]}", "--no-train"]
    text = ctx.runner.module("defeat.profile", args, log="profile" if size is None else f"profile_{size[0]}x{size[1]}")
    res = parse_json_stdout(text, "defeat.profile")
    res.pop("config", None)
    return res


def posenet_run(ctx: BenchContext, name: str, sequence: str, max_frames: int | None) -> dict:
    """PoseNet-only dead reckoning (``defeat.profile vo``), scored here against the ground truth it writes."""
    from .trajectory import evaluate, read_kitti

    ck = ctx.need_checkpoint()
    d = ctx.work / "accuracy" / name / "posenet"
    args = ["vo", "--checkpoint", ck, "--sequence", sequence, "--data-root", ctx.data_root,
            "--out", d / "trajectory.kitti.txt", "--gt-out", d / "gt.kitti.txt", "--json"]
    if max_frames:
        args += ["--max-frames", max_frames]
    rec = parse_json_stdout(ctx.runner.module("defeat.profile", args, log=f"posenet_{name}"), "defeat.profile vo")
    est, _ = read_kitti(d / "trajectory.kitti.txt")
    gt, _ = read_kitti(d / "gt.kitti.txt")
    m = evaluate(gt, est, align="sim3", delta=1, delta_unit="frames")
    return {"ate_sim3": m["ate_rmse"], "ate_se3": evaluate(gt, est, align="se3")["ate_rmse"],
            "rpe_trans": m["rpe_trans_rmse"], "rpe_rot_deg": m["rpe_rot_deg_rmse"], "fps": rec["fps"],
            "seconds": rec["seconds"], "frames": rec["frames"], "checkpoint": str(ck)}


def section_accuracy(ctx: BenchContext) -> dict:
    """ATE (Sim(3)) and RPE per sequence and front end."""
    out: dict = {}
    for name, (sequence, max_frames) in guarded_sequences(ctx).items():
        row = out.setdefault(name, {})
        if isinstance(sequence, dict):  # the data could not be prepared
            row.update({fe: sequence for fe in ctx.frontends})
            continue
        for fe in ctx.frontends:
            if fe == "posenet":
                row[fe] = guarded(posenet_run, ctx, name, sequence, max_frames)
                continue
            ck = ctx.need_checkpoint() if fe == "defeat" and ctx.has_checkpoint() else None
            if fe == "defeat" and ck is None:
                row[fe] = {"error": f"StepError: checkpoint {ctx.checkpoint} not found"}
                continue
            config = accuracy_config(name, fe)
            extra = ("--config", config) if config is not None else ()
            if fe == "defeat" and name == RECORDED and importlib.util.find_spec("rerun") is not None:
                extra += ("--rerun",)   # the recording's cost is read off this run (section speed)
            row[fe] = guarded(lambda: _accuracy_entry(slam_run(
                ctx, sequence, fe, ctx.work / "accuracy" / name / fe, ck, max_frames, log=f"slam_{name}_{fe}",
                extra=extra)))
            if "error" not in row[fe]:
                row[fe]["config"] = config.name if config is not None else "defaults"
        if name == "kitti_07":
            row.update({f"reference_{f}": guarded(reference_run, ctx, f, max_frames)
                        for f in ("sift", "orb") if f in ctx.frontends})
    return out


def reference_run(ctx: BenchContext, features: str, max_frames: int | None) -> dict:
    """The issue's yardstick on KITTI 07 (``eval.reference_vo``: frame-to-frame essential VO with the
    ground-truth step lengths), to read next to the SLAM rows."""
    odo = Path(ctx.data_root) / "kitti_odometry"
    res = evaluate_reference(odo / "sequences" / "07", odo / "poses" / "07.txt", ReferenceVOConfig(features),
                             max_frames)
    return {"ate_sim3": res["ate_sim3_gt_step_lengths"], "frames": res["frames"],
            "config": "eval.reference_vo, ground-truth step lengths"}


def accuracy_config(sequence: str, frontend: str) -> Path | None:
    """The SLAM config file the accuracy section runs ``frontend`` on ``sequence`` with (None: the default)."""
    name = SLAM_CONFIGS.get((sequence, frontend))
    return SLAM_CONFIG_DIR / name if name else None


def guarded_sequences(ctx: BenchContext) -> dict:
    names = {"kitti_07": lambda: ("kitti_07", ctx.cfg.kitti_frames),
             "synthetic_day": lambda: (str(ctx.synthetic("day")), None),
             "synthetic_night": lambda: (str(ctx.synthetic("night")), None)}
    out = {}
    for name, make in names.items():
        try:
            out[name] = make()
        except (StepError, OSError, ValueError) as exc:
            out[name] = ({"error": f"data: {exc}"}, None)
    return out


def section_speed(ctx: BenchContext, profile: dict, accuracy: dict, bare_fps=None) -> dict:
    """SLAM end-to-end frames/s against the bare networks at the same resolution, and the training step.

    ``bare_fps(size)`` times the bare forward at another (h, w) (default: ``defeat.profile --size``).
    """
    if bare_fps is None:
        pose_s = profile.get("forward", {}).get("pose_s_per_batch")

        def bare_fps(size):
            # DispNet and FeatNet at the working size, PoseNet at its trained size (as slam.run runs them)
            fwd = section_profile(ctx, list(size)).get("forward", {})
            nets = fwd.get("disp_feat_points_s_per_batch", fwd.get("disp_feat_s_per_batch"))
            if nets is None or pose_s is None:
                return None
            return ctx.cfg.profile_batch / (nets + pose_s)
    res: dict = {"profile": profile}
    fwd, train = profile.get("forward", {}), profile.get("train", {})
    # slam.run's defeat front end takes FeatNet's descriptors at its keypoints only (frontend.point_descriptors):
    # its ratio is against the same computation
    res["nets_fps"] = fwd.get("points_nets_fps", fwd.get("all_nets_fps"))
    res["dense_nets_fps"] = fwd.get("all_nets_fps")
    res["nets_size"] = profile.get("size")
    res["train_step_s"], res["bare_fwd_bwd_s"] = train.get("train_step_s"), train.get("bare_fwd_bwd_s")
    res["train_over_bare"] = train.get("train_over_bare")
    slam = {}
    for name, row in accuracy.items():
        m = row.get("defeat", {})
        if m.get("fps"):
            slam[name] = {"fps": m["fps"], "working_size": m.get("working_size")}
    res["slam_defeat"] = slam
    # slam.run --rerun writes the recording after the run: its seconds are all it adds
    res["recording_over_run"] = {name: row["defeat"]["recording_s"] / row["defeat"]["seconds"]
                                 for name, row in accuracy.items()
                                 if row.get("defeat", {}).get("recording_s") is not None and row["defeat"].get("seconds")}
    # Each SLAM run is compared with the bare networks at its own working size (the networks may run at
    # another size than they were trained at), timed once per distinct size.
    bare = {tuple(res["nets_size"] or ()): res["nets_fps"]}
    size_of = {k: tuple(v.get("working_size") or res["nets_size"] or ()) for k, v in slam.items()}
    for size in size_of.values():
        if size and size not in bare:
            try:
                bare[size] = bare_fps(size)
            except (StepError, ValueError, OSError, KeyError) as exc:  # one failed timing must not end the bench
                bare[size] = None
                res.setdefault("bare_errors", {})["x".join(map(str, size))] = f"{type(exc).__name__}: {exc}"
    res["bare_fps_at"] = {"x".join(map(str, k)): f for k, f in bare.items() if k}
    res["slam_over_nets"] = {}
    for k, v in slam.items():
        f = bare.get(size_of[k])
        if f:
            res["slam_over_nets"][k] = v["fps"] / f
    return res


def probe_costs(frame_seconds: list[float], probes: tuple[int, ...], window: int) -> dict[str, float]:
    """Median per-frame seconds in ``[p - window, p + window]`` around each probe frame (1-based)."""
    t = np.asarray(frame_seconds, np.float64)
    out = {}
    for p in probes:
        lo, hi = max(0, p - 1 - window), min(len(t), p + window)
        if lo >= hi or p > len(t):
            raise ValueError(f"per-frame times cover {len(t)} frames, the probe needs frame {p}")
        out[str(p)] = float(np.median(t[lo:hi]))
    return out


def same_place_probe(positions: np.ndarray, early: int, late_from: int, window: int) -> int:
    """The 1-based frame at or after ``late_from`` (a later lap) nearest in position to frame ``early``.

    Comparing the per-frame cost at one place on two laps measures growth with the map, not the
    scene (a busy crossing costs more than a straight street whatever the map's size).

    Args:
        positions: (N, 3) camera centres, frame i at row i - 1.
        early: 1-based probe frame of the first lap.
        late_from: the first 1-based frame that may serve as the late probe.
        window: the late probe keeps this many frames after it inside the sequence.
    """
    n = len(positions)
    last = n - window
    if not window < early <= n:
        raise ValueError(f"early probe {early} must lie in ({window}, {n}] (window {window}, {n} frames)")
    if late_from <= early + 2 * window:
        raise ValueError(f"late probes start at frame {late_from}, within two windows ({window}) of the early "
                         f"probe {early}: the two windows would overlap")
    if late_from > last:
        raise ValueError(f"a drive of {n} frames has no frame in [{late_from}, {last}] for the late probe "
                         f"(early probe {early}, window {window}); drive longer")
    cand = np.arange(late_from, last + 1)
    d = np.linalg.norm(positions[cand - 1] - positions[early - 1], axis=1)
    return int(cand[int(np.argmin(d))])


def section_long(ctx: BenchContext, size: tuple[int, int] | None) -> dict:
    """Per-frame cost early and late in a long synthetic drive at the network size (it must not grow)."""
    size = tuple(size or (96, 320))
    frontend = ctx.long_frontend or ("defeat" if ctx.has_checkpoint() else "orb")
    folder = ctx.synthetic("day", ctx.cfg.long_frames, size)
    ck = ctx.need_checkpoint() if ctx.has_checkpoint() else None
    # The classical front end uses the checkpoint's depth when one exists (monocular-only tracking
    # of a 1000-frame drive measures scale drift, not cost).
    m = slam_run(ctx, str(folder), frontend, ctx.work / "long" / frontend, ck,
                 learned_depth=ck is not None, log=f"slam_long_{frontend}")
    res = {"frontend": frontend, "frames": m.get("frames"), "size": list(size), "fps": m.get("fps"),
           "keyframes": m.get("keyframes"), "loop_closures": m.get("loop_closures"), "ate_sim3": m.get("ate_sim3"),
           "probes": list(ctx.cfg.long_probes)}
    if m["frame_seconds"] is None:
        res["missing"] = ("slam.run wrote no per-frame times (expected metrics.json 'frame_seconds': "
                          "one wall-clock duration per processed frame)")
        return res
    early, late_from = ctx.cfg.long_probes
    centres = SyntheticGT.read(folder).poses[:, :3, 3]
    late = same_place_probe(centres, early, late_from, ctx.cfg.long_window)
    res["probes"] = [early, late]
    res["probe_distance_m"] = float(np.linalg.norm(centres[late - 1] - centres[early - 1]))
    cost = probe_costs(m["frame_seconds"], (early, late), ctx.cfg.long_window)
    res["cost_s"] = cost
    first, last = cost[str(early)], cost[str(late)]
    res["growth"] = last / first if first > 0 else None
    return res


def predict_depth(ctx: BenchContext, checkpoint: Path, images: Path, out: Path, features: bool = False) -> Path:
    args = ["--checkpoint", checkpoint, "--images", images, "--out", out]
    ctx.runner.module("defeat.predict", args + (["--save-features"] if features else []), log=f"predict_{out.name}")
    return out


def section_ablation(ctx: BenchContext) -> dict:
    """Full vs "no feat": depth errors by day and night (median scaling, no crop) and ATE by night."""
    from .depth import evaluate_depth_folders

    models = {"full": False, "no_feat": True}
    res: dict = {"depth": {}, "ate_night": {}}
    for model, nofeat in models.items():
        for cond in ("day", "night"):
            def depth_cell(cond=cond, nofeat=nofeat, model=model):
                folder = ctx.synthetic(cond)
                pred = predict_depth(ctx, ctx.need_checkpoint(nofeat), folder / "image_2",
                                     ctx.work / "ablation" / f"depth_{model}_{cond}")
                return evaluate_depth_folders(pred / "depth16", folder / "depth", median_scaling=True, crop=None,
                                              min_depth=1e-3, max_depth=80.0)
            res["depth"].setdefault(model, {})[cond] = guarded(depth_cell)
        if not ctx.cfg.ablation_slam:
            continue
        # Both checkpoints drive the same ORB front end with their learned depth: only the model differs.
        res["ate_night"][model] = guarded(lambda nofeat=nofeat, model=model: _accuracy_entry(slam_run(
            ctx, str(ctx.synthetic("night")), "orb", ctx.work / "ablation" / f"slam_{model}_night",
            ctx.need_checkpoint(nofeat), learned_depth=True, log=f"slam_ablation_{model}")))
    return res


def _session_entry(m: dict) -> dict:
    keys = ("ate_sim3", "ate_sim3_pose_graph", "loop_closures", "cross_session_closures", "merge_scale",
            "tracking_failures", "fps", "frames")
    return {k: m.get(k) for k in keys}


def section_multisession(ctx: BenchContext) -> dict:
    """Per RANSAC seed: a synthetic day run, the night run alone, and the night run against that day run.

    The defeat front end with the cross-domain checkpoint when it exists (``defeat/assets/demo_xdomain.pt``
    next to ``--checkpoint``), since only that model verifies night keyframes against day ones.
    """
    ck = ctx.checkpoint.with_name("demo_xdomain.pt")
    ck = ck if ck.is_file() else ctx.need_checkpoint()
    day, night = str(ctx.synthetic("day")), str(ctx.synthetic("night"))
    work = ctx.work / "multisession"
    out: dict = {"checkpoint": ck.name, "seeds": {}}
    for seed in ctx.cfg.slam_seeds:
        s = ("--set", f"seed={seed}")
        per: dict = {}
        per["day"] = guarded(lambda: _session_entry(slam_run(ctx, day, "defeat", work / f"day_{seed}", ck,
                                                             log=f"slam_ms_day_{seed}", extra=s)))
        per["night"] = guarded(lambda: _session_entry(slam_run(ctx, night, "defeat", work / f"night_{seed}", ck,
                                                               log=f"slam_ms_night_{seed}", extra=s)))
        ref = ("--reference", work / f"day_{seed}") + s
        per["night_with_day"] = ({"error": "no day run to localise against"} if "error" in per["day"] else guarded(
            lambda: _session_entry(slam_run(ctx, night, "defeat", work / f"night_ref_{seed}", ck,
                                            log=f"slam_ms_night_ref_{seed}", extra=ref))))
        out["seeds"][str(seed)] = per
    return out

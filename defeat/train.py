"""Self-supervised training of DeFeat-Net from monocular video.

    python -m defeat.train --config configs/train/kitti07.yaml --out runs/k07 [--max-steps N]
        [--device auto|cpu|cuda] [--resume] [--data-root DIR] [--set key=value ...]
    torchrun --nproc_per_node 2 -m defeat.train ...     (DDP: gloo on CPU, NCCL on GPU)

Writes ``OUT/metrics.jsonl`` (one object per logged step), ``OUT/run.json`` (config,
version, command) and ``OUT/checkpoints/{last,step_NNNNNNN}.pt``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

import torch
import torch.distributed as dist
import yaml
from tqdm import tqdm

from common.cli import UsageError, check_writable_dir, existing_file, guarded, positive_int

from . import __version__
from .checkpoint import (CheckpointError, IncompatibleCheckpoint, check_compatible, load_checkpoint,
                         load_model_state, make_checkpoint, require_resumable, save_atomic)
from .config import load_config
from .data.aligned import AlignedPairs
from .data.split_triplets import SplitTriplets, kitti_raw_root
from .device import pick_device
from .ema import WeightAverage
from .data.triplets import TripletSet, batch_indices, color_jitter, step_generator
from .model import DeFeatModel

TERMS = ("photo", "smooth", "feat_warp", "contrastive", "known_warp", "layout", "pose_cycle", "pose_unmasked",
         "pose_align", "pose_teacher", "cross_domain")


def build_data(cfg: dict, data_root: str | None) -> TripletSet | SplitTriplets | None:
    """Open every configured sequence through the registry and cache its triplets (None: the
    cross-domain objective, which uses no triplets)."""
    from .data.registry import open_sequence

    if cfg["train"]["objective"] == "cross_domain":
        return None
    d = cfg["data"]
    if d["split"] is not None:
        return split_data(d, data_root or d["data_root"])
    seqs = []
    for name in d["sequences"]:
        seq = open_sequence(name, data_root=data_root or d["data_root"])
        idx = list(range(0, len(seq), d["stride"]))
        if d["max_frames"]:
            idx = idx[: d["max_frames"]]
        seqs.append(seq.subset(idx) if len(idx) != len(seq) else seq)
    teacher = None
    if cfg["loss"]["pose_teacher"] == "essential":
        from .data.registry import cache_root
        from .pose_teacher import cached_teacher

        teacher = [cached_teacher(s, d["frame_gap"], cache_root() / "pose_teacher")[0] for s in seqs]
    return TripletSet(seqs, tuple(d["size"]), d["frame_gap"], light=d["camera_light"], teacher=teacher)


def split_data(d: dict, data_root: str | None) -> SplitTriplets:
    """Triplets of the split list ``d["split"]`` over KITTI raw under the data root."""
    from .data.kitti_raw import read_split
    from .data.registry import resolve_data_root

    root = resolve_data_root(data_root)
    path = Path(d["split"])
    if not path.is_absolute() and not path.is_file() and (root / path).is_file():
        path = root / path
    return SplitTriplets(read_split(path), kitti_raw_root(root), tuple(d["size"]), d["frame_gap"])


def warmup_pool(cfg: dict, data: TripletSet | None) -> list[int] | None:
    """Triplet ids of ``data.warmup_sequences`` (None when there is no warm-up)."""
    d = cfg["data"]
    if data is None or not d["warmup_steps"]:
        return None
    keep = {i for i, name in enumerate(d["sequences"]) if name in set(d["warmup_sequences"])}
    pool = [j for j, (s, _) in enumerate(data.index) if s in keep]
    if not pool:
        raise ValueError(f"data.warmup_sequences {d['warmup_sequences']} give no training triplets")
    return pool


def build_cross(cfg: dict, data_root: str | None) -> AlignedPairs | None:
    """Aligned pairs of the configured ``cross_domain.runs``, or None when the term is off."""
    from .data.registry import open_sequence

    c = cfg["cross_domain"]
    if c["weight"] <= 0:
        return None
    root = data_root or cfg["data"]["data_root"]
    runs = [(open_sequence(a, data_root=root), open_sequence(b, data_root=root)) for a, b in c["runs"]]
    return AlignedPairs(runs, tuple(cfg["data"]["size"]), c["max_dist"], c["max_angle_deg"], c["within_gap"])


class Trainer:
    """One training run; works alone or as one rank of a DDP group."""

    def __init__(self, cfg: dict, out: Path, device: torch.device, data: TripletSet | None,
                 rank: int = 0, world: int = 1, cross: AlignedPairs | None = None) -> None:
        self.cfg, self.out, self.device, self.data, self.cross = cfg, out, device, data, cross
        self.rank, self.world = rank, world
        torch.manual_seed(cfg["seed"])  # identical initial weights on every rank
        self.model = DeFeatModel(cfg).to(device)
        self.module = self.model
        if cfg["train"]["objective"] == "cross_domain":  # FeatNet alone: depth and pose stay as loaded
            for name in ("disp", "pose"):
                self.module.nets[name].requires_grad_(False).eval()
        if world > 1:
            ids = [device.index] if device.type == "cuda" else None
            self.model = torch.nn.parallel.DistributedDataParallel(self.module, device_ids=ids)
        t = cfg["train"]
        self.trainable = [p for p in self.module.parameters() if p.requires_grad]
        self.opt = torch.optim.Adam(self.trainable, lr=t["lr"], weight_decay=t["weight_decay"])
        step_size = t["lr_decay_steps"] or 10**12
        self.sched = torch.optim.lr_scheduler.StepLR(self.opt, step_size=step_size, gamma=t["lr_decay"])
        self.step = 0
        self.bad_steps = 0
        self.moments_since = 0   # the step Adam's moments started from zero (0: a fresh run)
        self.ema = WeightAverage(self.module, t["ema_decay"]) if t["ema_decay"] > 0 else None
        self.ema_since = 0       # the step the weight average started from the live weights
        self.warmup_pool = warmup_pool(cfg, data)

    # -- checkpoints -------------------------------------------------------------------
    def checkpoint(self) -> dict:
        extra = {"bad_steps": self.bad_steps, "moments_since": self.moments_since}
        if self.ema is not None:
            extra["ema_since"] = self.ema_since
        return make_checkpoint(self.cfg, self.step, self.module.state_dict(), self.opt.state_dict(),
                               self.sched.state_dict(), extra,
                               ema_state=self.ema.state_dict() if self.ema is not None else None)

    def save(self) -> None:
        if self.rank != 0:
            return
        ckdir = self.out / "checkpoints"
        ck = self.checkpoint()
        save_atomic(ck, ckdir / f"step_{self.step:07d}.pt")
        save_atomic(ck, ckdir / "last.pt")
        keep = self.cfg["train"]["keep_checkpoints"]
        periodic = sorted(ckdir.glob("step_*.pt"))
        for old in periodic[:-keep] if keep > 0 else []:
            old.unlink(missing_ok=True)

    def init_weights(self, path: Path) -> None:
        """Start from another run's network weights (fresh optimiser and schedule: fine-tuning)."""
        ck = load_checkpoint(path, map_location=self.device)
        check_compatible(ck["config"], self.cfg, path)
        load_model_state(self.module, ck["model"], path)

    def resume(self, path: Path) -> None:
        ck = load_checkpoint(path, map_location=self.device)
        require_resumable(ck, path)  # checked before anything is loaded: a refused file changes nothing
        check_compatible(ck["config"], self.cfg, path)
        load_model_state(self.module, ck["model"], path)
        self.opt.load_state_dict(ck["optimizer"])
        self.sched.load_state_dict(ck["scheduler"])
        self.follow_config_schedule()
        self.step = ck["step"]
        self.bad_steps = int(ck["extra"].get("bad_steps", 0))
        # a state packed without Adam's moments restarts them here
        self.moments_since = self.step if not self.opt.state else int(ck["extra"].get("moments_since", 0))
        if self.ema is not None:   # a run that had no average starts one here
            self.ema.reset(self.module)
            self.ema_since = self.step
            if ck.get("ema") is not None:
                self.ema.load(ck["ema"], path)
                self.ema_since = int(ck["extra"].get("ema_since", 0))

    def follow_config_schedule(self) -> None:
        """Make a resumed schedule the config's: ``--set train.lr=...`` (or ``lr_decay_steps``, ``lr_decay``) on
        ``--resume`` takes effect from the resumed step, as if the run had had it from the start. A schedule equal
        to the saved one is left exactly as saved, so an unchanged resume stays bit-exact."""
        t, sched = self.cfg["train"], self.sched
        step_size = t["lr_decay_steps"] or 10**12
        base = [t["lr"]] * len(self.opt.param_groups)
        if (sched.step_size, sched.gamma, list(sched.base_lrs)) == (step_size, t["lr_decay"], base):
            return
        sched.step_size, sched.gamma, sched.base_lrs = step_size, t["lr_decay"], base
        lr = t["lr"] * t["lr_decay"] ** (sched.last_epoch // step_size)
        for g in self.opt.param_groups:
            g["lr"], g["initial_lr"] = lr, t["lr"]
        sched._last_lr = [lr] * len(self.opt.param_groups)

    def restart_scale(self) -> float:
        """Factor on the learning rate of this step: the ``train.restart_warmup`` ramp after Adam's moments
        restarted (1 on a fresh run and once the ramp is over)."""
        w = self.cfg["train"]["restart_warmup"]
        if not w or not self.moments_since:
            return 1.0
        return min(1.0, (self.step - self.moments_since + 1) / w)

    # -- one step ----------------------------------------------------------------------
    def batch_ids(self, step: int) -> list[int]:
        """Triplet ids of the global batch of ``step`` (only warm-up sequences before data.warmup_steps)."""
        B, seed = self.cfg["train"]["batch_size"] * self.world, self.cfg["seed"]
        pool = self.warmup_pool if step < self.cfg["data"]["warmup_steps"] else None
        if pool is None:
            return batch_indices(len(self.data), B, step, seed)
        return [pool[j] for j in batch_indices(len(pool), B, step, seed)]

    def batch(self, step: int) -> dict[str, torch.Tensor]:
        """This rank's share of the global batch of ``step`` (a pure function of seed and step)."""
        B, seed = self.cfg["train"]["batch_size"], self.cfg["seed"]
        ids = self.batch_ids(step)
        flips = torch.rand(B * self.world, generator=step_generator(seed, step, 1)) < 0.5
        mine = slice(self.rank * B, (self.rank + 1) * B)
        flip = flips[mine] if self.cfg["data"]["flip"] else None
        b = self.data.batch(ids[mine], flip)
        b["net_in"] = color_jitter(b["images"], self.cfg["data"]["color_jitter"],
                                   step_generator(seed, step, 2 + self.rank))
        return {k: v.to(self.device, non_blocking=True) for k, v in b.items()}

    def cross_batch(self, step: int) -> dict[str, torch.Tensor] | None:
        """This rank's aligned pairs of ``step`` (a pure function of seed and step), or None."""
        if self.cross is None:
            return None
        B, seed = self.cfg["cross_domain"]["batch_size"], self.cfg["seed"]
        ids = batch_indices(len(self.cross), B * self.world, step, seed + 1)
        swap = torch.rand(B * self.world, generator=step_generator(seed, step, 50)) < 0.5
        mine = slice(self.rank * B, (self.rank + 1) * B)
        b = self.cross.batch(ids[mine], swap[mine])
        return {k: v.to(self.device, non_blocking=True) for k, v in b.items()}

    def train_step(self) -> dict[str, float] | None:
        """Run one optimiser step; returns the logged terms, or None when the loss was not finite."""
        b = self.batch(self.step) if self.data is not None else {"images": None, "K": None, "net_in": None}
        g = step_generator(self.cfg["seed"], self.step, 100 + self.rank)
        amp = self.cfg["train"]["amp"] and self.device.type == "cuda"
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
            out = self.model(b["images"], b["K"], b["net_in"], generator=g, cross=self.cross_batch(self.step),
                             step=self.step, light=b.get("light"), teacher=b.get("teacher"))
        loss = out["loss"].float()
        finite = torch.isfinite(loss).float()
        if self.world > 1:  # every rank must agree to skip, or DDP would deadlock
            dist.all_reduce(finite, op=dist.ReduceOp.MIN)
        self.opt.zero_grad(set_to_none=True)
        if finite.item() < 1:
            self.bad_steps += 1
            return None
        loss.backward()
        clip = self.cfg["train"]["grad_clip"]
        if clip > 0:
            torch.nn.utils.clip_grad_norm_(self.trainable, clip)
        scale = self.restart_scale()
        scheduled = [g["lr"] for g in self.opt.param_groups]
        for g in self.opt.param_groups:
            g["lr"] *= scale
        self.opt.step()
        for g, lr in zip(self.opt.param_groups, scheduled):  # exactly as scheduled: StepLR builds on it
            g["lr"] = lr
        self.sched.step()
        if self.ema is not None:
            self.ema.update(self.module)
        self.bad_steps = 0
        logged = {"loss": loss.item()} | ({"lr_scale": scale} if scale < 1 else {})
        logged.update({k: float(out[k].detach()) for k in TERMS if k in out})
        logged.update({k: float(out[k]) for k in ("automask_frac", "align_cost_ratio", "teacher_frac") if k in out})
        return logged

    # -- the loop ----------------------------------------------------------------------
    def run(self, max_steps: int) -> bool:
        """Train to ``max_steps``; False when a signal stopped it first (the step reached is saved)."""
        log_path = self.out / "metrics.jsonl"
        if self.rank == 0:
            truncate_log(log_path, self.step)
        stop = StopRequest(enabled=self.world == 1)
        with stop:
            self._loop(max_steps, log_path, stop)
        if stop.requested:
            print(f"stopped by signal {stop.requested} at step {self.step}; saved "
                  f"{self.out / 'checkpoints' / 'last.pt'} (continue with --resume)", file=sys.stderr)
        return stop.requested is None

    def _loop(self, max_steps: int, log_path: Path, stop: "StopRequest") -> None:
        t = self.cfg["train"]
        bar = tqdm(total=max_steps, initial=self.step, disable=self.rank != 0, dynamic_ncols=True,
                   desc="train", file=sys.stderr)
        last = time.perf_counter()
        with open(log_path, "a") if self.rank == 0 else open(os.devnull, "w") as log:
            while self.step < max_steps and not stop.requested:
                logged = self.train_step()
                if logged is None:
                    if self.bad_steps >= t["max_bad_steps"]:
                        self.save()
                        raise SystemExit(f"stopping: {self.bad_steps} consecutive steps with a non-finite "
                                         f"loss at step {self.step} (lower train.lr or check the data)")
                    tqdm.write(f"warning: non-finite loss at step {self.step}; update skipped", file=sys.stderr)
                    self.step += 1
                    continue
                self.step += 1
                now = time.perf_counter()
                sec, last = now - last, now
                if self.step % t["log_every"] == 0 or self.step == max_steps:
                    rec = {"step": self.step, **logged, "lr": self.opt.param_groups[0]["lr"], "sec_per_step": sec}
                    log.write(json.dumps(rec) + "\n")
                    log.flush()
                bar.set_postfix({k: f"{v:.4f}" for k, v in logged.items() if k in ("loss",) + TERMS}
                                | {"step/s": f"{1 / max(sec, 1e-9):.2f}"})
                bar.update(1)
                if self.step % t["ckpt_every"] == 0:
                    self.save()
        bar.close()
        if self.step % t["ckpt_every"] != 0:
            self.save()


STOPPED = 75  # exit status of a run stopped by a signal before max_steps (EX_TEMPFAIL: resume it)


class StopRequest:
    """SIGTERM / SIGINT while training: finish the current step, save a checkpoint, return normally.

    A long CPU run is stopped and resumed many times (across sessions); without this, the steps since
    the last periodic checkpoint would be lost. A second signal falls through to the default action.
    Single-process runs only: DDP ranks would have to agree on the step to stop at.
    """

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.requested: int | None = None
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame) -> None:
        if self.requested is not None:  # asked twice: stop now
            signal.signal(signum, signal.SIG_DFL)
            signal.raise_signal(signum)
        self.requested = signum

    def __enter__(self) -> "StopRequest":
        if self.enabled:
            for sig in (signal.SIGTERM, signal.SIGINT):
                if signal.getsignal(sig) is signal.SIG_IGN:  # e.g. SIGINT of a background job: stays ignored
                    continue
                previous = signal.signal(sig, self._handle)
                self._previous[sig] = signal.SIG_DFL if previous is None else previous
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def truncate_log(path: Path, step: int) -> None:
    """Drop log lines past ``step``: a killed run may have logged steps its last checkpoint never saw
    (and may have been killed in the middle of a line, which is dropped too, with a warning)."""
    if not path.exists():
        return
    keep = []
    for ln in path.read_text().splitlines():
        try:
            if ln.strip() and json.loads(ln)["step"] <= step:
                keep.append(ln)
        except (ValueError, KeyError, TypeError):
            print(f"warning: {path}: dropped a damaged log line {ln[:60]!r}", file=sys.stderr)
    path.write_text("".join(ln + "\n" for ln in keep))


# Ranges of the values the loop counts, divides or slices with (dotted key, test, what is allowed);
# the config's own validation (defeat.config) checks keys and types.
_RANGES = (
    ("seed", lambda v: v >= 0, "an integer >= 0"),
    ("train.batch_size", lambda v: v >= 1, "an integer >= 1"),
    ("train.max_steps", lambda v: v >= 1, "an integer >= 1"),
    ("train.lr", lambda v: v >= 0, "a finite number >= 0"),
    ("train.lr_decay_steps", lambda v: v >= 0, "an integer >= 0 (0: constant)"),
    ("train.lr_decay", lambda v: v > 0, "a finite number > 0"),
    ("train.weight_decay", lambda v: v >= 0, "a finite number >= 0"),
    ("train.log_every", lambda v: v >= 1, "an integer >= 1"),
    ("train.ckpt_every", lambda v: v >= 1, "an integer >= 1"),
    ("train.keep_checkpoints", lambda v: v >= 0, "an integer >= 0 (0: keep all)"),
    ("train.grad_clip", lambda v: v >= 0, "a finite number >= 0 (0: off)"),
    ("train.ema_decay", lambda v: 0 <= v < 1, "a number in [0, 1) (0: no weight average)"),
    ("train.max_bad_steps", lambda v: v >= 1, "an integer >= 1"),
    ("train.restart_warmup", lambda v: v >= 0, "an integer >= 0 (0: no ramp)"),
    ("data.frame_gap", lambda v: v >= 1, "an integer >= 1"),
    ("data.stride", lambda v: v >= 1, "an integer >= 1"),
    ("data.max_frames", lambda v: v is None or v >= 1, "null (all) or an integer >= 1"),
    ("data.size", lambda v: len(v) == 2 and all(isinstance(x, int) and x >= 32 for x in v),
     "[height, width], multiples of 32 and >= 32"),
    ("data.color_jitter", lambda v: v >= 0, "a finite number >= 0"),
    ("cross_domain.batch_size", lambda v: v >= 1, "an integer >= 1"),
)


def check_ranges(cfg: dict) -> None:
    """Refuse a training config value outside its range, naming the key, the value and what is allowed."""
    for key, ok, allowed in _RANGES:
        node = cfg
        for part in key.split("."):
            node = node[part]
        finite = not isinstance(node, float) or math.isfinite(node)
        try:
            good = finite and bool(ok(node))
        except TypeError:
            good = False
        if not good:
            raise UsageError(f"config key '{key}' = {node!r}: must be {allowed}")
    for key in ("train.init_from", "model.pretrained"):
        section, name = key.split(".")
        path = cfg[section][name]
        if path is not None and not Path(path).is_file():
            raise UsageError(f"config key '{key}' = {path!r}: no such file")


def check_out(out: Path, resume: bool) -> None:
    """Before any work: OUT must be a writable folder; a fresh run must not start over a run there
    (it would truncate that run's log and replace its checkpoints), and --resume needs a checkpoint."""
    check_writable_dir(out)
    ckdir = out / "checkpoints"
    found = [out / n for n in ("run.json", "metrics.jsonl") if (out / n).exists()]
    found += sorted(ckdir.glob("*.pt")) if ckdir.is_dir() else []
    if resume and not any(p.parent == ckdir for p in found):
        raise CheckpointError(f"--resume: no checkpoint in {ckdir} (start without --resume)")
    if not resume and found:
        raise UsageError(f"--out {out} already holds a training run ({found[0].name}): pass --resume to "
                         "continue it, or choose another --out")


def resume_newest(trainer: Trainer, ckdir: Path) -> Path:
    """Resume from ``last.pt``, else from the newest periodic checkpoint that loads; returns the file used.

    Why: a kill during a copy or a full disk can leave ``last.pt`` truncated while the periodic
    checkpoint beside it is intact. A checkpoint of other networks stops the resume (the run's
    other checkpoints differ the same way).
    """
    candidates = [ckdir / "last.pt"] + sorted(ckdir.glob("step_*.pt"), reverse=True)
    problems = []
    for path in candidates:
        if not path.is_file():
            continue
        try:
            trainer.resume(path)
        except IncompatibleCheckpoint:
            raise
        except CheckpointError as exc:
            problems.append(str(exc))
            print(f"warning: {exc}", file=sys.stderr)
            continue
        if problems:
            print(f"resuming from {path} (step {trainer.step}) instead", file=sys.stderr)
        return path
    raise CheckpointError(f"--resume: no intact checkpoint in {ckdir}: " + "; ".join(problems or ["none found"]))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m defeat.train", description=__doc__.split("\n")[1])
    p.add_argument("--config", required=True, help="YAML file under configs/train/")
    p.add_argument("--out", required=True, help="run folder (metrics.jsonl, checkpoints/)")
    p.add_argument("--max-steps", type=positive_int, default=None, help="override train.max_steps (>= 1)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/last.pt")
    p.add_argument("--data-root", default=None, help="root of the datasets (else $DEFEAT_DATA_ROOT)")
    p.add_argument("--pretrained", type=existing_file, default=None, metavar="PATH",
                   help="local torchvision-format ImageNet ResNet state dict for the encoders (model.pretrained)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set train.lr=2e-4 (repeatable)")
    return p.parse_args(argv)


def setup_distributed(device_name: str) -> tuple[int, int, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1, pick_device(device_name)
    device = pick_device(device_name)
    rank = int(os.environ["RANK"])
    if device.type == "cuda":
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return rank, world, device


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        return guarded(lambda: _main(args))
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def _yaml_problem(exc: yaml.YAMLError) -> str:
    mark = getattr(exc, "problem_mark", None)
    return f"{getattr(exc, 'problem', None) or exc}" + (f" at line {mark.line + 1}" if mark is not None else "")


def load_train_config(path: str, overrides: list[str]) -> dict:
    """:func:`defeat.config.load_config`, with YAML syntax errors naming the file or the --set value."""
    try:
        if Path(path).is_file():
            yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as exc:
        raise UsageError(f"--config {path} is not valid YAML: {_yaml_problem(exc)}") from None
    for item in overrides:
        try:
            yaml.safe_load(item.partition("=")[2])
        except yaml.YAMLError as exc:
            raise UsageError(f"--set {item!r}: the value is not valid YAML ({_yaml_problem(exc)})") from None
    return load_config(path, overrides)


def _main(args: argparse.Namespace) -> int:
    cfg = load_train_config(args.config, args.overrides)
    if args.max_steps is not None:
        cfg["train"]["max_steps"] = args.max_steps
    if args.pretrained is not None:
        cfg["model"]["pretrained"] = str(args.pretrained)
    check_ranges(cfg)
    out = Path(args.out)
    check_out(out, args.resume)
    rank, world, device = setup_distributed(args.device)
    out.mkdir(parents=True, exist_ok=True)
    data = build_data(cfg, args.data_root)
    cross = build_cross(cfg, args.data_root)
    trainer = Trainer(cfg, out, device, data, rank, world, cross)
    last = out / "checkpoints" / "last.pt"
    resumed = None
    if args.resume:
        resumed = resume_newest(trainer, out / "checkpoints")
    elif cfg["train"]["init_from"]:
        trainer.init_weights(Path(cfg["train"]["init_from"]))
    if rank == 0:
        record = {"version": __version__, "config": cfg, "command": sys.argv, "world_size": world,
                  "device": str(device), "triplets": 0 if data is None else len(data), "started_step": trainer.step,
                  "cross_domain_pairs": 0 if cross is None else len(cross)}
        (out / "run.json").write_text(json.dumps(record, indent=2))
        what = f"{len(data)} triplets" if data is not None else f"{len(cross)} aligned pairs (FeatNet only)"
        print(f"training on {what} at {cfg['data']['size'][0]}x{cfg['data']['size'][1]}, "
              f"{world} process(es) on {device}; writing {out}", file=sys.stderr)
    started = trainer.step
    if not trainer.run(cfg["train"]["max_steps"]):
        return STOPPED
    if rank == 0:
        # no step run and none saved (already at max_steps): the state is the one resumed from
        saved = trainer.step != started or trainer.step % cfg["train"]["ckpt_every"] != 0
        final = last if saved or resumed is None else resumed
        print(f"done: step {trainer.step}; checkpoint {final}; log {out / 'metrics.jsonl'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

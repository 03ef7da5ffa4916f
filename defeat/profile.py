"""Measure the networks of a checkpoint, and chain PoseNet into a dead-reckoning trajectory.

    python -m defeat.profile --checkpoint C [--size HxW] [--batch B] [--repeats N] [--warmup W] [--json]
    python -m defeat.profile vo --checkpoint C --sequence NAME [--data-root DIR] [--max-frames N]
                                --out FILE [--gt-out FILE] [--json]

The first form times (a) the bare inference forward passes (DispNet + FeatNet per frame,
PoseNet per frame pair) and (b) one full training step (forward, objective, backward, Adam)
against the bare forward + backward of the three networks alone (no losses), each as the
median of ``--repeats`` runs after ``--warmup`` untimed ones. The inputs are seeded noise:
the cost of a convolutional network does not depend on what the pixels show.

The ``vo`` form writes ``T_world_cam`` of every frame as a KITTI pose file by chaining the
PoseNet predictions ``T_{t+1}_t`` of consecutive frames (PoseNet alone, no SLAM), and with
``--gt-out`` the sequence's ground-truth poses in the same format, so ``eval`` can score it.
"""
from __future__ import annotations

import argparse
import copy
import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from . import __version__
from .checkpoint import CheckpointError, load_checkpoint, load_model_state
from .config import ConfigError, validate
from .data.errors import DatasetError
from .device import pick_device
from .model import DeFeatModel
from .nets.feat_points import descriptors_at

# Keypoints a frame for the descriptors-at-points timing: the SLAM front end's default (frontend.keypoints.n).
POINTS = 1000


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_call(fn: Callable[[], object], device: torch.device, repeats: int, warmup: int) -> float:
    """Median wall seconds of ``fn()`` over ``repeats`` runs after ``warmup`` untimed runs."""
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return float(statistics.median(times))


def _inputs(batch: int, size: tuple[int, int], device: torch.device, seed: int = 0) -> dict[str, torch.Tensor]:
    """Seeded noise triplets (B, 3, 3, h, w) and a KITTI-like K (B, 3, 3) at (h, w)."""
    g = torch.Generator().manual_seed(seed)
    h, w = size
    images = torch.rand(batch, 3, 3, h, w, generator=g)
    K = torch.tensor([[0.58 * w, 0.0, w / 2], [0.0, 0.58 * w, h / 2], [0.0, 0.0, 1.0]]).expand(batch, 3, 3)
    return {"images": images.to(device), "K": K.contiguous().to(device)}


def _output_sum(out) -> torch.Tensor:
    """Sum of every tensor in a network's output (tensor, tuple or list of them): a loss-free scalar."""
    if isinstance(out, torch.Tensor):
        return out.float().sum()
    return sum(_output_sum(o) for o in out)


def profile_forward(model: DeFeatModel, size: tuple[int, int], batch: int, repeats: int, warmup: int,
                    device: torch.device, points: int = POINTS) -> dict:
    """Bare inference passes: frames/s of DispNet + FeatNet, pairs/s of PoseNet, in the channels-last layout
    that :class:`defeat.predict.DeFeatPredictor` runs them in (on a copy: the model keeps its layout); and
    DispNet with FeatNet's descriptors at ``points`` random points a frame only (what ``slam.run`` computes,
    :func:`defeat.nets.feat_points.descriptors_at`)."""
    nets = copy.deepcopy(model.nets).to(memory_format=torch.channels_last).eval()
    x = _inputs(batch, size, device)["images"]
    frame, other = (t.contiguous(memory_format=torch.channels_last) for t in (x[:, 1], x[:, 2]))
    g = torch.Generator().manual_seed(1)
    pts = [torch.rand(points, 2, generator=g) * torch.tensor([size[1] - 1.0, size[0] - 1.0]) for _ in range(batch)]

    @torch.inference_mode()
    def dense():
        nets["disp"](frame)
        if "feat" in nets:
            nets["feat"](frame)

    @torch.inference_mode()
    def at_points():
        nets["disp"](frame)
        if "feat" in nets:
            descriptors_at(nets["feat"], frame, [p.to(device) for p in pts])

    @torch.inference_mode()
    def pose():
        nets["pose"](frame, other)

    t_dense = time_call(dense, device, repeats, warmup)
    t_points = time_call(at_points, device, repeats, warmup)
    t_pose = time_call(pose, device, repeats, warmup)
    return {"disp_feat_fps": batch / t_dense, "pose_pairs_per_s": batch / t_pose,
            # A VO/SLAM frame needs its depth, its descriptors and one PoseNet pair.
            "all_nets_fps": batch / (t_dense + t_pose),
            "disp_feat_s_per_batch": t_dense, "pose_s_per_batch": t_pose,
            "points": points, "disp_feat_points_s_per_batch": t_points, "points_nets_fps": batch / (t_points + t_pose)}


def profile_training(model: DeFeatModel, cfg: dict, size: tuple[int, int], batch: int, repeats: int,
                     warmup: int, device: torch.device) -> dict:
    """Seconds of one full training step vs the bare forward + backward of the three networks."""
    model.train()
    b = _inputs(batch, size, device, seed=1)
    opt = torch.optim.Adam(model.parameters(), lr=cfg["train"]["lr"])
    g = torch.Generator(device=device)

    def full_step():
        g.manual_seed(0)
        opt.zero_grad(set_to_none=True)
        out = model(b["images"], b["K"], generator=g)
        out["loss"].backward()
        opt.step()

    images = b["images"]
    centre = images[:, 1]
    # The same calls the model's forward makes: DispNet on B targets, PoseNet on 2B pairs, FeatNet on 3B frames
    # (and on the B warped views when the known-warp term is on).
    src = torch.cat([centre, centre])
    dst = torch.cat([images[:, 0], images[:, 2]])
    feat_in = images.flatten(0, 1)
    if model.loss_cfg.known_warp_weight > 0:
        feat_in = torch.cat([feat_in, centre])

    def bare_fwd_bwd():
        model.zero_grad(set_to_none=True)
        total = _output_sum(model.nets["disp"](centre)) + _output_sum(model.nets["pose"](src, dst))
        if model.loss_cfg.pose_cycle_weight > 0:  # the pairs once more, in reverse
            total = total + _output_sum(model.nets["pose"](dst, src))
        if model.use_features:
            total = total + _output_sum(model.nets["feat"](feat_in))
        total.backward()

    # Interleaved, so that a change of the machine's speed during the measurement (another process,
    # frequency scaling) affects both sides alike; the ratio is the median of the per-round ratios.
    for _ in range(warmup):
        bare_fwd_bwd()
        full_step()
    bare, full = [], []
    for _ in range(max(1, repeats)):
        bare.append(time_call(bare_fwd_bwd, device, 1, 0))
        full.append(time_call(full_step, device, 1, 0))
    ratios = [f / b for f, b in zip(full, bare)]
    return {"train_step_s": statistics.median(full), "bare_fwd_bwd_s": statistics.median(bare),
            "train_over_bare": statistics.median(ratios)}


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 96x320 (HxW), got {text!r}") from None
    if h % 32 or w % 32 or h <= 0 or w <= 0:
        raise argparse.ArgumentTypeError(f"size {text!r}: both sides must be positive multiples of 32")
    return h, w


def load_model(path: str | Path, device: torch.device) -> tuple[dict, DeFeatModel]:
    ck = load_checkpoint(path, map_location="cpu")
    cfg = validate(ck["config"])
    model = DeFeatModel(cfg)
    load_model_state(model, ck["model"], path)
    return cfg, model.to(device)


def run_profile(checkpoint: str | Path, size: tuple[int, int] | None = None, batch: int = 1, repeats: int = 5,
                warmup: int = 2, device: str = "auto", train: bool = True, train_batch: int | None = None) -> dict:
    """Every timing of the first CLI form, as one JSON-ready dict."""
    dev = pick_device(device)
    cfg, model = load_model(checkpoint, dev)
    hw = tuple(size) if size else tuple(int(v) for v in cfg["data"]["size"])
    train_batch = int(train_batch or cfg["train"]["batch_size"])
    out = {"checkpoint": str(checkpoint), "size": list(hw), "batch": batch, "train_batch": train_batch,
           "repeats": repeats, "warmup": warmup, "device": str(dev), "torch_threads": torch.get_num_threads(),
           "has_features": model.use_features, "version": __version__, "torch": torch.__version__,
           "platform": platform.platform(), "forward": profile_forward(model, hw, batch, repeats, warmup, dev)}
    if train:
        out["train"] = profile_training(model, cfg, hw, train_batch, repeats, warmup, dev)
    out["config"] = cfg
    return out


# -- PoseNet dead reckoning -----------------------------------------------------------------
def chain_relative(T_next_prev: np.ndarray, T_world_first: np.ndarray | None = None) -> np.ndarray:
    """(N-1, 4, 4) ``T_{t+1}_t`` -> (N, 4, 4) ``T_world_t`` with ``T_world_{t+1} = T_world_t @ inv(T_{t+1}_t)``."""
    T_next_prev = np.asarray(T_next_prev, np.float64)
    poses = [np.eye(4) if T_world_first is None else np.asarray(T_world_first, np.float64)]
    for T in T_next_prev:
        poses.append(poses[-1] @ np.linalg.inv(T))
    return np.stack(poses)


def write_kitti_poses(path: str | Path, poses: np.ndarray) -> None:
    """(N, 4, 4) -> KITTI rows (3 x 4 row-major, 12 numbers a line)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.asarray(poses, np.float64)[:, :3, :].reshape(len(poses), 12), fmt="%.12e")


def posenet_vo(checkpoint: str | Path, sequence: str, data_root: str | None = None, max_frames: int | None = None,
               batch: int = 8, device: str = "auto") -> tuple[np.ndarray, np.ndarray | None, float]:
    """PoseNet-only trajectory of ``sequence``: (N, 4, 4) T_world_cam, ground truth or None, seconds."""
    import cv2

    from .data.registry import open_sequence
    from .predict import DeFeatPredictor

    pred = DeFeatPredictor.from_checkpoint(checkpoint, device)
    seq = open_sequence(sequence, data_root)
    n = len(seq) if max_frames is None else min(len(seq), int(max_frames))
    if n < 2:
        raise ValueError(f"sequence {sequence}: need at least 2 frames for PoseNet odometry, got {n}")
    h, w = pred.input_size

    def load(i: int) -> torch.Tensor:
        img = cv2.resize(seq.image(i), (w, h), interpolation=cv2.INTER_AREA)
        return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)

    t0 = time.perf_counter()
    rel, prev = [], load(0)
    for start in range(1, n, batch):
        cur = [load(i) for i in range(start, min(n, start + batch))]
        frames = torch.stack([prev, *cur])
        rel.append(pred.relative_pose(frames[:-1], frames[1:]))  # T_{t+1}_t for each consecutive pair
        prev = cur[-1]
    poses = chain_relative(np.concatenate(rel))
    seconds = time.perf_counter() - t0
    gt = seq.poses[:n] if seq.poses is not None else None
    return poses, gt, seconds


def _vo_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m defeat.profile vo",
                                description="PoseNet-only dead reckoning of a sequence, as a KITTI pose file.")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--sequence", required=True, help="registry name or folder")
    p.add_argument("--data-root", default=None)
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--out", required=True, help="KITTI pose file to write (T_world_cam, network scale)")
    p.add_argument("--gt-out", default=None, help="also write the ground-truth poses of the same frames here")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    try:
        poses, gt, seconds = posenet_vo(a.checkpoint, a.sequence, a.data_root, a.max_frames, a.batch, a.device)
    except (CheckpointError, ConfigError, DatasetError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    write_kitti_poses(a.out, poses)
    if a.gt_out:
        if gt is None:
            print(f"error: sequence {a.sequence} has no ground-truth poses for --gt-out", file=sys.stderr)
            return 2
        write_kitti_poses(a.gt_out, gt)
    rec = {"sequence": a.sequence, "frames": len(poses), "seconds": seconds, "fps": len(poses) / seconds,
           "out": a.out, "gt_out": a.gt_out, "checkpoint": a.checkpoint, "version": __version__}
    print(json.dumps(rec, indent=2) if a.json else
          f"PoseNet odometry of {a.sequence}: {len(poses)} frames in {seconds:.1f} s -> {a.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["vo"]:
        return _vo_main(argv[1:])
    p = argparse.ArgumentParser(prog="python -m defeat.profile", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--size", type=_size, default=None, help="HxW (default: the checkpoint's data.size)")
    p.add_argument("--batch", type=int, default=1, help="frames per inference call (default 1)")
    p.add_argument("--train-batch", type=int, default=None, help="triplets per training step (default: the config's)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--no-train", action="store_true", help="skip the training-step timing")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    a = p.parse_args(argv)
    if a.batch < 1 or a.repeats < 1 or a.warmup < 0 or (a.train_batch is not None and a.train_batch < 1):
        p.error("--batch, --train-batch and --repeats must be >= 1, --warmup >= 0")
    try:
        res = run_profile(a.checkpoint, a.size, a.batch, a.repeats, a.warmup, a.device, train=not a.no_train,
                          train_batch=a.train_batch)
    except (CheckpointError, ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(res, indent=2))
        return 0
    f = res["forward"]
    print(f"{res['checkpoint']} at {res['size'][0]}x{res['size'][1]} on {res['device']} "
          f"({res['torch_threads']} threads), batch {res['batch']}:")
    print(f"  DispNet+FeatNet {f['disp_feat_fps']:.2f} frames/s, PoseNet {f['pose_pairs_per_s']:.2f} pairs/s, "
          f"all three {f['all_nets_fps']:.2f} frames/s; with FeatNet at {f['points']} points a frame "
          f"{f['points_nets_fps']:.2f} frames/s")
    if "train" in res:
        t = res["train"]
        print(f"  training step {t['train_step_s']:.3f} s vs bare forward+backward {t['bare_fwd_bwd_s']:.3f} s "
              f"(x{t['train_over_bare']:.2f}, batch {res['train_batch']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

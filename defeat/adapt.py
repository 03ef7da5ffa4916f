"""Adapt a trained DeFeat-Net to a new recording, self-supervised: the paper's objective on its own frames.

    python -m defeat.adapt --sequence NAME|PATH [--data-root D] [--checkpoint C] --out FILE.pt
                           [--steps N] [--lr LR] [--seed S] [--device auto]

Fine-tunes all three networks from ``--checkpoint`` (default: the shipped model) on the triplets of one
sequence with the checkpoint's own losses and sizes. Only the images and the intrinsics are read: no
ground-truth depth or pose, and terms that would need them (the cross-domain term) are switched off. The
result is an inference checkpoint that ``python -m slam.run --checkpoint FILE.pt`` takes. The training run
itself lives in ``FILE.pt.run/`` (log, checkpoints); running the same command again after an interruption
continues it, and SIGTERM / Ctrl-C stops it with the current step saved.
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import torch

from common.cli import UsageError, check_out_file, existing_file, guarded, positive_float, positive_int

from . import __version__
from .checkpoint import load_checkpoint, shipped_checkpoint
from .config import validate
from .device import pick_device
from .export import check_destination, export
from .train import STOPPED, Trainer, build_data, resume_newest

DEFAULT_STEPS = 200      # sized so that the shipped model finishes within 15 minutes on 2 CPU cores
DEFAULT_LR = 5e-5        # a quarter of the training rate: adapt, do not retrain


def adapt_config(base: dict, sequence: str, checkpoint: Path, steps: int, lr: float, seed: int,
                 data_root: str | None) -> dict:
    """The fine-tuning config: ``base`` (the checkpoint's) on one sequence, self-supervised terms only."""
    cfg = copy.deepcopy(base)
    cfg["seed"] = int(seed)
    cfg["data"].update(sequences=[str(sequence)], data_root=data_root, max_frames=None, stride=1,
                       warmup_sequences=[], warmup_steps=0)
    cfg["loss"]["feat_warp_warmup"] = 0  # FeatNet is already trained: its warp error may steer depth at once
    cfg.setdefault("cross_domain", {}).update(weight=0.0, runs=[])  # reads rendered depth and poses
    cfg["train"].update(objective="full", max_steps=int(steps), lr=float(lr), lr_decay_steps=0,
                        ckpt_every=max(1, min(100, int(steps))), init_from=str(checkpoint))
    return validate(cfg)


def run_folder(out: Path) -> Path:
    """Where the adaptation run behind the inference checkpoint ``out`` keeps its log and checkpoints."""
    return Path(str(out) + ".run")


# What must match for a second call to continue a run folder instead of refusing it.
SAME_RUN_KEYS = (("data", "sequences"), ("data", "data_root"), ("train", "init_from"), ("train", "lr"), ("seed",))


def check_same_run(work: Path, cfg: dict) -> None:
    """Refuse to continue ``work`` when it was started for another recording, model, rate or seed."""
    try:
        old = json.loads((work / "run.json").read_text())["config"]
    except (OSError, ValueError, KeyError):
        raise UsageError(f"{work} holds a checkpoint but no readable run.json; remove the folder or choose "
                         "another --out") from None
    for keys in SAME_RUN_KEYS:
        a, b = old, cfg
        for k in keys:
            a, b = a.get(k) if isinstance(a, dict) else None, b.get(k) if isinstance(b, dict) else None
        if a != b:
            raise UsageError(f"{work} is an adaptation run with {'.'.join(keys)} = {a!r}, not {b!r}; remove "
                             "the folder to start over, or choose another --out")


def adapt(sequence: str, out: Path, checkpoint: Path, steps: int = DEFAULT_STEPS, lr: float = DEFAULT_LR,
          seed: int = 0, data_root: str | None = None, device: str = "auto") -> dict:
    """Fine-tune and write the inference checkpoint ``out``; returns a summary."""
    base = load_checkpoint(checkpoint)["config"]
    cfg = adapt_config(base, sequence, checkpoint, steps, lr, seed, data_root)
    work = run_folder(out)
    resuming = (work / "checkpoints" / "last.pt").is_file()
    if resuming:
        check_same_run(work, cfg)
    data = build_data(cfg, data_root)
    trainer = Trainer(cfg, work, pick_device(device), data)
    if resuming:
        resume_newest(trainer, work / "checkpoints")
    else:
        work.mkdir(parents=True, exist_ok=True)
        trainer.init_weights(checkpoint)
    (work / "run.json").write_text(json.dumps({"version": __version__, "config": cfg, "command": sys.argv,
                                               "tool": "defeat.adapt", "triplets": len(data)}, indent=2))
    print(f"adapting {checkpoint} on {sequence} ({len(data)} triplets at {cfg['data']['size'][0]}x"
          f"{cfg['data']['size'][1]}), {steps} steps; run folder {work}", file=sys.stderr)
    if not trainer.run(steps):  # stopped by a signal: the run folder holds the step reached
        return {"step": trainer.step, "finished": False, "run": str(work)}
    summary = export(work / "checkpoints" / "last.pt", out)
    return {**summary, "finished": True, "run": str(work), "out": str(out)}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m defeat.adapt", description=__doc__.split("\n")[0])
    p.add_argument("--sequence", required=True, help="registry name or folder of the recording to adapt to")
    p.add_argument("--data-root", default=None, help="root of the datasets (else $DEFEAT_DATA_ROOT)")
    p.add_argument("--checkpoint", type=existing_file, default=None,
                   help="model to start from (default: the shipped one, defeat/assets/demo_xdomain.pt)")
    p.add_argument("--out", required=True, help="inference checkpoint to write (e.g. runs/adapted.pt)")
    p.add_argument("--steps", type=positive_int, default=DEFAULT_STEPS)
    p.add_argument("--lr", type=positive_float, default=DEFAULT_LR)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return guarded(lambda: _main(args))


def _main(args: argparse.Namespace) -> int:
    checkpoint = args.checkpoint or shipped_checkpoint()
    if checkpoint is None:
        raise UsageError("no --checkpoint given and no shipped model in defeat/assets (demo_xdomain.pt, demo.pt)")
    out = check_out_file(Path(args.out))
    if out.resolve() == Path(checkpoint).resolve():
        raise UsageError(f"--out {out} is the model adapted from; write the result elsewhere")
    check_destination(run_folder(out) / "checkpoints" / "last.pt", out)  # no training checkpoint, no foreign file
    # a folder is stored by absolute path, so that the run can be continued from another directory
    sequence = str(Path(args.sequence).resolve()) if Path(args.sequence).is_dir() else args.sequence
    torch.manual_seed(args.seed)
    r = adapt(sequence, out, Path(checkpoint), args.steps, args.lr, args.seed, args.data_root, args.device)
    if not r["finished"]:
        print(f"stopped at step {r['step']} of {args.steps}; run the same command again to continue", file=sys.stderr)
        return STOPPED
    print(f"wrote {r['out']} (step {r['step']}, {r['bytes'] / 1e6:.1f} MB); use it with "
          f"python -m slam.run --checkpoint {r['out']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

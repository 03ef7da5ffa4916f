"""A long training run's resumable state as one compact file that can travel in git.

    python -m defeat.train_state pack --run runs/defeat --out train_state/defeat.pt
    python -m defeat.train_state unpack --state train_state/defeat.pt --run runs/defeat
    python -m defeat.train --config configs/train/defeat.yaml --out runs/defeat --resume

A training checkpoint is three copies of the weights (the weights and Adam's two moments) in
float32. The packed state keeps the weights, BatchNorm statistics, schedule and step exactly and
stores Adam's moments in bfloat16 (float32's exponent range, so the second moment of tiny
gradients does not underflow as in float16): a third smaller, and a resumed run continues within
bfloat16 rounding of the moments, not bit for bit. The run's ``metrics.jsonl`` and ``run.json``
travel inside it, so the log of the whole run survives across machines.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from .checkpoint import CheckpointError, load_checkpoint, save_atomic

MOMENTS = ("exp_avg", "exp_avg_sq")


def _cast_moments(optimizer: dict, dtype: torch.dtype) -> dict:
    state = {k: {n: (t.to(dtype) if n in MOMENTS else t) for n, t in s.items()}
             for k, s in optimizer["state"].items()}
    return {**optimizer, "state": state}


def pack(run: Path, out: Path) -> dict:
    """Write ``run``'s last checkpoint, log and run record to ``out``; returns a summary."""
    ck = load_checkpoint(run / "checkpoints" / "last.pt")
    if ck["optimizer"] is None:
        raise CheckpointError(f"{run}/checkpoints/last.pt has no optimiser state: not a training checkpoint")
    ck["optimizer"] = _cast_moments(ck["optimizer"], torch.bfloat16)
    files = {}
    for name in ("metrics.jsonl", "run.json"):
        if (run / name).is_file():
            files[name] = (run / name).read_text()
    ck["extra"] = {**ck["extra"], "packed_files": files}
    save_atomic(ck, out)
    return {"step": ck["step"], "bytes": out.stat().st_size}


def unpack(state: Path, run: Path, force: bool = False) -> dict:
    """Restore ``state`` as ``run/checkpoints/last.pt`` (+ its log) so ``defeat.train --resume`` continues.

    A run folder whose own last checkpoint is further along is left alone unless ``force``.
    """
    ck = load_checkpoint(state)
    last = run / "checkpoints" / "last.pt"
    if last.is_file() and not force:
        have = load_checkpoint(last)["step"]
        if have >= ck["step"]:
            return {"step": have, "restored": False}
    ck["optimizer"] = _cast_moments(ck["optimizer"], torch.float32)
    files = ck["extra"].pop("packed_files", {})
    run.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (run / name).write_text(text)
    save_atomic(ck, last)
    return {"step": ck["step"], "restored": True}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m defeat.train_state", description=__doc__.split("\n")[1])
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("pack", help="run folder -> compact state file")
    a.add_argument("--run", required=True)
    a.add_argument("--out", required=True)
    b = sub.add_parser("unpack", help="compact state file -> run folder, ready for --resume")
    b.add_argument("--state", required=True)
    b.add_argument("--run", required=True)
    b.add_argument("--force", action="store_true", help="overwrite a run folder that is further along")
    args = p.parse_args(argv)
    try:
        if args.cmd == "pack":
            info = pack(Path(args.run), Path(args.out))
            print(f"packed step {info['step']} of {args.run} into {args.out} ({info['bytes'] / 1e6:.1f} MB)")
        else:
            info = unpack(Path(args.state), Path(args.run), args.force)
            verb = "restored" if info["restored"] else "kept (it is as far or further along)"
            print(f"{args.run}: step {info['step']} {verb}; continue with defeat.train --resume")
    except CheckpointError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Turn a training run's checkpoint into a small inference checkpoint.

    python -m defeat.export --run runs/demo --out defeat/assets/demo.pt [--checkpoint last.pt]

Keeps the config, step and network weights; drops the optimiser state (two thirds
of a training checkpoint). The result loads with ``torch.load(weights_only=True)``.
``--weights average`` (the default where the run keeps one, ``train.ema_decay``) writes the moving
average of the weights (:mod:`defeat.ema`), ``live`` the weights the optimiser stepped last.

``--out`` may not lie in a run's ``checkpoints/`` folder (an inference checkpoint there would
replace what ``defeat.train --resume`` continues from), and an existing ``--out`` is replaced
only when it is itself an export.
"""
from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

from common.cli import UsageError, check_out_file, guarded

from .checkpoint import CheckpointError, load_checkpoint, make_checkpoint, save_atomic


WEIGHTS = ("auto", "average", "live")


def export(src: Path, dst: Path, weights: str = "auto") -> dict:
    """Write the weights-only copy of ``src`` to ``dst`` (``weights``: "average", "live", or "auto": the
    average where ``src`` has one); returns a summary."""
    if weights not in WEIGHTS:
        raise UsageError(f"weights {weights!r}: expected one of {WEIGHTS}")
    ck = load_checkpoint(src)
    if weights == "average" and ck.get("ema") is None:
        raise UsageError(f"{src} holds no weight average (the run had train.ema_decay 0): export --weights live")
    use = "average" if weights == "average" or (weights == "auto" and ck.get("ema") is not None) else "live"
    extra = {"exported_from": str(src), "train_step": ck["step"], "weights": use}
    if use == "average":
        extra["ema_decay"] = ck["config"]["train"]["ema_decay"]
        extra["ema_since"] = int(ck["extra"].get("ema_since", 0))
    out = make_checkpoint(ck["config"], ck["step"], ck["ema"] if use == "average" else ck["model"], extra=extra)
    save_atomic(out, dst)
    digest = hashlib.sha256(dst.read_bytes()).hexdigest()[:16]
    return {"step": ck["step"], "bytes": dst.stat().st_size, "sha256_16": digest, "weights": use}


def check_destination(src: Path, dst: Path) -> None:
    """Refuse a ``dst`` that would overwrite a training checkpoint or a file export did not make."""
    check_out_file(dst)
    where = dst.resolve().parent
    if where.name == "checkpoints" or where == src.resolve().parent or any(where.glob("step_*.pt")):
        raise UsageError(f"--out {dst} lies in a run's checkpoints folder ({where}), where an inference "
                         "checkpoint would replace what `defeat.train --resume` continues from; "
                         "write it elsewhere (e.g. defeat/assets/NAME.pt)")
    if dst.exists():
        try:
            own = "exported_from" in load_checkpoint(dst)["extra"]
        except (CheckpointError, TypeError):
            own = False
        if not own:
            raise UsageError(f"--out {dst} exists and is not an earlier export; it is left as it is: "
                             "choose another file name or remove it yourself")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m defeat.export", description=__doc__.split("\n")[1])
    p.add_argument("--run", type=Path, required=True, help="training output folder")
    p.add_argument("--checkpoint", default="last.pt", help="file name under RUN/checkpoints/")
    p.add_argument("--out", type=Path, required=True, help="the inference checkpoint to write")
    p.add_argument("--weights", choices=WEIGHTS, default="auto",
                   help="the weight average or the live weights (auto: the average where the run keeps one)")
    args = p.parse_args(argv)
    return guarded(lambda: _main(args))


def _main(args: argparse.Namespace) -> int:
    if Path(args.checkpoint).name != args.checkpoint:
        raise UsageError(f"--checkpoint {args.checkpoint!r}: give a file name under {args.run}/checkpoints/, "
                         "not a path")
    src = args.run / "checkpoints" / args.checkpoint
    if not src.is_file():
        raise CheckpointError(f"checkpoint not found: {src}")
    check_destination(src, args.out)
    info = export(src, args.out, args.weights)
    print(f"wrote {args.out}: step {info['step']} ({info['weights']} weights), {info['bytes'] / 1e6:.1f} MB, "
          f"sha256 {info['sha256_16']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

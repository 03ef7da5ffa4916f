"""Atomic, pickle-free checkpoints.

A checkpoint is a dict of tensors, numbers, strings, lists and dicts only, so it
loads with ``torch.load(weights_only=True)``: opening one never runs code.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from . import __version__
from .config import ConfigError, diff_sections, validate

FORMAT = "defeat-slam-checkpoint/1"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or was made by an incompatible config."""


class IncompatibleCheckpoint(CheckpointError):
    """A readable checkpoint whose networks differ from the requested ones (another file of the
    same run would differ the same way, so a resume does not fall back over it)."""


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes (the provenance of a result: which checkpoint made it)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def save_atomic(obj: dict[str, Any], path: str | Path) -> Path:
    """Write ``obj`` to ``path`` through a temporary file and a rename, so a kill never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def make_checkpoint(cfg: dict, step: int, model_state: dict, optimizer_state: dict | None = None,
                    scheduler_state: dict | None = None, extra: dict | None = None,
                    ema_state: dict | None = None) -> dict:
    """A checkpoint dict; ``ema_state`` is the run's weight average (:mod:`defeat.ema`), if it keeps one."""
    return {
        "format": FORMAT,
        "version": __version__,
        "config": cfg,
        "step": int(step),
        "model": model_state,
        "optimizer": optimizer_state,
        "scheduler": scheduler_state,
        "extra": extra or {},
        "ema": ema_state,
    }


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Load a checkpoint safely (``weights_only=True``) and check its format and config."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # truncated file, foreign pickle, ...
        raise CheckpointError(f"{path}: not a loadable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a DeFeat-SLAM checkpoint (expected format {FORMAT!r})")
    for key in ("model", "ema"):
        state = ckpt.get(key)
        if key == "ema" and state is None:   # no weight average kept (and checkpoints from before it)
            continue
        if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
            raise CheckpointError(f"{path}: {key!r} is not a dict of tensors (damaged checkpoint)")
    try:
        ckpt["config"] = validate(ckpt["config"])
    except (ConfigError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: its config is invalid for this version: {exc}") from None
    check_finite_weights(ckpt["model"], path)
    if ckpt.get("ema") is not None:
        check_finite_weights(ckpt["ema"], path)
    return ckpt


def check_finite_weights(state: dict[str, torch.Tensor], path: str | Path) -> None:
    """Refuse a state dict holding NaN or infinite values: networks with such weights give NaN
    everywhere, which downstream would read as "no motion" or "no match" rather than fail."""
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(f"{path}: {len(bad)} weight tensor(s) hold NaN or infinite values (e.g. {bad[0]}); "
                              "the training diverged or the file is damaged: use an earlier checkpoint")


def require_resumable(ckpt: dict, path: str | Path) -> None:
    """Refuse a checkpoint without optimiser and scheduler state (an inference checkpoint)."""
    if not isinstance(ckpt.get("optimizer"), dict) or not isinstance(ckpt.get("scheduler"), dict) \
            or not isinstance(ckpt.get("step"), int):
        raise CheckpointError(f"{path}: holds no optimiser/scheduler state (an inference checkpoint, e.g. from "
                              "defeat.export?): a run cannot resume from it")


def check_compatible(ckpt_cfg: dict, cfg: dict, path: str | Path) -> None:
    """Stop with the differing keys when a checkpoint's networks differ from the requested ones.

    Both configs are resolved (:func:`load_checkpoint` fills a key the checkpoint predates with its default);
    without FeatNet on either side its keys (``feat_*``) describe nothing and are not compared."""
    a, b = ckpt_cfg["model"], cfg["model"]
    if not a["use_features"] and not b["use_features"]:
        a, b = ({k: v for k, v in m.items() if not k.startswith("feat_")} for m in (a, b))
    diffs = diff_sections({"model": a}, {"model": b}, "model")
    if diffs:
        raise IncompatibleCheckpoint(f"{path} was trained with a different network config: " + "; ".join(diffs))


def check_state_fits(own: dict[str, torch.Tensor], state: dict[str, torch.Tensor], path: str | Path,
                     what: str = "state dict") -> None:
    """Raise :class:`IncompatibleCheckpoint` naming the first differing shape, or the missing and unexpected
    keys, where ``state`` (the checkpoint's ``what``) does not fit ``own`` (the networks' state dict)."""
    unexpected = []
    for k, v in state.items():
        if k not in own:
            unexpected.append(k)
        elif own[k].shape != v.shape:
            raise IncompatibleCheckpoint(f"{path}: {k} of the {what} has shape {tuple(v.shape)}, "
                                         f"the networks expect {tuple(own[k].shape)} (incompatible config)")
    missing = [k for k in own if k not in state]
    if missing or unexpected:
        raise IncompatibleCheckpoint(f"{path}: the {what} does not fit the networks "
                                     f"(missing {missing[:5]}, unexpected {unexpected[:5]})")


def load_model_state(model: torch.nn.Module, state: dict, path: str | Path) -> None:
    """``load_state_dict`` with a message that names missing and unexpected keys."""
    check_state_fits(model.state_dict(), state, path)
    model.load_state_dict(state)


SHIPPED = ("demo_xdomain.pt", "demo.pt")  # under defeat/assets, first present wins


def shipped_checkpoint() -> Path | None:
    """The model the tools use by default (``defeat/assets/demo_xdomain.pt``: demo.pt with FeatNet fine-tuned
    on the cross-domain term, configs/train/synthetic_crossdomain.yaml; else ``demo.pt``), or None."""
    assets = Path(__file__).resolve().parent / "assets"
    return next((assets / n for n in SHIPPED if (assets / n).is_file()), None)

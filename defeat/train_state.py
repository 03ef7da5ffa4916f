"""A long training run's resumable state as one compact file that can travel in git.

    python -m defeat.train_state pack --run runs/defeat --out train_state/defeat.pt [--moments none]
    python -m defeat.train_state unpack --state train_state/defeat.pt --run runs/defeat
    python -m defeat.train --config configs/train/defeat.yaml --out runs/defeat --resume
    python -m defeat.train_state ablate --checkpoint runs/defeat/checkpoints/step_0001400.pt --run runs/defeat_nofeat
    python -m defeat.train_state grow --checkpoint runs/defeat/checkpoints/last.pt --run runs/local \
        --set model.feat_local=true

``grow`` continues a run with networks that have more parts (``--set model.feat_local=true``) or a wider
descriptor (``--set model.feat_dims=32``: FeatNet's last projections keep their trained rows): every trained
weight and its Adam moments as they were, the new parameters at their initialisation (drawn with the run's
seed), the step and schedule unchanged. A new PoseNet output factor (``--set model.pose_rot_scale=0.1``) keeps
what PoseNet predicts and changes how fast Adam moves it. ``--new-pose`` builds PoseNet anew under the keys
(``--set model.pose_correlation=6``, another architecture): DispNet, FeatNet and their Adam state as they were.

``ablate`` branches the "no feat" ablation off the full model: the same checkpoint without FeatNet (its
weights and Adam moments), ``model.use_features`` false. Until ``loss.feat_warp_warmup`` no feature term
reaches DispNet or PoseNet, so a branch taken before it has trained them exactly as a no-feat run would
(up to the order of random draws), and the two then differ only in the feature terms.

A training checkpoint is three copies of the weights (the weights and Adam's two moments) in
float32. The packed state keeps the weights, BatchNorm statistics, schedule and step exactly and
stores Adam's moments in bfloat16 (float32's exponent range, so the second moment of tiny
gradients does not underflow as in float16): a third smaller, and a resumed run continues within
bfloat16 rounding of the moments, not bit for bit. ``--moments none`` leaves the moments out (half the
file again, for a git history near its budget): the resumed run restarts Adam's moments and their bias
correction from zero, as a fresh Adam at the run's learning rate, on the exact weights. The run's
``metrics.jsonl`` and ``run.json`` travel inside it, so the log of the whole run survives across machines.
``--weights float16`` also stores the weights and BatchNorm statistics in float16 (half the file again; unpack
returns them to float32): the resumed run starts from weights rounded to 11 significant bits, a perturbation
far below one training step's, for a history that must stay small. The weight average (``train.ema_decay``)
travels in the weights' precision; ``--average none`` leaves it out and the resumed run starts a new one.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from common.config import parse_override

from .checkpoint import CheckpointError, load_checkpoint, save_atomic
from .config import ConfigError, validate

MOMENTS = ("exp_avg", "exp_avg_sq")


def _cast_moments(optimizer: dict, dtype: torch.dtype) -> dict:
    state = {k: {n: (t.to(dtype) if n in MOMENTS else t) for n, t in s.items()}
             for k, s in optimizer["state"].items()}
    return {**optimizer, "state": state}


def _cast_floats(state: dict, dtype: torch.dtype) -> dict:
    return {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in state.items()}


def pack(run: Path, out: Path, moments: str = "bfloat16", weights: str = "float32", average: str = "keep") -> dict:
    """Write ``run``'s last checkpoint, log and run record to ``out``, Adam's moments in bfloat16 or (``moments``
    "none") left out, the weights in float32 or float16, the weight average kept or (``average`` "none") left
    out (the resumed run starts a new one); returns a summary."""
    ck = load_checkpoint(run / "checkpoints" / "last.pt")
    if average not in ("keep", "none"):
        raise CheckpointError(f"average {average!r}: expected 'keep' or 'none'")
    if average == "none":
        ck["ema"] = None
    if weights not in ("float32", "float16"):
        raise CheckpointError(f"weights {weights!r}: expected 'float32' or 'float16'")
    if ck["optimizer"] is None:
        raise CheckpointError(f"{run}/checkpoints/last.pt has no optimiser state: not a training checkpoint")
    if moments == "none":
        ck["optimizer"] = {**ck["optimizer"], "state": {}}
    elif moments == "bfloat16":
        ck["optimizer"] = _cast_moments(ck["optimizer"], torch.bfloat16)
    else:
        raise CheckpointError(f"moments {moments!r}: expected 'bfloat16' or 'none'")
    files = {}
    for name in ("metrics.jsonl", "run.json"):
        if (run / name).is_file():
            files[name] = (run / name).read_text()
    if weights == "float16":
        ck["model"] = _cast_floats(ck["model"], torch.float16)
        if ck.get("ema") is not None:
            ck["ema"] = _cast_floats(ck["ema"], torch.float16)
    ck["extra"] = {**ck["extra"], "packed_files": files, "packed_weights": weights}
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
    if ck["extra"].pop("packed_weights", "float32") != "float32":
        ck["model"] = _cast_floats(ck["model"], torch.float32)
        if ck.get("ema") is not None:
            ck["ema"] = _cast_floats(ck["ema"], torch.float32)
    files = ck["extra"].pop("packed_files", {})
    run.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (run / name).write_text(text)
    save_atomic(ck, last)
    return {"step": ck["step"], "restored": True}


FEAT = "nets.feat."
# FeatNet's two last 1x1 projections, the only parameters whose shape model.feat_dims sets: growing the descriptor
# keeps their trained rows (the old dimensions) and draws the new rows, so a run can widen it without starting
# over.
WIDENABLE = (FEAT + "feature_conv.weight", FEAT + "local.conv.weight")


def _trainable(cfg: dict) -> list[str]:
    """Names of the model's trainable parameters, in the optimiser's order."""
    from .model import DeFeatModel

    return [n for n, p in DeFeatModel(cfg).named_parameters() if p.requires_grad]


def _optimizer_by_name(opt: dict, old: list[str], new: list[str]) -> dict:
    """Adam's state of the parameters ``old`` (the optimiser's order) re-indexed for the parameters ``new``;
    those of ``new`` not in ``old`` start without state (a fresh Adam for them)."""
    if len(opt["param_groups"]) != 1 or len(opt["param_groups"][0]["params"]) != len(old):
        raise CheckpointError("the optimiser state does not match the model's parameters")
    index = {n: i for i, n in enumerate(old)}
    state = {j: opt["state"][index[n]] for j, n in enumerate(new) if n in index and index[n] in opt["state"]}
    return {"state": state, "param_groups": [{**opt["param_groups"][0], "params": list(range(len(new)))}]}


def without_features(ck: dict) -> dict:
    """The training checkpoint ``ck`` of the full model as one of the same model without FeatNet."""
    cfg = ck["config"]
    if not cfg["model"]["use_features"]:
        raise CheckpointError("the checkpoint has no FeatNet already (model.use_features: false)")
    if ck["step"] > cfg["loss"]["feat_warp_warmup"]:
        raise CheckpointError(f"step {ck['step']} is past loss.feat_warp_warmup ({cfg['loss']['feat_warp_warmup']}): "
                              "the feature-warp loss has already trained DispNet and PoseNet; branch from an earlier one")
    names = _trainable(cfg)
    optimizer = _optimizer_by_name(ck["optimizer"], names, [n for n in names if not n.startswith(FEAT)])
    model = {k: v for k, v in ck["model"].items() if not k.startswith(FEAT)}
    config = {**cfg, "model": {**cfg["model"], "use_features": False}}
    return {**ck, "config": config, "model": model, "optimizer": optimizer, "ema": None}


POSE = "nets.pose."


def grown(ck: dict, model_keys: dict, new_pose: bool = False) -> dict:
    """The training checkpoint ``ck`` under the model keys ``model_keys``, which may only add parameters; with
    ``new_pose``, PoseNet is built anew under them instead (its weights at their initialisation, no Adam state)."""
    from .model import DeFeatModel

    cfg = ck["config"]
    try:  # the typed schema checks the keys and their types
        config = validate({**cfg, "model": {**cfg["model"], **model_keys}})
    except ConfigError as exc:
        raise CheckpointError(f"grow: {exc}") from None
    with torch.random.fork_rng(devices=[]):  # the new parameters' draw is reproducible and leaves the caller's RNG
        torch.manual_seed(int(cfg["seed"]))
        state = DeFeatModel(config).state_dict()
    widened = {}
    for k, v in ck["model"].items():
        if new_pose and k.startswith(POSE):
            continue
        if k in state and state[k].shape == v.shape:
            state[k] = v
        elif k in state and _widens(k, v.shape, state[k].shape):
            state[k][: v.shape[0]] = v
            widened[k] = state[k].shape[0]
        else:
            raise CheckpointError(f"{model_keys} changes or removes the trained parameter {k}; grow only adds parts")
    new = _trainable(config)
    optimizer = _optimizer_by_name(ck["optimizer"], _trainable(cfg), new)
    if new_pose:  # the new PoseNet starts with a fresh Adam
        optimizer["state"] = {j: v for j, v in optimizer["state"].items() if not new[j].startswith(POSE)}
    for j, name in enumerate(new):  # the new rows of a widened projection start without moments
        if name in widened and j in optimizer["state"]:
            optimizer["state"][j] = {m: _pad_rows(t, widened[name]) if m in MOMENTS else t
                                     for m, t in optimizer["state"][j].items()}
    if not new_pose:
        _rescale_pose_output(state, optimizer, new, cfg["model"], config["model"])
    # the weight average of the old networks is dropped: the branch's run starts its own on --resume
    return {**ck, "config": config, "model": state, "optimizer": optimizer, "ema": None}


# PoseNet's last layer: rows 0:3 give the rotation (times model.pose_rot_scale), rows 3:6 the translation.
POSE_OUT = {"pose_rot_scale": slice(0, 3), "pose_trans_scale": slice(3, 6)}
POSE_LAYER = POSE + "decoder.3."
POWER = {"exp_avg": 1, "exp_avg_sq": 2}  # how each Adam moment scales with the gradient


def _rescale_pose_output(state: dict, optimizer: dict, names: list[str], old: dict, new: dict) -> None:
    """A changed PoseNet output factor keeps the trained network's output: its rows of the last layer are divided
    by the factor's change r, and their Adam moments multiplied by r (exp_avg) and r^2 (exp_avg_sq), the gradient's
    own change. Adam's steps, the same in the weights' units, are then r times larger in the output's: the factor
    sets how fast the pose can move, not what it is."""
    for key, rows in POSE_OUT.items():
        r = new[key] / old[key]
        if r == 1.0:
            continue
        for part in ("weight", "bias"):
            name = POSE_LAYER + part
            state[name] = _scale_rows(state[name], rows, 1.0 / r)
            j = names.index(name)
            if j in optimizer["state"]:  # a new dict: the checkpoint's own stays as read
                optimizer["state"][j] = {m: _scale_rows(t, rows, r ** POWER[m]) if m in POWER else t
                                         for m, t in optimizer["state"][j].items()}


def _scale_rows(t: torch.Tensor, rows: slice, factor: float) -> torch.Tensor:
    """A copy of ``t`` with its rows ``rows`` multiplied by ``factor`` (the checkpoint's own tensors stay as read)."""
    out = t.clone()
    out[rows] *= factor
    return out


def _widens(name: str, old: torch.Size, new: torch.Size) -> bool:
    """Whether ``name`` is one of the descriptor's last projections gaining output channels (model.feat_dims)."""
    return name in WIDENABLE and len(old) == len(new) and old[1:] == new[1:] and new[0] > old[0]


def _pad_rows(t: torch.Tensor, rows: int) -> torch.Tensor:
    return torch.cat([t, t.new_zeros((rows - t.shape[0], *t.shape[1:]))])


def _require_new_run(run: Path, cmd: str) -> None:
    """Refuse, before any work, a run folder that already has a checkpoint: ``cmd`` starts a new one."""
    last = run / "checkpoints" / "last.pt"
    if last.exists():
        raise CheckpointError(f"{last} exists: {cmd} starts a new run folder")


def _branch(ck: dict, checkpoint: Path, run: Path) -> dict:
    """Write ``ck`` as the new run folder ``run``'s last checkpoint, with the log of ``checkpoint``'s run to its step."""
    last = run / "checkpoints" / "last.pt"
    last.parent.mkdir(parents=True, exist_ok=True)
    save_atomic(ck, last)
    src = checkpoint.parent.parent / "metrics.jsonl"
    if src.is_file():  # the shared history up to the branch
        lines = [x for x in src.read_text().splitlines() if x.strip() and json.loads(x).get("step", 0) <= ck["step"]]
        (run / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    return {"step": ck["step"]}


def ablate(checkpoint: Path, run: Path) -> dict:
    """Start the no-feat run folder ``run`` from the full model's training ``checkpoint``."""
    _require_new_run(run, "ablate")
    return _branch(without_features(load_checkpoint(checkpoint)), checkpoint, run)


def grow(checkpoint: Path, run: Path, model_keys: dict, new_pose: bool = False) -> dict:
    """Start the run folder ``run`` from the training ``checkpoint`` with the networks of ``model_keys``."""
    _require_new_run(run, "grow")
    return _branch(grown(load_checkpoint(checkpoint), model_keys, new_pose), checkpoint, run)


def _model_keys(items: list[str]) -> dict:
    """``model.KEY=VALUE`` items -> {KEY: VALUE} (values as YAML, as every ``--set``)."""
    out = {}
    for item in items:
        try:
            section = parse_override(item)
        except ConfigError as exc:
            raise CheckpointError(str(exc)) from None
        if set(section) != {"model"}:
            raise CheckpointError(f"--set {item!r}: grow changes the networks only (model.KEY=VALUE)")
        out.update(section["model"])
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m defeat.train_state", description=__doc__.split("\n")[1])
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("pack", help="run folder -> compact state file")
    a.add_argument("--run", required=True)
    a.add_argument("--out", required=True)
    a.add_argument("--moments", choices=("bfloat16", "none"), default="bfloat16",
                   help="Adam's moments in bfloat16 (default), or none: the resumed run restarts them")
    a.add_argument("--weights", choices=("float32", "float16"), default="float32",
                   help="the weights exactly (default), or rounded to float16 for a smaller file")
    a.add_argument("--average", choices=("keep", "none"), default="keep",
                   help="the weight average (train.ema_decay), or none: the resumed run starts a new one")
    b = sub.add_parser("unpack", help="compact state file -> run folder, ready for --resume")
    b.add_argument("--state", required=True)
    b.add_argument("--run", required=True)
    b.add_argument("--force", action="store_true", help="overwrite a run folder that is further along")
    c = sub.add_parser("ablate", help="full-model training checkpoint -> no-feat run folder branched from it")
    c.add_argument("--checkpoint", required=True)
    c.add_argument("--run", required=True)
    g = sub.add_parser("grow", help="training checkpoint -> run folder whose networks have more parts")
    g.add_argument("--checkpoint", required=True)
    g.add_argument("--run", required=True)
    g.add_argument("--set", action="append", default=[], metavar="model.KEY=VALUE", required=True)
    g.add_argument("--new-pose", action="store_true",
                   help="build PoseNet anew under the keys (another architecture); DispNet and FeatNet are kept")
    args = p.parse_args(argv)
    try:
        if args.cmd == "pack":
            info = pack(Path(args.run), Path(args.out), args.moments, args.weights, args.average)
            print(f"packed step {info['step']} of {args.run} into {args.out} ({info['bytes'] / 1e6:.1f} MB)")
        elif args.cmd == "grow":
            keys = _model_keys(args.set)
            info = grow(Path(args.checkpoint), Path(args.run), keys, args.new_pose)
            sets = " ".join(f"--set model.{k}={json.dumps(v)}" for k, v in keys.items())
            print(f"{args.run}: grown at step {info['step']}; continue with defeat.train --resume {sets}")
        elif args.cmd == "ablate":
            info = ablate(Path(args.checkpoint), Path(args.run))
            print(f"{args.run}: the no-feat branch at step {info['step']}; continue with defeat.train --resume "
                  "--set model.use_features=false")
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

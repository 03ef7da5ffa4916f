"""Training configuration: plain nested data, YAML files, dotted overrides.

A config is a nested ``dict`` validated against :data:`DEFAULTS`: every key must
exist there (a typo stops the run with the dotted key named) and every value must
have the default's type. Results record the resolved config, so the dict is also
what checkpoints and ``metrics.jsonl`` carry.
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Iterable

import yaml

DEFAULTS: dict[str, Any] = {
    "seed": 0,
    "data": {
        "sequences": ["kitti_07"],   # registry names or folders (configs/sequences.yaml)
        "data_root": None,           # None: --data-root, $DEFEAT_DATA_ROOT, then the registry's default
        "size": [96, 320],           # network input (H, W); both divisible by 32
        "frame_gap": 1,              # k in {-gap, +gap}
        "max_frames": None,          # cap per sequence (None: all)
        "stride": 1,                 # use every n-th frame of each sequence
        "flip": True,                # horizontal flip augmentation
        "color_jitter": 0.2,         # brightness/contrast/saturation jitter on the network inputs
        # Curriculum: the first warmup_steps batches come only from these sequences (a subset of
        # `sequences`). From scratch, depth and pose bootstrap each other from a flat, motionless start;
        # mixed with night frames that start is far slower, so a run may learn on day frames first.
        "warmup_sequences": [],
        "warmup_steps": 0,
    },
    "model": {
        "num_layers": 18,
        "width": 64,
        "feat_width": 32,
        "feat_dims": 32,
        "feat_blocks": [3, 16, 3, 3],  # residual blocks per FeatNet stage (official layout)
        "pose_trans_scale": 0.01,
        "pose_rot_scale": 0.01,
        "use_features": True,
        "pretrained": None,
        "min_depth": 0.1,
        "max_depth": 100.0,
    },
    "loss": {
        "alpha": 0.85,
        "smooth_weight": 0.001,
        "margin": 0.5,
        "n_negatives": 10,
        "max_positives": 15000,
        "mining": "global+local",
        "photo_weight": 1.0,
        "feat_warp_weight": 1.0,
        "contrastive_weight": 1.0,
        "automask": True,
        "min_reprojection": True,
        "num_scales": 4,
        "feat_warp_warmup": 0,       # steps before the feature-warp loss trains depth and pose
        # Known-warp positives (defeat.losses.known_warp): contrastive loss between each target frame
        # and a randomly warped, night-styled copy of it; self-supervised, 0: off (the paper's objective).
        "known_warp_weight": 0.0,
        "known_warp_night_prob": 0.75,
        "known_warp_max_shift": 0.25,
        "compile": False,            # torch.compile the warp error Psi (needs a C++ compiler; eager if it fails)
    },
    "train": {
        "batch_size": 4,
        "lr": 1.0e-4,
        "lr_decay_steps": 0,         # 0: constant learning rate
        "lr_decay": 0.1,
        "weight_decay": 0.0,
        "max_steps": 1000,
        "log_every": 1,
        "ckpt_every": 100,
        "keep_checkpoints": 3,
        "amp": False,                # CUDA only: bfloat16/float16 autocast
        "grad_clip": 0.0,            # 0: off
        "max_bad_steps": 20,         # consecutive non-finite losses before the run stops
        "init_from": None,           # checkpoint whose network weights start the run (fine-tuning)
        "objective": "full",         # full: the paper's losses (+ cross_domain if weighted) | cross_domain:
                                     #   FeatNet alone on the cross-domain term, DispNet and PoseNet untouched
    },
    # Cross-domain consistency (the paper's proposed future work, section 5): eq. 7-8 between aligned
    # frames of two runs of one place, from their ground-truth depth and poses (defeat.losses.cross_domain).
    "cross_domain": {
        "weight": 0.0,               # 0: off, the paper's objective
        "runs": [],                  # [[run_a, run_b], ...] registry names with poses and depth
        "batch_size": 2,
        "max_positives": 3000,
        "margin": 0.5,
        "max_dist": 3.0,             # pair frames whose camera centres are this close ...
        "max_angle_deg": 15.0,       # ... and whose optical axes are this close
        "depth_tol": 0.05,           # relative depth agreement that marks a correspondence visible
        "max_depth": 60.0,
        "within_gap": 0,             # > 0: also pair frames this far apart within each run (same condition)
    },
}

# Keys whose default is None accept these types.
_NULLABLE: dict[str, tuple[type, ...]] = {
    "data.data_root": (str,),
    "data.max_frames": (int,),
    "model.pretrained": (str,),
    "train.init_from": (str,),
}


class ConfigError(ValueError):
    """A config file or override names an unknown key or a value of the wrong type."""


def _check(node: Any, default: Any, path: str) -> Any:
    if isinstance(default, dict):
        if not isinstance(node, dict):
            raise ConfigError(f"config key '{path}' must be a mapping, got {type(node).__name__}")
        for key in node:
            if key not in default:
                dotted = f"{path}.{key}" if path else key
                known = ", ".join(sorted(default))
                raise ConfigError(f"unknown config key '{dotted}' (known here: {known})")
        return {k: _check(node.get(k, copy.deepcopy(v)), v, f"{path}.{k}" if path else k)
                for k, v in default.items()}
    if node is None:
        if default is None or path in _NULLABLE:
            return None
        raise ConfigError(f"config key '{path}' may not be null")
    if default is None:
        allowed = _NULLABLE.get(path, (str, int, float))
        if not isinstance(node, allowed):
            raise ConfigError(f"config key '{path}' must be one of {[t.__name__ for t in allowed]}")
        return node
    if isinstance(default, bool):
        if not isinstance(node, bool):
            raise ConfigError(f"config key '{path}' must be true/false, got {node!r}")
        return node
    if isinstance(default, float) and isinstance(node, int) and not isinstance(node, bool):
        return float(node)
    if isinstance(default, float) and isinstance(node, str):
        # YAML 1.1 reads "3e-4" (no dot) as a string; accept what any user would mean by it.
        try:
            return float(node)
        except ValueError:
            raise ConfigError(f"config key '{path}' must be float, got {node!r}") from None
    if isinstance(default, list):
        if not isinstance(node, list):
            raise ConfigError(f"config key '{path}' must be a list, got {node!r}")
        return node
    if not isinstance(node, type(default)) or isinstance(node, bool):
        raise ConfigError(f"config key '{path}' must be {type(default).__name__}, got {node!r}")
    return node


def validate(cfg: dict) -> dict:
    """Fill defaults and check keys and types. Returns a new dict."""
    out = _check(cfg, DEFAULTS, "")
    h, w = out["data"]["size"]
    if h % 32 or w % 32:
        raise ConfigError(f"config key 'data.size' must be divisible by 32, got {out['data']['size']}")
    d = out["data"]
    stray = [n for n in d["warmup_sequences"] if n not in d["sequences"]]
    if stray:
        raise ConfigError(f"config key 'data.warmup_sequences' names {stray}, which are not in data.sequences")
    if d["warmup_steps"] < 0 or (d["warmup_steps"] > 0 and not d["warmup_sequences"]):
        raise ConfigError("config key 'data.warmup_steps' must be >= 0, and > 0 needs data.warmup_sequences")
    xd = out["cross_domain"]
    if xd["weight"] < 0 or (xd["weight"] > 0 and not xd["runs"]):
        raise ConfigError("config key 'cross_domain.weight' must be >= 0, and > 0 needs cross_domain.runs")
    if any(not isinstance(r, list) or len(r) != 2 or not all(isinstance(x, str) for x in r) for r in xd["runs"]):
        raise ConfigError(f"config key 'cross_domain.runs' must be a list of [run_a, run_b] name pairs, got {xd['runs']!r}")
    if out["train"]["objective"] not in ("full", "cross_domain"):
        raise ConfigError(f"config key 'train.objective' must be full or cross_domain, got {out['train']['objective']!r}")
    if out["train"]["objective"] == "cross_domain" and xd["weight"] <= 0:
        raise ConfigError("train.objective=cross_domain trains only the cross-domain term: set cross_domain.weight > 0")
    if xd["weight"] > 0 and not out["model"]["use_features"]:
        raise ConfigError("cross_domain.weight > 0 trains FeatNet: it needs model.use_features=true")
    if out["loss"]["mining"] not in ("global", "local", "global+local"):
        raise ConfigError(f"config key 'loss.mining' must be global, local or global+local, got {out['loss']['mining']!r}")
    return out


def parse_override(item: str) -> tuple[list[str], Any]:
    """``"train.lr=3e-4"`` -> (["train", "lr"], 0.0003); the value is parsed as YAML."""
    if "=" not in item:
        raise ConfigError(f"override '{item}' must look like key.sub=value")
    key, raw = item.split("=", 1)
    return key.strip().split("."), yaml.safe_load(raw)


def apply_overrides(cfg: dict, overrides: Iterable[str]) -> dict:
    out = copy.deepcopy(cfg)
    for item in overrides:
        keys, value = parse_override(item)
        node = out
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override '{item}': '{k}' is not a section")
        node[keys[-1]] = value
    return out


def load_config(path: str | Path | None, overrides: Iterable[str] = ()) -> dict:
    """Read a YAML config (or the defaults when ``path`` is None), apply overrides, validate."""
    raw: dict = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        raw = yaml.safe_load(path.read_text()) or {}
        if not isinstance(raw, dict):
            raise ConfigError(f"{path}: a config must be a YAML mapping")
    try:
        return validate(apply_overrides(raw, overrides))
    except ConfigError as exc:
        where = f"{path}: " if path is not None else ""
        raise ConfigError(f"{where}{exc}") from None


def diff_sections(a: dict, b: dict, section: str) -> list[str]:
    """Dotted keys under ``section`` whose values differ between two resolved configs."""
    out = []
    for k in sorted(set(a[section]) | set(b[section])):
        if a[section].get(k) != b[section].get(k):
            out.append(f"{section}.{k}: {a[section].get(k)!r} != {b[section].get(k)!r}")
    return out

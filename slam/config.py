"""SLAM run configuration: YAML file + dotted ``key=value`` overrides, every key checked.

Keys and types come from configs/slam/default.yaml (the schema); :data:`BOUNDS` gives each numeric
or enumerated key what it may hold (ratios in (0, 1], counts >= 1, thresholds > 0, ...), so a bad
value stops the run before any work with the key, the value and what is allowed.
"""
from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any, Callable, Iterable

import yaml

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "slam" / "default.yaml"


def _merge(base: dict, upd: dict, prefix: str = "") -> dict:
    out = copy.deepcopy(base)
    for k, v in upd.items():
        key = f"{prefix}{k}"
        if k not in out:
            raise ValueError(f"unknown config key {key!r} (known here: {', '.join(sorted(out))})")
        if isinstance(out[k], dict):
            if not isinstance(v, dict):
                raise ValueError(f"config key {key!r} is a section; give {key}.SUBKEY=VALUE")
            out[k] = _merge(out[k], v, key + ".")
        else:
            out[k] = _checked(key, out[k], v)
    return out


def _checked(key: str, default: Any, value: Any) -> Any:
    """``value`` if it has the default's type (ints pass for floats; a null default takes anything).

    Why: YAML reads ``1e9`` as a string and ``yes`` as a bool; such a value would otherwise fail
    deep inside the tracker with a message that does not name the key.
    """
    if default is None or value is None:
        return value
    if isinstance(default, bool) or isinstance(value, bool):
        ok = isinstance(default, bool) and isinstance(value, bool)
    elif isinstance(default, (int, float)):
        ok = isinstance(value, (int, float)) and (isinstance(default, float) or isinstance(value, int))
    else:
        ok = isinstance(value, type(default))
    if not ok:
        hint = " (YAML reads 1e9 as text: write 1.0e9)" if isinstance(value, str) and isinstance(default, (int, float)) else ""
        raise ValueError(f"config key {key!r} expects type {type(default).__name__} (default {default!r}), "
                         f"got {value!r} of type {type(value).__name__}{hint}")
    return float(value) if isinstance(default, float) else value


Check = tuple[Callable[[Any], bool], str]
# The front ends slam.frontend.build_source can build (kept here so the config check needs no torch).
FRONTEND_KINDS = ("defeat", "orb", "sift", "xfeat")


def _num(test: Callable[[float], bool], text: str) -> Check:
    return (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and test(v), text)


def _choice(*options: str) -> Check:
    return (lambda v: v in options, "one of " + ", ".join(options))


def _ints(n: int, test: Callable[[int], bool], text: str, nullable: bool = False) -> Check:
    def ok(v: Any) -> bool:
        if v is None:
            return nullable
        return isinstance(v, list) and len(v) == n and all(isinstance(x, int) and not isinstance(x, bool) and test(x)
                                                           for x in v)
    return ok, ("null or " if nullable else "") + text


POS = _num(lambda v: v > 0, "a finite number > 0")
NONNEG = _num(lambda v: v >= 0, "a finite number >= 0")
COUNT = _num(lambda v: v >= 1, "an integer >= 1")
COUNT0 = _num(lambda v: v >= 0, "an integer >= 0")
RATIO = _num(lambda v: 0 < v <= 1, "a number in (0, 1]")
FRACTION = _num(lambda v: 0 <= v <= 1, "a number in [0, 1]")
CELLS = _ints(2, lambda x: x >= 1, "[rows, cols], integers >= 1")
SIGMAS = (lambda v: isinstance(v, list) and len(v) == 6 and all(POS[0](x) for x in v),
          "six finite numbers > 0 (rotation rad x3, translation x3)")

# What each key may hold; test_config checks that every numeric key of default.yaml has an entry.
BOUNDS: dict[str, Check] = {
    "seed": COUNT0,
    "frontend.kind": _choice(*FRONTEND_KINDS),
    "frontend.chunk": COUNT,
    "frontend.prefetch": COUNT0,
    "frontend.posenet_prior": _choice("on_failure", "always"),
    "frontend.device": _choice("auto", "cpu", "cuda"),
    "frontend.size": _ints(2, lambda x: x >= 8, "[h, w], integers >= 8", nullable=True),
    "frontend.max_width": _num(lambda v: v >= 8, "an integer >= 8"),
    "frontend.net_size": _ints(2, lambda x: x >= 32 and x % 32 == 0, "[h, w], positive multiples of 32",
                               nullable=True),
    "frontend.keypoints.method": _choice("corners", "saliency", "grid"),
    "frontend.keypoints.n": COUNT,
    "frontend.keypoints.nms_radius": COUNT0,
    "frontend.keypoints.border": COUNT0,
    "frontend.keypoints.quality": RATIO,
    "frontend.keypoints.min_keypoints": COUNT0,
    "frontend.keypoints.grid_step": COUNT,
    "frontend.keypoints.cells": CELLS,
    "frontend.classical.n_features": COUNT,
    "frontend.classical.cells": CELLS,
    "frontend.classical.fast_threshold": COUNT,
    "tracker.ratio": RATIO,
    "tracker.radius": POS,
    "tracker.pnp_max_error": POS,
    "tracker.essential_max_error": POS,
    "tracker.min_inliers": COUNT,
    "tracker.min_keypoints": COUNT,
    "tracker.prefer_essential_ratio": POS,
    "tracker.max_depth": POS,
    "tracker.lost_after": COUNT,
    "tracker.extra_edges": COUNT0,
    "tracker.init_min_parallax_px": NONNEG,
    "tracker.init_min_points": COUNT,
    "tracker.init_max_frames": COUNT,
    "tracker.min_triangulation_deg": NONNEG,
    "tracker.weak_triangulation_deg": NONNEG,
    "tracker.min_depth_points": COUNT0,
    "tracker.densify_min_deg": NONNEG,
    "tracker.ransac_max_trials": COUNT,
    "tracker.max_rotation_change_deg": POS,
    "keyframe.max_parallax_px": POS,
    "keyframe.min_inlier_ratio": FRACTION,
    "keyframe.min_inliers": COUNT0,
    "keyframe.max_distance_ratio": POS,
    "keyframe.max_frames": COUNT,
    "local_ba.window": _num(lambda v: v >= 2, "an integer >= 2"),
    "local_ba.fixed": COUNT,
    "local_ba.iterations": COUNT,
    "local_ba.sigma_px": POS,
    "local_ba.huber_px": POS,
    "local_ba.max_error_px": POS,
    "local_ba.max_depth": POS,
    "track_linking.min_gap": COUNT,
    "track_linking.max_gap": COUNT,
    "track_linking.radius": POS,
    "track_linking.ratio": RATIO,
    "track_linking.max_epipolar_px": POS,
    "track_linking.max_reproj_px": POS,
    "track_linking.min_overlap": COUNT,
    "global_ba.iterations": COUNT,
    "global_ba.held": COUNT,
    "global_ba.held_at": FRACTION,
    "global_ba.min_shared": COUNT0,
    "global_ba.max_keyframes": COUNT,
    "global_ba.focal_passes": COUNT,
    "rotation_factors.from_pass": COUNT,
    "rotation_factors.sigma_deg": POS,
    "rotation_factors.ratio": RATIO,
    "rotation_factors.ransac_px": POS,
    "rotation_factors.min_inliers": COUNT,
    "backend.robust": _choice("cauchy", "huber", "none"),
    "backend.robust_param": POS,
    "backend.prior_sigmas": SIGMAS,
    "backend.reference_prior_sigmas": SIGMAS,
    "backend.loop_sigma_scale": POS,
    "backend.merge_min_spread": NONNEG,
    "backend.merge_robust_param": POS,
    "backend.merge_live_sigma_scale": POS,
    "place.exclude_recent": COUNT0,
    "place.top_k": COUNT,
    "place.min_score": _num(lambda v: -1 <= v <= 1, "a number in [-1, 1] (cosine similarity)"),
    "place.min_inliers": COUNT,
    "place.min_inlier_ratio": FRACTION,
    "place.ratio": RATIO,
    "place.guided": COUNT0,
    "place.guided_window": COUNT0,
    "place.guided_min_inliers": COUNT,
    "place.guided_min_inlier_ratio": FRACTION,
    "place.max_error_px": POS,
    "mapping.voxel": POS,
    "mapping.trunc": (lambda v: v is None or POS[0](v), "null (4 voxels) or a finite number > 0"),
    "mapping.max_depth": POS,
    "validity.min_tracked_fraction": FRACTION,
}
# Pairs that must be ordered: (smaller key, larger key, may they be equal, why).
ORDERED = (("track_linking.min_gap", "track_linking.max_gap", True, "the gaps matched run from min_gap to max_gap"),
           ("local_ba.fixed", "local_ba.window", False, "the window must adjust a keyframe besides the held ones"))


def _get(cfg: dict, key: str) -> Any:
    node: Any = cfg
    for part in key.split("."):
        node = node[part]
    return node


def check_ranges(cfg: dict) -> dict:
    """Refuse a value outside :data:`BOUNDS` (or an unordered :data:`ORDERED` pair); returns ``cfg``."""
    for key, (ok, allowed) in BOUNDS.items():
        value = _get(cfg, key)
        if not ok(value):
            raise ValueError(f"config key {key!r} = {value!r}: must be {allowed}")
    for small, large, equal_ok, why in ORDERED:
        a, b = _get(cfg, small), _get(cfg, large)
        if a > b or (a == b and not equal_ok):
            raise ValueError(f"config keys {small!r} = {a!r} and {large!r} = {b!r}: need {small} "
                             f"{'<=' if equal_ok else '<'} {large} ({why})")
    return cfg


def load_config(path: str | Path | None = None, overrides: Iterable[str] = ()) -> dict:
    """Defaults, then the file ``path`` (keys must exist in the defaults), then ``overrides``.

    Args:
        path: a YAML file, or None for configs/slam/default.yaml alone.
        overrides: ``"a.b=value"`` strings; the value is parsed as YAML (``true``, ``3``, ``[1, 2]``).

    Raises:
        ValueError naming the key that does not exist, the override that is malformed or the value
        outside its range (:data:`BOUNDS`).
    """
    if not DEFAULT_CONFIG.is_file():
        raise FileNotFoundError(f"default SLAM config {DEFAULT_CONFIG} is missing from the installation")
    cfg = yaml.safe_load(DEFAULT_CONFIG.read_text())
    if path is not None and Path(path).resolve() != DEFAULT_CONFIG:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"config file {p} not found")
        try:
            upd = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as e:
            raise ValueError(f"config file {p} is not valid YAML: {e}") from None
        if not isinstance(upd, dict):
            raise ValueError(f"config file {p} must hold a mapping of sections, got {type(upd).__name__}")
        cfg = _merge(cfg, upd)
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects key=value, got {item!r}")
        try:
            nested: Any = yaml.safe_load(value)
        except yaml.YAMLError as e:
            raise ValueError(f"--set {item!r}: the value is not valid YAML ({str(e).splitlines()[0]})") from None
        for part in reversed(key.strip().split(".")):
            nested = {part: nested}
        cfg = _merge(cfg, nested)
    return check_ranges(cfg)

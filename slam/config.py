"""The SLAM run's config: the typed schema (:mod:`slam.schema`), a YAML preset, ``--set key=value``.

Keys, types and defaults come from :class:`slam.schema.SlamConfig` through the project's one loader
(:mod:`common.config`); :data:`BOUNDS` gives each numeric key what it may hold (ratios in (0, 1],
counts >= 1, thresholds > 0, ...), so a bad value stops the run before any work with the key, the value
and what is allowed. ``python -m slam.config [--config F] [--set k=v ...]`` prints the resolved YAML.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any, Callable, Iterable

import yaml

from common.cli import guarded
from common.config import ConfigError, load

from .schema import FRONTEND_KINDS, SlamConfig

__all__ = ["BOUNDS", "ConfigError", "FRONTEND_KINDS", "SlamConfig", "check_ranges", "load_config"]

Check = tuple[Callable[[Any], bool], str]
def _num(test: Callable[[float], bool], text: str) -> Check:
    return (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and test(v), text)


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

# What each numeric key may hold (choices are the schema's Literal types); a test checks that every
# numeric key of the schema has an entry.
BOUNDS: dict[str, Check] = {
    "seed": COUNT0,
    "frontend.chunk": COUNT,
    "frontend.prefetch": COUNT0,
    "frontend.size": _ints(2, lambda x: x >= 8, "[h, w], integers >= 8", nullable=True),
    "frontend.max_width": _num(lambda v: v >= 8, "an integer >= 8"),
    "frontend.net_size": _ints(2, lambda x: x >= 32 and x % 32 == 0, "[h, w], positive multiples of 32",
                               nullable=True),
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
    "backend.robust_param": POS,
    "backend.prior_sigmas": SIGMAS,
    "backend.reference_prior_sigmas": SIGMAS,
    "backend.loop_sigma_scale": POS,
    "backend.merge_min_spread": NONNEG,
    "backend.merge_robust_param": POS,
    "backend.merge_live_sigma_scale": POS,
    "backend.sim3_odometry_scale_sigma": POS,
    "backend.sim3_loop_scale_sigma": POS,
    "backend.sim3_prior_scale_sigma": POS,
    "place.exclude_recent": COUNT0,
    "place.top_k": COUNT,
    "place.min_score": _num(lambda v: -1 <= v <= 1, "a number in [-1, 1] (cosine similarity)"),
    "place.min_inliers": COUNT,
    "place.min_inlier_ratio": FRACTION,
    "place.ratio": RATIO,
    "place.cross_min_inliers": COUNT,
    "place.cross_min_inlier_ratio": FRACTION,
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
            raise ConfigError(f"config key {key!r} = {value!r}: must be {allowed}")
    for small, large, equal_ok, why in ORDERED:
        a, b = _get(cfg, small), _get(cfg, large)
        if a > b or (a == b and not equal_ok):
            raise ConfigError(f"config keys {small!r} = {a!r} and {large!r} = {b!r}: need {small} "
                             f"{'<=' if equal_ok else '<'} {large} ({why})")
    return cfg


def load_config(path: str | Path | None = None, overrides: Iterable[str] = ()) -> dict:
    """The schema's defaults, then the YAML preset ``path``, then ``overrides``; plain nested data.

    Args:
        path: a YAML file of overrides (configs/slam/*.yaml), or None for the defaults alone.
        overrides: ``"a.b=value"`` strings; the value is parsed as YAML (``true``, ``3``, ``[1, 2]``).

    Raises:
        ConfigError (a ValueError) naming the key that does not exist, the override that is malformed
        or the value of the wrong type or outside its range (:data:`BOUNDS`).
    """
    return check_ranges(load(SlamConfig, path, overrides))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m slam.config", description="Print the resolved SLAM config as YAML.")
    p.add_argument("--config", default=None, help="YAML preset (configs/slam/*.yaml); default: the schema's defaults")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    a = p.parse_args(argv)
    return guarded(lambda: _print(load_config(a.config, a.overrides)))


def _print(cfg: dict) -> int:
    sys.stdout.write(yaml.safe_dump(cfg, sort_keys=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())

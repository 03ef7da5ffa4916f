"""The Python defaults of the SLAM config objects equal configs/slam/default.yaml.

The YAML is what ``python -m slam.run`` runs; objects built from their defaults (as most tests
build them) must run the same system. Each dataclass or function below is filled from one section
of the YAML; every key that section sets must equal the Python default of the field or argument it
fills. Python defaults for things the YAML does not set are not checked.
"""
from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest
import yaml

from slam import keypoints, mapping
from slam.backend import PoseGraph
from slam.classical import ClassicalSource
from slam.config import DEFAULT_CONFIG
from slam.global_ba import GlobalBAConfig
from slam.keyframes import KeyframeCriteria
from slam.local_ba import LocalBAConfig
from slam.merge import MergeConfig
from slam.pipeline import tracker_config
from slam.place import PlaceDatabase, verify_candidate
from slam.rotation_factors import RotationFactorConfig
from slam.track_linking import TrackLinkingConfig
from slam.tracker import TrackerConfig


@pytest.fixture(scope="module")
def cfg() -> dict:
    with open(DEFAULT_CONFIG) as f:
        return yaml.safe_load(f)


def _field_defaults(cls) -> dict:
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def _arg_defaults(fn) -> dict:
    return {k: p.default for k, p in inspect.signature(fn).parameters.items() if p.default is not inspect.Parameter.empty}


def _norm(v):
    """YAML lists and Python tuples compare equal (``cells: [4, 8]`` vs ``(4, 8)``)."""
    return list(v) if isinstance(v, (list, tuple)) else v


def _assert_same(section: str, yaml_values: dict, defaults: dict, rename: dict | None = None) -> None:
    rename = rename or {}
    diffs, missing = [], []
    for key, value in yaml_values.items():
        name = rename.get(key, key)
        if name not in defaults:
            missing.append(f"{section}.{key} -> {name}")
            continue
        d = defaults[name]
        if _norm(d) != _norm(value) or type(d) is bool and type(value) is not bool:
            diffs.append(f"{section}.{key}: YAML {value!r}, Python default {d!r}")
    assert not missing, f"YAML keys without a Python default: {missing}"
    assert not diffs, "Python defaults differ from configs/slam/default.yaml:\n" + "\n".join(diffs)


# (section path in the YAML, dataclass) where the section fills the dataclass one to one.
DATACLASSES = [
    (("tracker",), TrackerConfig),
    (("keyframe",), KeyframeCriteria),
    (("local_ba",), LocalBAConfig),
    (("global_ba",), GlobalBAConfig),
    (("track_linking",), TrackLinkingConfig),
    (("rotation_factors",), RotationFactorConfig),
]


def _section(cfg: dict, path: tuple[str, ...]) -> dict:
    for p in path:
        cfg = cfg[p]
    return cfg


@pytest.mark.parametrize("path,cls", DATACLASSES, ids=[c.__name__ for _, c in DATACLASSES])
def test_dataclass_defaults_match_yaml(cfg, path, cls):
    sec = _section(cfg, path)
    assert sec, f"section {'.'.join(path)} is empty"
    _assert_same(".".join(path), sec, _field_defaults(cls))
    # and nothing the YAML sets is left out of the dataclass (the pipeline does cls(**section))
    cls(**sec)


def test_tracker_seed_default_matches_yaml(cfg):
    assert TrackerConfig().seed == cfg["seed"]


def test_tracker_config_from_yaml_equals_defaults(cfg):
    """The tracker the CLI builds from the default YAML is the one ``TrackerConfig()`` gives."""
    assert tracker_config(cfg) == TrackerConfig()


@pytest.mark.parametrize("path,cls", DATACLASSES, ids=[c.__name__ for _, c in DATACLASSES])
def test_backend_configs_from_yaml_equal_defaults(cfg, path, cls):
    """slam.pipeline builds these as ``cls(**cfg[section])`` (the tracker inside :func:`tracker_config`)."""
    assert cls(**_section(cfg, path)) == cls()


def test_merge_config_defaults_match_yaml(cfg):
    """slam.run_graph.RunGraph.merge: MergeConfig(backend.merge_min_spread, merge_robust_param, merge_live_sigma_scale)."""
    b = cfg["backend"]
    sec = {k: b[k] for k in ("merge_min_spread", "merge_robust_param", "merge_live_sigma_scale")}
    _assert_same("backend", sec, _field_defaults(MergeConfig),
                 {k: k[len("merge_"):] for k in sec})
    assert MergeConfig(*(float(v) for v in sec.values())) == MergeConfig()


def test_pose_graph_defaults_match_yaml(cfg):
    """slam.run_graph.RunGraph: PoseGraph(robust=backend.robust, robust_param=backend.robust_param)."""
    b = cfg["backend"]
    _assert_same("backend", {k: b[k] for k in ("robust", "robust_param")}, _arg_defaults(PoseGraph.__init__))
    assert PoseGraph().robust_param == PoseGraph(robust=b["robust"], robust_param=b["robust_param"]).robust_param


def test_verify_candidate_defaults_match_yaml(cfg):
    """slam.run_graph.RunGraph._verify: retrieved (not guided) candidates, and the run's seed."""
    p = cfg["place"]
    sec = {k: p[k] for k in ("ratio", "max_error_px", "min_inliers", "min_inlier_ratio")}
    _assert_same("place", {**sec, "seed": cfg["seed"]}, _arg_defaults(verify_candidate))


def test_place_query_defaults_match_yaml(cfg):
    """slam.run_graph.RunGraph._closures: PlaceDatabase.query(exclude_recent, top_k, min_score)."""
    p = cfg["place"]
    _assert_same("place", {k: p[k] for k in ("exclude_recent", "top_k", "min_score")},
                 _arg_defaults(PlaceDatabase.query))


def test_mapping_defaults_match_yaml(cfg):
    """slam.run: mapping.fuse_keyframes(..., mapping.voxel, mapping.trunc, mapping.max_depth)."""
    _assert_same("mapping", cfg["mapping"], _arg_defaults(mapping.fuse_keyframes))


def test_keypoint_defaults_match_yaml(cfg):
    """slam.frontend.DeFeatSource: keypoints.detect(image, dense, method, **frontend.keypoints)."""
    kp = dict(cfg["frontend"]["keypoints"])
    assert kp.pop("method") == "corners"
    _assert_same("frontend.keypoints", kp, _arg_defaults(keypoints.detect_corners))
    sal = {k: kp[k] for k in ("n", "nms_radius", "border", "cells")}
    _assert_same("frontend.keypoints", sal, _arg_defaults(keypoints.detect_saliency))
    # method "grid" reads grid_step and border from the options, with the same fallbacks
    img = np.zeros((64, 96, 3), np.float32)
    np.testing.assert_array_equal(keypoints.detect(img, None, "grid"),
                                  keypoints.grid_points(img.shape[:2], kp["grid_step"], kp["border"]))


def test_classical_defaults_match_yaml(cfg):
    """slam.frontend.build_source: ClassicalSource(kind, n_features, clahe, predictor, cells, fast_threshold)."""
    _assert_same("frontend.classical", cfg["frontend"]["classical"], _arg_defaults(ClassicalSource.__init__))

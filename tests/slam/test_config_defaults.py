"""Function defaults that mirror a SLAM config key equal the schema's (slam.schema.SlamConfig).

The schema holds every default ``python -m slam.run`` runs with; the section dataclasses are the schema
itself, but a few stages take their options as function arguments, and objects built from those
defaults (as most tests build them) must run the same system. Python defaults for things the config
does not set are not checked.
"""
from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from common.config import defaults as schema_defaults
from slam.frontend import keypoints
from slam.io import mapping
from slam.backend.merge import MergeConfig
from slam.backend.place import PlaceDatabase, verify_candidate
from slam.backend.pose_graph import PoseGraph
from slam.config import load_config
from slam.frontend.classical import ClassicalSource
from slam.pipeline import make_tracker
from slam.schema import KeyframeCriteria, LocalBAConfig, SlamConfig, TrackerConfig


@pytest.fixture(scope="module")
def cfg() -> dict:
    return schema_defaults(SlamConfig)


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


def _assert_same(section: str, schema_values: dict, defaults: dict, rename: dict | None = None) -> None:
    rename = rename or {}
    diffs, missing = [], []
    for key, value in schema_values.items():
        name = rename.get(key, key)
        if name not in defaults:
            missing.append(f"{section}.{key} -> {name}")
            continue
        d = defaults[name]
        if _norm(d) != _norm(value) or type(d) is bool and type(value) is not bool:
            diffs.append(f"{section}.{key}: schema {value!r}, Python default {d!r}")
    assert not missing, f"Config keys without a Python default: {missing}"
    assert not diffs, "Python defaults differ from the schema:\n" + "\n".join(diffs)


def test_loader_defaults_are_the_schema(cfg):
    assert load_config() == cfg


def test_tracker_from_the_config_equals_defaults(cfg):
    """The tracker the CLI builds from the defaults is the one ``Tracker(K, hw, TrackerConfig())`` gives."""
    tr = make_tracker(load_config(), np.eye(3), (96, 320))
    assert (tr.cfg, tr.keyframe_criteria, tr.local_ba_cfg, tr.seed) == (TrackerConfig(), KeyframeCriteria(),
                                                                        LocalBAConfig(), cfg["seed"])
    tr = make_tracker(load_config(None, ["tracker.ransac_max_trials=500", "seed=3"]), np.eye(3), (96, 320))
    assert tr.cfg.ransac_max_trials == 500 and tr.seed == 3


def test_merge_config_defaults_match_schema(cfg):
    """slam.backend.run_graph.RunGraph.merge: MergeConfig(backend.merge_min_spread, merge_robust_param, merge_live_sigma_scale)."""
    b = cfg["backend"]
    sec = {k: b[k] for k in ("merge_min_spread", "merge_robust_param", "merge_live_sigma_scale")}
    _assert_same("backend", sec, _field_defaults(MergeConfig),
                 {k: k[len("merge_"):] for k in sec})
    assert MergeConfig(*(float(v) for v in sec.values())) == MergeConfig()


def test_pose_graph_defaults_match_schema(cfg):
    """slam.backend.run_graph.RunGraph: PoseGraph(robust=backend.robust, robust_param=backend.robust_param)."""
    b = cfg["backend"]
    _assert_same("backend", {k: b[k] for k in ("robust", "robust_param")}, _arg_defaults(PoseGraph.__init__))
    assert PoseGraph().robust_param == PoseGraph(robust=b["robust"], robust_param=b["robust_param"]).robust_param


def test_verify_candidate_defaults_match_schema(cfg):
    """slam.backend.run_graph.RunGraph._verify: retrieved (not guided) candidates, and the run's seed."""
    p = cfg["place"]
    sec = {k: p[k] for k in ("ratio", "max_error_px", "min_inliers", "min_inlier_ratio")}
    _assert_same("place", {**sec, "seed": cfg["seed"]}, _arg_defaults(verify_candidate))


def test_place_query_defaults_match_schema(cfg):
    """slam.backend.run_graph.RunGraph._closures: PlaceDatabase.query(exclude_recent, top_k, min_score)."""
    p = cfg["place"]
    _assert_same("place", {k: p[k] for k in ("exclude_recent", "top_k", "min_score")},
                 _arg_defaults(PlaceDatabase.query))


def test_mapping_defaults_match_schema(cfg):
    """slam.run: mapping.fuse_keyframes(..., mapping.voxel, mapping.trunc, mapping.max_depth)."""
    _assert_same("mapping", cfg["mapping"], _arg_defaults(mapping.fuse_keyframes))


def test_keypoint_defaults_match_schema(cfg):
    """slam.frontend.build.DeFeatSource: keypoints.detect(image, dense, method, **frontend.keypoints)."""
    kp = dict(cfg["frontend"]["keypoints"])
    assert kp.pop("method") == "corners"
    _assert_same("frontend.keypoints", kp, _arg_defaults(keypoints.detect_corners))
    sal = {k: kp[k] for k in ("n", "nms_radius", "border", "cells")}
    _assert_same("frontend.keypoints", sal, _arg_defaults(keypoints.detect_saliency))
    # method "grid" reads grid_step and border from the options, with the same fallbacks
    img = np.zeros((64, 96, 3), np.float32)
    np.testing.assert_array_equal(keypoints.detect(img, None, "grid"),
                                  keypoints.grid_points(img.shape[:2], kp["grid_step"], kp["border"]))


def test_classical_defaults_match_schema(cfg):
    """slam.frontend.build.build_source: ClassicalSource(kind, n_features, clahe, predictor, cells, fast_threshold)."""
    _assert_same("frontend.classical", cfg["frontend"]["classical"], _arg_defaults(ClassicalSource.__init__))


def test_config_cli_prints_the_resolved_yaml(capsys):
    import yaml

    from slam.config import main

    assert main(["--config", "configs/slam/kitti_sift.yaml", "--set", "seed=2"]) == 0
    out = yaml.safe_load(capsys.readouterr().out)
    assert out == load_config("configs/slam/kitti_sift.yaml", ["seed=2"]) and out["seed"] == 2
    assert main(["--set", "tracker.radious=3"]) == 2
    assert "unknown config key 'tracker.radious'" in capsys.readouterr().err

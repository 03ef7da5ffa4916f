"""slam.demo records both runs (day/run.rrd, night/run.rrd): read back with rerun's own reader, each holds the
run's trajectory, keyframes, closures and ground truth in the counts its metrics.json reports, and the night
recording draws its cross-session closures to the day run's keyframes (the demo's town, 100 frames a run)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from test_recording import _column, _entities  # same folder: pytest puts it on sys.path

from defeat.data.registry import open_sequence
from slam.demo import main

FRAMES = 100   # enough for the night run to verify cross-session closures (none in its first 60: docs/experiments.md)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["--max-frames", str(FRAMES), "--out", str(out)]) == 0
    return out


def _count(ents: dict, entity: str) -> int:
    rows = _column(ents[entity], "LineStrips3D:strips")
    return len(rows[0]) if rows and rows[0] else 0


@pytest.mark.parametrize("run", ["day", "night"])
def test_demo_recordings_hold_the_runs(demo, run):
    m = json.loads((demo / run / "metrics.json").read_text())
    ents = _entities(demo / run / "run.rrd")
    translations = [t[0] for t in _column(ents["/world/camera"], "Transform3D:translation") if t]
    assert len(translations) == m["frames"] == FRAMES
    assert len(_column(ents["/world/keyframes"], "Points3D:positions")[0]) == m["keyframes"]
    gt = open_sequence(f"synthetic_{run}").poses[:FRAMES, :3, 3]
    np.testing.assert_allclose(np.array(_column(ents["/world/ground_truth"], "LineStrips3D:strips")[0][0]), gt, atol=1e-4)
    assert _count(ents, "/world/closures/loop") == m["loop_closures"]
    assert _count(ents, "/world/closures/cross_session") == m["cross_session_closures"]
    assert m["recording"]["cross_session"] == m["cross_session_closures"]


def test_night_closures_reach_the_day_keyframes(demo):
    night = json.loads((demo / "night" / "metrics.json").read_text())
    day = json.loads((demo / "day" / "metrics.json").read_text())
    assert night["cross_session_closures"] > 0
    ents = _entities(demo / "night" / "run.rrd")
    ref = np.array(_column(ents["/world/reference/keyframes"], "Points3D:positions")[0])
    assert len(ref) == day["keyframes"]
    ends = np.array(_column(ents["/world/closures/cross_session"], "LineStrips3D:strips")[0])   # (M, 2, 3)
    # each segment's far end is one of the reference keyframes
    far = np.linalg.norm(ends[:, 1, None, :] - ref[None], axis=-1).min(axis=1)
    np.testing.assert_allclose(far, 0.0, atol=1e-4)

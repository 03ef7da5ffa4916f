"""slam.io.session: saved runs round-trip exactly and refuse incompatible or missing files."""
from __future__ import annotations

import json

import numpy as np
import pytest

from defeat.data.errors import DatasetError
from slam.io.session import load_run, save_run
from slam.types import FrameFeatures, Keyframe

H, W = 12, 16


def _keyframes(kind: str = "float", seed: int = 0) -> list[Keyframe]:
    rng = np.random.default_rng(seed)
    out = []
    for i, m in enumerate([5, 0, 9]):  # different keypoint counts, one keyframe without any
        if kind == "float":
            desc = rng.normal(size=(m, 8)).astype(np.float32)
        else:
            desc = rng.integers(0, 256, size=(m, 32), dtype=np.uint8)
        feats = FrameFeatures(
            keypoints=rng.uniform(0, W - 1, size=(m, 2)).astype(np.float32), descriptors=desc, kind=kind,
            depth=rng.uniform(1, 50, size=(H, W)).astype(np.float32) if i != 1 else None,
            dense=rng.normal(size=(4, H, W)).astype(np.float32),
            global_desc=rng.normal(size=(20,)).astype(np.float32),
            kp_depth=rng.uniform(1, 9, size=(m,)).astype(np.float32) if i == 2 else None,
            place_desc=rng.normal(size=(m, desc.shape[1])).astype(desc.dtype) if i == 0 else None)
        T = np.eye(4)
        T[:3, 3] = rng.normal(size=3)
        out.append(Keyframe(kf_id=10 + i, frame_index=3 * i, session="day", T_world_cam=T, feats=feats,
                            image=rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8),
                            K=np.array([[20.0, 0, 7.5], [0, 21.0, 5.5], [0, 0, 1]]), timestamp=0.1 * i + 1e9,
                            segment=i // 2))
    return out


def _poses(kfs):
    """Optimised poses differ from the keyframes' tracking poses: shift each by 1 cm x kf_id."""
    out = {}
    for kf in kfs:
        T = kf.T_world_cam.copy()
        T[:3, 3] += 0.01 * kf.kf_id
        out[kf.kf_id] = T
    return out


@pytest.mark.parametrize("kind", ["float", "binary"])
def test_round_trip_exact(tmp_path, kind):
    kfs, meta = _keyframes(kind), {"sequence": "robotcar_day", "frontend": "defeat", "config": {"ratio": 0.9}}
    poses = _poses(kfs)
    save_run(tmp_path / "run", kfs, poses, meta, depth_dtype="float32", dense_stride=None)
    back, bposes, bmeta = load_run(tmp_path / "run")
    assert len(back) == len(kfs)
    for a, b in zip(kfs, back):
        assert (a.kf_id, a.frame_index, a.session, a.timestamp, a.segment) == \
               (b.kf_id, b.frame_index, b.session, b.timestamp, b.segment)
        for x, y in [(a.T_world_cam, b.T_world_cam), (a.K, b.K), (a.image, b.image), (poses[a.kf_id], bposes[b.kf_id]),
                     (a.feats.keypoints, b.feats.keypoints), (a.feats.descriptors, b.feats.descriptors),
                     (a.feats.global_desc, b.feats.global_desc)]:
            assert x.dtype == y.dtype and np.array_equal(x, y)
        assert b.feats.kind == kind and b.feats.dense is None  # dense maps not kept without a stride
        assert (a.feats.depth is None) == (b.feats.depth is None)
        if a.feats.depth is not None:
            assert np.array_equal(a.feats.depth, b.feats.depth)
        assert (a.feats.kp_depth is None) == (b.feats.kp_depth is None)
        if a.feats.kp_depth is not None:
            assert np.array_equal(a.feats.kp_depth, b.feats.kp_depth)
        assert (a.feats.place_desc is None) == (b.feats.place_desc is None)
        if a.feats.place_desc is not None:
            assert a.feats.place_desc.dtype == b.feats.place_desc.dtype
            assert np.array_equal(a.feats.place_desc, b.feats.place_desc)
    assert bmeta["sequence"] == "robotcar_day" and bmeta["config"] == {"ratio": 0.9}
    assert bmeta["descriptor_kind"] == kind and bmeta["descriptor_dim"] == (8 if kind == "float" else 32)
    assert bmeta["global_dim"] == 20 and bmeta["dense_dim"] == 4 and bmeta["working_size"] == [H, W]


def test_float16_depth_and_pooled_dense(tmp_path):
    kfs = _keyframes()
    save_run(tmp_path, kfs, _poses(kfs), {"frontend": "defeat"}, dense_stride=4)
    back, _, _ = load_run(tmp_path)
    d0, b0 = kfs[0].feats.depth, back[0].feats.depth
    assert b0.dtype == np.float32
    np.testing.assert_allclose(b0, d0, rtol=1e-3)  # float16 keeps 11 significant bits
    # dense: 4x4 average pooling, then unit norm per pixel, computed here with explicit loops
    dense = kfs[0].feats.dense
    ref = np.zeros((4, H // 4, W // 4))
    for y in range(H // 4):
        for x in range(W // 4):
            v = dense[:, 4 * y:4 * y + 4, 4 * x:4 * x + 4].reshape(4, -1).mean(1)
            ref[:, y, x] = v / np.linalg.norm(v)
    np.testing.assert_allclose(back[0].feats.dense, ref, atol=2e-3)


def test_id_offset(tmp_path):
    kfs = _keyframes()
    save_run(tmp_path, kfs, _poses(kfs), {})
    back, poses, _ = load_run(tmp_path, id_offset=1000)
    assert [kf.kf_id for kf in back] == [1010, 1011, 1012] and sorted(poses) == [1010, 1011, 1012]


def test_missing_and_incompatible(tmp_path):
    with pytest.raises(DatasetError, match="no saved SLAM session") as e:
        load_run(tmp_path / "nowhere")
    assert "nowhere" in str(e.value)
    kfs = _keyframes()
    save_run(tmp_path, kfs, _poses(kfs), {"frontend": "defeat"})
    load_run(tmp_path, expect={"frontend": "defeat", "descriptor_dim": 8, "global_dim": 20})
    with pytest.raises(DatasetError, match="frontend='defeat', the current run has 'orb'"):
        load_run(tmp_path, expect={"frontend": "orb"})
    with pytest.raises(DatasetError, match="descriptor_dim=8, the current run has 64"):
        load_run(tmp_path, expect={"descriptor_dim": 64})
    meta = json.loads((tmp_path / "session.json").read_text())
    meta["version"] = 99
    (tmp_path / "session.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="version 99"):
        load_run(tmp_path)


def test_save_rejects_mixed_features_and_missing_poses(tmp_path):
    kfs = _keyframes()
    with pytest.raises(ValueError, match="no optimised pose for keyframe 12"):
        save_run(tmp_path, kfs, {10: np.eye(4), 11: np.eye(4)}, {})
    mixed = kfs[:1] + _keyframes("binary")[2:]
    with pytest.raises(ValueError, match="binary descriptors"):
        save_run(tmp_path, mixed, _poses(mixed), {})

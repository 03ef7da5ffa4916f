"""slam.backend.place: global descriptors, retrieval and geometric verification."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam.frontend.matching import match
from slam.backend.place import (PlaceDatabase, dense_global_descriptor, global_descriptor, keypoint_global_descriptor,
                        verify_candidate)
from slam.types import FrameFeatures, Keyframe

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
H, W = 120, 160


def _kf(kf_id: int, feats: FrameFeatures, session: str = "", K_: np.ndarray = K) -> Keyframe:
    h, w = (feats.depth.shape if feats.depth is not None else (H, W))
    return Keyframe(kf_id=kf_id, frame_index=kf_id, session=session, T_world_cam=np.eye(4), feats=feats,
                    image=np.zeros((h, w, 3), np.uint8), K=K_)


def _unit(x: np.ndarray, axis: int) -> np.ndarray:
    return x / np.linalg.norm(x, axis=axis, keepdims=True)


# ------------------------------------------------------------------ global descriptors
def test_dense_descriptor_matches_bruteforce():
    rng = np.random.default_rng(0)
    dense = _unit(rng.normal(size=(8, 10, 14)), 0).astype(np.float32)
    g = dense_global_descriptor(dense, p=3.0)
    # brute force: loop over regions and channels, cube roots written with np.cbrt
    parts = []
    for y0, y1, x0, x1 in [(0, 10, 0, 14), (0, 5, 0, 7), (0, 5, 7, 14), (5, 10, 0, 7), (5, 10, 7, 14)]:
        v = np.array([np.cbrt(np.mean(dense[c, y0:y1, x0:x1].astype(np.float64) ** 3)) for c in range(8)])
        parts.append(v / np.linalg.norm(v))
    ref = np.concatenate(parts) / np.sqrt(5.0)
    np.testing.assert_allclose(g, ref, atol=1e-6)
    assert g.dtype == np.float32 and g.shape == (40,)


def test_keypoint_descriptor_float_and_binary():
    rng = np.random.default_rng(1)
    f = _unit(rng.normal(size=(50, 16)), 1).astype(np.float32)
    np.testing.assert_allclose(keypoint_global_descriptor(f), _unit(f.mean(0), 0), atol=1e-6)
    b = rng.integers(0, 256, size=(30, 4), dtype=np.uint8)
    bits = np.array([[(byte >> (7 - k)) & 1 for byte in row for k in range(8)] for row in b], np.float64)
    np.testing.assert_allclose(keypoint_global_descriptor(b), _unit((2 * bits - 1).mean(0), 0), atol=1e-6)
    assert global_descriptor(None, b).shape == (32,)
    with pytest.raises(ValueError, match="needs a dense map"):
        global_descriptor(None, None)


def _smooth_map(rng: np.random.Generator, n: int, h: int, w: int) -> np.ndarray:
    """A random descriptor map with spatial structure (blurred noise), unit norm per pixel."""
    raw = rng.normal(size=(n, h // 4, w // 4)).astype(np.float32)
    up = np.stack([cv2.resize(c, (w, h), interpolation=cv2.INTER_CUBIC) for c in raw])
    return _unit(up, 0)


def test_retrieval_finds_place_among_distractors():
    rng = np.random.default_rng(2)
    n, h, w, places = 16, 24, 32, 30
    maps = [_smooth_map(rng, n, h, w) for _ in range(places)]
    db = PlaceDatabase()
    for i, m in enumerate(maps):
        db.add(_kf(i, FrameFeatures(np.zeros((0, 2)), np.zeros((0, 16), np.float32), dense=m), session="day"))
    hits = 0
    for target in range(places):
        # a revisit: shifted by 2 px, noisy, channels re-normalised (as FeatNet output would be)
        q = np.roll(maps[target], 2, axis=2) + rng.normal(scale=0.3, size=maps[target].shape).astype(np.float32)
        qkf = _kf(1000 + target, FrameFeatures(np.zeros((0, 2)), np.zeros((0, 16), np.float32), dense=_unit(q, 0)),
                  session="night")
        res = db.query(qkf, exclude_recent=5, top_k=3, session="day", min_score=-1.0)  # ranking only, no floor
        hits += res[0][0] == target
        assert len(res) == 3 and res[0][1] >= res[1][1] >= res[2][1]
    print(f"synthetic retrieval top-1: {hits}/{places}")
    assert hits == places


def test_query_excludes_recent_and_filters_session():
    db = PlaceDatabase()
    g = _unit(np.ones(4, np.float32), 0)
    for i in range(6):
        db.add(_kf(i, FrameFeatures(np.zeros((0, 2)), np.zeros((0, 4), np.float32), global_desc=g)))
    db.add(_kf(0, FrameFeatures(np.zeros((0, 2)), np.zeros((0, 4), np.float32), global_desc=g), session="ref"))
    q = _kf(5, FrameFeatures(np.zeros((0, 2)), np.zeros((0, 4), np.float32), global_desc=g))
    got = db.query(q, exclude_recent=3, top_k=10)
    assert sorted(k for k, _ in got) == [0, 0, 1, 2]  # live 0, 1, 2 and ref 0; live 3, 4, 5 too recent
    assert db.query(q, exclude_recent=3, top_k=10, session="ref") == [(0, pytest.approx(1.0))]
    assert db.keyframe(0, "ref").session == "ref"
    with pytest.raises(ValueError, match="already stored"):
        db.add(_kf(0, FrameFeatures(np.zeros((0, 2)), np.zeros((0, 4), np.float32), global_desc=g), session="ref"))


def test_centred_sessions_rank_by_what_differs_between_places():
    """Two runs of the same 8 places whose descriptors share a large per-run offset: by the plain cosine a
    query of the night run prefers whatever place of the day run lies nearest its offset; with each run's
    mean taken out it finds its own place. Scores and the min_score filter stay the plain cosine."""
    rng = np.random.default_rng(0)
    places = rng.normal(size=(8, 16))
    day_off, night_off = rng.normal(size=16) * 4, rng.normal(size=16) * 4
    day = _unit(places + day_off, 1).astype(np.float32)
    night = _unit(places + night_off, 1).astype(np.float32)
    empty = (np.zeros((0, 2)), np.zeros((0, 4), np.float32))
    dbs = {c: PlaceDatabase(centre_sessions=c) for c in (False, True)}
    for c, db in dbs.items():
        for i in range(8):
            db.add(_kf(i, FrameFeatures(*empty, global_desc=day[i]), session="day"))
        for i in range(8):
            db.add(_kf(i, FrameFeatures(*empty, global_desc=night[i])))
    hits = {c: sum(db.query(_kf(i, FrameFeatures(*empty, global_desc=night[i])), top_k=1, session="day",
                             min_score=-1)[0][0] == i for i in range(8)) for c, db in dbs.items()}
    assert hits[True] == 8 and hits[False] < 8
    q = _kf(2, FrameFeatures(*empty, global_desc=night[2]))
    (k, score), = dbs[True].query(q, top_k=1, session="day", min_score=-1)
    assert k == 2 and score == pytest.approx(float(day[2] @ night[2]), abs=1e-6)
    assert dbs[True].query(q, top_k=8, session="day", min_score=2.0) == []
    mu = dbs[True].session_mean("day")
    np.testing.assert_allclose(mu, day.astype(np.float64).mean(0), atol=1e-6)
    small = PlaceDatabase(centre_sessions=True)  # below MIN_CENTRED keyframes a session is not centred
    for i in range(3):
        small.add(_kf(i, FrameFeatures(*empty, global_desc=day[i]), session="day"))
    assert small.session_mean("day") is None
    plain = sorted(range(3), key=lambda i: -float(day[i] @ night[2]))
    assert [k for k, _ in small.query(q, top_k=3, session="day", min_score=-1)] == plain


# ------------------------------------------------------------------ geometric verification
def _pose(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _two_view(seed: int, n: int = 150):
    """Candidate sees a tilted plane (analytic depth map); the query camera is at a known pose."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # (H, W, 3), z = 1
    normal, dist = np.array([0.2, -0.1, 1.0]), 6.0  # plane normal . X = dist
    depth = (dist / (rays @ normal)).astype(np.float32)
    px = np.stack([rng.integers(2, W - 2, n), rng.integers(2, H - 2, n)], 1)  # integer pixels: exact depth
    X = rays[px[:, 1], px[:, 0]] * depth[px[:, 1], px[:, 0], None].astype(np.float64)
    T_q_c = _pose([0.02, -0.08, 0.01], [0.4, 0.05, -0.3])
    Xq = X @ T_q_c[:3, :3].T + T_q_c[:3, 3]
    uv = Xq @ K.T
    kp_q = uv[:, :2] / uv[:, 2:]
    desc = _unit(rng.normal(size=(n, 32)), 1).astype(np.float32)
    noisy = _unit(desc + rng.normal(scale=0.05, size=desc.shape), 1).astype(np.float32)
    perm = rng.permutation(n)  # the query's keypoints come in another order
    cand = _kf(0, FrameFeatures(px.astype(np.float32), desc, depth=depth), session="day")
    query = _kf(50, FrameFeatures(kp_q[perm].astype(np.float32), noisy[perm]))
    return query, cand, T_q_c


def test_verify_recovers_relative_pose():
    query, cand, T_q_c = _two_view(seed=3)
    res = verify_candidate(query, cand, match, min_inliers=30)
    assert res is not None
    T_c_q, n_in, _ = res
    err_t = np.linalg.norm(T_c_q[:3, 3] - np.linalg.inv(T_q_c)[:3, 3])
    err_r = np.degrees(Rotation.from_matrix(T_c_q[:3, :3] @ T_q_c[:3, :3]).magnitude())
    print(f"verification: {n_in} inliers, |dt| {err_t:.2e} m, |dR| {err_r:.2e} deg")
    assert n_in >= 140 and err_t < 1e-2 and err_r < 0.05


def test_verify_handles_different_intrinsics():
    query, cand, T_q_c = _two_view(seed=4)
    K2 = K.copy()
    K2[0, 0], K2[0, 2] = 250.0, 70.0  # the query camera has another focal length and principal point
    kp = query.feats.keypoints.astype(np.float64)
    rays = np.c_[kp, np.ones(len(kp))] @ np.linalg.inv(K).T
    query.feats.keypoints = (rays @ K2.T)[:, :2].astype(np.float32)
    query.K = K2
    T_c_q = verify_candidate(query, cand, match, min_inliers=30).T_cand_query
    np.testing.assert_allclose(T_c_q, np.linalg.inv(T_q_c), atol=1e-2)


def test_verify_matches_place_descriptors():
    """With ``place_desc`` set, verification matches those, not the tracking descriptors."""
    query, cand, T_q_c = _two_view(seed=7)
    rng = np.random.default_rng(8)
    place_q, place_c = query.feats.descriptors, cand.feats.descriptors
    # tracking descriptors that match nothing across the two views
    query.feats.descriptors = _unit(rng.normal(size=place_q.shape), 1).astype(np.float32)
    assert verify_candidate(query, cand, match, min_inliers=30) is None
    query.feats.place_desc, cand.feats.place_desc = place_q, place_c.copy()
    cand.feats.descriptors = _unit(rng.normal(size=place_c.shape), 1).astype(np.float32)
    T_c_q, n_in, _ = verify_candidate(query, cand, match, min_inliers=30)
    assert n_in >= 140
    np.testing.assert_allclose(T_c_q, np.linalg.inv(T_q_c), atol=1e-2)
    with pytest.raises(ValueError, match="place descriptors"):
        FrameFeatures(query.feats.keypoints, query.feats.descriptors, place_desc=place_q[:5])


def test_verify_prefers_keypoint_depth():
    """The candidate's keypoint depths (bundle-adjusted) win over its dense map; the map fills the
    keypoints that have none."""
    from slam.backend.place import _match_depth

    query, cand, T_q_c = _two_view(seed=9)
    kp = cand.feats.keypoints.astype(np.float64)
    true_z = cand.feats.depth[kp[:, 1].astype(int), kp[:, 0].astype(int)].astype(np.float64)
    cand.feats.depth = cand.feats.depth * np.float32(1.7)  # a dense map off in scale
    cand.feats.kp_depth = true_z.astype(np.float32)
    cand.feats.kp_depth[::4] = np.nan
    idx = np.arange(len(kp))
    z = _match_depth(cand.feats, kp, idx)
    known = np.isfinite(cand.feats.kp_depth)
    np.testing.assert_allclose(z[known], true_z[known], rtol=1e-6)
    np.testing.assert_allclose(z[~known], 1.7 * true_z[~known], rtol=1e-5)
    cand.feats.kp_depth[::4] = true_z[::4]
    T_c_q = verify_candidate(query, cand, match, min_inliers=30).T_cand_query
    np.testing.assert_allclose(T_c_q, np.linalg.inv(T_q_c), atol=1e-2)


def test_verify_rejects_random_matches():
    query, cand, _ = _two_view(seed=5)
    rng = np.random.default_rng(6)
    # same descriptors, but the keypoints scrambled: every match is geometrically wrong
    query.feats.keypoints = query.feats.keypoints[rng.permutation(len(query.feats))]
    assert verify_candidate(query, cand, match, min_inliers=30) is None
    # and a candidate without any depth cannot be verified
    query2, cand2, _ = _two_view(seed=5)
    cand2.feats.depth = None
    assert verify_candidate(query2, cand2, match, min_inliers=30) is None


# ------------------------------------------------------------------ real RobotCar day/night (informative)
def _sift_feats(path: Path) -> FrameFeatures:
    assert path.exists(), f"real test data missing: {path}"
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    img = cv2.resize(img, (256, 256), interpolation=cv2.INTER_AREA)
    kps, desc = cv2.SIFT_create(nfeatures=500).detectAndCompute(img, None)
    desc = _unit(np.sqrt(desc / np.maximum(desc.sum(1, keepdims=True), 1e-9)), 1)  # RootSIFT
    return FrameFeatures(np.array([k.pt for k in kps], np.float32), desc.astype(np.float32))


def test_robotcar_day_night_classical_retrieval():
    """Classical baseline on real day/night pairs: mean RootSIFT. Ranks are printed (not asserted)."""
    pairs = DATA / "day_night_pairs"
    db = PlaceDatabase()
    names = ["anchor_0", "anchor_1", "negative_0", "negative_1"]
    for i, name in enumerate(names):
        db.add(_kf(i, _sift_feats(pairs / f"{name}.png"), session="day"))
    ranks = []
    for i in (0, 1):
        q = _kf(100 + i, _sift_feats(pairs / f"positive_{i}.png"), session="night")
        res = db.query(q, exclude_recent=0, top_k=4, session="day")
        assert len(res) == 4 and all(np.isfinite(s) and -1.0 <= s <= 1.0 + 1e-6 for _, s in res)
        ranks.append([k for k, _ in res].index(i) + 1)
    print(f"RobotCar night->day rank of the true place among 4 (mean RootSIFT): {ranks}")


def test_sequence_candidates_follow_the_last_match():
    from slam.backend.place import sequence_candidates
    order = list(range(100, 120))
    assert sequence_candidates(order, 105, gap=0, ahead=2, window=5) == [104, 105, 106, 107, 108]
    assert sequence_candidates(order, 105, gap=3, ahead=2, window=5) == list(range(104, 112))  # widens with the gap
    assert sequence_candidates(order, 100, gap=0, ahead=1, window=5) == [100, 101, 102]  # clipped at the start
    assert sequence_candidates(order, 118, gap=2, ahead=4, window=5) == [117, 118, 119]  # and at the end
    assert sequence_candidates(order, 105, gap=6, ahead=2, window=5) == []  # stale match
    assert sequence_candidates(order, 105, gap=0, ahead=0, window=5) == []  # off
    assert sequence_candidates(order, 999, gap=0, ahead=2, window=5) == []  # not a reference keyframe


def test_backward_matches_walk_back_from_each_match():
    from slam.backend.place import backward_matches
    order = list(range(100, 130))
    truth = {k: 100 + 2 * k for k in range(12)}  # live keyframe k shows reference keyframe 100 + 2k
    calls = []

    def verify(k, c):
        calls.append((k, c))
        return (np.eye(4), 80 - abs(c - truth[k])) if abs(c - truth[k]) <= 1 else None

    got = backward_matches(list(range(12)), order, {8: truth[8]}, verify, ahead=3, window=2)
    assert [(k, c) for k, c, _, _ in got] == [(k, truth[k]) for k in range(7, -1, -1)]  # best-supported, back to 0
    assert all(k < 8 for k, _ in calls)  # nothing after the last match, nothing for matched keyframes
    assert all(n == 80 for *_, n in got)
    # a chain that breaks: live keyframes 5..3 show nothing; the walk gives up after `window` misses
    blind = lambda k, c: None if 2 <= k <= 5 else verify(k, c)  # noqa: E731
    got = backward_matches(list(range(12)), order, {8: truth[8]}, blind, ahead=3, window=2)
    assert [k for k, *_ in got] == [7, 6]
    assert backward_matches(list(range(5)), order, {}, verify, 3, 2) == []  # no match: nothing to walk from


def test_verify_measures_the_query_unit_in_the_candidate_unit():
    """A query whose own depths are in a unit 0.8 times the candidate's: the closure reports 1 / 0.8 (its
    depth in the query camera, from the candidate's depths, over the query's own), a brute-force median."""
    query, cand, T_q_c = _two_view(seed=11)
    assert np.isnan(verify_candidate(query, cand, match, min_inliers=30).scale)  # no query depths: unknown
    kp_c = cand.feats.keypoints.astype(np.float64)
    z_c = cand.feats.depth[kp_c[:, 1].astype(int), kp_c[:, 0].astype(int)].astype(np.float64)
    X_c = np.c_[kp_c, np.ones(len(kp_c))] @ np.linalg.inv(K).T * z_c[:, None]
    z_true_q = (X_c @ T_q_c[:3, :3].T + T_q_c[:3, 3])[:, 2]
    # the query keypoints are a permutation of the candidate's: put each one's depth in its own unit
    q_of = {tuple(np.round(p, 3)): i for i, p in enumerate(query.feats.keypoints.astype(np.float64))}
    uv = X_c @ T_q_c[:3, :3].T + T_q_c[:3, 3]
    uv = (uv @ K.T)[:, :2] / (uv @ K.T)[:, 2:]
    kp_depth = np.full(len(query.feats), np.nan, np.float32)
    for c, p in enumerate(uv.astype(np.float32).astype(np.float64)):
        kp_depth[q_of[tuple(np.round(p, 3))]] = 0.8 * z_true_q[c]
    query.feats.kp_depth = kp_depth
    got = verify_candidate(query, cand, match, min_inliers=30)
    assert got.scale == pytest.approx(1 / 0.8, rel=1e-3)
    query.feats.kp_depth = np.where(np.arange(len(kp_depth)) < 5, kp_depth, np.nan).astype(np.float32)
    assert np.isnan(verify_candidate(query, cand, match, min_inliers=30).scale)  # too few points with a depth

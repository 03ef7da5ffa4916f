"""Long-range track linking: guided pair matching against the true correspondences, the track join
against a breadth-first reference, and split tracks of a synthetic drive joined again."""
import cv2
import numpy as np

from slam.geometry_est import sampson_distance
from slam.optim.track_linking import TrackLinkingConfig, join_tracks, link_tracks, pair_matches
from slam.tracking.store import KeyframeStore
from slam.types import FrameFeatures, Keyframe

from test_global_ba import _chain  # same folder: pytest puts it on sys.path
from test_local_ba import HW, K, _observe, _rot


def _fundamental_from_projections(T_cur_ref):
    """F from the two projection matrices, F = [e']_x P2 P1^+ (Hartley & Zisserman 9.2.2): a route
    independent of the essential-matrix formula in sampson_distance."""
    P1 = K @ np.eye(4)[:3]
    P2 = K @ T_cur_ref[:3]
    C1 = np.array([0.0, 0.0, 0.0, 1.0])  # the reference camera centre
    e2 = P2 @ C1
    e_x = np.array([[0, -e2[2], e2[1]], [e2[2], 0, -e2[0]], [-e2[1], e2[0], 0]])
    return e_x @ P2 @ np.linalg.pinv(P1)


def test_sampson_distance_matches_opencv():
    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, :3] = _rot([0.2, 1, 0.1], 7.0)
    T[:3, 3] = [0.3, -0.1, -1.0]
    X = np.c_[rng.uniform(-4, 4, 50), rng.uniform(-2, 2, 50), rng.uniform(5, 20, 50)]
    u1 = (X @ K.T)[:, :2] / X[:, 2:]
    Xc = X @ T[:3, :3].T + T[:3, 3]
    u2 = (Xc @ K.T)[:, :2] / Xc[:, 2:] + rng.normal(0, 2.0, (50, 2))
    F = _fundamental_from_projections(T)
    ref = np.array([cv2.sampsonDistance(np.r_[a, 1.0], np.r_[b, 1.0], F) for a, b in zip(u1, u2)])  # squared
    got = sampson_distance(T, u1, u2, K)
    assert got.shape == (50,)
    np.testing.assert_allclose(got ** 2, ref, rtol=1e-6, atol=1e-12)
    exact = sampson_distance(T, u1, (Xc @ K.T)[:, :2] / Xc[:, 2:], K)
    assert np.max(exact) < 1e-6


def _two_keyframes(n=120, seed=0):
    """Keyframe a (identity) sees n points with depth; b, 1.5 m on with a yaw, sees them in shuffled
    order plus 40 distractor keypoints. Descriptors: one random unit vector per point, shared."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-3, 3, n), rng.uniform(-1, 1, n), rng.uniform(10, 20, n)]
    Tb = np.eye(4)
    Tb[:3, :3] = _rot([0, 1, 0], 4.0)
    Tb[:3, 3] = [0.2, 0.0, 1.5]
    cam, pt, uv = _observe([np.eye(4), Tb], X, noise_px=0.0)
    assert np.array_equal(pt[cam == 0], np.arange(n)) and np.array_equal(pt[cam == 1], np.arange(n))
    desc = rng.normal(size=(n, 32)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    perm = rng.permutation(n)  # b's keypoint k is point perm[k]
    extra_kp = np.c_[rng.uniform(0, HW[1], 40), rng.uniform(0, HW[0], 40)]
    extra_d = rng.normal(size=(40, 32)).astype(np.float32)
    extra_d /= np.linalg.norm(extra_d, axis=1, keepdims=True)
    fa = FrameFeatures(uv[cam == 0].astype(np.float32), desc, kp_depth=X[:, 2].astype(np.float32))
    fb = FrameFeatures(np.r_[uv[cam == 1][perm], extra_kp].astype(np.float32), np.r_[desc[perm], extra_d])
    a = Keyframe(0, 0, "s", np.eye(4), fa, np.zeros(HW + (3,), np.uint8), K.copy())
    b = Keyframe(1, 1, "s", Tb, fb, np.zeros(HW + (3,), np.uint8), K.copy())
    return a, b, perm


def test_pair_matches_finds_exactly_the_true_pairs():
    a, b, perm = _two_keyframes()
    m = pair_matches(a, b, K, HW, TrackLinkingConfig())
    truth = {(int(p), k) for k, p in enumerate(perm)}
    assert {tuple(r) for r in m.tolist()} == truth


def test_pair_matches_rejects_off_epipolar_and_far_predictions():
    a, b, perm = _two_keyframes()
    inv = np.argsort(perm)  # point -> b keypoint
    kp = b.feats.keypoints
    kp[inv[0]] += [0.0, 3.0]       # 3 px off: off its epipolar line (nearly horizontal) and its prediction
    kp[inv[1]] += [2.5, 0.0]       # 2.5 px along the line: Sampson keeps it, but depth says it is 2.5 px off
    kp[inv[2]] += [30.0, 0.0]      # outside the search radius
    cfg = TrackLinkingConfig(max_reproj_px=2.0)
    got = {tuple(r) for r in pair_matches(a, b, K, HW, cfg).tolist()}
    for p in (0, 1, 2):
        assert (p, int(inv[p])) not in got
    assert len(got) == len(perm) - 3
    a.T_world_cam = np.linalg.inv(b.T_world_cam)  # no overlap left: nothing tried
    assert len(pair_matches(a, b, K, HW, cfg)) == 0


def _components_bfs(landmarks, matches):
    """Reference: explicit adjacency lists and breadth-first search over (keyframe, keypoint) nodes."""
    nodes = [(k, i) for k, lm in enumerate(landmarks) for i in range(len(lm))]
    adj = {v: set() for v in nodes}
    by_id = {}
    for k, lm in enumerate(landmarks):
        for i, l in enumerate(lm):
            if l >= 0:
                by_id.setdefault(int(l), []).append((k, i))
    for members in by_id.values():
        for u in members:
            adj[u].update(members)
    for ka, kb, pairs in matches:
        for i, j in pairs:
            adj[(ka, int(i))].add((kb, int(j)))
            adj[(kb, int(j))].add((ka, int(i)))
    seen, comps = set(), []
    for v in nodes:
        if v in seen:
            continue
        comp, todo = [], [v]
        seen.add(v)
        while todo:
            u = todo.pop()
            comp.append(u)
            for w in adj[u] - seen:
                seen.add(w)
                todo.append(w)
        comps.append(comp)
    return comps


def test_join_tracks_against_breadth_first_search():
    rng = np.random.default_rng(5)
    sizes = [30, 25, 40, 35, 30]
    landmarks = [np.where(rng.random(s) < 0.5, rng.integers(0, 20, s), -1) for s in sizes]
    for lm in landmarks:  # one keypoint per landmark and keyframe, as the tracker keeps them
        _, first = np.unique(lm, return_index=True)
        keep = np.zeros(len(lm), bool)
        keep[first] = True
        lm[~keep] = -1
    matches = []
    for ka in range(5):
        for kb in range(ka + 1, 5):
            matches.append((ka, kb, np.c_[rng.integers(0, sizes[ka], 6), rng.integers(0, sizes[kb], 6)]))
    new, next_id, conflicts = join_tracks([lm.copy() for lm in landmarks], matches, 100)
    n_conflicts = 0
    fresh = set()
    for comp in _components_bfs(landmarks, matches):
        kfs = [k for k, _ in comp]
        old = sorted({int(landmarks[k][i]) for k, i in comp if landmarks[k][i] >= 0})
        labels = {int(new[k][i]) for k, i in comp}
        if len(kfs) != len(set(kfs)):  # one keyframe twice: left as it was
            n_conflicts += 1
            assert all(new[k][i] == landmarks[k][i] for k, i in comp)
        elif len(comp) >= 2:
            assert len(labels) == 1
            label = labels.pop()
            assert label == (old[0] if old else label) and (old or label >= 100)
            if not old:
                fresh.add(label)
        else:
            assert new[comp[0][0]][comp[0][1]] == landmarks[comp[0][0]][comp[0][1]]
    assert conflicts == n_conflicts > 0
    assert fresh == set(range(100, next_id))


def test_link_tracks_joins_tracks_the_tracker_split():
    """Along a drive, tracks the tracker cut at every keyframe are joined back into one track per
    point, and no track mixes two points."""
    poses, X = _chain(n=8)
    cam, pt, uv = _observe(poses, X, noise_px=0.0, seed=2)
    rng = np.random.default_rng(1)
    desc = rng.normal(size=(len(X), 32)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    kfs, store = [], KeyframeStore(K, "s")
    for c, T in enumerate(poses):
        sel = cam == c
        Xc = (np.linalg.inv(T) @ np.c_[X[pt[sel]], np.ones(sel.sum())].T).T[:, :3]
        f = FrameFeatures(uv[sel].astype(np.float32), desc[pt[sel]], kp_depth=Xc[:, 2].astype(np.float32))
        kf = store.add(c, np.zeros(HW + (3,), np.uint8), f, T.copy(), 0.0, 0)
        # the tracker's view: a landmark id per point and keyframe *pair*, so tracks are 2 long
        kf.landmarks = np.where(pt[sel] % 2 == c % 2, pt[sel] * 100 + c, pt[sel] * 100 + c - 1)
        kfs.append(kf)
    point_of = [pt[cam == c] for c in range(len(poses))]
    before = np.mean(np.unique(np.concatenate([k.landmarks for k in kfs]), return_counts=True)[1])
    before_ids = [k.landmarks.copy() for k in kfs]
    links = link_tracks(kfs, K, HW, TrackLinkingConfig(min_gap=1, max_gap=7), next_id=10 ** 6)
    stats = links.stats
    assert stats["conflicts"] == 0 and stats["matches"] > 0
    assert all(np.array_equal(k.landmarks, b) for k, b in zip(kfs, before_ids))  # data only: nothing written
    store.relink(links)
    assert store.next_landmark == links.next_id >= 10 ** 6  # every point had a track: none new
    for p in np.unique(pt):
        seen_by = [c for c in range(len(kfs)) if p in point_of[c]]
        ids = {int(kfs[c].landmarks[np.flatnonzero(point_of[c] == p)[0]]) for c in seen_by}
        if len(seen_by) >= 2:
            assert len(ids) == 1, f"point {p} split over tracks {ids}"
    for c, kf in enumerate(kfs):  # one point per track
        for other in range(c + 1, len(kfs)):
            common, ia, ib = np.intersect1d(kf.landmarks, kfs[other].landmarks, return_indices=True)
            assert np.array_equal(point_of[c][ia], point_of[other][ib])
    assert stats["mean_length"] > 1.5 * before


def test_link_tracks_without_pairs_changes_nothing():
    a, b, _ = _two_keyframes()
    a.landmarks = np.arange(len(a.feats), dtype=np.int64)
    links = link_tracks([a], K, HW, TrackLinkingConfig())
    assert links.stats["matches"] == 0 and np.array_equal(links.landmarks[a.kf_id], np.arange(len(a.feats)))
    b.landmarks = None  # no tracks yet: read as all -1, and left as it was
    links = link_tracks([a, b], K, HW, TrackLinkingConfig())  # one apart: below min_gap, not matched
    assert links.stats["pairs"] == 0 and np.all(links.landmarks[b.kf_id] == -1) and b.landmarks is None
    assert np.array_equal(links.landmarks[a.kf_id], np.arange(len(a.feats)))

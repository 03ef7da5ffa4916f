"""Place recognition: global descriptors, a retrieval database, and geometric verification.

A keyframe's global descriptor pools its FeatNet dense map (signed GeM over the whole image
and a 2x2 grid) or, for classical front ends, its keypoint descriptors. Retrieval is cosine
similarity against every stored keyframe in one matrix product. A retrieved candidate becomes
a loop / cross-session closure only after :func:`verify_candidate` finds enough PnP inliers
between the query's keypoints and the candidate's keypoints lifted with its depth.
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import numpy as np

from slam.geometry_est import backproject, keypoint_depth, pose_pnp, transform
from slam.types import FrameFeatures, Keyframe

_BITS = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).astype(np.float32)  # (256, 8)


def _l2n(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=axis, keepdims=True), 1e-12)


def _signed_gem(x: np.ndarray, p: float) -> np.ndarray:
    """GeM over the last two axes of (n, h, w) features that may be negative: sign-preserving powers."""
    m = (np.sign(x) * np.abs(x) ** p).mean(axis=(-2, -1))
    return np.sign(m) * np.abs(m) ** (1.0 / p)


def dense_global_descriptor(dense: np.ndarray, p: float = 3.0, grid: int = 2) -> np.ndarray:
    """Pool an (n, h, w) descriptor map into ((1 + grid^2) * n,) float32, unit norm.

    The whole image and each cell of a ``grid`` x ``grid`` pyramid level are pooled with signed
    GeM and L2-normalised separately, so every region weighs the same; the concatenation is
    normalised again. The grid keeps coarse layout (sky on top, road below), which a single
    pooled vector loses.
    """
    d = np.asarray(dense, dtype=np.float64)
    if d.ndim != 3 or d.shape[1] < grid or d.shape[2] < grid:
        raise ValueError(f"dense descriptor map must be (n, h, w) with h, w >= {grid}, got {d.shape}")
    _, h, w = d.shape
    ys = np.linspace(0, h, grid + 1).round().astype(int)
    xs = np.linspace(0, w, grid + 1).round().astype(int)
    regions = [d] + [d[:, ys[r]:ys[r + 1], xs[c]:xs[c + 1]] for r in range(grid) for c in range(grid)]
    pooled = np.stack([_l2n(_signed_gem(reg, p)) for reg in regions])  # (R, n)
    return _l2n(pooled.reshape(-1)).astype(np.float32)


def keypoint_global_descriptor(descriptors: np.ndarray) -> np.ndarray:
    """Mean of keypoint descriptors, unit norm: (M, D) float -> (D,); (M, B) uint8 bits -> (8B,) of +-1 means."""
    desc = np.asarray(descriptors)
    if desc.ndim != 2 or desc.shape[0] == 0:
        raise ValueError(f"keypoint descriptors must be (M, D) with M > 0, got {desc.shape}")
    if desc.dtype == np.uint8:
        desc = 2.0 * _BITS[desc].reshape(len(desc), -1) - 1.0  # packed bits -> +-1
    return _l2n(desc.astype(np.float64).mean(0)).astype(np.float32)


def global_descriptor(dense: Optional[np.ndarray], descriptors: Optional[np.ndarray], p: float = 3.0) -> np.ndarray:
    """(G,) float32 unit-norm place descriptor: from ``dense`` (n, h, w) if given, else keypoint ``descriptors``."""
    if dense is not None:
        return dense_global_descriptor(dense, p=p)
    if descriptors is not None:
        return keypoint_global_descriptor(descriptors)
    raise ValueError("global_descriptor needs a dense map (n, h, w) or keypoint descriptors (M, D)")


def keyframe_descriptor(kf: Keyframe) -> np.ndarray:
    """The keyframe's stored global descriptor, computed (and cached on ``kf.feats``) when missing."""
    if kf.feats.global_desc is None:
        kf.feats.global_desc = global_descriptor(kf.feats.dense, kf.feats.descriptors if len(kf.feats) else None)
    return np.asarray(kf.feats.global_desc, dtype=np.float32)


MIN_CENTRED = 5  # keyframes a session needs before its mean descriptor is taken out (centre_sessions)


class PlaceDatabase:
    """Keyframes' global descriptors, searched by cosine similarity.

    Entries are keyed by ``(session, kf_id)``; :meth:`keyframe` returns the stored keyframe.

    Args:
        centre_sessions: rank candidates by the cosine of descriptors less the mean of their own session
            (the query's: of its session's keyframes stored so far, once it has :data:`MIN_CENTRED`). Why:
            what every frame of a run shares (a descriptor's code of image position, the condition's light)
            dominates the pooled descriptor, and it differs between a day and a night run
            (docs/experiments.md). ``min_score`` and the returned scores stay the plain cosine.
    """

    def __init__(self, centre_sessions: bool = False) -> None:
        self._desc = np.zeros((0, 0), dtype=np.float32)  # (capacity, G), first len(self) rows used
        self._kfs: list[Keyframe] = []
        self._ids = np.zeros(0, dtype=np.int64)
        self._sessions: list[str] = []
        self._index: dict[tuple[str, int], int] = {}
        self.centre_sessions = bool(centre_sessions)
        self._sums: dict[str, np.ndarray] = {}   # per session: sum of its descriptors (float64) and their count
        self._counts: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self._kfs)

    def add(self, kf: Keyframe) -> None:
        key = (kf.session, int(kf.kf_id))
        if key in self._index:
            raise ValueError(f"PlaceDatabase.add: keyframe {kf.kf_id} of session {kf.session!r} already stored")
        g = keyframe_descriptor(kf)
        n = len(self)
        if n and g.shape[0] != self._desc.shape[1]:
            raise ValueError(f"PlaceDatabase.add: keyframe {kf.kf_id} has a {g.shape[0]}-d global descriptor, "
                             f"the database holds {self._desc.shape[1]}-d ones (different front end?)")
        if n == self._desc.shape[0]:  # grow by doubling: amortised O(1) adds, one contiguous matrix to search
            grown = np.zeros((max(16, 2 * n), g.shape[0]), dtype=np.float32)
            if n:
                grown[:n] = self._desc[:n]
            self._desc = grown
        self._desc[n] = g
        self._sums[kf.session] = self._sums.get(kf.session, 0.0) + g.astype(np.float64)
        self._counts[kf.session] = self._counts.get(kf.session, 0) + 1
        self._ids = np.append(self._ids, key[1])
        self._sessions.append(kf.session)
        self._kfs.append(kf)
        self._index[key] = n

    def keyframe(self, kf_id: int, session: str = "") -> Keyframe:
        """The stored keyframe ``kf_id`` of ``session``."""
        try:
            return self._kfs[self._index[(session, int(kf_id))]]
        except KeyError:
            raise KeyError(f"PlaceDatabase: no keyframe {kf_id} in session {session!r}") from None

    def query(self, kf: Keyframe, exclude_recent: int = 15, top_k: int = 5, session: Optional[str] = None,
              min_score: float = 0.5) -> list[tuple[int, float]]:
        """Most similar stored keyframes, best first.

        Args:
            kf: the query keyframe (need not be stored).
            exclude_recent: keyframes of the query's own session with ``|kf_id - kf.kf_id| < exclude_recent``
                are skipped (they look alike because they are neighbours, not a loop); the query itself always is.
            top_k: at most this many results.
            session: only search this session (e.g. the reference run); None searches all.
            min_score: drop results with cosine similarity below this.

        Returns:
            list of ``(kf_id, cosine similarity)``.
        """
        n = len(self)
        if n == 0 or top_k <= 0:
            return []
        q = keyframe_descriptor(kf)
        scores = self._desc[:n] @ q
        sess = np.array(self._sessions)
        rank = self._centred_scores(q, kf.session, sess, scores) if self.centre_sessions else scores
        same = sess == kf.session
        ok = ~(same & (np.abs(self._ids - int(kf.kf_id)) < max(int(exclude_recent), 1)))
        if session is not None:
            ok &= sess == session
        ok &= scores >= min_score
        cand = np.flatnonzero(ok)
        best = cand[np.argsort(-rank[cand], kind="stable")[:top_k]]
        return [(int(self._ids[i]), float(scores[i])) for i in best]

    def session_mean(self, session: str) -> Optional[np.ndarray]:
        """(G,) mean descriptor of the session's stored keyframes, or None below :data:`MIN_CENTRED` of them."""
        c = self._counts.get(session, 0)
        return self._sums[session] / c if c >= MIN_CENTRED else None

    def _centred_scores(self, q: np.ndarray, session: str, sess: np.ndarray, plain: np.ndarray) -> np.ndarray:
        """(n,) cosines of the stored descriptors and ``q``, each less its session's mean (where known);
        ``plain`` (the cosines without) while the query's session is too small to centre."""
        mu_q = self.session_mean(session)
        if mu_q is None:
            return plain
        means = {s: self.session_mean(s) for s in set(self._sessions)}
        rows = self._desc[:len(self)].astype(np.float64)
        for s, mu in means.items():
            if mu is not None:
                rows[sess == s] -= mu
        rows /= np.maximum(np.linalg.norm(rows, axis=1, keepdims=True), 1e-12)
        qc = q - mu_q
        return rows @ (qc / max(float(np.linalg.norm(qc)), 1e-12))


def sequence_candidates(order: list[int], last: int, gap: int, ahead: int, window: int) -> list[int]:
    """Keyframes of a reference run to verify after a match with ``last``, ``gap`` live keyframes ago.

    Retrieval alone placed few night keyframes in the day run; once one is placed, the next
    ones most likely show the reference keyframes that follow it. So the one before ``last``,
    ``last`` and up to ``gap + 1 + ahead`` after it are proposed, while ``gap <= window``.

    Args:
        order: the reference's keyframe ids in time order.
        last: the reference keyframe of the last verified match (in ``order``).
        gap: live keyframes made since that match.
        ahead: how many more than ``gap + 1`` to look ahead (0: off).
        window: the match is stale, and nothing is proposed, once ``gap`` exceeds this.
    """
    if ahead <= 0 or gap > window or last not in order:
        return []
    at = order.index(last)
    return list(order[max(0, at - 1):min(len(order), at + 2 + gap + ahead)])


def backward_matches(live_ids: list[int], order: list[int], matched: dict[int, int], verify: Callable,
                     ahead: int, window: int) -> list[tuple[int, int, np.ndarray, int]]:
    """Matches for the live keyframes before each verified one, walking back along the reference.

    The guided search (:func:`sequence_candidates`) only looks forward, so the stretch of a run
    before its first match (and after each break of the chain) gets no closure; at the end of the
    run the same search walks backwards from every match instead.

    Args:
        live_ids: the live run's keyframe ids in time order.
        order: the reference's keyframe ids in time order.
        matched: ``live id -> reference id`` of the verified matches so far.
        verify: ``verify(live_id, ref_id) -> (T_ref_live, n_inliers, ...) or None`` (:class:`Verified`).
        ahead, window: as in :func:`sequence_candidates` (here: behind).

    Returns:
        new ``(live id, reference id, T_ref_live, n_inliers)``, the best-supported one per live keyframe.
    """
    back, out = order[::-1], []
    last, gap = None, 0
    for k in reversed(live_ids):
        if k in matched:
            last, gap = matched[k], 0
            continue
        if last is None:
            continue
        hits = [(c, r) for c in sequence_candidates(back, last, gap, ahead, window) for r in [verify(k, c)] if r]
        if not hits:
            gap += 1
            continue
        c, r = max(hits, key=lambda h: h[1][1])
        out.append((k, c, r[0], r[1]))
        last, gap = c, 0
    return out


def _default_matcher() -> Callable:
    from slam.frontend.matching import match
    return match


def _match_depth(cf: FrameFeatures, kp: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(K,) depth of the candidate's matched keypoints: the keypoint depth where it is known (refined by
    bundle adjustment, so it agrees with the candidate's pose), else the dense map's value there."""
    z = np.full(len(idx), np.nan)
    if cf.kp_depth is not None:
        z = np.asarray(cf.kp_depth, np.float64)[idx]
    if cf.depth is not None:
        miss = ~np.isfinite(z)
        z[miss] = keypoint_depth(cf.depth, kp[miss])
    return z


class Verified(NamedTuple):
    """A candidate that passed :func:`verify_candidate`."""

    T_cand_query: np.ndarray   # (4, 4) float64, translation in the candidate's unit of length
    n_inliers: int
    scale: float               # the query's unit in the candidate's (:func:`closure_scale`); NaN: unknown


# fewest inliers with a depth on both sides for a closure's relative scale
MIN_SCALE_POINTS = 10


def closure_scale(T_query_cand: np.ndarray, kp_c: np.ndarray, z_c: np.ndarray, z_q: np.ndarray, K_c: np.ndarray
                  ) -> float:
    """How long the query's unit of length is in the candidate's: the median over matched points of their
    depth in the query camera as the candidate's depths and the closure put it, over the query's own depth.

    Why: a monocular run's unit drifts, so a loop's two ends measure length differently; an SE(3) closure
    cannot say so, a Sim(3) one needs this ratio (slam.backend.sim3_graph).

    Args:
        T_query_cand: (4, 4) candidate camera into query camera, candidate units.
        kp_c: (P, 2) the candidate's matched keypoints (in ``K_c``'s pixels); z_c: (P,) their depth.
        z_q: (P,) the query keypoints' own depths (NaN where unknown).
    Returns:
        the ratio, or NaN with fewer than ``MIN_SCALE_POINTS`` points of positive depth on both sides.
    """
    z_c, z_q = np.asarray(z_c, np.float64), np.asarray(z_q, np.float64)
    ok = np.isfinite(z_c) & (z_c > 0) & np.isfinite(z_q) & (z_q > 0)
    if ok.sum() < MIN_SCALE_POINTS:
        return float("nan")
    z = transform(T_query_cand, backproject(np.asarray(kp_c, np.float64)[ok], z_c[ok], K_c))[:, 2]
    ratio = z / z_q[ok]
    ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
    return float(np.median(ratio)) if len(ratio) >= MIN_SCALE_POINTS else float("nan")


def verify_candidate(query: Keyframe, cand: Keyframe, matcher: Optional[Callable] = None, min_inliers: int = 25,
                     ratio: float = 1.0, max_error_px: float = 6.0, min_inlier_ratio: float = 0.3,
                     seed: int = 0) -> Optional[Verified]:
    """Geometric check of a retrieved place: match keypoints, PnP RANSAC on the candidate's depth.

    Args:
        query, cand: keyframes; ``cand`` needs keypoint depths (``feats.kp_depth``, used where finite) or a
            depth map (``feats.depth``, for the rest). Both match their ``feats.place_descriptors``.
        matcher: ``match(desc_a, desc_b, kind=..., ratio=...) -> (K, 2)`` index pairs; defaults to slam.frontend.matching.match.
        min_inliers: fewer PnP inliers than this rejects the candidate.
        ratio: Lowe ratio for the matcher (1.0: mutual nearest neighbours only; day/night
            descriptors rarely pass Lowe's test).
        max_error_px: RANSAC inlier threshold in pixels of the query image.
        min_inlier_ratio: inliers over matches below this rejects it too (random matches reach a few %).
        seed: RANSAC seed.

    Returns:
        :class:`Verified` (the relative pose, its inliers, and the relative scale where the query has
        keypoint depths), or None when rejected.
    """
    qf, cf = query.feats, cand.feats
    if qf.kind != cf.kind:
        raise ValueError(f"verify_candidate: query keyframe {query.kf_id} has {qf.kind} descriptors, "
                         f"candidate {cand.kf_id} has {cf.kind}")
    if len(qf) < 4 or len(cf) < 4:
        return None
    matcher = matcher or _default_matcher()
    pairs = np.asarray(matcher(qf.place_descriptors, cf.place_descriptors, kind=qf.kind, ratio=ratio), dtype=np.int64)
    if len(pairs) < min_inliers:
        return None
    kp_q = qf.keypoints[pairs[:, 0]].astype(np.float64)
    kp_c = cf.keypoints[pairs[:, 1]].astype(np.float64)
    if cf.depth is None and cf.kp_depth is None:
        return None
    depth = _match_depth(cf, kp_c, pairs[:, 1])
    K_c = np.asarray(cand.K, np.float64)
    # pose_pnp takes one K: express the query's pixels in the candidate's intrinsics (same rays).
    kp_q = (np.c_[kp_q, np.ones(len(kp_q))] @ (K_c @ np.linalg.inv(np.asarray(query.K, np.float64))).T)[:, :2]
    hw = cf.depth.shape if cf.depth is not None else cand.image.shape[:2]
    res = pose_pnp(kp_c, depth, kp_q, K_c, max_error_px=max_error_px, hw=tuple(hw),
                   min_inliers=min_inliers, seed=seed, min_inlier_ratio=min_inlier_ratio)
    if res is None:
        return None
    T_query_cand, inliers = res
    n_in = int(inliers.sum())
    if n_in < min_inliers or n_in < min_inlier_ratio * len(pairs):
        return None
    z_q = np.full(len(pairs), np.nan) if qf.kp_depth is None else np.asarray(qf.kp_depth, np.float64)[pairs[:, 0]]
    scale = closure_scale(T_query_cand, kp_c[inliers], depth[inliers], z_q[inliers], K_c)
    return Verified(np.linalg.inv(T_query_cand), n_in, scale)

"""slam.backend.run_graph: a run's pose graph and closures, on a two-view scene with a known relative pose."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation
from test_place import K, _two_view  # the tilted-plane scene of the verification tests

from slam.backend.run_graph import RunGraph
from slam.config import load_config
from slam.pipeline import REFERENCE_ID_OFFSET


def _scene(session_merge: bool):
    """A reference keyframe (day) at the origin and a live keyframe (night) that sees the same plane."""
    query, cand, T_q_c = _two_view(seed=3)
    cand.kf_id, cand.session = REFERENCE_ID_OFFSET, "day"
    query.kf_id, query.session = 0, "night"
    cfg = load_config(overrides=[f"backend.session_merge={str(session_merge).lower()}"])
    cand.T_world_cam = np.eye(4)
    g = RunGraph(cfg, K, reference=[cand])
    return g, query, np.linalg.inv(T_q_c)


def _pose_error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    dt = float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))
    dr = float(np.degrees(Rotation.from_matrix(T[:3, :3].T @ T_true[:3, :3]).magnitude()))
    return dt, dr


def test_relocalise_puts_the_live_keyframe_at_its_true_pose():
    g, query, T_world_query = _scene(session_merge=True)
    T = g.relocalise(query)
    assert T is not None
    dt, dr = _pose_error(T, T_world_query)
    assert dt < 1e-2 and dr < 0.05


def test_cross_session_closure_is_held_for_the_merge():
    g, query, T_world_query = _scene(session_merge=True)
    query.T_world_cam = np.eye(4)  # solved alone, the live run starts at its own origin
    g.add_keyframe(query, soft_anchor=False)
    g.detect_closures(query)
    assert len(g.cross) == 1 and g.graph.n_cross_session == 0
    c = g.cross[0]
    assert (c.live_id, c.ref_id) == (0, REFERENCE_ID_OFFSET) and c.n_inliers >= 140
    dt, dr = _pose_error(c.T_ref_live, T_world_query)
    assert dt < 1e-2 and dr < 0.05
    assert c.sigmas.shape == (6,) and (c.sigmas > 0).all()


def test_without_the_merge_the_closure_goes_into_the_graph():
    g, query, T_world_query = _scene(session_merge=False)
    query.T_world_cam = np.eye(4)
    g.add_keyframe(query, soft_anchor=True)
    g.detect_closures(query)
    assert g.graph.n_cross_session == 1 and len(g.cross) == 1
    est = g.graph.optimize()
    # the reference is fixed and the live keyframe only softly anchored: the closure moves it
    dt, dr = _pose_error(est[0], T_world_query)
    assert dt < 0.05 and dr < 0.5


def test_loop_search_stops_at_the_first_verified_candidate():
    """Two copies of the same place in the run: the loop goes to the better-ranked one, verified alone."""
    query, cand, T_q_c = _two_view(seed=3)
    g = RunGraph(load_config(), K)
    for kf_id in (0, 1):
        kf = _two_view(seed=3)[1]
        kf.kf_id, kf.session, kf.T_world_cam = kf_id, query.session, np.eye(4)
        g.add_keyframe(kf, soft_anchor=False)
        g._add_place(kf)
    query.kf_id, query.T_world_cam = 50, np.eye(4)
    g.add_keyframe(query, soft_anchor=False)
    every = g._closures(query, query.session, exclude=15)
    assert [h[0] for h in every] == [0, 1]  # both verify; equal scores keep the database's order
    calls = []
    verify = g._verify
    g._verify = lambda *a, **k: calls.append(a[1].kf_id) or verify(*a, **k)
    g.detect_closures(query)
    assert calls == [0] and g.graph.n_loops == 1
    dt, dr = _pose_error(every[0][1], np.linalg.inv(T_q_c))  # keyframe 0 at the origin: T_cand_query is the pose
    assert dt < 1e-2 and dr < 0.05


def test_closures_to_the_reference_have_their_own_gate():
    """place.cross_*: a retrieved candidate of the reference session clears those gates, not the loop's."""
    query, cand, _ = _two_view(seed=3)
    cand.kf_id, cand.session, cand.T_world_cam = REFERENCE_ID_OFFSET, "day", np.eye(4)
    query.kf_id, query.session = 0, "night"
    n_in = RunGraph(load_config(), K, reference=[cand])._verify(query, cand, guided=False).n_inliers
    cross = RunGraph(load_config(overrides=[f"place.cross_min_inliers={n_in + 1}"]), K, reference=[cand])
    assert cross._verify(query, cand, guided=False) is None and cross.relocalise(query) is None
    loop = RunGraph(load_config(overrides=[f"place.min_inliers={n_in + 1}", "place.cross_min_inliers=1"]), K,
                    reference=[cand])
    assert loop.relocalise(query) is not None  # the loop's own gate does not apply between sessions
    same = _two_view(seed=3)[1]  # the same place within the live session: the loop's gate
    same.kf_id, same.session = 1, "night"
    assert loop._verify(query, same, guided=False) is None

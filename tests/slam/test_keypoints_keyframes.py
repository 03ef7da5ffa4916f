"""Keypoint detection, sub-pixel descriptor sampling and keyframe selection."""
import numpy as np
import torch

from slam.frontend.keypoints import descriptor_saliency, detect_corners, sample_descriptors, select_spread
from slam.tracking.keyframes import KeyframeCriteria, median_parallax, need_keyframe


def test_sample_descriptors_matches_manual_bilinear():
    rng = np.random.default_rng(0)
    dense = rng.normal(size=(5, 7, 9)).astype(np.float32)
    kp = np.array([[0.0, 0.0], [3.25, 2.5], [8.0, 6.0], [4.9, 0.1]], np.float32)
    got = sample_descriptors(dense, kp)
    for (u, v), g in zip(kp.astype(np.float64), got):
        u0, v0 = int(np.floor(u)), int(np.floor(v))
        u1, v1 = min(u0 + 1, 8), min(v0 + 1, 6)
        a, b = u - u0, v - v0
        want = ((1 - a) * (1 - b) * dense[:, v0, u0] + a * (1 - b) * dense[:, v0, u1]
                + (1 - a) * b * dense[:, v1, u0] + a * b * dense[:, v1, u1])
        assert np.allclose(g, want / np.linalg.norm(want), atol=1e-5)


def test_corners_found_subpixel_and_grid_fallback_on_black():
    img = np.zeros((96, 160, 3), np.float32)
    for k, (u, v) in enumerate([(30, 30), (80, 50), (130, 70)]):
        img[v:v + 15, u:u + 15] = 0.2 + 0.2 * k  # bright squares: corners at their vertices
    kp = detect_corners(img, n=100, min_keypoints=0)
    d = np.abs(kp[:, None, :] - np.array([[30, 30], [44, 30], [30, 44], [44, 44]], np.float32)[None]).max(-1)
    assert (d.min(0) < 2.0).all()
    black = detect_corners(np.zeros((96, 160, 3), np.float32), n=100, min_keypoints=20, grid_step=16)
    assert len(black) >= 20  # grid fill-in: never an empty frame


def test_select_spread_caps_per_cell():
    pts = np.array([[1, 1]] * 10 + [[90, 90]], np.int64)
    sc = np.arange(11, dtype=np.float32)
    keep = select_spread(pts, sc, (100, 100), n=4, cells=(2, 2))
    assert 10 in keep and len(keep) == 2  # one per cell (cap = ceil(4 / 4)), strongest first


def test_saliency_peaks_at_descriptor_edge():
    d = torch.zeros(2, 10, 10)
    d[0, :, :5] = 1
    d[1, :, 5:] = 1
    s = descriptor_saliency(d)
    assert s[:, 4:6].min() > s[:, :3].max()


def test_keyframe_criteria_each_fire():
    c = KeyframeCriteria(max_parallax_px=40, min_inlier_ratio=0.25, min_inliers=60, max_distance_ratio=0.15,
                         max_frames=20)
    base = dict(n_inliers=300, n_ref_usable=500, parallax_px=10.0, translation=0.5, median_depth=10.0, frames_since=3)
    assert need_keyframe(c, **base) == (False, "")
    assert need_keyframe(c, **{**base, "parallax_px": 41.0})[0]
    assert need_keyframe(c, **{**base, "n_inliers": 59})[1].startswith("inliers")
    assert need_keyframe(c, **{**base, "n_inliers": 100})[1].startswith("inlier ratio")
    assert need_keyframe(c, **{**base, "translation": 2.0})[1].startswith("distance")
    assert need_keyframe(c, **{**base, "frames_since": 20})[0]
    assert median_parallax(np.zeros((3, 2)), np.array([[3, 4], [0, 1], [6, 8]])) == 5.0

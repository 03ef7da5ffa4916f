"""The procedural day/night world: photometry, determinism, geometry, files and errors."""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from defeat.data.errors import DatasetError
from defeat.data.synthetic import ensure_synthetic, generate, intrinsics, read_synthetic, world_mesh
from defeat.data.synthetic.__main__ import main as cli_main
from defeat.data.synthetic.world import camera_path

SIZE = (64, 192)
FRAMES = 8


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("synthetic")
    return {c: generate(root / c, FRAMES, c, seed=3, size=SIZE) for c in ("day", "night")}


def _warp_error(seq, tgt: int, src: int) -> tuple[float, int]:
    """Mean |I_tgt - I_src(warped)| over valid, non-occluded pixels, using GT depth and poses."""
    img_t, img_s = seq.image(tgt), seq.image(src)
    d_t, d_s = seq.depth(tgt).astype(np.float64), seq.depth(src).astype(np.float64)
    K = seq.K
    H, W = d_t.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    # Backproject target pixels: X = z * K^-1 [u, v, 1].
    x = (u - K[0, 2]) / K[0, 0] * d_t
    y = (v - K[1, 2]) / K[1, 1] * d_t
    pts = np.stack([x, y, d_t, np.ones_like(d_t)], -1).reshape(-1, 4)
    T_src_tgt = np.linalg.inv(seq.poses[src]) @ seq.poses[tgt]
    q = pts @ T_src_tgt.T
    z = q[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        us = K[0, 0] * q[:, 0] / z + K[0, 2]
        vs = K[1, 1] * q[:, 1] / z + K[1, 2]
    ok = (d_t.reshape(-1) > 0) & (z > 0.1) & (us > 1) & (us < W - 2) & (vs > 1) & (vs < H - 2)
    # Occlusion: the source must see this very point (its depth agrees at the nearest pixel).
    ui = np.clip(np.round(np.nan_to_num(us)), 0, W - 1).astype(int)
    vi = np.clip(np.round(np.nan_to_num(vs)), 0, H - 1).astype(int)
    ok &= np.abs(d_s[vi, ui] - z) < 0.03 * z + 0.05
    mx = np.where(ok, us, -10).reshape(H, W).astype(np.float32)
    my = np.where(ok, vs, -10).reshape(H, W).astype(np.float32)
    warped = cv2.remap(img_s, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    err = np.abs(warped - img_t).mean(-1).reshape(-1)[ok]
    return float(err.mean()), int(ok.sum())


def test_day_warp_is_photometrically_consistent_night_is_not(runs):
    day, night = read_synthetic(runs["day"]), read_synthetic(runs["night"])
    e_day = [_warp_error(day, i + 1, i) for i in range(FRAMES - 1)]
    e_night = [_warp_error(night, i + 1, i) for i in range(FRAMES - 1)]
    assert min(n for _, n in e_day + e_night) > 0.3 * SIZE[0] * SIZE[1]  # most pixels are compared
    m_day = float(np.mean([e for e, _ in e_day]))
    m_night = float(np.mean([e for e, _ in e_night]))
    print(f"\nmean abs photometric warp error: day {m_day:.4f}, night {m_night:.4f}")
    assert m_day < 0.03
    assert m_night > 2.0 * m_day
    # The same warp with a wrong pose is much worse: the day error measures the geometry.
    bad = day.poses.copy()
    bad[1, :3, 3] += bad[1, :3, :3] @ np.array([0.0, 0.0, 0.5])
    day.poses = bad
    assert _warp_error(day, 1, 0)[0] > 2.0 * m_day


def test_night_brightness_changes_with_the_moving_headlights(runs):
    """A surface point the car approaches gets brighter at night, but not by day."""
    ratios = {}
    for cond, path in runs.items():
        seq = read_synthetic(path)
        H, W = SIZE
        d0 = seq.depth(0)
        v, u = np.mgrid[0:H, 0:W]
        sel = (d0 > 4) & (d0 < 15) & (v > H * 0.6)  # road ahead
        K = seq.K
        pts = np.stack([(u - K[0, 2]) / K[0, 0] * d0, (v - K[1, 2]) / K[1, 1] * d0, d0, np.ones_like(d0)], -1)[sel]
        q = pts @ (np.linalg.inv(seq.poses[6]) @ seq.poses[0]).T
        us = np.round(K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2]).astype(int)
        vs = np.round(K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]).astype(int)
        ok = (q[:, 2] > 1) & (us >= 0) & (us < W) & (vs >= 0) & (vs < H)
        i0 = seq.image(0).mean(-1)[sel][ok]
        i4 = seq.image(6).mean(-1)[vs[ok], us[ok]]
        ratios[cond] = i4.mean() / i0.mean()
    print(f"\nbrightness ratio of road points after driving 6 m towards them: {ratios}")
    assert 0.9 < ratios["day"] < 1.1
    assert ratios["night"] > 1.25


def _file_digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_other_town(tmp_path):
    a = generate(tmp_path / "a", 3, "night", seed=5, size=(32, 96))
    b = generate(tmp_path / "b", 3, "night", seed=5, size=(32, 96))
    c = generate(tmp_path / "c", 3, "night", seed=6, size=(32, 96))
    da, db, dc = _file_digests(a), _file_digests(b), _file_digests(c)
    assert len(da) == 3 * 2 + 4 and da == db
    assert all(da[k] != dc[k] for k in da if k.startswith(("image_2", "depth")))
    assert da["poses.txt"] != dc["poses.txt"]
    assert not list(tmp_path.glob(".*tmp*"))  # nothing half-written left behind
    ma, mc = world_mesh(5), world_mesh(6)
    assert len(ma.triangles) != len(mc.triangles) or not np.allclose(np.asarray(ma.vertices), np.asarray(mc.vertices))


def test_backprojected_depth_lands_on_the_world_mesh(runs):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(world_mesh(3)))
    for cond in ("day", "night"):
        seq = read_synthetic(runs[cond])
        clouds = []
        for i in (0, 3):
            d = seq.depth(i).astype(np.float64)
            v, u = np.mgrid[0:SIZE[0], 0:SIZE[1]]
            m = d > 0
            K = seq.K
            cam = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], -1)[m]
            world = cam @ seq.poses[i][:3, :3].T + seq.poses[i][:3, 3]
            dist = scene.compute_distance(o3d.core.Tensor(world.astype(np.float32))).numpy()
            assert np.median(dist) < 0.005 and np.quantile(dist, 0.99) < 0.05, (cond, i)
            clouds.append(world)
        # Both frames see largely the same surfaces: nearest neighbours close for most points.
        nn, _ = cKDTree(clouds[1]).query(clouds[0])
        assert np.mean(nn < 0.3) > 0.35


def test_depth_is_along_the_optical_axis(runs):
    """First default-day frame: no pitch/roll, camera 1.65 m up, so road depth = h f / (v - cy) for every u."""
    seq = read_synthetic(runs["day"])
    assert np.allclose(seq.poses[0], np.eye(4), atol=1e-9)
    d = seq.depth(0)
    H, W = SIZE
    v = H - 1
    row = d[v, W // 3: 2 * W // 3]
    expected = 1.65 * seq.K[1, 1] / (v - seq.K[1, 2])
    assert np.all(np.abs(row - expected) < 1.0 / 256 + 1e-6)


def test_route_loop_speed_height_and_night_offset():
    T_day = camera_path(0, 300, 10.0, 0.0, 0.0, motion_seed=0)[1]
    T_night = camera_path(0, 300, 9.5, 6.0, 0.6, motion_seed=1)[1]
    p, q = T_day[:, :3, 3], T_night[:, :3, 3]
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert 0.9 < np.median(step) < 1.05 and step.min() > 0.5
    assert np.abs(p[:, 1]).max() < 0.2  # world y is down: height constant
    dist = np.linalg.norm(p[:, None] - p[None], axis=-1)
    far_apart_in_time = np.abs(np.arange(300)[:, None] - np.arange(300)[None]) > 100
    assert (dist[far_apart_in_time] < 1.5).any()  # the route revisits a place
    turn = np.degrees(np.arccos(np.clip(T_day[:, :3, 2] @ T_day[0, :3, 2], -1, 1)))
    assert turn.max() > 80  # it turns corners
    # Night: same streets (near the day path) but not the same poses.
    d_nd = np.linalg.norm(q[:, None] - p[None], axis=-1).min(1)
    assert d_nd.max() < 1.5 and np.linalg.norm(q[0] - p[0]) > 4.0
    assert np.abs(np.linalg.norm(q - p, axis=1)).min() > 0.2


def test_files_calibration_and_cache(runs, tmp_path):
    seq = read_synthetic(runs["night"])
    assert seq.condition == "night" and len(seq) == FRAMES and seq.size == SIZE
    assert np.allclose(seq.K, intrinsics(SIZE)) and np.isclose(seq.K[0, 0], 0.58 * SIZE[1])
    assert seq.K.flags["C_CONTIGUOUS"]  # read from P2 (3x4): OpenCV misreads a strided view
    assert np.allclose(np.diff(seq.timestamps), 0.1)
    raw = cv2.imread(str(runs["night"] / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == SIZE
    assert cv2.imread(str(seq.image_paths[0]), cv2.IMREAD_UNCHANGED).dtype == np.uint8
    meta = json.loads((runs["night"] / "meta.json").read_text())
    assert meta["seed"] == 3 and meta["options"]["start_offset_m"] > 0
    first = ensure_synthetic(tmp_path, 2, "day", 1, (32, 96))
    stamp = (first / "image_2" / "000000.png").stat().st_mtime_ns
    again = ensure_synthetic(tmp_path, 2, "day", 1, (32, 96))
    assert again == first and (again / "image_2" / "000000.png").stat().st_mtime_ns == stamp
    other = ensure_synthetic(tmp_path, 2, "day", 1, (32, 96), lateral_offset_m=0.3)
    assert other != first
    with pytest.raises(ValueError, match="unknown synthetic option"):
        ensure_synthetic(tmp_path, 2, "day", 1, (32, 96), headlamps=True)


def test_read_synthetic_errors_name_the_file(runs, tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        read_synthetic(tmp_path / "nowhere")
    broken = tmp_path / "broken"
    shutil.copytree(runs["day"], broken)
    (broken / "image_2" / "000003.png").unlink()
    with pytest.raises(DatasetError, match=r"000003\.png"):
        read_synthetic(broken)
    shutil.copy(runs["day"] / "image_2" / "000003.png", broken / "image_2" / "000003.png")
    lines = (broken / "poses.txt").read_text().splitlines()
    (broken / "poses.txt").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DatasetError, match=r"poses\.txt.*truncated|poses\.txt"):
        read_synthetic(broken)
    (broken / "poses.txt").write_text("\n".join(lines) + "\n")
    (broken / "depth" / "000001.png").write_bytes(b"")
    seq = read_synthetic(broken)
    with pytest.raises(DatasetError, match=r"000001\.png"):
        seq.depth(1)


def test_motion_blur_option_blurs_images_not_depth(tmp_path):
    sharp = read_synthetic(generate(tmp_path / "sharp", 2, "day", 4, (32, 96)))
    blurred = read_synthetic(generate(tmp_path / "blur", 2, "day", 4, (32, 96), motion_blur=0.8))
    assert np.array_equal(sharp.depth(1), blurred.depth(1))
    assert np.abs(sharp.image(1) - blurred.image(1)).mean() > 0.003


def test_cli_writes_and_reports(tmp_path, capsys):
    cli_main(["--out", str(tmp_path / "cli"), "--frames", "2", "--condition", "night", "--seed", "2",
              "--size", "32x96"])
    out = capsys.readouterr().out
    assert "wrote 2 night frames" in out and str(tmp_path / "cli") in out
    assert len(read_synthetic(tmp_path / "cli")) == 2

"""slam.io.mapping: TSDF fusion of exactly rendered depth of a known room, checked against its surfaces."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam.io.mapping import fuse_keyframes, o3d, save_map
from slam.types import FrameFeatures, Keyframe

H, W = 60, 80
K = np.array([[40.0, 0, 39.5], [0, 40.0, 29.5], [0, 0, 1]])
VOXEL = 0.05
FACE_COLOURS = np.array([[230, 30, 30], [30, 230, 30], [30, 30, 230], [230, 230, 30], [30, 230, 230], [230, 30, 230]],
                        np.uint8)


def _room() -> o3d.t.geometry.RaycastingScene:
    box = o3d.geometry.TriangleMesh.create_box(4.0, 3.0, 5.0).translate((-2.0, -1.5, -2.5))  # room around the origin
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
    return scene


def _cameras() -> list[np.ndarray]:
    """T_world_cam inside the room, looking around (yaw) and up/down (pitch)."""
    out = []
    for k, (yaw, pitch) in enumerate([(0, 0), (90, 0), (180, 0), (270, 0), (45, 60), (225, -60), (0, 85), (0, -85)]):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("yx", [yaw, pitch], degrees=True).as_matrix()
        T[:3, 3] = [0.3 * np.cos(k), 0.2 * np.sin(k), 0.2]
        out.append(T)
    return out


def _render(scene, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact depth (z, metres) and face-coloured RGB seen by a pinhole camera."""
    rays = scene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(np.linalg.inv(T_world_cam)), W, H)
    hit = scene.cast_rays(rays)
    d = rays.numpy()[..., 3:]
    z = hit["t_hit"].numpy() * (d @ T_world_cam[:3, 2])  # ray length -> depth along the optical axis
    face = hit["primitive_ids"].numpy().astype(np.int64) // 2  # create_box: two triangles per face
    return z.astype(np.float32), FACE_COLOURS[face % 6]


def _keyframes(scene, poses):
    kfs = []
    for i, T in enumerate(poses):
        depth, rgb = _render(scene, T)
        feats = FrameFeatures(np.zeros((0, 2)), np.zeros((0, 8), np.float32), depth=depth)
        kfs.append(Keyframe(kf_id=i, frame_index=i, session="", T_world_cam=T, feats=feats, image=rgb, K=K))
    return kfs


@pytest.fixture(scope="module")
def fused():
    scene = _room()
    poses = _cameras()
    kfs = _keyframes(scene, poses)
    mesh, pcd = fuse_keyframes(kfs, {i: T for i, T in enumerate(poses)}, voxel=VOXEL, max_depth=10.0)
    return scene, kfs, poses, mesh, pcd


def test_fused_points_lie_on_the_room(fused):
    scene, _, _, mesh, pcd = fused
    pts = np.asarray(pcd.points, np.float32)
    dist = scene.compute_distance(o3d.core.Tensor(pts)).numpy()
    vdist = scene.compute_distance(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32))).numpy()
    print(f"TSDF: {len(pts)} points, distance to true surfaces median {np.median(dist):.4f} m, "
          f"p99 {np.percentile(dist, 99):.4f} m, max {dist.max():.4f} m (voxel {VOXEL} m); "
          f"mesh vertices max {vdist.max():.4f} m")
    assert len(pts) > 5000  # the room's 94 m^2 at 5 cm voxels: most of it must be there
    assert np.percentile(dist, 99) < VOXEL and dist.max() < 2 * VOXEL
    assert vdist.max() < 2 * VOXEL and len(mesh.triangles) > 5000
    # coverage: every wall / floor / ceiling received points
    faces = scene.compute_closest_points(o3d.core.Tensor(pts))["primitive_ids"].numpy() // 2
    assert set(np.unique(faces)) == set(range(6))


def test_fused_colours_follow_the_walls(fused):
    scene, _, _, _, pcd = fused
    pts = np.asarray(pcd.points, np.float32)
    faces = scene.compute_closest_points(o3d.core.Tensor(pts))["primitive_ids"].numpy() // 2
    cols = np.asarray(pcd.colors) * 255.0
    # away from the edges (where two walls' colours blend in a voxel) colour = that wall's colour
    dist_edge = np.abs(np.abs(pts) - np.array([2.0, 1.5, 2.5])).min(1)  # distance to the nearest wall plane
    second = np.sort(np.abs(np.abs(pts) - np.array([2.0, 1.5, 2.5])), axis=1)[:, 1]
    inner = second > 3 * VOXEL
    assert inner.sum() > 0.5 * len(pts) and (dist_edge[inner] < 2 * VOXEL).all()
    err = np.abs(cols[inner] - FACE_COLOURS[faces[inner]]).max(1)
    assert np.percentile(err, 99) < 10.0


def test_wrong_extrinsic_convention_would_be_caught():
    """Passing T_world_cam itself (not its inverse) must not produce the room: guards the convention."""
    scene = _room()
    poses = _cameras()
    kfs = _keyframes(scene, poses)
    # fuse with poses inverted: what fuse_keyframes would do if it forgot the inverse
    _, pcd = fuse_keyframes(kfs, {i: np.linalg.inv(T) for i, T in enumerate(poses)}, voxel=VOXEL, max_depth=10.0)
    dist = scene.compute_distance(o3d.core.Tensor(np.asarray(pcd.points, np.float32))).numpy()
    assert np.median(dist) > 2 * VOXEL


def test_save_map_round_trip(fused, tmp_path):
    _, _, _, mesh, pcd = fused
    paths = save_map(tmp_path / "out", mesh, pcd)
    assert paths["mesh"].name == "map.ply" and paths["points"].name == "map_points.ply"
    back = o3d.io.read_point_cloud(str(paths["points"]))
    assert len(back.points) == len(pcd.points) and back.has_colors()
    np.testing.assert_allclose(np.asarray(back.points), np.asarray(pcd.points), atol=1e-5)
    m = o3d.io.read_triangle_mesh(str(paths["mesh"]))
    assert len(m.triangles) == len(mesh.triangles) and m.has_vertex_colors()
    coarse = save_map(tmp_path / "coarse", mesh, pcd, voxel=4 * VOXEL)
    assert 0 < len(o3d.io.read_point_cloud(str(coarse["points"])).points) < len(pcd.points) / 4


def test_fuse_errors(fused):
    _, kfs, poses, _, _ = fused
    with pytest.raises(ValueError, match="no optimised pose for keyframe 3"):
        fuse_keyframes(kfs[:4], {0: poses[0], 1: poses[1], 2: poses[2]}, voxel=VOXEL)
    no_depth = [Keyframe(kf_id=0, frame_index=0, session="", T_world_cam=np.eye(4),
                         feats=FrameFeatures(np.zeros((0, 2)), np.zeros((0, 8), np.float32)),
                         image=np.zeros((H, W, 3), np.uint8), K=K)]
    with pytest.raises(ValueError, match="nothing to fuse"):
        fuse_keyframes(no_depth, {0: np.eye(4)}, voxel=VOXEL)


def _shrunk(kfs, poses, s: float):
    """The same room and cameras at ``s`` times the size (a model's depth in units far from metres)."""
    out, shrunk_poses = [], []
    for kf, T in zip(kfs, poses):
        Ts = T.copy()
        Ts[:3, 3] *= s
        feats = FrameFeatures(np.zeros((0, 2)), np.zeros((0, 8), np.float32), depth=kf.feats.depth * s)
        out.append(Keyframe(kf_id=kf.kf_id, frame_index=kf.frame_index, session="", T_world_cam=Ts, feats=feats,
                            image=kf.image, K=K))
        shrunk_poses.append(Ts)
    return out, shrunk_poses


def test_an_empty_map_names_the_depth_scale_and_a_voxel_that_works(fused):
    import re

    from slam.io.mapping import EmptyMapError

    scene, kfs, poses, _, _ = fused
    s = 1.0 / 400.0
    small, small_poses = _shrunk(kfs, poses, s)
    with pytest.raises(EmptyMapError, match="median") as exc:
        fuse_keyframes(small, {i: T for i, T in enumerate(small_poses)}, voxel=VOXEL, max_depth=10.0)
    hint = dict(re.findall(r"mapping\.(\w+)=([0-9.e+-]+)", str(exc.value)))
    voxel, max_depth = float(hint["voxel"]), float(hint["max_depth"])
    _, pcd = fuse_keyframes(small, {i: T for i, T in enumerate(small_poses)}, voxel=voxel, max_depth=max_depth)
    pts = np.asarray(pcd.points, np.float32) / s   # back in the room's metres
    dist = scene.compute_distance(o3d.core.Tensor(pts)).numpy()
    assert len(pts) > 1000 and np.percentile(dist, 99) < 2 * voxel / s


def test_an_empty_map_costs_the_run_its_map_only(fused):
    from types import SimpleNamespace

    from slam.run import _write_map

    _, kfs, poses, _, _ = fused
    small, small_poses = _shrunk(kfs, poses, 1.0 / 400.0)
    res = SimpleNamespace(keyframes=small, kf_poses={i: T for i, T in enumerate(small_poses)})
    metrics: dict = {}
    cfg = {"mapping": {"voxel": VOXEL, "trunc": None, "max_depth": 10.0}}
    assert _write_map(None, res, cfg, "defeat", metrics) == {}
    assert "the fused map is empty" in metrics["map"]["error"]

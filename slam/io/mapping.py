"""Dense map: Open3D TSDF fusion of keyframe depth and colour at the optimised poses.

Open3D's integrator takes the *extrinsic* ``T_cam_world = inv(T_world_cam)``. Learned monocular
depth is only defined up to the network's scale; the map inherits that scale (and the pose
graph's), so ``voxel``/``trunc``/``max_depth`` are in the same units as the depth maps.
"""
from __future__ import annotations

import ctypes
import logging
from pathlib import Path

import numpy as np

from slam.types import Keyframe

log = logging.getLogger(__name__)


class EmptyMapError(ValueError):
    """The keyframes fused into nothing: their depths are out of scale with the voxel (see the message)."""


def _preload_libusb() -> None:
    # open3d links libusb-1.0.so.0, which minimal systems lack; the libusb-package wheel ships it.
    try:
        import libusb_package
        path = libusb_package.get_library_path()
        if path:
            ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    except (ImportError, OSError):
        pass


_preload_libusb()
import open3d as o3d  # noqa: E402  (after the preload on purpose)


def _rgbd(kf: Keyframe, max_depth: float) -> o3d.geometry.RGBDImage:
    depth = np.ascontiguousarray(kf.feats.depth, dtype=np.float32)
    h, w = depth.shape
    img = np.asarray(kf.image)
    if img.shape[:2] != (h, w) or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"keyframe {kf.kf_id} (session {kf.session!r}): image {img.shape} does not match "
                         f"its depth map ({h}, {w}); expected (h, w, 3) uint8 at the working resolution")
    if img.dtype != np.uint8:
        img = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(img)), o3d.geometry.Image(depth),
        depth_scale=1.0, depth_trunc=float(max_depth), convert_rgb_to_intensity=False)


def _intrinsic(K: np.ndarray, h: int, w: int) -> o3d.camera.PinholeCameraIntrinsic:
    return o3d.camera.PinholeCameraIntrinsic(int(w), int(h), float(K[0, 0]), float(K[1, 1]),
                                             float(K[0, 2]), float(K[1, 2]))


def fuse_keyframes(keyframes: list[Keyframe], poses: dict[int, np.ndarray], voxel: float = 0.1,
                   trunc: float | None = None, max_depth: float = 30.0
                   ) -> tuple[o3d.geometry.TriangleMesh, o3d.geometry.PointCloud]:
    """TSDF-fuse keyframe depth (``kf.feats.depth``, (h, w) metres) and colour (``kf.image``, (h, w, 3) uint8).

    Args:
        keyframes: keyframes to fuse; ones without depth are skipped (with a log line).
        poses: ``kf_id -> T_world_cam`` (4, 4) after optimisation; every fused keyframe needs one.
        voxel: TSDF voxel size (depth units).
        trunc: truncation distance; default 4 voxels.
        max_depth: depth beyond this is ignored (far, unreliable learned depth; sky).

    Returns:
        (mesh with vertex colours, point cloud voxel-downsampled at ``voxel``).
    """
    if voxel <= 0 or max_depth <= 0:
        raise ValueError(f"fuse_keyframes: voxel ({voxel}) and max_depth ({max_depth}) must be > 0")
    trunc = 4.0 * voxel if trunc is None else float(trunc)
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=float(voxel), sdf_trunc=trunc, color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    fusable = [kf for kf in keyframes if kf.feats.depth is not None]
    for kf in keyframes:
        if kf.feats.depth is None:
            log.info("mapping: keyframe %d has no depth, skipped", kf.kf_id)
    if not fusable:
        raise ValueError("fuse_keyframes: no keyframe has a depth map; nothing to fuse")
    for kf in fusable:  # check every pose before the (slow) integration starts
        T = poses.get(kf.kf_id)
        if T is None:
            raise ValueError(f"fuse_keyframes: no optimised pose for keyframe {kf.kf_id} (session {kf.session!r})")
        if np.shape(T) != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"fuse_keyframes: pose of keyframe {kf.kf_id} must be a finite (4, 4) matrix")
    for kf in fusable:
        h, w = kf.feats.depth.shape
        extrinsic = np.linalg.inv(np.asarray(poses[kf.kf_id], dtype=np.float64))  # T_cam_world
        vol.integrate(_rgbd(kf, max_depth), _intrinsic(kf.K, h, w), extrinsic)
    mesh = vol.extract_triangle_mesh()
    if len(mesh.vertices) == 0:
        raise EmptyMapError(_empty_map_message(fusable, voxel, trunc, max_depth))
    mesh.compute_vertex_normals()
    pcd = vol.extract_point_cloud().voxel_down_sample(float(voxel))
    return mesh, pcd


def _empty_map_message(keyframes: list[Keyframe], voxel: float, trunc: float, max_depth: float) -> str:
    """Why fusion gave no surface, with the keyframe depths' median: learned depth is in the model's own units,
    which may be far from the voxel's."""
    z = np.concatenate([np.asarray(kf.feats.depth, np.float64).ravel() for kf in keyframes])
    z = z[np.isfinite(z) & (z > 0)]
    if z.size == 0:
        return "the fused map is empty: no keyframe depth is finite and positive"
    med = float(np.median(z))
    return (f"the fused map is empty: the {len(keyframes)} keyframes' depths (median {med:.3g}, in the depth map's "
            f"own units) do not fit voxel {voxel:g}, truncation {trunc:g} and max depth {max_depth:g}; "
            f"try --set mapping.voxel={med / 50:.3g} mapping.max_depth={med * 3:.3g}")


def save_map(out_dir: Path, mesh: o3d.geometry.TriangleMesh, pcd: o3d.geometry.PointCloud,
             voxel: float | None = None) -> dict[str, Path]:
    """Write ``map.ply`` (mesh) and ``map_points.ply`` (point cloud, downsampled again if ``voxel``).

    Returns:
        ``{"mesh": path, "points": path}``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if voxel is not None:
        pcd = pcd.voxel_down_sample(float(voxel))
    paths = {"mesh": out_dir / "map.ply", "points": out_dir / "map_points.ply"}
    if not o3d.io.write_triangle_mesh(str(paths["mesh"]), mesh):
        raise OSError(f"could not write the mesh to {paths['mesh']}")
    if not o3d.io.write_point_cloud(str(paths["points"]), pcd):
        raise OSError(f"could not write the point cloud to {paths['points']}")
    return paths

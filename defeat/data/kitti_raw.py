"""Reader for KITTI raw drives (synced + rectified), the Eigen / Eigen-Zhou split lists.

Layout (as the raw-data zips extract)::

    root/DATE/calib_cam_to_cam.txt   K_xx, D_xx, R_xx, T_xx, S_rect_xx, R_rect_xx, P_rect_xx
    root/DATE/calib_velo_to_cam.txt  R, T: velodyne -> unrectified camera 0
    root/DATE/calib_imu_to_velo.txt  R, T: OXTS IMU -> velodyne
    root/DATE/DATE_drive_XXXX_sync/image_02/data/0000000000.png + image_02/timestamps.txt
    root/DATE/DATE_drive_XXXX_sync/velodyne_points/data/0000000000.bin  float32 (x, y, z, reflectance)
    root/DATE/DATE_drive_XXXX_sync/oxts/data/0000000000.txt             30 numbers (oxts/dataformat.txt)

Frames: rectified camera ``c`` (2 = left colour, 3 = right colour). Its frame is rectified camera 0
translated by ``t_c = K^-1 P_rect_0c[:, 3]``, so ``T_camc_velo = [I|t_c] R_rect_00 T_cam0_velo``.
Depth follows the monodepth2 / Eigen protocol; poses follow the KITTI devkit's OXTS conversion.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from .errors import DatasetError
from .kitti_odometry import camera_offset, image_hw, list_images, projection, read_calib_file
from .sequence import Sequence
from .transforms import euler_zyx

GET_DATA = ("download DATE_calib.zip and DATE_drive_XXXX_sync.zip from the KITTI raw data page "
            "(cvlibs.net/datasets/kitti/raw_data.php; list in splits/kitti_archives_to_download.txt) "
            "and extract them into <data root>/kitti_raw")
EARTH_RADIUS_M = 6378137.0


def rigid(calib: dict[str, np.ndarray], path: Path) -> np.ndarray:
    """(4, 4) transform from the ``R:`` (9 numbers) and ``T:`` (3 numbers) rows of ``calib``."""
    R, T = calib.get("R"), calib.get("T")
    if R is None or T is None or R.size != 9 or T.size != 3:
        got = {k: (None if v is None else v.size) for k, v in (("R", R), ("T", T))}
        raise DatasetError(path, f"expected 'R:' with 9 and 'T:' with 3 numbers, got {got}",
                           "the file looks truncated; " + GET_DATA)
    out = np.eye(4)
    out[:3, :3] = R.reshape(3, 3)
    out[:3, 3] = T
    return out


def _matrix(calib: dict[str, np.ndarray], key: str, shape: tuple[int, int], path: Path) -> np.ndarray:
    vals = calib.get(key)
    if vals is None or vals.size != shape[0] * shape[1]:
        have = "no row" if vals is None else f"{vals.size} numbers"
        raise DatasetError(path, f"'{key}:' expected {shape[0] * shape[1]} numbers, {have}",
                           "the file looks truncated; " + GET_DATA)
    return vals.reshape(shape)


@dataclass
class RawCalibration:
    """Calibration of one KITTI raw day for rectified camera ``camera``.

    Attributes:
        P_rect: (3, 4) rectified projection of the camera (from rectified camera-0 coordinates).
        R_rect_00: (4, 4) rectifying rotation of camera 0.
        T_cam0_velo: (4, 4) velodyne -> unrectified camera 0.
        T_velo_imu: (4, 4) IMU -> velodyne, or None when calib_imu_to_velo.txt is absent.
        size: (H, W) of the rectified images (S_rect).
    """

    camera: int
    P_rect: np.ndarray
    R_rect_00: np.ndarray
    T_cam0_velo: np.ndarray
    T_velo_imu: Optional[np.ndarray]
    size: tuple[int, int]

    @property
    def K(self) -> np.ndarray:
        return self.P_rect[:, :3].copy()

    @property
    def T_cam_velo(self) -> np.ndarray:
        """(4, 4) velodyne -> this rectified camera (OpenCV frame)."""
        shift = np.eye(4)
        shift[:3, 3] = camera_offset(self.P_rect)
        return shift @ self.R_rect_00 @ self.T_cam0_velo

    @property
    def P_velo_to_image(self) -> np.ndarray:
        """(3, 4) the protocol's ``P_rect_0c @ R_rect_00 @ T_cam0_velo``: velodyne points to pixels."""
        return self.P_rect @ self.R_rect_00 @ self.T_cam0_velo


def read_raw_calibration(date_dir: str | Path, camera: int = 2) -> RawCalibration:
    """Read ``calib_cam_to_cam.txt``, ``calib_velo_to_cam.txt`` (+ ``calib_imu_to_velo.txt``) of a day."""
    date_dir = Path(date_dir)
    c2c_path = date_dir / "calib_cam_to_cam.txt"
    c2c = read_calib_file(c2c_path)
    P = projection(c2c, f"P_rect_{camera:02d}", c2c_path)
    R_rect = np.eye(4)
    R_rect[:3, :3] = _matrix(c2c, "R_rect_00", (3, 3), c2c_path)
    w, h = _matrix(c2c, f"S_rect_{camera:02d}", (1, 2), c2c_path)[0]
    v2c_path = date_dir / "calib_velo_to_cam.txt"
    T_cam0_velo = rigid(read_calib_file(v2c_path), v2c_path)
    i2v_path = date_dir / "calib_imu_to_velo.txt"
    T_velo_imu = rigid(read_calib_file(i2v_path), i2v_path) if i2v_path.is_file() else None
    return RawCalibration(camera, P, R_rect, T_cam0_velo, T_velo_imu, (int(round(h)), int(round(w))))


def read_timestamps(path: Path) -> np.ndarray:
    """KITTI raw ``timestamps.txt`` (``YYYY-MM-DD hh:mm:ss.nnnnnnnnn``) -> (N,) float64 POSIX seconds."""
    if not path.is_file():
        raise DatasetError(path, "timestamps.txt not found", GET_DATA)
    lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    try:
        ns = np.array(lines, dtype="datetime64[ns]").astype(np.int64)
    except ValueError as e:
        raise DatasetError(path, f"bad timestamp line: {e}", "expected 'YYYY-MM-DD hh:mm:ss.nnnnnnnnn'") from e
    return (ns // 1000).astype(np.float64) * 1e-6 + (ns % 1000).astype(np.float64) * 1e-9


def read_velodyne(path: Path) -> np.ndarray:
    """A velodyne scan ``.bin`` -> (N, 4) float32 (x, y, z, reflectance), x forward, metres."""
    if not path.is_file():
        raise DatasetError(path, "velodyne scan not found", GET_DATA)
    raw = np.fromfile(path, dtype="<f4")
    if raw.size % 4:
        raise DatasetError(path, f"{raw.size * 4} bytes is not a whole number of 16-byte points",
                           "the scan is truncated; re-extract the drive")
    return raw.reshape(-1, 4)


def velodyne_depth(points: np.ndarray, P_velo_to_image: np.ndarray, hw: tuple[int, int],
                   pixel_offset: int = 1) -> np.ndarray:
    """Sparse depth image from a scan, the monodepth2 / Eigen ground-truth protocol.

    Points behind the scanner (velodyne x < 0) are dropped, the rest projected with
    ``P_velo_to_image`` (3, 4); pixel coordinates are rounded then shifted by ``-pixel_offset``
    (the protocol's MATLAB-inherited ``round(u) - 1``; pass 0 for plain rounding); out-of-image
    points are dropped and the nearest depth wins where several land on one pixel.

    Args:
        points: (N, 3+) velodyne points.
    Returns:
        (H, W) float32 camera depth (z) in metres, 0 where there is no point.
    """
    pts = points[points[:, 0] >= 0, :3].astype(np.float64)
    uvz = np.hstack([pts, np.ones((len(pts), 1))]) @ P_velo_to_image.T
    z = uvz[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(uvz[:, 0] / z) - pixel_offset
        v = np.round(uvz[:, 1] / z) - pixel_offset
    h, w = hw
    keep = (u >= 0) & (v >= 0) & (u < w) & (v < h) & (z > 0)
    depth = np.full(h * w, np.inf)
    np.minimum.at(depth, v[keep].astype(np.int64) * w + u[keep].astype(np.int64), z[keep])
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(h, w).astype(np.float32)


def read_oxts(paths: list[Path]) -> np.ndarray:
    """OXTS records (one ``.txt`` of 30 numbers per frame) -> (N, 30) float64."""
    rows = []
    for p in paths:
        if not p.is_file():
            raise DatasetError(p, "OXTS record not found", GET_DATA)
        vals = p.read_text().split()
        if len(vals) != 30:
            raise DatasetError(p, f"OXTS record has {len(vals)} numbers, expected 30 (oxts/dataformat.txt)")
        rows.append([float(v) for v in vals])
    return np.asarray(rows, dtype=np.float64).reshape(-1, 30)


def oxts_to_poses(oxts: np.ndarray) -> np.ndarray:
    """KITTI devkit ``convertOxtsToPose``: IMU poses relative to the first record.

    Position: Mercator projection (x east, y north) with scale ``cos(lat_0)``, altitude up;
    rotation ``Rz(yaw) Ry(pitch) Rx(roll)``.

    Args:
        oxts: (N, 30) records (lat, lon, alt, roll, pitch, yaw, ...).
    Returns:
        (N, 4, 4) float64 ``T_imu0_imu``.
    """
    lat, lon, alt, roll, pitch, yaw = (oxts[:, i] for i in range(6))
    scale = np.cos(np.deg2rad(lat[0]))
    t = np.stack([scale * EARTH_RADIUS_M * np.deg2rad(lon),
                  scale * EARTH_RADIUS_M * np.log(np.tan(np.deg2rad(90.0 + lat) / 2.0)), alt], axis=1)
    R = euler_zyx(roll, pitch, yaw)
    # inv(T_0) @ T_i, formed from differences: positions are ~1e6 m, so subtract before rotating.
    T = np.tile(np.eye(4), (len(oxts), 1, 1))
    T[:, :3, :3] = R[0].T @ R
    T[:, :3, 3] = (t - t[0]) @ R[0]
    return T


def drive_folder(root: Path, date: str, drive: str | int) -> Path:
    """``root/DATE/DATE_drive_XXXX_sync`` from ``drive`` = ``1``, ``0001`` or a full folder name."""
    m = re.search(r"(\d{4})(?:_sync)?$", str(drive))
    if m is None:
        raise ValueError(f"drive must be a 4-digit number or DATE_drive_XXXX_sync, got {drive!r}")
    return Path(root) / date / f"{date}_drive_{m[1]}_sync"


def read_kitti_raw(root: str | Path, date: str, drive: str | int, camera: int = 2,
                   name: Optional[str] = None, pixel_offset: int = 1) -> Sequence:
    """Open a synced KITTI raw drive as seen by rectified camera ``camera`` (2 or 3).

    Ground truth: depth when ``velodyne_points/data`` exists (projected per frame on demand),
    poses ``T_world_cam`` (world = this camera at frame 0) from OXTS when ``oxts/data`` exists.
    """
    if camera not in (2, 3):
        raise ValueError(f"camera must be 2 (left colour) or 3 (right colour), got {camera}")
    drive_dir = drive_folder(Path(root), date, drive)
    img_dir = drive_dir / f"image_{camera:02d}" / "data"
    if not img_dir.is_dir():
        raise DatasetError(img_dir, f"image folder of camera {camera} not found", GET_DATA)
    paths = list_images(img_dir)
    if not paths:
        raise DatasetError(img_dir, "no images in the camera folder", GET_DATA)
    ids = np.array([int(p.stem) for p in paths])
    calib = read_raw_calibration(drive_dir.parent, camera)
    ts_path = drive_dir / f"image_{camera:02d}" / "timestamps.txt"
    times = read_timestamps(ts_path)
    if times.shape[0] <= ids.max():
        raise DatasetError(ts_path, f"{times.shape[0]} timestamps but {img_dir} has frame {ids.max()} "
                           f"({ids.size} images)", "timestamps and image files must correspond; " + GET_DATA)

    depth_loader = None
    velo_dir = drive_dir / "velodyne_points" / "data"
    size = image_hw(paths[0])
    if velo_dir.is_dir():
        P_vi = calib.P_velo_to_image

        def depth_loader(i: int) -> np.ndarray:
            return velodyne_depth(read_velodyne(velo_dir / f"{ids[i]:010d}.bin"), P_vi, size, pixel_offset)

    poses = None
    oxts_dir = drive_dir / "oxts" / "data"
    if oxts_dir.is_dir():
        if calib.T_velo_imu is None:
            raise DatasetError(drive_dir.parent / "calib_imu_to_velo.txt", "needed to turn OXTS into camera poses",
                               GET_DATA)
        T_imu0_imu = oxts_to_poses(read_oxts([oxts_dir / f"{i:010d}.txt" for i in ids]))
        T_cam_imu = calib.T_cam_velo @ calib.T_velo_imu
        poses = T_cam_imu @ T_imu0_imu @ np.linalg.inv(T_cam_imu)  # first camera = world
        poses = np.linalg.inv(poses[0]) @ poses  # exactly identity at frame 0 (here ids[0] may be > 0)

    meta = {"dataset": "kitti_raw", "date": date, "drive": drive_dir.name, "camera": camera,
            "frame_ids": ids.tolist(), "S_rect": list(calib.size), "T_cam_velo": calib.T_cam_velo.tolist()}
    return Sequence(name=name or f"kitti_raw_{drive_dir.name.removesuffix('_sync')}", root=drive_dir,
                    image_paths=paths, K=calib.K, size=size, timestamps=times[ids], poses=poses,
                    depth_loader=depth_loader, condition="day", meta=meta)


@dataclass(frozen=True)
class SplitEntry:
    """One line of a split file: ``DATE/DRIVE FRAME SIDE`` (or ``SEQ FRAME SIDE`` for the odom split)."""

    folder: str
    frame: int
    side: str

    @property
    def camera(self) -> int:
        return 2 if self.side == "l" else 3

    @property
    def date(self) -> str:
        return self.folder.split("/")[0]

    @property
    def drive(self) -> str:
        """The drive folder's name (``DATE_drive_XXXX_sync``)."""
        return self.folder.rsplit("/", 1)[-1]


def read_split(path: str | Path) -> list[SplitEntry]:
    """Parse a monodepth2 split list (``eigen_zhou/train_files.txt`` ...)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "split file not found", "the split lists ship with monodepth2 (splits/)")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 3 or parts[2] not in ("l", "r") or not parts[1].isdigit():
            raise DatasetError(path, f"line {n} is {line!r}", "expected 'DATE/DRIVE FRAME SIDE' with SIDE l or r")
        out.append(SplitEntry(parts[0], int(parts[1]), parts[2]))
    return out

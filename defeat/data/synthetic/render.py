"""Ray-cast rendering of the town: exact depth, and day or night shading in numpy.

Primary rays go through pixel centres (integer (u, v)) with direction
``R_town_cam @ K^-1 [u, v, 1]``, whose camera z component is 1, so Open3D's
``t_hit`` *is* the depth along the optical axis. Day: sun with ray-cast shadows
plus sky light. Night: faint moonlight, two headlights fixed to the car (a spot
beam with inverse-square falloff, so a surface brightens as the car approaches),
shadowed street lamps, lit windows, glare and strong sensor noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from .textures import Hits, shade_materials
from .town import Town

_EPS = 0.02  # shadow-ray start offset along the normal, metres


@dataclass(frozen=True)
class Lighting:
    """Knobs of one condition (see ``lighting_for``)."""

    night: bool
    exposure: float
    headlight: float = 0.0      # radiant intensity of each headlight
    lamp: float = 0.0           # radiant intensity of each street lamp
    glare: bool = False
    read_noise: float = 0.003   # std of additive noise on the [0, 1] image
    shot_noise: float = 0.006   # std scale of signal-dependent noise


def lighting_for(condition: str, glare: bool, noise: float) -> Lighting:
    if condition == "day":
        return Lighting(night=False, exposure=1.6, read_noise=0.003 * noise, shot_noise=0.006 * noise)
    return Lighting(night=True, exposure=1.8, headlight=300.0, lamp=14.0, glare=glare,
                    read_noise=0.02 * noise, shot_noise=0.045 * noise)


def _mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` for tall (N, 3) ``a`` without BLAS.

    Multi-threaded BLAS on these skinny products spins its threads against Open3D's
    ray-casting pool; on 2 cores that made every frame several times slower.
    """
    return np.einsum("ij,j...->i...", a, b)


def make_scene(town: Town) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(town.verts.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(town.tris.astype(np.int32))
    scene.add_triangles(mesh)
    return scene


def _occluded(scene, p: np.ndarray, d: np.ndarray, tfar: float | np.ndarray) -> np.ndarray:
    """(N,) bool: is anything hit along ``p + t d`` for t in (0, tfar)?"""
    if len(p) == 0:
        return np.zeros(0, bool)
    rays = o3d.core.Tensor(np.concatenate([p, d], 1).astype(np.float32))
    if np.isscalar(tfar):
        return scene.test_occlusions(rays, tnear=0.0, tfar=float(tfar)).numpy().astype(bool)
    hit = scene.cast_rays(rays)["t_hit"].numpy()
    return hit < tfar


def _sky(dirs: np.ndarray, town: Town, night: bool) -> np.ndarray:
    """Linear radiance (N, 3) of the sky along unit ``dirs`` (N, 3)."""
    el = np.clip(dirs[:, 2], -0.2, 1.0)[:, None]
    if night:
        glow = np.exp(-np.maximum(el, 0) / 0.08)  # city light scattered near the horizon
        return np.array([0.0008, 0.001, 0.0025]) + glow * np.array([0.008, 0.005, 0.003])
    horizon, zenith = np.array([0.75, 0.82, 0.9]), np.array([0.22, 0.4, 0.75])
    w = np.sqrt(np.clip(el, 0, 1))
    sky = horizon * (1 - w) + zenith * w
    cs = np.clip(_mul(dirs, town.sun_dir), 0, 1)[:, None]
    return sky + np.array([1.0, 0.9, 0.7]) * (0.25 * cs ** 8 + 4.0 * (cs > 0.9995))


def _day_light(scene, town: Town, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    sun = town.sun_dir
    lam = np.clip(_mul(n, sun), 0, None)
    lit = lam > 0
    vis = np.zeros(len(p))
    vis[lit] = ~_occluded(scene, p[lit] + _EPS * n[lit], np.tile(sun, (lit.sum(), 1)), 1e4)
    sky = (0.55 + 0.45 * n[:, 2])[:, None] * np.array([0.34, 0.38, 0.46])
    bounce = (0.5 - 0.5 * n[:, 2])[:, None] * np.array([0.08, 0.075, 0.07])
    return np.array([1.35, 1.25, 1.1]) * (lam * vis)[:, None] + sky + bounce


def _headlights(scene, T_town_cam: np.ndarray, p: np.ndarray, n: np.ndarray, power: float) -> np.ndarray:
    """Irradiance (N, 3) from two low-beam headlights fixed to the car.

    The beam is shaped in tangent space of the camera axes: wide horizontally, a soft
    falloff below the horizon and a sharp cut-off above it, as low beams have.
    """
    R, c = T_town_cam[:3, :3], T_town_cam[:3, 3]
    pc = _mul(p - c, R)  # points and normals in camera axes
    nc = _mul(n, R)
    total = np.zeros(len(p))
    for side in (-0.72, 0.72):
        # Lamp 1 m below and 1.2 m ahead of the camera.
        vx, vy, vz = pc[:, 0] - side, pc[:, 1] - 1.0, pc[:, 2] - 1.2
        r2 = vx * vx + vy * vy + vz * vz
        front = vz > 0.05
        inv_z = 1.0 / np.where(front, vz, 1.0)
        tx, ty = vx * inv_z, vy * inv_z - 0.03
        beam = np.exp(-(tx / 0.4) ** 2) * np.exp(-(ty / np.where(ty > 0, 0.22, 0.025)) ** 2) * front
        lam = np.clip(-(nc[:, 0] * vx + nc[:, 1] * vy + nc[:, 2] * vz) / np.sqrt(r2), 0, None)
        total += power * beam * lam / np.maximum(r2, 1.0)
    # One shadow ray set from between the lamps (parked cars shadow the facades behind them).
    mid = c + R @ np.array([0.0, 1.0, 1.2])
    idx = np.flatnonzero(total > 2e-3)
    sh = _occluded(scene, p[idx] + _EPS * n[idx], mid - p[idx], 0.98)
    total[idx[sh]] = 0.0
    return total[:, None] * np.array([1.0, 0.97, 0.9])


def _lamp_light(scene, town: Town, cam: np.ndarray, p: np.ndarray, n: np.ndarray,
                power: float, max_lamps: int = 6, reach: float = 35.0) -> np.ndarray:
    """Irradiance (N, 3) from the street lamps nearest the camera, with shadows."""
    out = np.zeros((len(p), 3))
    if len(town.lamps) == 0:
        return out
    d = np.linalg.norm(town.lamps - cam, axis=1)
    order = np.argsort(d, kind="stable")[:max_lamps]
    px, py, pz = p[:, 0], p[:, 1], p[:, 2]
    for k in order:
        pos = town.lamps[k]
        vx, vy, vz = pos[0] - px, pos[1] - py, pos[2] - pz
        r2 = vx * vx + vy * vy + vz * vz
        idx = np.flatnonzero(r2 < reach * reach)  # beyond this a lamp adds < 1 % of its near light
        r = np.sqrt(r2[idx])
        down = np.clip(vz[idx] / r, 0, 1)  # lamps shine downwards
        cos_i = (n[idx, 0] * vx[idx] + n[idx, 1] * vy[idx] + n[idx, 2] * vz[idx]) / r
        e = power * (0.1 + 0.9 * down ** 3) * np.clip(cos_i, 0, None) / np.maximum(r2[idx], 1.0)
        keep = e > 2e-3
        idx, e = idx[keep], e[keep]
        v = np.stack([vx[idx], vy[idx], vz[idx]], -1)
        sh = _occluded(scene, p[idx] + _EPS * n[idx], v, 0.97)
        e[sh] = 0.0
        tint = np.array([1.0, 0.72, 0.4]) if k % 3 else np.array([0.9, 0.92, 1.0])
        out[idx] += e[:, None] * tint
    return out


def _glare(img: np.ndarray) -> np.ndarray:
    """Bloom and a horizontal streak around over-exposed light sources (H, W, 3) linear.

    Blurred at quarter resolution: the halo is smooth, so nothing is lost and it is much cheaper.
    """
    bright = np.clip(img - 1.0, 0, 4.0).astype(np.float32)
    h, w = img.shape[:2]
    small = cv2.resize(bright, (max(w // 4, 1), max(h // 4, 1)), interpolation=cv2.INTER_AREA)
    s = max(w / 640.0, 0.3)
    halo = cv2.GaussianBlur(small, (0, 0), s) * 0.6 + cv2.GaussianBlur(small, (0, 0), 4 * s) * 0.35
    halo += cv2.GaussianBlur(small, (0, 0), sigmaX=10 * s, sigmaY=0.3 * s) * 0.25
    return img + cv2.resize(halo, (w, h), interpolation=cv2.INTER_LINEAR)


def render_frame(scene, town: Town, T_town_cam: np.ndarray, K: np.ndarray, size: tuple[int, int],
                 light: Lighting) -> tuple[np.ndarray, np.ndarray]:
    """Render linear radiance (H, W, 3) float64 and depth (H, W) float32 (0 = sky)."""
    H, W = size
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    R, c = T_town_cam[:3, :3], T_town_cam[:3, 3]
    d = _mul(d_cam, R.T)
    rays = np.concatenate([np.broadcast_to(c, d.shape), d], 1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = ans["t_hit"].numpy()
    prim = ans["primitive_ids"].numpy()
    hit = np.isfinite(t_hit) & (t_hit < 255.0)
    depth = np.where(hit, t_hit, 0.0).astype(np.float32).reshape(H, W)

    norm_d = np.linalg.norm(d, axis=1)
    dirs = d / norm_d[:, None]
    radiance = np.zeros((H * W, 3))
    radiance[~hit] = _sky(dirs[~hit], town, light.night)
    idx = np.flatnonzero(hit)
    tri = prim[idx].astype(np.int64)
    p = c + d[idx] * t_hit[idx, None].astype(np.float64)
    n = town.normals[tri]
    cosv = np.einsum("ij,ij->i", n, dirs[idx])
    n = n * -np.sign(cosv + 1e-12)[:, None]  # face the camera whatever the winding
    rel = p - town.origin[tri]
    s = np.einsum("ij,ij->i", rel, town.s_axis[tri])
    t = np.einsum("ij,ij->i", rel, town.t_axis[tri])
    fp = t_hit[idx] * norm_d[idx] / K[0, 0] / np.maximum(np.abs(cosv), 0.1)
    hits = Hits(p=p, s=s, t=t, obj=town.obj[tri], width=town.width[tri], fp=fp)
    albedo, emit = shade_materials(town, town.mat[tri], hits, light.night)
    if light.night:
        irr = np.array([0.0025, 0.003, 0.0045]) * (0.6 + 0.4 * n[:, 2])[:, None]
        irr = irr + _headlights(scene, T_town_cam, p, n, light.headlight)
        irr = irr + _lamp_light(scene, town, c, p, n, light.lamp)
    else:
        irr = _day_light(scene, town, p, n)
    radiance[idx] = albedo * irr + emit
    return radiance.reshape(H, W, 3), depth


def develop(radiance: np.ndarray, light: Lighting, rng: np.random.Generator) -> np.ndarray:
    """Camera response: glare, exposure, tone curve, gamma, noise, 8-bit quantisation.

    Args:
        radiance: (H, W, 3) linear radiance.
    Returns:
        (H, W, 3) uint8 RGB.
    """
    img = _glare(radiance) if light.glare else radiance
    y = (1.0 - np.exp(-light.exposure * img)) ** (1 / 2.2)
    sigma = np.sqrt(light.read_noise ** 2 + light.shot_noise ** 2 * y)
    y = y + sigma * rng.standard_normal(y.shape)
    return np.clip(np.round(y * 255.0), 0, 255).astype(np.uint8)

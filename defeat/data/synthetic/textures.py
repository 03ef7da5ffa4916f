"""Procedural materials: albedo and emission at ray hits, from texture coordinates in metres.

Every function receives the hits of one material as flat arrays (N = number of
hits) and returns display-referred albedo (N, 3) in [0, 1]; ``shade_materials``
converts to linear light. Patterns are pure functions of the surface point, so
they are identical in every frame and in both lighting conditions (only the
lit windows and lamps differ at night, through the emission).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import primitives as P
from .noise import band, fbm, hash01, lod_fade, pulses
from .town import BRICK, PANELS, ROAD_HALF_WIDTH, Town


@dataclass
class Hits:
    """Surface samples of one material. All arrays have leading dimension N."""

    p: np.ndarray     # (N, 3) town-frame point
    s: np.ndarray     # (N,) texture coordinate along the face, metres
    t: np.ndarray     # (N,) texture coordinate up the face, metres
    obj: np.ndarray   # (N,) object row
    width: np.ndarray  # (N,) face width
    fp: np.ndarray    # (N,) pixel footprint on the surface, metres

    def take(self, m: np.ndarray) -> "Hits":
        return Hits(self.p[m], self.s[m], self.t[m], self.obj[m], self.width[m], self.fp[m])


def _grey(v: np.ndarray) -> np.ndarray:
    return np.repeat(np.asarray(v)[:, None], 3, axis=1)


def _mix(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Blend colours (N, 3) or (3,) with weights (N,)."""
    return a * (1 - w[:, None]) + b * w[:, None]


def _asphalt(town: Town, h: Hits) -> np.ndarray:
    key = town.seed * 31 + 1
    x, y, fp = h.p[:, 0], h.p[:, 1], h.fp
    base = 0.30 + 0.10 * fbm(x, y, key, 3.0, 3, fp) + 0.14 * fbm(x, y, key + 5, 0.25, 3, fp)
    col = _grey(base) * np.array([1.0, 1.0, 1.03])
    hw = ROAD_HALF_WIDTH
    sx, sy = town.street_x, town.street_y
    ix = np.argmin(np.abs(x[:, None] - sx[None]), axis=1)
    iy = np.argmin(np.abs(y[:, None] - sy[None]), axis=1)
    dx, dy = x - sx[ix], y - sy[iy]
    in_v = (np.abs(dx) < hw) & (y > sy[0] - hw) & (y < sy[-1] + hw)
    in_h = (np.abs(dy) < hw) & (x > sx[0] - hw) & (x < sx[-1] + hw)
    paint = np.zeros_like(x)
    for lat, along, cross, own, other in ((dx, y, dy, in_v, in_h), (dy, x, dx, in_h, in_v)):
        road = own & ~other
        gap = np.abs(cross) - hw  # distance beyond the junction's edge
        centre = band(lat, -0.07, 0.07, fp) * pulses(along, 9.0, 0.0, 3.0, fp) * (gap > 4.5)
        edge = band(np.abs(lat), 3.55, 3.7, fp) * (gap > 4.5)
        zebra = band(np.abs(lat), 0.0, 3.4, fp) * pulses(lat, 1.0, 0.0, 0.5, fp) * band(gap, 0.8, 3.8, fp)
        stop = band(np.abs(lat), 0.2, 3.4, fp) * band(gap, 4.0, 4.35, fp)
        paint = np.maximum(paint, road * np.clip(centre + edge + zebra + stop, 0, 1))
    wear = 0.8 + 0.4 * fbm(x, y, key + 9, 0.4, 2, fp)
    return _mix(col, np.array([0.85, 0.85, 0.8]) * wear[:, None], paint * 0.95)


def _sidewalk(town: Town, h: Hits) -> np.ndarray:
    key = town.seed * 31 + 2
    x, y, fp = h.p[:, 0], h.p[:, 1], h.fp
    tile = 0.5
    ti, tj = np.floor(x / tile).astype(np.int64), np.floor(y / tile).astype(np.int64)
    var = (hash01(key, ti, tj) - 0.5) * lod_fade(tile, fp)
    joint = 1 - (1 - pulses(x, tile, 0.0, 0.03, fp)) * (1 - pulses(y, tile, 0.0, 0.03, fp))
    v = (0.62 + 0.12 * var + 0.1 * fbm(x, y, key, 1.5, 3, fp)) * (1 - 0.45 * joint)
    return _grey(v) * np.array([1.0, 0.97, 0.92])


def _kerb(town: Town, h: Hits) -> np.ndarray:
    key = town.seed * 31 + 3
    joint = pulses(h.s, 1.0, 0.0, 0.02, h.fp)
    v = (0.7 + 0.12 * fbm(h.s, h.t * 4, key, 0.5, 2, h.fp)) * (1 - 0.4 * joint)
    return _grey(v)


def _windows(h: Hits, par: np.ndarray, inner: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Window coverage (N,) plus the window's column and row index (N,) on a facade."""
    floor_h, col, win_w, win_h, sill, ground_h, height = (par[:, k] for k in range(1, 8))
    grow = 0.0 if inner else 0.09
    ncol = np.maximum(np.floor((h.width - 1.0) / col), 0)
    margin = 0.5 * (h.width - ncol * col)
    s0 = margin + 0.5 * (col - win_w) - grow
    ws = pulses(h.s, col, s0, win_w + 2 * grow, h.fp) * band(h.s, margin, h.width - margin, h.fp)
    upper = pulses(h.t, floor_h, ground_h + sill - grow, win_h + 2 * grow, h.fp)
    upper = upper * band(h.t, ground_h, height - 0.9, h.fp)
    shop = par[:, 9] > 0.5
    g0, g1 = np.where(shop, 0.5, 1.2), ground_h - np.where(shop, 0.5, 0.9)
    ground = band(h.t, g0 - grow, g1 + grow, h.fp)
    gw = pulses(h.s, col, margin + 0.5 * col - 0.5 * np.minimum(col - 0.35, win_w * 1.5) - grow,
                np.minimum(col - 0.35, win_w * 1.5) + 2 * grow, h.fp)
    gw = gw * band(h.s, margin, h.width - margin, h.fp)
    cover = ws * upper + gw * ground
    ci = np.floor((h.s - margin) / col).astype(np.int64)
    ri = np.where(h.t < ground_h, -1, np.floor((h.t - ground_h) / floor_h)).astype(np.int64)
    return np.clip(cover, 0, 1), ci, ri


def _bricks(key: int, h: Hits, par: np.ndarray, base: np.ndarray) -> np.ndarray:
    row = np.floor(h.t / 0.077).astype(np.int64)
    sb = h.s + 0.125 * (row % 2)
    brick_id = np.floor(sb / 0.25).astype(np.int64)
    brick_var = 1 + 0.35 * (hash01(key + 1, row, brick_id, h.obj) - 0.5) * lod_fade(0.077, h.fp)
    mortar = 1 - (1 - pulses(h.t, 0.077, 0.0, 0.013, h.fp)) * (1 - pulses(sb, 0.25, 0.0, 0.013, h.fp))
    return _mix(base * brick_var[:, None], np.array([0.72, 0.7, 0.65]), mortar)


def _plaster(key: int, h: Hits, par: np.ndarray, base: np.ndarray) -> np.ndarray:
    return base * (1 + 0.12 * fbm(h.s, h.t, key + 2, 0.3, 3, h.fp))[:, None]


def _panels(key: int, h: Hits, par: np.ndarray, base: np.ndarray) -> np.ndarray:
    s, t, fp = h.s, h.t, h.fp
    seams = 1 - (1 - pulses(s, 1.5, 0.0, 0.03, fp)) * (1 - pulses(t, par[:, 1], 0.0, 0.03, fp))
    panel_id = hash01(key + 3, np.floor(s / 1.5).astype(np.int64), np.floor(t / par[:, 1]).astype(np.int64), h.obj)
    return base * ((1 + 0.15 * (panel_id - 0.5) * lod_fade(1.5, fp)) * (1 - 0.5 * seams))[:, None]


def _facade(town: Town, h: Hits, night: bool) -> tuple[np.ndarray, np.ndarray]:
    key = town.seed * 31 + 4
    par, base = town.obj_par[h.obj], town.obj_color[h.obj]
    s, t, fp = h.s, h.t, h.fp
    style = par[:, 0].astype(int)
    # Wall: bricks, plaster or concrete panels, all with large-scale weathering.
    stain = 1 + 0.25 * fbm(s + 37 * h.obj, t, key, 3.0, 4, fp)
    wall = np.empty((len(s), 3))
    brick, panels = style == BRICK, style == PANELS
    for sel, pattern in ((brick, _bricks), (panels, _panels), (~(brick | panels), _plaster)):
        if sel.any():  # each pattern only where it is the wall's style
            wall[sel] = pattern(key, h.take(sel), par[sel], base[sel])
    wall = wall * stain[:, None]
    # A darker plinth band at street level.
    wall = _mix(wall, wall * 0.55, band(t, 0.0, 0.45, fp))
    outer, ci, ri = _windows(h, par, inner=False)
    glass, _, _ = _windows(h, par, inner=True)
    frame_col = np.where(hash01(key + 5, h.obj)[:, None] < 0.5, np.array([0.85, 0.85, 0.82]), np.array([0.2, 0.2, 0.22]))
    win_id = hash01(key + 6, h.obj, ci, ri)
    # Day glass: dark, reflecting a little sky, brighter towards the top of each pane.
    glass_col = np.array([0.16, 0.2, 0.26]) * (0.6 + 0.8 * win_id)[:, None]
    col = _mix(wall, frame_col, np.clip(outer - glass, 0, 1))
    col = _mix(col, glass_col, glass)
    emit = np.zeros_like(col)
    if night:
        lit = (hash01(key + 7, h.obj, ci, ri) < np.where(ri < 0, 0.6, par[:, 8])).astype(float)
        warm = np.where(hash01(key + 8, h.obj, ci, ri)[:, None] < 0.75, np.array([1.0, 0.78, 0.45]), np.array([0.75, 0.85, 1.0]))
        curtain = 0.65 + 0.35 * fbm(s * 3, t, key + 9, 0.4, 2, fp)
        strength = (0.2 + 0.7 * hash01(key + 10, h.obj, ci, ri) ** 2) * curtain
        emit = warm * (glass * lit * strength)[:, None]
    return col, emit


def _roof(town: Town, h: Hits) -> np.ndarray:
    v = 0.3 + 0.12 * fbm(h.p[:, 0], h.p[:, 1], town.seed * 31 + 11, 2.0, 3, h.fp)
    return _grey(v)


def _car_body(town: Town, h: Hits) -> np.ndarray:
    base = town.obj_color[h.obj]
    trim = band(h.t, 0.55, 0.6, h.fp)  # a bumper line along the sides
    return _mix(base * (1 + 0.06 * fbm(h.s, h.t, town.seed * 31 + 12, 0.5, 2, h.fp))[:, None],
                np.array([0.1, 0.1, 0.1]), trim * 0.8)


def _car_glass(town: Town, h: Hits) -> np.ndarray:
    """Side and end windows framed by body-coloured pillars and sills."""
    base = town.obj_color[h.obj]
    glass = np.array([0.2, 0.24, 0.28]) * (1 + 0.3 * fbm(h.s, h.t, town.seed * 31 + 15, 0.8, 2, h.fp))[:, None]
    pillar = band(h.s, 0.0, 0.1, h.fp) + band(h.s, h.width - 0.1, h.width, h.fp) \
        + band(h.s, 0.5 * h.width - 0.05, 0.5 * h.width + 0.05, h.fp) * (h.width > 1.9)
    sill = band(h.t, 0.0, 1.06, h.fp)
    return _mix(glass, base, np.clip(pillar + sill, 0, 1))


def _leaves(town: Town, h: Hits) -> np.ndarray:
    key = town.seed * 31 + 13
    base = town.obj_color[h.obj]
    f = 1 + 0.6 * fbm(h.s, h.t, key, 0.6, 4, h.fp) + 0.5 * fbm(h.p[:, 0] + h.p[:, 2], h.p[:, 1], key + 1, 0.15, 2, h.fp)
    return np.clip(base * f[:, None], 0, 1)


def _bark(town: Town, h: Hits) -> np.ndarray:
    v = 0.3 + 0.15 * fbm(h.s * 6, h.t, town.seed * 31 + 14, 0.5, 3, h.fp)
    return _grey(v) * np.array([1.0, 0.8, 0.6])


def _const(rgb) -> callable:
    return lambda town, h: np.tile(np.asarray(rgb, float), (len(h.s), 1))


_ALBEDO = {
    P.GROUND: _asphalt, P.SIDEWALK: _sidewalk, P.KERB: _kerb, P.ROOF: _roof, P.CAR_BODY: _car_body,
    P.CAR_GLASS: _car_glass, P.TYRE: _const([0.05, 0.05, 0.05]),
    P.POLE: _const([0.35, 0.37, 0.38]), P.LAMP: _const([0.6, 0.6, 0.55]), P.BARK: _bark, P.LEAVES: _leaves,
}


def shade_materials(town: Town, mat: np.ndarray, hits: Hits, night: bool) -> tuple[np.ndarray, np.ndarray]:
    """Linear albedo (N, 3) and emitted radiance (N, 3) of every hit."""
    albedo = np.zeros((len(mat), 3))
    emit = np.zeros((len(mat), 3))
    for m in np.unique(mat):
        sel = mat == m
        h = hits.take(sel)
        if m == P.FACADE:
            a, e = _facade(town, h, night)
            emit[sel] = e
        else:
            a = _ALBEDO[int(m)](town, h)
            if m == P.LAMP and night:
                emit[sel] = np.array([6.0, 4.6, 2.8])
        albedo[sel] = a
    return np.clip(albedo, 0.0, 1.0) ** 2.2, emit

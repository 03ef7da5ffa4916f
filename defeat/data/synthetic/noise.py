"""Deterministic procedural building blocks: integer hashing, value noise, filtered stripes.

Everything here is a pure function of its inputs (no global random state), so a
texture evaluated at the same surface point always gives the same value, whichever
frame or condition looks at it. Patterns take a ``footprint`` (metres of surface
covered by one pixel) and are box-filtered over it, so distant bricks blur into
their mean colour instead of aliasing into noise that would differ between
neighbouring frames.
"""
from __future__ import annotations

import numpy as np

_M1 = np.uint32(0x85EBCA6B)
_M2 = np.uint32(0xC2B2AE35)
_GOLD = np.uint32(0x9E3779B1)


def _fmix(h: np.ndarray) -> np.ndarray:
    """Murmur3 finaliser on a uint32 array (wrapping arithmetic)."""
    h = h ^ (h >> np.uint32(16))
    h = h * _M1
    h = h ^ (h >> np.uint32(13))
    h = h * _M2
    return h ^ (h >> np.uint32(16))


def _start(key: int) -> np.ndarray:
    return np.full((), (int(key) * 0x9E3779B1 + 0x165667B1) & 0xFFFFFFFF, dtype=np.uint32)


def _absorb(h: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Mix one integer array into the running hash ``h``."""
    a32 = (np.asarray(a, dtype=np.int64) & 0xFFFFFFFF).astype(np.uint32)
    return _fmix(h ^ (a32 * _GOLD + np.uint32(0x27D4EB2D)))


def _to01(h: np.ndarray) -> np.ndarray:
    return h.astype(np.float64) / 4294967296.0


def hash_u32(key: int, *ints: np.ndarray) -> np.ndarray:
    """Hash integer arrays (broadcast together) with an integer ``key`` to uint32."""
    h = _start(key)
    for a in ints:
        h = _absorb(h, a)
    return h


def hash01(key: int, *ints: np.ndarray) -> np.ndarray:
    """Hash integer arrays to float64 values uniform in [0, 1)."""
    return _to01(hash_u32(key, *ints))


def lod_fade(cell: float | np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """1 where a feature of size ``cell`` metres spans >= 4 pixels, 0 below 2 pixels."""
    return np.clip((cell / np.maximum(footprint, 1e-6) - 2.0) / 2.0, 0.0, 1.0)


def value_noise(x: np.ndarray, y: np.ndarray, key: int, cell: float) -> np.ndarray:
    """Bilinear value noise in [0, 1) with lattice spacing ``cell`` metres."""
    gx, gy = x / cell, y / cell
    ix, iy = np.floor(gx), np.floor(gy)
    fx, fy = gx - ix, gy - iy
    fx = fx * fx * (3 - 2 * fx)  # smoothstep weights hide the lattice
    fy = fy * fy * (3 - 2 * fy)
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    # The hash absorbs x first, so the corners share its two x stages (the same values as hash01).
    hx0, hx1 = _absorb(_start(key), ix), _absorb(_start(key), ix + 1)
    v00, v01 = _to01(_absorb(hx0, iy)), _to01(_absorb(hx0, iy + 1))
    v10, v11 = _to01(_absorb(hx1, iy)), _to01(_absorb(hx1, iy + 1))
    return (v00 * (1 - fx) + v10 * fx) * (1 - fy) + (v01 * (1 - fx) + v11 * fx) * fy


def fbm(x: np.ndarray, y: np.ndarray, key: int, cell: float, octaves: int,
        footprint: np.ndarray) -> np.ndarray:
    """Fractal value noise, zero mean, roughly in [-0.5, 0.5].

    Octaves finer than a couple of pixels fade to zero so the pattern is
    band-limited at the pixel footprint.
    """
    x, y, footprint = np.broadcast_arrays(x, y, footprint)
    out = np.zeros(x.shape)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        c = cell / (2.0 ** o)
        fade = lod_fade(c, footprint)
        # A faded octave adds exactly zero, so it is evaluated only where it is visible.
        live = fade > 0
        if live.all():
            out += amp * fade * (value_noise(x, y, key + 977 * o, c) - 0.5)
        elif live.any():
            out[live] += amp * fade[live] * (value_noise(x[live], y[live], key + 977 * o, c) - 0.5)
        total += amp
        amp *= 0.5
    return out / total


def _pulse_integral(x: np.ndarray, period: float | np.ndarray, phase: float | np.ndarray,
                    width: float | np.ndarray) -> np.ndarray:
    """Integral from a fixed origin of the pulse train that is 1 on [k*period + phase, + width]."""
    z = x - phase
    k = np.floor(z / period)
    return k * width + np.clip(z - k * period, 0.0, width)


def pulses(x: np.ndarray, period: float | np.ndarray, phase: float | np.ndarray,
           width: float | np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Box-filtered pulse train: fraction of ``[x - fp/2, x + fp/2]`` lying inside a pulse.

    The pulse train is 1 on intervals ``[k * period + phase, k * period + phase + width]``.
    Exact box filtering, so the result tends to ``width / period`` as the footprint grows.
    """
    w = np.maximum(footprint, 1e-4)
    hi = _pulse_integral(x + 0.5 * w, period, phase, width)
    lo = _pulse_integral(x - 0.5 * w, period, phase, width)
    return np.clip((hi - lo) / w, 0.0, 1.0)


def band(x: np.ndarray, lo: float | np.ndarray, hi: float | np.ndarray,
         footprint: np.ndarray) -> np.ndarray:
    """Box-filtered indicator of the single interval ``[lo, hi]``."""
    w = np.maximum(footprint, 1e-4)
    a = np.clip(x - 0.5 * w, lo, hi)
    b = np.clip(x + 0.5 * w, lo, hi)
    return (b - a) / w

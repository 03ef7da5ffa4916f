"""The renderer's procedural noise against direct evaluations written differently."""
from __future__ import annotations

import numpy as np

from defeat.data.synthetic import textures
from defeat.data.synthetic.noise import fbm, hash01, lod_fade, value_noise
from defeat.data.synthetic.textures import Hits
from defeat.data.synthetic.world import town_of
from defeat.data.synthetic.primitives import FACADE


def _points(n: int = 4000, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-50, 50, n), rng.uniform(-50, 50, n)
    fp = np.exp(rng.uniform(np.log(1e-3), np.log(2.0), n))  # near and far pixels: octaves fade on part of them
    return x, y, fp


def test_value_noise_is_the_bilinear_blend_of_hashed_corners() -> None:
    x, y, _ = _points()
    cell = 0.7
    ref = np.empty_like(x)
    for k in range(len(x)):  # one point at a time, each corner hashed on its own
        gx, gy = x[k] / cell, y[k] / cell
        i, j = int(np.floor(gx)), int(np.floor(gy))
        sx = (gx - i) ** 2 * (3 - 2 * (gx - i))
        sy = (gy - j) ** 2 * (3 - 2 * (gy - j))
        c = {(a, b): float(hash01(5, np.array([i + a]), np.array([j + b]))[0]) for a in (0, 1) for b in (0, 1)}
        ref[k] = (c[0, 0] * (1 - sx) + c[1, 0] * sx) * (1 - sy) + (c[0, 1] * (1 - sx) + c[1, 1] * sx) * sy
    np.testing.assert_allclose(value_noise(x, y, 5, cell), ref, rtol=0, atol=1e-12)


def test_fbm_equals_the_sum_over_every_octave_bit_for_bit() -> None:
    """Octaves that have faded to zero are skipped; the result is the full weighted sum exactly."""
    x, y, fp = _points()
    cell, octaves, key = 3.0, 4, 11
    terms = [0.5 ** o * lod_fade(cell / 2 ** o, fp) * (value_noise(x, y, key + 977 * o, cell / 2 ** o) - 0.5)
             for o in range(octaves)]
    faded = [float(np.mean(lod_fade(cell / 2 ** o, fp) == 0)) for o in range(octaves)]
    assert 0 < max(faded) < 1  # some octave is skipped on part of the points only
    ref = np.zeros_like(x)
    for t in terms:
        ref = ref + t
    assert np.array_equal(fbm(x, y, key, cell, octaves, fp), ref / sum(0.5 ** o for o in range(octaves)))


def test_facade_wall_styles_are_each_the_pattern_of_their_own_hits() -> None:
    """Shading a facade's hits together equals shading each object's hits alone (the wall pattern is chosen per
    hit by its object's style, and nothing mixes between hits)."""
    town = town_of(0)
    rows = np.flatnonzero(town.mat == FACADE)
    rng = np.random.default_rng(1)
    tri = rng.choice(rows, 3000)
    n = len(tri)
    hits = Hits(p=rng.uniform(-20, 20, (n, 3)), s=rng.uniform(0, town.width[tri]), t=rng.uniform(0, 12, n),
                obj=town.obj[tri], width=town.width[tri], fp=np.exp(rng.uniform(np.log(1e-3), np.log(0.5), n)))
    styles = town.obj_par[hits.obj, 0].astype(int)
    assert len(np.unique(styles)) >= 2
    col, emit = textures._facade(town, hits, night=True)
    for obj in np.unique(hits.obj)[:25]:
        m = hits.obj == obj
        c1, e1 = textures._facade(town, hits.take(m), night=True)
        assert np.array_equal(c1, col[m]) and np.array_equal(e1, emit[m])

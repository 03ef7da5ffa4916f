"""Night-style photometric change: determinism, range, darkening, and the blur against scipy."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter

from defeat.data.night_style import (NightStyle, colour_clusters, degraded, gaussian_blur, invert_where, material_light,
                                     night_style, polarity_field, shadow_field)


def _img(seed=0, B=3, H=24, W=40):
    return torch.rand(B, 3, H, W, generator=torch.Generator().manual_seed(seed))


def test_same_generator_same_output_and_valid_range():
    x = _img()
    a = night_style(x, torch.Generator().manual_seed(1))
    b = night_style(x, torch.Generator().manual_seed(1))
    c = night_style(x, torch.Generator().manual_seed(2))
    assert a.shape == x.shape and torch.equal(a, b) and not torch.equal(a, c)
    assert a.min() >= 0 and a.max() <= 1


def test_darkened_samples_are_darker_than_day_like_ones():
    x = torch.full((16, 3, 24, 40), 0.6)
    quiet = dict(glare_max=0, shot_noise=(0.0, 0.0), read_noise=(0.0, 0.0), gamma=(1.0, 1.0))
    night = night_style(x, torch.Generator().manual_seed(3), NightStyle(prob=1.0, **quiet))
    day = night_style(x, torch.Generator().manual_seed(3), NightStyle(prob=0.0, **quiet))
    assert night.mean() < 0.6 * 0.9 < day.mean()
    # Fall-off: the top row (far from the headlights) is darker than the bottom on average.
    assert night[:, :, 0].mean() < night[:, :, -1].mean()


def test_blur_matches_scipy_with_nearest_border():
    x = _img(4, B=2, H=20, W=30)
    sigma = torch.tensor([0.7, 1.0])
    y = gaussian_blur(x.double(), sigma.double(), radius=3)
    for b, s in enumerate(sigma.tolist()):
        for c in range(3):
            ref = gaussian_filter(x[b, c].double().numpy(), s, mode="nearest", truncate=3 / s)
            assert np.allclose(y[b, c].numpy(), ref, atol=1e-10)


def test_blur_with_zero_sigma_is_the_identity():
    x = _img(5)
    assert torch.allclose(gaussian_blur(x, torch.zeros(3)), x, atol=1e-6)


def test_depth_falloff_is_the_inverse_square_law_over_the_ambient_floor():
    """Against a float64 loop: a + (1 - a) min(1, (r / d)^2) with r = fraction * median depth, per frame."""
    from defeat.data.night_style import depth_falloff

    d = 0.5 + 30 * torch.rand(2, 1, 6, 7, generator=torch.Generator().manual_seed(0))
    out = depth_falloff(d, torch.Generator().manual_seed(4), (0.3, 1.5), (0.02, 0.3))
    g = torch.Generator().manual_seed(4)
    frac = 0.3 + 1.2 * torch.rand((2, 1, 1, 1), generator=g)
    amb = 0.02 + 0.28 * torch.rand((2, 1, 1, 1), generator=g)
    for b in range(2):
        vals = sorted(d[b].flatten().double().tolist())
        med = vals[(len(vals) - 1) // 2]  # torch's median: the lower of the two middle values
        r, a = med * float(frac[b]), float(amb[b])
        for i in range(6):
            for j in range(7):
                ref = a + (1 - a) * min(1.0, (r / float(d[b, 0, i, j])) ** 2)
                assert abs(float(out[b, 0, i, j]) - ref) < 1e-5


def test_depth_darkens_the_far_scene_and_leaves_the_default_draws_alone():
    x = torch.full((8, 3, 24, 40), 0.6)
    quiet = dict(glare_max=0, shot_noise=(0.0, 0.0), read_noise=(0.0, 0.0), gamma=(1.0, 1.0), prob=1.0)
    depth = torch.ones(8, 1, 24, 40)
    depth[:, :, :, 20:] = 40.0                     # right half far away
    lit = night_style(x, torch.Generator().manual_seed(5), NightStyle(**quiet), depth)
    assert lit[..., 20:].mean() < 0.5 * lit[..., :20].mean()
    # without depth, the output is what it was before the option existed (the same draws; sum pinned from
    # the code before it, so committed runs resume with the same known-warp views)
    a = night_style(_img(), torch.Generator().manual_seed(6))
    assert abs(a.double().sum().item() - 2134.8433818304798) < 1e-3


def test_degraded_scales_blur_and_noise_and_nothing_else():
    x = _img(4)
    base = NightStyle()
    assert degraded(base, 1.0) == base
    half = degraded(base, 0.5)
    assert half.blur_sigma == (0.0, 0.6) and half.read_noise == (0.0, 0.015)
    assert np.allclose(half.shot_noise, (0.0, 0.005)) and half.gain == base.gain and half.prob == base.prob
    # s = 0: the same lighting, glare and gamma draws, no blur and no noise: the view is a pure function of the
    # lighting, so two generators that differ only after the lighting draws agree
    sharp = night_style(x, torch.Generator().manual_seed(5), degraded(base, 0.0))
    quiet = NightStyle(blur_sigma=(0.0, 0.0), shot_noise=(0.0, 0.0), read_noise=(0.0, 0.0))
    assert torch.equal(sharp, night_style(x, torch.Generator().manual_seed(5), quiet))
    noisy = night_style(x, torch.Generator().manual_seed(5), base)
    lo = night_style(x, torch.Generator().manual_seed(5), degraded(base, 0.3))
    assert (lo - sharp).abs().mean() < (noisy - sharp).abs().mean()
    with pytest.raises(ValueError):
        degraded(base, -1.0)


def test_polarity_field_flips_about_the_asked_share_of_cells_smoothly():
    f = polarity_field(64, 48, 160, torch.Generator().manual_seed(0), 0.3, 16)
    assert f.shape == (64, 1, 48, 160) and f.min() >= -1 and f.max() <= 1
    centres = f[:, 0, 8::16, 8::16]                 # half a pixel off the centres of the 3 x 10 grid's cells
    assert (centres.abs() > 1 - 4 / 32).all()
    assert abs((centres < 0).float().mean().item() - 0.3) < 0.03
    # bilinear between cells: neighbouring pixels differ by at most the slope across one cell
    assert (f[..., 1:] - f[..., :-1]).abs().max() <= 2 / 16 + 1e-6
    assert torch.equal(polarity_field(2, 8, 8, torch.Generator().manual_seed(1), 0.0, 4), torch.ones(2, 1, 8, 8))
    with pytest.raises(ValueError):
        polarity_field(1, 8, 8, torch.Generator(), 1.5, 4)


def test_invert_where_is_identity_inversion_and_their_blend():
    x = _img(7, B=2, H=4, W=6).double()
    assert torch.equal(invert_where(x, torch.ones(2, 1, 4, 6, dtype=torch.float64)), x)
    assert torch.allclose(invert_where(x, -torch.ones(2, 1, 4, 6, dtype=torch.float64)), 1 - x)
    half = torch.full((2, 1, 4, 6), 0.5, dtype=torch.float64)
    assert torch.allclose(invert_where(x, half), 0.75 * x + 0.25 * (1 - x))


def test_polarity_swaps_bright_and_dark_in_darkened_samples_only():
    x = torch.zeros(8, 3, 32, 32)
    x[..., ::2] = 0.8                               # stripes: bright columns on a dark ground
    quiet = dict(glare_max=0, shot_noise=(0.0, 0.0), read_noise=(0.0, 0.0), gamma=(1.0, 1.0), blur_sigma=(0.0, 0.0),
                 falloff_floor=(1.0, 1.0), tint=0.0, gain=(0.5, 0.5))
    flipped = night_style(x, torch.Generator().manual_seed(2), NightStyle(prob=1.0, polarity=1.0, **quiet))
    assert (flipped[..., 1::2] > flipped[..., ::2]).all()   # the dark columns are now the bright ones
    day = night_style(x, torch.Generator().manual_seed(2), NightStyle(prob=0.0, polarity=1.0, **quiet))
    assert (day[..., ::2] > day[..., 1::2]).all()
    # off (the default) makes no draw: the output is the one pinned before the option existed
    a = night_style(_img(), torch.Generator().manual_seed(6))
    assert abs(a.double().sum().item() - 2134.8433818304798) < 1e-3


def _rectangle_reference(H, W, uc, vc, a, b, ang):
    """Pixel centres strictly inside the rotated rectangle, by its four edge inequalities in float64."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    du, dv = u - uc, v - vc
    x = du * np.cos(ang) + dv * np.sin(ang)
    y = -du * np.sin(ang) + dv * np.cos(ang)
    return (np.abs(x) < a) & (np.abs(y) < b)


def test_shadow_field_darkens_rotated_rectangles_with_sharp_edges():
    B, H, W, n = 48, 40, 64, 3
    g = torch.Generator().manual_seed(0)
    f = shadow_field(B, H, W, g, 1.0, n, (0.05, 0.3), (0.3, 0.3), edge_px=1e-3)
    assert f.shape == (B, 1, H, W) and f.min() > 0 and f.max() <= 1
    # replay the draws to know each sample's rectangles, then compare with the edge inequalities
    g = torch.Generator().manual_seed(0)
    torch.rand((B, 1, 1, 1), generator=g)
    on = torch.rand((B, n, 1, 1), generator=g) < 0.5
    uc, vc = W * torch.rand((B, n, 1, 1), generator=g), H * torch.rand((B, n, 1, 1), generator=g)
    a = W * (0.05 + 0.25 * torch.rand((B, n, 1, 1), generator=g))
    b = W * (0.05 + 0.25 * torch.rand((B, n, 1, 1), generator=g))
    ang = torch.pi * torch.rand((B, n, 1, 1), generator=g)
    for i in range(B):
        layers = sum(_rectangle_reference(H, W, *(float(t[i, j]) for t in (uc, vc, a, b, ang))).astype(int)
                     for j in range(n) if on[i, j])
        expected = 0.3 ** np.asarray(layers, dtype=np.float64)
        got = f[i, 0].double().numpy()
        near_edge = np.abs(got - expected) > 1e-3   # pixel centres within a hair of an edge
        assert near_edge.mean() < 0.01
    assert (f < 0.99).float().mean() > 0.1        # some light is cut in most samples


def test_shadows_only_in_darkened_samples_and_off_makes_no_draw():
    x = torch.full((16, 3, 24, 40), 0.6)
    quiet = dict(glare_max=0, shot_noise=(0.0, 0.0), read_noise=(0.0, 0.0), gamma=(1.0, 1.0), blur_sigma=(0.0, 0.0),
                 falloff_floor=(1.0, 1.0), tint=0.0, gain=(0.5, 0.5))
    night = night_style(x, torch.Generator().manual_seed(4), NightStyle(prob=1.0, shadows=1.0, **quiet))
    plain = night_style(x, torch.Generator().manual_seed(4), NightStyle(prob=1.0, **quiet))
    assert torch.allclose(plain, torch.full_like(plain, 0.3))
    assert night.max() <= 0.3 + 1e-6 and (night < 0.29).any()    # a uniform frame only gets darker patches
    day = night_style(x, torch.Generator().manual_seed(4), NightStyle(prob=0.0, shadows=1.0, **quiet))
    assert torch.allclose(day, day[:, :, :1, :1].expand_as(day))  # day-like samples: uniform, no shadows
    a = night_style(_img(), torch.Generator().manual_seed(6), NightStyle(shadows=0.0))
    assert abs(a.double().sum().item() - 2134.8433818304798) < 1e-3
    with pytest.raises(ValueError):
        shadow_field(1, 8, 8, torch.Generator(), 1.5, 3, (0.1, 0.2), (0.3, 0.5))


def _facades(B=6, H=48, W=96, seed=0):
    """Frames of flat-coloured blocks (random colours, one per 8 x 16 tile from a palette of 5) and the palette
    index of every pixel."""
    g = torch.Generator().manual_seed(seed)
    palette = torch.rand(B, 5, 3, generator=g)
    tiles = torch.randint(0, 5, (B, H // 8, W // 16), generator=g)
    index = tiles.repeat_interleave(8, dim=1).repeat_interleave(16, dim=2)         # (B, H, W)
    img = torch.gather(palette, 1, index.view(B, -1, 1).expand(B, H * W, 3)).view(B, H, W, 3).permute(0, 3, 1, 2)
    return img.contiguous(), index


def test_colour_clusters_recover_a_partition_of_flat_colours():
    img, index = _facades()
    label = colour_clusters(img, torch.Generator().manual_seed(1), k=5)
    assert label.shape == index.shape and label.dtype == torch.int64
    for b in range(img.shape[0]):
        # the same partition: each colour to one label and each label to one colour, checked pixel pair by pair
        pairs = {(int(i), int(l)) for i, l in zip(index[b].flatten(), label[b].flatten())}
        present = {i for i, _ in pairs}
        assert len(pairs) == len(present) == len({l for _, l in pairs})
    with pytest.raises(ValueError):
        colour_clusters(img, torch.Generator(), k=0)


def _windows(B=4, H=48, W=96):
    """A bright wall with dark 4 x 2 px windows on an 8 px grid: the windows an eighth of the frame."""
    img = torch.full((B, 3, H, W), 0.7)
    win = torch.zeros(H, W, dtype=torch.bool)
    for v in range(2, H, 8):
        for u in range(2, W, 8):
            win[v:v + 4, u:u + 2] = True
    img[:, :, win] = 0.1
    return img, win


def test_material_light_turns_dark_windows_into_light_sources_and_keeps_materials_whole():
    img, win = _windows()
    cfg = NightStyle(materials=1.0, material_count=2, emitter_prob=1.0, emitter_area=0.2, emitter_level=(0.9, 0.9))
    gain, emit, emitting = material_light(img, torch.Generator().manual_seed(0), cfg)
    assert gain.shape == emitting.shape == (4, 1, 48, 96) and emit.shape == img.shape
    assert torch.equal(emitting[:, 0].bool(), win.expand(4, -1, -1))            # the windows, and nothing else
    for b in range(4):                                                          # one gain per material
        assert gain[b, 0][win].unique().numel() == 1 and gain[b, 0][~win].unique().numel() == 1
    assert emit[emitting.expand_as(emit).bool()].min() >= 0.9 * 0.6 * 0.85 - 1e-6
    # larger than the area cap: no light source; with chance 0: nothing relit
    capped = material_light(img, torch.Generator().manual_seed(0), NightStyle(materials=1.0, material_count=2,
                                                                             emitter_prob=1.0, emitter_area=0.05))
    assert capped[2].sum() == 0
    off = material_light(img, torch.Generator().manual_seed(0), NightStyle(materials=0.0, material_count=2))
    assert torch.equal(off[0], torch.ones_like(off[0])) and off[2].sum() == 0
    with pytest.raises(ValueError):
        material_light(img, torch.Generator(), NightStyle(materials=1.5))


def test_materials_light_windows_above_their_wall_in_darkened_samples_only():
    img, win = _windows(B=8)
    quiet = dict(glare_max=0, shot_noise=(0.0, 0.0), read_noise=(0.0, 0.0), gamma=(1.0, 1.0), blur_sigma=(0.0, 0.0),
                 falloff_floor=(1.0, 1.0), tint=0.0, gain=(0.3, 0.3), material_count=2, emitter_prob=1.0,
                 emitter_area=0.2)
    night = night_style(img, torch.Generator().manual_seed(3), NightStyle(prob=1.0, materials=1.0, **quiet))
    grey = night.mean(dim=1)
    assert (grey[:, win].min(dim=1).values > grey[:, ~win].max(dim=1).values).all()   # lit from inside
    day = night_style(img, torch.Generator().manual_seed(3), NightStyle(prob=0.0, materials=1.0, **quiet))
    assert (day.mean(dim=1)[:, win].max(dim=1).values < day.mean(dim=1)[:, ~win].min(dim=1).values).all()
    a = night_style(_img(), torch.Generator().manual_seed(6), NightStyle(materials=0.0))
    assert abs(a.double().sum().item() - 2134.8433818304798) < 1e-3             # off: no draw

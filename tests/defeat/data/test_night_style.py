"""Night-style photometric change: determinism, range, darkening, and the blur against scipy."""
from __future__ import annotations

import numpy as np
import torch
from scipy.ndimage import gaussian_filter

from defeat.data.night_style import NightStyle, gaussian_blur, night_style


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

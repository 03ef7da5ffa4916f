"""Night-style photometric change of a frame: the appearance gap FeatNet must bridge, drawn at random.

Used to make the second view of a known-warp pair (:mod:`defeat.losses.known_warp`): the same
frame, geometrically warped by a known transform and rendered as if by night, so the descriptor
learns that a place keeps its code when exposure, gamma, colour cast, headlight fall-off, glare,
blur and sensor noise change. Everything is drawn from the caller's generator, so a step of a
training run is a pure function of (seed, step).

Order of operations follows the image formation: scene radiance is scaled by the lighting
(exposure, fall-off, colour cast), glare is added in the optics, the lens blurs, the sensor adds
shot noise (variance proportional to the signal) and read noise, and the camera applies its tone
curve (gamma) last.

Optionally (``polarity`` > 0) some regions of the scene also swap bright and dark before the lighting:
at night the light comes from the scene itself (lit windows, lamps, headlights on a wall), so where a
window is darker than its wall by day it is brighter by night. A global tone curve is monotonic and
never does this; a descriptor of grey-value patterns that has only seen monotonic changes does not
carry across it.

Optionally (``shadows`` > 0) hard-edged patches of the scene are also darkened before the lighting, as cast
shadows are: by day the sun draws edges across walls and road that are gone by night, and lamps draw others.
Such edges show no texture of the place, and a descriptor that keys on them does not carry from day to night.

Optionally (``materials`` > 0) each material of the scene is relit on its own: by night the light on a surface
depends on which lamps reach it and on what it is made of, so the brightness order of two materials that day
shows is not kept (a wall darker than the road, the road than the sky, may come out the other way), and some
small dark materials become light sources (windows lit from inside, a car's lamps). The materials are clusters
of the frame's own colours (a few k-means steps), so all windows of one facade change together; nothing but
the frame itself is read.

Given the frame's depth (in training, the network's own prediction: self-supervised), the headlight light
also falls with the inverse square of the distance, as it does at night: near surfaces stay lit, the far
street and the sky go dark, which an image-space lobe alone cannot do.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F

from ..geometry import pixel_grid


@dataclass(frozen=True)
class NightStyle:
    """Ranges of the random photometric change (uniform unless stated)."""

    prob: float = 0.75                       # chance a sample is darkened; otherwise only jitter + noise
    gain: tuple[float, float] = (0.2, 0.9)  # exposure factor, log-uniform
    gamma: tuple[float, float] = (0.8, 1.5)  # output = input ** gamma after the lighting
    tint: float = 0.2                        # per-channel colour cast in [1 - tint, 1 + tint]
    falloff_floor: tuple[float, float] = (0.3, 0.8)  # darkest share of light far from the headlights
    glare_max: int = 3                       # up to this many glare blobs
    glare_amp: tuple[float, float] = (0.2, 0.6)
    blur_sigma: tuple[float, float] = (0.0, 1.2)   # px
    shot_noise: tuple[float, float] = (0.0, 0.02)  # variance per unit signal
    read_noise: tuple[float, float] = (0.0, 0.03)  # std
    # With a depth map: light (reach / depth)^2, capped at 1, the reach a fraction of the frame's median
    # depth (monocular depth has no metric scale), on top of an ambient floor.
    reach: tuple[float, float] = (0.3, 1.5)
    ambient: tuple[float, float] = (0.02, 0.3)
    # Chance that a cell of a coarse grid (about ``polarity_cell`` px square) of a darkened sample has its
    # brightness inverted (x -> 1 - x); the field is smooth between cells. 0: off, and no draw is made.
    polarity: float = 0.0
    polarity_cell: int = 16
    # Chance that a darkened sample is crossed by up to ``shadow_count`` hard-edged rectangles (random size,
    # place and angle) whose light is cut to a share in ``shadow_depth``. 0: off, and no draw is made.
    shadows: float = 0.0
    shadow_count: int = 3
    shadow_size: tuple[float, float] = (0.05, 0.35)   # half-sides, fractions of the image width
    shadow_depth: tuple[float, float] = (0.2, 0.7)    # light left inside a shadow
    # Chance that a darkened sample has its ``material_count`` colour clusters relit one by one: each scaled by
    # a gain from ``material_gain`` (log-uniform), and each covering at most ``emitter_area`` of the frame and
    # mostly darker than its surroundings turned, with chance ``emitter_prob``, into a light source of a level
    # from ``emitter_level``. 0: off, and no draw is made.
    materials: float = 0.0
    material_count: int = 12
    material_gain: tuple[float, float] = (0.15, 2.0)
    emitter_prob: float = 0.5
    emitter_area: float = 0.12
    emitter_window: int = 7                  # px: half-side of the neighbourhood an emitter is darker than
    emitter_level: tuple[float, float] = (0.5, 1.0)


def degraded(cfg: NightStyle, s: float) -> NightStyle:
    """``cfg`` with its blur and noise scaled by ``s`` (blur sigma and noise std times s; 0: a sharp,
    noiseless view). The draws stay the same in number, so every other random choice is unchanged."""
    if s < 0:
        raise ValueError(f"degradation scale must be >= 0, got {s}")
    return replace(cfg, blur_sigma=tuple(s * b for b in cfg.blur_sigma),
                   shot_noise=tuple(s * s * v for v in cfg.shot_noise), read_noise=tuple(s * r for r in cfg.read_noise))


def _u(g: torch.Generator, shape: tuple[int, ...], lo: float, hi: float) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(shape, generator=g)


def _falloff(B: int, H: int, W: int, g: torch.Generator, floor: tuple[float, float]) -> torch.Tensor:
    """(B, 1, H, W) headlight pattern: bright ellipse low in the image, fading to a floor."""
    u, v = pixel_grid(1, H, W)[0].unbind(-1)
    u0 = W * _u(g, (B, 1, 1), 0.3, 0.7)
    v0 = H * _u(g, (B, 1, 1), 0.6, 1.1)
    su = W * _u(g, (B, 1, 1), 0.25, 0.8)
    sv = H * _u(g, (B, 1, 1), 0.3, 0.9)
    a = _u(g, (B, 1, 1), *floor)
    lobe = torch.exp(-((u - u0) / su) ** 2 - ((v - v0) / sv) ** 2)
    return (a + (1 - a) * lobe)[:, None]


def depth_falloff(depth: torch.Tensor, g: torch.Generator, reach: tuple[float, float],
                  ambient: tuple[float, float]) -> torch.Tensor:
    """(B, 1, H, W) share of the light reaching each pixel of depth (B, 1, H, W) > 0 (CPU): the inverse-square
    law ``min(1, (r / depth)^2)`` with ``r`` drawn as a fraction of each frame's median depth, over an
    ambient floor ``a``: ``a + (1 - a) * min(1, (r / depth)^2)``."""
    B = depth.shape[0]
    r = depth.flatten(1).median(dim=1).values.view(B, 1, 1, 1) * _u(g, (B, 1, 1, 1), *reach)
    a = _u(g, (B, 1, 1, 1), *ambient)
    return a + (1 - a) * (r / depth.clamp(min=1e-6)).pow(2).clamp(max=1.0)


def _glare(B: int, H: int, W: int, g: torch.Generator, n_max: int, amp: tuple[float, float]) -> torch.Tensor:
    """(B, 1, H, W) sum of up to ``n_max`` Gaussian glare blobs (street lamps, oncoming lights)."""
    u, v = pixel_grid(1, H, W)[0].unbind(-1)
    count = torch.randint(0, n_max + 1, (B, 1, 1, 1), generator=g)
    uc, vc = W * torch.rand((B, n_max, 1, 1), generator=g), H * _u(g, (B, n_max, 1, 1), 0.0, 0.6)
    r = W * _u(g, (B, n_max, 1, 1), 0.005, 0.03)
    a = _u(g, (B, n_max, 1, 1), *amp)
    blobs = a * torch.exp(-((u - uc) ** 2 + (v - vc) ** 2) / (2 * r ** 2))
    on = (torch.arange(n_max).view(1, n_max, 1, 1) < count).float()
    return (blobs * on).sum(dim=1, keepdim=True)


def polarity_field(B: int, H: int, W: int, g: torch.Generator, p: float, cell: int) -> torch.Tensor:
    """(B, 1, H, W) field in [-1, 1]: -1 on the cells (about ``cell`` px square) drawn with chance ``p``, +1
    on the others, bilinear in between (so no edge appears where the sign changes)."""
    if not 0.0 <= p <= 1.0 or cell < 1:
        raise ValueError(f"polarity chance must be in [0, 1] and its cell >= 1 px, got {p} and {cell}")
    gh, gw = max(1, round(H / cell)), max(1, round(W / cell))
    signs = 1.0 - 2.0 * (torch.rand((B, 1, gh, gw), generator=g) < p).float()
    return F.interpolate(signs, size=(H, W), mode="bilinear", align_corners=False)


def shadow_field(B: int, H: int, W: int, g: torch.Generator, p: float, count: int,
                 size: tuple[float, float], depth: tuple[float, float], edge_px: float = 0.75) -> torch.Tensor:
    """(B, 1, H, W) share of the light in (0, 1]: each sample is drawn with chance ``p`` to carry ``count``
    rectangles (half-sides ``size`` of W, any angle, centres anywhere in the frame), each kept or not with
    chance 1/2, and the light inside a kept one falls to a share drawn from ``depth``; overlapping shadows
    multiply. The edges are a logistic ramp ``edge_px`` px wide: sharp, as a cast shadow's."""
    if not 0.0 <= p <= 1.0 or count < 1 or edge_px <= 0:
        raise ValueError(f"shadow chance must be in [0, 1], count >= 1 and edge > 0, got {p}, {count}, {edge_px}")
    u, v = pixel_grid(1, H, W)[0].unbind(-1)                     # (H, W)
    on = (torch.rand((B, 1, 1, 1), generator=g) < p) & (torch.rand((B, count, 1, 1), generator=g) < 0.5)
    uc, vc = W * torch.rand((B, count, 1, 1), generator=g), H * torch.rand((B, count, 1, 1), generator=g)
    a, b = W * _u(g, (B, count, 1, 1), *size), W * _u(g, (B, count, 1, 1), *size)
    ang = torch.pi * torch.rand((B, count, 1, 1), generator=g)
    k = _u(g, (B, count, 1, 1), *depth)
    x = (u - uc) * torch.cos(ang) + (v - vc) * torch.sin(ang)
    y = -(u - uc) * torch.sin(ang) + (v - vc) * torch.cos(ang)
    inside = torch.sigmoid((a - x.abs()) / edge_px) * torch.sigmoid((b - y.abs()) / edge_px)
    return (1 - on.float() * (1 - k) * inside).prod(dim=1, keepdim=True)


def colour_clusters(images: torch.Tensor, g: torch.Generator, k: int, iters: int = 3, stride: int = 3) -> torch.Tensor:
    """(B, H, W) label in [0, k) of each pixel's colour cluster: k-means in RGB, started from k pixels' colours
    (one at random, then each the farthest from those chosen), ``iters`` assignment and update steps on every
    ``stride``-th pixel of every ``stride``-th row (a cluster left empty keeps its centre), then every pixel given
    its nearest centre."""
    if k < 1 or iters < 1:
        raise ValueError(f"cluster count and iterations must be >= 1, got {k} and {iters}")
    B, C, H, W = images.shape
    img = images.detach().float().cpu()
    full = img.reshape(B, C, H * W).transpose(1, 2)                               # (B, N, 3)
    x = img[..., ::stride, ::stride].reshape(B, C, -1).transpose(1, 2)
    n = x.shape[1]
    # farthest-point start from one random pixel: rare colours (a facade's windows) get a centre of their own
    first = torch.randint(0, n, (B, 1), generator=g)
    centres = torch.gather(x, 1, first[..., None].expand(B, 1, C))
    near = torch.cdist(x, centres)[..., 0]                                       # (B, N)
    for _ in range(k - 1):
        far = near.argmax(dim=1, keepdim=True)
        c = torch.gather(x, 1, far[..., None].expand(B, 1, C))
        centres = torch.cat([centres, c], dim=1)
        near = torch.minimum(near, torch.cdist(x, c)[..., 0])
    for _ in range(iters):
        label = torch.cdist(x, centres).argmin(dim=2)                            # (B, N)
        onehot = F.one_hot(label, k).float()                                     # (B, N, k)
        count = onehot.sum(dim=1)[..., None]                                     # (B, k, 1)
        mean = onehot.transpose(1, 2) @ x / count.clamp(min=1)
        centres = torch.where(count > 0, mean, centres)
    return torch.cdist(full, centres).argmin(dim=2).view(B, H, W)


def material_light(images: torch.Tensor, g: torch.Generator, cfg: NightStyle) -> tuple[torch.Tensor, torch.Tensor,
                                                                                      torch.Tensor]:
    """Per-material relighting of (B, 3, H, W) images in [0, 1] (drawn for every sample; the caller keeps it
    for the darkened ones).

    Returns:
        gain (B, 1, H, W): the factor on each pixel's reflected light (1 where a sample is not relit);
        emit (B, 3, H, W): the light an emitting pixel shows instead, in [0, 1];
        emitting (B, 1, H, W): 1 where a pixel is a light source, else 0.
    """
    if not 0.0 <= cfg.materials <= 1.0 or not 0.0 <= cfg.emitter_prob <= 1.0:
        raise ValueError(f"material and emitter chances must be in [0, 1], got {cfg.materials}, {cfg.emitter_prob}")
    B, _, H, W = images.shape
    k = cfg.material_count
    label = colour_clusters(images, g, k)
    on = (torch.rand((B, 1), generator=g) < cfg.materials).float()
    lo, hi = torch.log(torch.tensor(cfg.material_gain[0])), torch.log(torch.tensor(cfg.material_gain[1]))
    gains = torch.exp(_u(g, (B, k), float(lo), float(hi)))
    flat = (label.view(B, -1) + k * torch.arange(B).view(B, 1)).view(-1)         # (B * N,) sample-wise labels
    pixels = torch.bincount(flat, minlength=B * k).view(B, k).float()
    area = pixels / (H * W)                                                      # (B, k) share of the frame
    grey = images.detach().float().cpu().mean(dim=1, keepdim=True)              # (B, 1, H, W)
    r = cfg.emitter_window
    around = F.avg_pool2d(F.pad(grey, (r, r, r, r), mode="replicate"), 2 * r + 1, stride=1)
    hole = (grey < around - 0.03).float().view(-1)                              # darker than what surrounds it
    holes = torch.bincount(flat, weights=hole, minlength=B * k).view(B, k) / pixels.clamp(min=1)
    # small materials that are mostly darker than their surroundings (by day a window in its wall) may light up
    emits = (torch.rand((B, k), generator=g) < cfg.emitter_prob) & (area <= cfg.emitter_area) & (holes > 0.5)
    level = _u(g, (B, k, 1), *cfg.emitter_level) * _u(g, (B, k, 3), 0.6, 1.0)  # warm or cold, never black
    per_gain = on * gains + (1 - on)
    pick = label.view(B, H * W)
    gain = torch.gather(per_gain, 1, pick).view(B, 1, H, W)
    emitting = torch.gather(on * emits.float(), 1, pick).view(B, 1, H, W)
    emit = torch.gather(level.transpose(1, 2), 2, pick[:, None].expand(B, 3, H * W)).view(B, 3, H, W)
    # a lit window keeps a little of its texture: its brightest pixels the brightest
    return gain, emit * (0.85 + 0.15 * grey), emitting


def invert_where(x: torch.Tensor, field: torch.Tensor) -> torch.Tensor:
    """``x`` (B, C, H, W) in [0, 1] under the field (B, 1, H, W) in [-1, 1]: ``x`` where it is 1, ``1 - x``
    where it is -1, ``field * (x - 1/2) + 1/2`` in between."""
    return field * (x - 0.5) + 0.5


def gaussian_blur(x: torch.Tensor, sigma: torch.Tensor, radius: int = 3) -> torch.Tensor:
    """Per-sample separable Gaussian blur of (B, C, H, W) with sigma (B,) px (0: unchanged).

    A grouped convolution gives every (sample, channel) its own kernel in one call.
    """
    B, C, H, W = x.shape
    t = torch.arange(-radius, radius + 1, dtype=x.dtype, device=x.device)
    s = sigma.to(x).clamp(min=1e-3).view(B, 1)
    k = torch.exp(-0.5 * (t / s) ** 2)
    k = k / k.sum(dim=1, keepdim=True)
    k = k.repeat_interleave(C, dim=0)                       # (B*C, 2r+1)
    y = F.pad(x.reshape(1, B * C, H, W), (radius, radius, radius, radius), mode="replicate")
    y = F.conv2d(y, k.view(B * C, 1, 1, -1), groups=B * C)
    y = F.conv2d(y, k.view(B * C, 1, -1, 1), groups=B * C)
    return y.view(B, C, H, W)


def night_style(images: torch.Tensor, g: torch.Generator, cfg: NightStyle = NightStyle(),
                depth: torch.Tensor | None = None) -> torch.Tensor:
    """Random night-style version of each image.

    Args:
        images: (B, 3, H, W) in [0, 1] (CPU or GPU; the draws are made on the CPU generator).
        g: CPU generator for every random choice.
        cfg: the ranges.
        depth: (B, 1, H, W) depth of the images (any one scale per frame), or None: no inverse-square fall-off
            (and the same draws as before it existed).
    Returns:
        (B, 3, H, W) in [0, 1].
    """
    B, _, H, W = images.shape
    dev = images.device
    dark = (torch.rand((B, 1, 1, 1), generator=g) < cfg.prob).float()
    if cfg.polarity > 0:
        flip = polarity_field(B, H, W, g, cfg.polarity, cfg.polarity_cell)
        images = invert_where(images, (dark * flip + (1 - dark)).to(dev))
    if cfg.shadows > 0:
        shade = shadow_field(B, H, W, g, cfg.shadows, cfg.shadow_count, cfg.shadow_size, cfg.shadow_depth)
        images = images * (dark * shade + (1 - dark)).to(dev)
    if cfg.materials > 0:
        m_gain, emit, emitting = material_light(images, g, cfg)
        images = (images * (dark * m_gain + (1 - dark)).to(dev)).clamp(0, 1)
        emitting = dark * emitting
    lo, hi = torch.log(torch.tensor(cfg.gain[0])), torch.log(torch.tensor(cfg.gain[1]))
    gain = torch.exp(_u(g, (B, 1, 1, 1), float(lo), float(hi)))
    tint = _u(g, (B, 3, 1, 1), 1 - cfg.tint, 1 + cfg.tint)
    light = gain * tint * _falloff(B, H, W, g, cfg.falloff_floor)
    if depth is not None:
        light = light * depth_falloff(depth.detach().float().cpu(), g, cfg.reach, cfg.ambient)
    light = dark * light + (1 - dark) * _u(g, (B, 1, 1, 1), 0.7, 1.2)   # day-like samples: exposure jitter only
    glare = dark * _glare(B, H, W, g, cfg.glare_max, cfg.glare_amp)
    x = images * light.to(dev) + glare.to(dev)
    if cfg.materials > 0:                       # light sources shine whatever the scene's lighting
        e = emitting.to(dev)
        x = x * (1 - e) + emit.to(dev) * e
    x = gaussian_blur(x.clamp(0, 1), _u(g, (B,), *cfg.blur_sigma))
    shot = _u(g, (B, 1, 1, 1), *cfg.shot_noise).to(dev)
    read = _u(g, (B, 1, 1, 1), *cfg.read_noise).to(dev)
    noise = torch.randn(x.shape, generator=g).to(dev)
    x = x + noise * torch.sqrt(shot * x + read ** 2)
    gamma = _u(g, (B, 1, 1, 1), *cfg.gamma).to(dev)
    return x.clamp(1e-6, 1).pow(gamma).clamp(0, 1)

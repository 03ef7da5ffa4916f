"""SAND spatial negative mining (Spencer et al., CVPR 2019, "Scale-Adaptive Neural Dense Features").

For every positive match ``p1 -> c`` (c in frame t+k), negatives are pixels of frame t+k chosen by
their distance to ``c``:

- ``"global"``: anywhere in the image, at least ``global_min_dist`` px from c. Gives features that
  tell apart distant scene parts (SAND-G: best global AUC).
- ``"local"``: within ``local_radius = (r_min, r_max)`` px of c, i.e. a disc around c minus the
  small neighbourhood where a true match may still lie given depth/pose error and bilinear
  blur. Gives locally discriminative features (SAND-L: best local AUC).
- ``"global+local"``: the first ``n // 2`` negatives global, the rest local.

Defaults. The official DeFeat code mines globally with no minimum distance (``alpha = beta =
None``: a random per-axis shift of up to max(H, W), wrapped). We could not retrieve SAND's
published (alpha, beta) values, so the defaults here are documented choices: ``local_radius =
(3, 25)`` px and ``global_min_dist = 25`` px, making the two ranges disjoint so "global+local"
covers near and far context. SAND-GL proper also splits the *feature channels* between the mining
strategies (hierarchical context aggregation); here the split is over negatives, not channels.

Distances are Euclidean, in pixels of the feature map. Negatives are integer pixel centres inside
the image. Sampling is vectorised rejection sampling (at most ``rounds`` rounds, each redrawing only
the rejected samples, so the same generator state gives the same negatives); a negative
that found no admissible pixel (e.g. an image smaller than the radius) is flagged invalid.
"""
from __future__ import annotations

import torch

MODES = ("global", "local", "global+local")


def _uniform(shape: tuple[int, ...], generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    device = generator.device if generator is not None else like.device
    return torch.rand(shape, generator=generator, device=device, dtype=like.dtype).to(like.device)


def _sample_box(lo: torch.Tensor, hi: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Integers uniform in [lo, hi] (inclusive) from uniforms u in [0, 1)."""
    return (lo + torch.floor(u * (hi - lo + 1))).clamp(max=hi)


def _rejection(centre: torch.Tensor, n: int, H: int, W: int, d_min: float, d_max: float,
               generator: torch.Generator | None, rounds: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Integer pixels with ``d_min <= |x - centre| <= d_max`` inside the image.

    Each round redraws only the still-rejected samples, so the cost is about one full pass.

    Args:
        centre: (B, P, 2) float pixel coordinates (u, v).
    Returns:
        (B, P, n, 2) int64 coordinates and (B, P, n) bool validity.
    """
    B, P, _ = centre.shape
    c = centre[:, :, None, :].expand(-1, -1, n, -1).reshape(-1, 2)
    size = torch.tensor([W - 1, H - 1], dtype=c.dtype, device=c.device)
    # Candidate box: the d_max-neighbourhood of c clipped to the image.
    lo = torch.clamp(torch.ceil(c - d_max), min=0).minimum(size)
    hi = torch.minimum(torch.floor(c + d_max), size).clamp(min=0)
    out = torch.zeros_like(c)
    ok = torch.zeros(c.shape[0], dtype=torch.bool, device=c.device)
    pending = torch.arange(c.shape[0], device=c.device)
    for _ in range(rounds):
        if pending.numel() == 0:
            break
        cand = _sample_box(lo[pending], hi[pending], _uniform((pending.numel(), 2), generator, c))
        dist = (cand - c[pending]).norm(dim=-1)
        accept = (dist >= d_min) & (dist <= d_max)
        done = pending[accept]
        out[done] = cand[accept]
        ok[done] = True
        pending = pending[~accept]
    return out.long().view(B, P, n, 2), ok.view(B, P, n)


def mine_negatives(targets: torch.Tensor, H: int, W: int, n: int, mode: str = "global+local",
                   generator: torch.Generator | None = None,
                   local_radius: tuple[float, float] = (3.0, 25.0), global_min_dist: float = 25.0,
                   rounds: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw ``n`` spatial negatives in frame t+k for each positive target ``c``.

    Args:
        targets: (B, P, 2) sub-pixel positive locations ``c = (u, v)`` in an (H, W) map.
        n: negatives per positive.
        mode: "global", "local" or "global+local".
        generator: source of randomness (torch's global RNG when None); the same seed gives the
            same negatives.
        local_radius: (r_min, r_max) px for local negatives.
        global_min_dist: minimum distance px for global negatives.
        rounds: rejection-sampling rounds before a negative is declared invalid.
    Returns:
        negatives: (B, P, n, 2) int64 pixel coordinates ``(u, v)`` (zeros where invalid).
        valid: (B, P, n) bool.
    """
    if mode not in MODES:
        raise ValueError(f"unknown negative mining mode {mode!r}; expected one of {MODES}")
    r_min, r_max = local_radius
    if not 0 <= r_min <= r_max:
        raise ValueError(f"local_radius must satisfy 0 <= r_min <= r_max, got {local_radius}")
    # float32 represents every pixel coordinate of any practical image exactly.
    c = targets.detach().float()
    far = float(H + W)  # beyond any in-image distance: the box becomes the whole image
    n_global = {"global": n, "local": 0, "global+local": n // 2}[mode]
    parts = []
    if n_global:
        parts.append(_rejection(c, n_global, H, W, global_min_dist, far, generator, rounds))
    if n - n_global:
        parts.append(_rejection(c, n - n_global, H, W, r_min, r_max, generator, rounds))
    neg = torch.cat([p[0] for p in parts], dim=2)
    valid = torch.cat([p[1] for p in parts], dim=2)
    return neg, valid


def sample_positives(admissible: torch.Tensor, max_n: int,
                     generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Up to ``max_n`` random True entries per row of (B, N) -> indices (B, P), valid (B, P)."""
    B, N = admissible.shape
    device = generator.device if generator is not None else admissible.device
    keys = torch.rand((B, N), generator=generator, device=device).to(admissible.device)
    keys = torch.where(admissible, keys, torch.full_like(keys, 2.0))  # inadmissible sort last
    P = min(max_n, N)
    order = keys.topk(P, dim=1, largest=False).indices
    return order, admissible.gather(1, order)

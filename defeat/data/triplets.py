"""Training samples: a target frame with its neighbours at -k and +k.

Frames are decoded and resized once and kept in memory: the training
resolutions that suit a CPU are small (160 frames at 96x320 are 15 MB), and
decoding PNGs every step would cost more than the networks. All randomness
(sample order, flips, jitter) is a pure function of ``(seed, step)``, so a run
resumed from a checkpoint draws exactly what the uninterrupted run would have.
"""
from __future__ import annotations

from typing import Sequence as Seq

import cv2
import numpy as np
import torch

from ..geometry import invert_transform
from .sequence import Sequence, scale_intrinsics


def resize_image(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) float32 -> (h, w, 3) float32 with area interpolation (no aliasing when shrinking)."""
    h, w = size
    if img.shape[:2] == (h, w):
        return img
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def camera_light(frames: torch.Tensor, sigma: float = 2.0) -> torch.Tensor:
    """The light that moves with the camera, as a divisor >= 1 of one run's frames.

    Headlights light the road ahead the same way in every frame, so the per-pixel median brightness of a run
    shows their pattern; scaled by its own median over the image and floored at 1, it brightens nothing and
    takes the extra light off where the headlights add it (dark regions are left as they are, their noise not
    amplified). Blurred by ``sigma`` px so that no scene texture is copied into it.

    Args:
        frames: (N, 3, h, w) the run's frames in [0, 1].
    Returns:
        (1, h, w) float32, >= 1.
    """
    grey = frames.mean(dim=1).flatten(1)                              # (N, h * w)
    median = grey.median(dim=0).values.view(frames.shape[-2:]).numpy()  # lower median for an even N
    smooth = cv2.GaussianBlur(median, (0, 0), sigma, borderType=cv2.BORDER_REFLECT) if sigma > 0 else median
    level = max(float(np.median(smooth)), 1e-6)
    return torch.from_numpy(np.maximum(smooth / level, 1.0).astype(np.float32))[None]


MIRROR = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))  # a pose seen in left-right mirrored images: M T M


class TripletSet:
    """All (t-k, t, t+k) triplets of one or more sequences, cached at network resolution.

    Args:
        sequences: the sequences to draw from (triplets never straddle two).
        size: (h, w) network input size.
        frame_gap: k.
        light: estimate the camera's own light of each night sequence (:func:`camera_light`; ``data.camera_light``),
            returned by :meth:`batch` as "light".
        teacher: per sequence (N - k, 4, 4) ``T_{t+k}_t`` of its frame pairs from two-view geometry, NaN where a pair
            has none (``loss.pose_teacher``; defeat.pose_teacher), returned by :meth:`batch` as "teacher"; or None.
    """

    def __init__(self, sequences: Seq[Sequence], size: tuple[int, int], frame_gap: int = 1,
                 light: bool = False, teacher: Seq[torch.Tensor] | None = None) -> None:
        self.size = (int(size[0]), int(size[1]))
        self.images: list[torch.Tensor] = []   # per sequence (N, 3, h, w) float32
        self.K: list[torch.Tensor] = []        # per sequence (3, 3) float32 at network resolution
        self.index: list[tuple[int, int]] = []  # (sequence, target frame)
        self.light: list[torch.Tensor] | None = [] if light else None  # per sequence (1, h, w), ones by day
        for s, seq in enumerate(sequences):
            if len(seq) < 2 * frame_gap + 1:
                raise ValueError(f"sequence {seq.name} at {seq.root} has {len(seq)} frames; "
                                 f"triplets with gap {frame_gap} need at least {2 * frame_gap + 1}")
            frames = np.stack([resize_image(seq.image(i), self.size) for i in range(len(seq))])
            self.images.append(torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous())
            self.K.append(torch.from_numpy(scale_intrinsics(seq.K, seq.size, self.size)).float())
            self.index += [(s, t) for t in range(frame_gap, len(seq) - frame_gap)]
            if self.light is not None:
                self.light.append(camera_light(self.images[-1]) if seq.condition == "night"
                                  else torch.ones(1, *self.size))
        self.gap = frame_gap
        self.teacher = None if teacher is None else [torch.as_tensor(T, dtype=torch.float32) for T in teacher]
        if self.teacher is not None:
            bad = [seq.name for seq, T in zip(sequences, self.teacher) if T.shape != (len(seq) - frame_gap, 4, 4)]
            if len(self.teacher) != len(sequences) or bad:
                raise ValueError(f"teacher poses must give (N - {frame_gap}, 4, 4) per sequence; wrong for {bad or 'the count'}")

    def __len__(self) -> int:
        return len(self.index)

    def batch(self, ids: Seq[int], flip: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Stack triplets ``ids``.

        Returns:
            dict with "images" (B, 3, 3, h, w) ordered (t-k, t, t+k) and "K" (B, 3, 3), with ``light`` set
            "light" (B, 1, h, w), and with ``teacher`` set "teacher" (B, 2, 4, 4), ``T_{t-k}_t`` and ``T_{t+k}_t``.
            Flipped samples (``flip[b]`` true) mirror all three frames (and their light and teacher poses) and
            move cx accordingly.
        """
        imgs, Ks, lights, teach = [], [], [], []
        for b, i in enumerate(ids):
            s, t = self.index[i]
            trip = self.images[s][[t - self.gap, t, t + self.gap]]
            flipped = flip is not None and bool(flip[b])
            trip, K = maybe_flip(trip, self.K[s], flipped)
            imgs.append(trip)
            Ks.append(K)
            if self.light is not None:
                lights.append(self.light[s].flip(-1) if flipped else self.light[s])
            if self.teacher is not None:
                T = self.teacher[s]
                pair = torch.stack([invert_transform(T[t - self.gap][None])[0], T[t]])  # NaN stays NaN
                teach.append(MIRROR @ pair @ MIRROR if flipped else pair)
        out = {"images": torch.stack(imgs), "K": torch.stack(Ks)}
        if self.light is not None:
            out["light"] = torch.stack(lights)
        if self.teacher is not None:
            out["teacher"] = torch.stack(teach)
        return out


def maybe_flip(trip: torch.Tensor, K: torch.Tensor, flip: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(3, 3, h, w) frames and (3, 3) intrinsics, mirrored left-right when ``flip`` (cx moves to w - 1 - cx)."""
    K = K.clone()
    if flip:
        trip = trip.flip(-1)
        K[0, 2] = trip.shape[-1] - 1 - K[0, 2]
    return trip, K


def step_generator(seed: int, step: int, stream: int = 0) -> torch.Generator:
    """A generator whose state depends only on (seed, step, stream)."""
    g = torch.Generator()
    g.manual_seed((int(seed) * 1_000_003 + int(step) * 97 + stream) % (2**63 - 1))
    return g


def batch_indices(n: int, batch_size: int, step: int, seed: int) -> list[int]:
    """Indices of the global batch at ``step``: epochs of seeded permutations, no repeats within an epoch."""
    start = step * batch_size
    out: list[int] = []
    while len(out) < batch_size:
        epoch, offset = divmod(start + len(out), n)
        g = torch.Generator()
        g.manual_seed(int(seed) * 7919 + epoch)
        perm = torch.randperm(n, generator=g)
        take = min(batch_size - len(out), n - offset)
        out += perm[offset:offset + take].tolist()
    return out


def color_jitter(images: torch.Tensor, strength: float, g: torch.Generator) -> torch.Tensor:
    """Same random brightness, contrast and saturation for the three frames of each sample.

    Args:
        images: (B, T, 3, h, w) in [0, 1].
    Returns:
        (B, T, 3, h, w) jittered copy; only the network inputs see it, the losses use the originals.
    """
    if strength <= 0:
        return images
    B = images.shape[0]
    f = 1 + (torch.rand(B, 3, generator=g) * 2 - 1) * strength
    bright, contrast, sat = (f[:, i].view(B, 1, 1, 1, 1) for i in range(3))
    out = images * bright
    mean = out.mean(dim=(2, 3, 4), keepdim=True)
    out = (out - mean) * contrast + mean
    gray = out.mean(dim=2, keepdim=True)
    out = (out - gray) * sat + gray
    return out.clamp(0, 1)

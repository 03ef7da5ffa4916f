"""Classical OpenCV front ends (ORB, SIFT) behind the same interface as the DeFeat one.

With a :class:`~defeat.predict.DeFeatPredictor` they use its learned depth (scale: the
network's); without one the tracker runs monocular VO whose scale is fixed by the first
baseline (unit length) and carried by triangulated points (see slam.tracking).
"""
from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

from ..geometry_est import sample_map
from ..types import FrameFeatures, Keyframe
from .keypoints import contrast_normalise, select_spread, to_gray_u8


class FeatureSource:
    """What the tracker needs from a front end.

    Attributes:
        name: "orb", "sift", "defeat", ...
        kind: descriptor kind, "float" or "binary".
        has_depth: whether frames come with learned depth.
    """

    name = "base"
    kind = "float"
    has_depth = False
    has_prior = False

    def extract(self, images: list[np.ndarray]) -> list[FrameFeatures]:
        """Features of a batch of (h, w, 3) float32 RGB images at working resolution."""
        raise NotImplementedError

    def prior(self, ref_image: np.ndarray, images: list[np.ndarray]) -> Optional[np.ndarray]:
        """(B, 4, 4) ``T_cur_ref`` priors of ``images`` relative to ``ref_image``, or None."""
        return None

    def describe_places(self, keyframes: list[Keyframe]) -> None:
        """Give new keyframes what place recognition needs beyond the tracking features (in place);
        by default nothing: the tracking descriptors serve."""


def _learned_depth(predictor, images: list[np.ndarray]) -> tuple[list[np.ndarray], Optional[list[np.ndarray]]]:
    """Depth (H, W) at the images' size and dense features (n, h, w) at the network's, per image,
    from one batched network call. Depth is upsampled bilinearly when the images are larger than
    the network input (keypoints and the map are then at image resolution); the descriptor map
    stays coarse, :func:`slam.frontend.keypoints.sample_descriptors` samples it in the image's frame."""
    import torch

    x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous().float()
    depth, feats = predictor.depth_and_features(x)
    dense = None if feats is None else list(feats.detach().cpu().numpy().astype(np.float32))
    return _depth_at_images(depth, x.shape[-2:]), dense


def network_depth(predictor, images: list[np.ndarray]) -> list[np.ndarray]:
    """Depth (H, W) at the images' size from one batched DispNet call (FeatNet not run)."""
    import torch

    x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous().float()
    return _depth_at_images(predictor.depth(x), x.shape[-2:])


def _depth_at_images(depth, hw) -> list[np.ndarray]:
    """(B, 1, h, w) network depth -> B float32 (H, W) maps at the images' size (bilinear when larger)."""
    import torch.nn.functional as F

    if tuple(depth.shape[-2:]) != tuple(hw):
        depth = F.interpolate(depth, size=tuple(hw), mode="bilinear", align_corners=False)
    return list(depth[:, 0].detach().cpu().numpy().astype(np.float32))


class ClassicalSource(FeatureSource):
    """ORB or SIFT keypoints + descriptors, optionally with learned depth.

    Args:
        method: "orb" or "sift".
        n_features: keypoints kept per frame (spread over a grid of ``cells``).
        clahe: contrast-normalise before detection (off for the plain baselines).
        predictor: a DeFeatPredictor for learned depth, or None (monocular).
        cells: (rows, cols) grid used to spread keypoints.
    """

    def __init__(self, method: str = "orb", n_features: int = 2000, clahe: bool = False, predictor=None,
                 cells: tuple[int, int] = (4, 8), fast_threshold: int = 12) -> None:
        if method not in ("orb", "sift"):
            raise ValueError(f"classical method must be 'orb' or 'sift', got {method!r}")
        self.name = method
        self.kind = "binary" if method == "orb" else "float"
        self.n_features = int(n_features)
        self.clahe = bool(clahe)
        self.cells = tuple(cells)
        self.predictor = predictor
        self.has_depth = predictor is not None
        if method == "orb":
            self.det = cv2.ORB_create(nfeatures=3 * self.n_features, scaleFactor=1.2, nlevels=8,
                                      edgeThreshold=19, patchSize=19, fastThreshold=int(fast_threshold))
        else:
            self.det = cv2.SIFT_create(nfeatures=3 * self.n_features, contrastThreshold=0.01)

    def _one(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gray = to_gray_u8(image)
        if self.clahe:
            gray = contrast_normalise(gray)
        kps, desc = self.det.detectAndCompute(gray, None)
        if desc is None or len(kps) == 0:
            width = 32 if self.kind == "binary" else 128
            dt = np.uint8 if self.kind == "binary" else np.float32
            return np.zeros((0, 2), np.float32), np.zeros((0, width), dt)
        pts = np.array([k.pt for k in kps], np.float32)
        resp = np.array([k.response for k in kps], np.float32)
        keep = select_spread(pts, resp, gray.shape[:2], self.n_features, self.cells)
        pts, desc = pts[keep], desc[keep]
        if self.kind == "float":  # RootSIFT: Hellinger kernel as a Euclidean distance
            desc = np.sqrt(desc / np.maximum(desc.sum(1, keepdims=True), 1e-9))
            desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-9)
        return pts, desc.astype(np.uint8 if self.kind == "binary" else np.float32)

    def extract(self, images: list[np.ndarray]) -> list[FrameFeatures]:
        depths = [None] * len(images)
        if self.predictor is not None and images:
            depths = network_depth(self.predictor, images)
        out = []
        for img, depth in zip(images, depths):
            kp, desc = self._one(img)
            kp_depth = None if depth is None else sample_map(depth, kp).astype(np.float32)
            out.append(FrameFeatures(keypoints=kp, descriptors=desc, kind=self.kind, depth=depth, kp_depth=kp_depth))
        return out

"""Pose cycle consistency: PoseNet read forwards and backwards should give inverse transforms.

Why: PoseNet fed only the temporal order (t-1, t), (t, t+1) can predict the motion from what the scene looks like
rather than from how the pair differs (forward at a constant speed; a turn's rotation from the look of an
intersection), and the photometric loss cannot correct it there: min-reprojection and the automask drop the pixels
of a badly warped support frame, and with them its gradient. A pose read off the scene gives a pair and its reverse
the same transform; their composition then moves twice as far instead of not at all. Self-supervised.
"""
from __future__ import annotations

import torch


def pose_cycle(T_ba: torch.Tensor, T_ab: torch.Tensor, rot_unit: float, trans_unit: float) -> torch.Tensor:
    """How far ``T_ab @ T_ba`` is from the identity, in PoseNet's own output units.

    Args:
        T_ba: (N, 4, 4) PoseNet(a, b), the transform from camera a into camera b.
        T_ab: (N, 4, 4) PoseNet(b, a).
        rot_unit: radians per unit of PoseNet's raw rotation output (its ``rot_scale``).
        trans_unit: translation per unit of its raw translation output (its ``trans_scale``).
    Returns:
        scalar mean over the N pairs of ``||R - I||_F^2 / (2 rot_unit^2) + ||t||^2 / trans_unit^2`` of the composition
        (for a small rotation angle theta, ``||R - I||_F^2 / 2`` is about theta^2).
    """
    if T_ba.shape != T_ab.shape or T_ba.shape[-2:] != (4, 4):
        raise ValueError(f"pose_cycle: T_ba {tuple(T_ba.shape)} and T_ab {tuple(T_ab.shape)} must both be (N, 4, 4)")
    E = T_ab @ T_ba
    eye = torch.eye(3, dtype=E.dtype, device=E.device)
    rot = (E[:, :3, :3] - eye).square().sum(dim=(1, 2)) / (2 * rot_unit ** 2)
    trans = E[:, :3, 3].square().sum(dim=1) / trans_unit ** 2
    return (rot + trans).mean()

"""Where an ATE comes from: the estimate rebuilt with one part of each frame-to-frame step taken
from the ground truth.

A monocular trajectory's error has three sources, and fixing one at a time says which dominates:
- the step lengths (scale drift): :func:`with_reference_step_lengths` keeps the estimate's
  rotations and translation directions and gives every step the ground-truth length;
- the rotations: :func:`with_reference_translations` keeps the estimate's relative rotations and
  takes the ground truth's relative translations, so only the rotation error is left;
- the translation directions: :func:`with_reference_rotations` keeps the estimate's directions and
  takes the ground truth's relative rotations and step lengths.
A part whose replacement lowers the ATE most is the one to work on. The issue's own yardstick for
KITTI 07 (a frame-to-frame essential-matrix VO given the ground-truth step lengths) is
:func:`with_reference_step_lengths` of such a VO (``eval.reference_vo``).
"""
from __future__ import annotations

import numpy as np

from .evaluate import evaluate
from .metrics import inverse_se3


def _steps(poses: np.ndarray) -> np.ndarray:
    """(N-1, 4, 4) relative poses ``inv(T_k) @ T_{k+1}``."""
    return np.einsum("nij,njk->nik", inverse_se3(poses[:-1]), poses[1:])


def _chain(first: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses from ``first`` and the relative ``steps``."""
    out = np.empty((len(steps) + 1, 4, 4))
    out[0] = first
    for k, S in enumerate(steps):
        out[k + 1] = out[k] @ S
    return out


def _check(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt, est = np.asarray(gt, np.float64), np.asarray(est, np.float64)
    if gt.shape != est.shape or gt.ndim != 3 or gt.shape[1:] != (4, 4) or len(gt) < 2:
        raise ValueError(f"need two (N, 4, 4) pose arrays of the same N >= 2, got {gt.shape} and {est.shape}")
    return gt, est


def _unit(t: np.ndarray) -> np.ndarray:
    """Rows of ``t`` (M, 3) as unit vectors; zero rows stay zero (a step the estimate did not move)."""
    n = np.linalg.norm(t, axis=1, keepdims=True)
    return np.divide(t, n, out=np.zeros_like(t), where=n > 0)


def with_reference_step_lengths(gt: np.ndarray, est: np.ndarray) -> np.ndarray:
    """(N, 4, 4) ``est`` with each step's translation rescaled to the ground-truth step length."""
    gt, est = _check(gt, est)
    s_est, s_gt = _steps(est), _steps(gt)
    s_est[:, :3, 3] = _unit(s_est[:, :3, 3]) * np.linalg.norm(s_gt[:, :3, 3], axis=1, keepdims=True)
    return _chain(est[0], s_est)


def with_reference_rotations(gt: np.ndarray, est: np.ndarray) -> np.ndarray:
    """(N, 4, 4) chain of the ground truth's relative rotations and step lengths with the estimate's
    translation directions (what is left is the direction error)."""
    gt, est = _check(gt, est)
    s_est, s_gt = _steps(est), _steps(gt)
    s = s_gt.copy()
    s[:, :3, 3] = _unit(s_est[:, :3, 3]) * np.linalg.norm(s_gt[:, :3, 3], axis=1, keepdims=True)
    return _chain(gt[0], s)


def with_reference_translations(gt: np.ndarray, est: np.ndarray) -> np.ndarray:
    """(N, 4, 4) chain of the estimate's relative rotations with the ground truth's relative
    translations (what is left is the rotation error)."""
    gt, est = _check(gt, est)
    s = _steps(est)
    s[:, :3, 3] = _steps(gt)[:, :3, 3]
    return _chain(gt[0], s)


def decompose(gt: np.ndarray, est: np.ndarray, align: str = "sim3") -> dict[str, float]:
    """ATE RMSE (m) of ``est`` as it is and with each part replaced by the ground truth's.

    Keys: ``as_is``, ``reference_step_lengths`` (scale drift removed), ``reference_translations``
    (only rotation error left), ``reference_rotations`` (only direction error left).
    """
    gt, est = _check(gt, est)
    parts = {"as_is": est, "reference_step_lengths": with_reference_step_lengths(gt, est),
             "reference_translations": with_reference_translations(gt, est),
             "reference_rotations": with_reference_rotations(gt, est)}
    return {k: float(evaluate(gt, v, align=align)["ate_rmse"]) for k, v in parts.items()}

"""An exponential moving average of a module's weights, kept beside a training run.

At a constant learning rate the weights of a self-supervised run wander around the optimum by the
gradient noise of a small batch; their average over the last ~1 / (1 - decay) steps sits nearer its centre
(Polyak averaging). The average never feeds back into training: the optimiser steps the live weights,
and ``defeat.export`` can write either.
"""
from __future__ import annotations

from pathlib import Path

import torch

from .checkpoint import check_state_fits


class WeightAverage:
    """``avg <- decay * avg + (1 - decay) * w`` for every floating tensor of ``module.state_dict()``.

    BatchNorm's running statistics are averaged like the weights (they are themselves averages of the live
    network's activations); integer buffers (``num_batches_tracked``) are copied. The average lives in
    float32 on the module's device and starts equal to the module's weights.
    """

    def __init__(self, module: torch.nn.Module, decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"weight-average decay must lie in (0, 1), got {decay}")
        self.decay = float(decay)
        self.reset(module)

    def reset(self, module: torch.nn.Module) -> None:
        """Start the average again from ``module``'s current weights."""
        live = module.state_dict()
        self._floats = [k for k, v in live.items() if v.is_floating_point()]
        self._counters = [k for k, v in live.items() if not v.is_floating_point()]
        self.state = {k: v.detach().clone().float() if v.is_floating_point() else v.detach().clone()
                      for k, v in live.items()}

    @torch.no_grad()
    def update(self, module: torch.nn.Module) -> None:
        """One step of the average towards ``module``'s current weights."""
        live = module.state_dict()
        torch._foreach_lerp_([self.state[k] for k in self._floats], [live[k].float() for k in self._floats],
                             1.0 - self.decay)
        for k in self._counters:
            self.state[k].copy_(live[k])

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The averaged weights, keyed as ``module.state_dict()`` (a copy: saving it never aliases live state)."""
        return {k: v.clone() for k, v in self.state.items()}

    def load(self, state: dict[str, torch.Tensor], path: str | Path) -> None:
        """Continue from a saved average; its keys and shapes must be the module's (else IncompatibleCheckpoint)."""
        check_state_fits(self.state, state, path, "weight average")
        for k, v in state.items():
            self.state[k] = v.to(self.state[k].device, self.state[k].dtype).clone()

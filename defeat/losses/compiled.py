"""``torch.compile`` with a fall-back to eager mode, for the losses' memory-bound elementwise chains."""
from __future__ import annotations

import warnings
from typing import Callable

import torch


class CompiledOrEager:
    """Calls ``fn`` through ``torch.compile`` when asked, and eagerly otherwise.

    Why: chains of elementwise operations over large tensors (the warp error's window statistics, the
    contrastive hinge over every anchor's negatives) are memory-bound in eager mode; compiled, they fuse
    into a few kernels. The first call of each input shape compiles (seconds). Where compilation is
    unavailable (no C++ compiler, an unsupported backend) a warning is printed once and the eager function
    is used from then on, with the same values up to float rounding.
    """

    def __init__(self, fn: Callable[..., torch.Tensor], what: str) -> None:
        self.fn, self.what = fn, what
        self.eager_only = False
        self._compiled: Callable[..., torch.Tensor] | None = None

    def compile(self) -> Callable[..., torch.Tensor]:
        if self._compiled is None:
            self._compiled = torch.compile(self.fn, dynamic=False)
        return self._compiled

    def __call__(self, *args, compiled: bool = False):
        if not compiled or self.eager_only:
            return self.fn(*args)
        try:
            return self.compile()(*args)
        except Exception as exc:  # torch._dynamo / inductor raise many types; any of them means "run eager"
            self.eager_only = True
            warnings.warn(f"torch.compile of {self.what} failed ({type(exc).__name__}: {exc}); using eager mode",
                          RuntimeWarning, stacklevel=2)
            return self.fn(*args)

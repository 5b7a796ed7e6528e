"""Guards against non-finite losses: a run stops at the first NaN or infinite loss or gradient.

Every gradient step (PPO, SL, SIL, both levels of the hierarchy) checks its loss before the
backward pass and the gradient norm before the optimiser step, so the parameters never take
a non-finite step. The error names the loss; the run driver adds the iteration and stops
without writing anything, so the last good checkpoint stays as it was and ``--resume``
continues from it.
"""

from __future__ import annotations

import math

import torch

__all__ = ["NonFiniteLossError", "check_finite"]


class NonFiniteLossError(FloatingPointError):
    """A loss or gradient norm that is NaN or infinite; the message names it."""


def check_finite(value: torch.Tensor | float, name: str) -> None:
    """Raise :class:`NonFiniteLossError` naming ``name`` unless ``value`` is finite."""
    v = float(value.detach()) if isinstance(value, torch.Tensor) else float(value)
    if not math.isfinite(v):
        raise NonFiniteLossError(f"{name} is {v}")

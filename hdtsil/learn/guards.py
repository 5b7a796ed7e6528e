"""Guards against non-finite losses: a run stops at the first NaN or infinite loss or gradient.

Every gradient step (PPO, SL, SIL, both levels of the hierarchy) checks its loss before the
backward pass and the gradient norm before the optimiser step, so the parameters never take
a non-finite step. The error names the loss; the run driver adds the iteration and stops
without writing anything, so the last good checkpoint stays as it was and ``--resume``
continues from it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import nn

__all__ = ["NonFiniteLossError", "check_finite", "guarded_step"]


class NonFiniteLossError(FloatingPointError):
    """A loss or gradient norm that is NaN or infinite; the message names it."""


def check_finite(value: torch.Tensor | float, name: str) -> None:
    """Raise :class:`NonFiniteLossError` naming ``name`` unless ``value`` is finite."""
    v = float(value.detach()) if isinstance(value, torch.Tensor) else float(value)
    if not math.isfinite(v):
        raise NonFiniteLossError(f"{name} is {v}")


def guarded_step(
    optimizer: torch.optim.Optimizer,
    loss: torch.Tensor,
    params: Iterable[torch.Tensor],
    max_grad_norm: float,
    name: str,
) -> torch.Tensor:
    """One clipped gradient step on ``loss``, refused before anything changes when the loss
    (before the backward pass) or the gradient norm (before the optimiser step) is not
    finite; returns the gradient norm before clipping."""
    check_finite(loss, name)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    norm = nn.utils.clip_grad_norm_(params, max_grad_norm)
    check_finite(norm, f"{name}'s gradient norm")
    optimizer.step()
    return norm

"""Pieces shared by the native numpy vector envs (Apple-Gold, Deep Sea)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from gymnasium.utils import seeding


def reseed_sub_envs(
    rngs: list[np.random.Generator] | None,
    seed: int | Sequence[int | None] | None,
    num_envs: int,
) -> tuple[list[np.random.Generator], Sequence[int]]:
    """The sub-envs' generators after ``reset(seed=...)``, and which of them are new.

    An int seeds sub-env i with ``seed + i``; a sequence gives one seed per sub-env; ``None``
    (or a None entry) continues the sub-env's generator (a fresh random one on the first
    reset, when ``rngs`` is None).
    """
    n = num_envs
    if seed is None:
        seeds: list[int | None] = [None] * n
    elif isinstance(seed, int | np.integer):
        seeds = [int(seed) + i for i in range(n)]
    else:
        seeds = list(seed)
        if len(seeds) != n:
            raise ValueError(f"reset: got {len(seeds)} seeds for {n} envs")
    if rngs is None:
        return [seeding.np_random(s)[0] for s in seeds], range(n)
    fresh = [i for i, s in enumerate(seeds) if s is not None]
    for i in fresh:
        rngs[i] = seeding.np_random(seeds[i])[0]
    return rngs, fresh

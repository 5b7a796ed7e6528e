"""Scores of zero-shot episodes on maze structures, against the exact planner.

For every episode (structure, start cell, gold cell, return):

- ``optimal``: the planner's optimal return for that start and gold within the time limit
  (:func:`maze_generator.planner.solve`), ``normalized = return / optimal``;
- ``myopic``: the best return of trajectories that never reach the gold (the apples' local
  optimum); the episode is *trapped* when it ends at or below it without the gold.

Solutions are computed once per (structure, gold cell) for all start cells.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from maze_generator.planner import MYOPIC, OPTIMAL, solve
from maze_generator.structure import Structure

__all__ = ["ZeroShotScores", "score_episodes", "score_zero_shot"]


class ZeroShotScores(NamedTuple):
    """Per-episode planner references and scores."""

    optimal: np.ndarray
    """(k,) optimal return of the episode's start and gold."""
    myopic: np.ndarray
    """(k,) best return without the gold."""
    normalized: np.ndarray
    """(k,) return / optimal."""
    trapped: np.ndarray
    """(k,) bool: the episode did not reach the gold and returned at most the myopic return."""


def score_episodes(
    structures: Sequence[Structure],
    local_structure: np.ndarray,
    start_cells: np.ndarray,
    gold_cells: np.ndarray,
    returns: np.ndarray,
    gold: np.ndarray,
) -> ZeroShotScores:
    """Scores of k episodes; ``local_structure`` indexes ``structures``."""
    k = len(returns)
    opt = np.empty(k)
    myo = np.empty(k)
    cache: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}
    for i in range(k):
        s = int(local_structure[i])
        g = (int(gold_cells[i, 0]), int(gold_cells[i, 1]))
        key = (s, *g)
        if key not in cache:
            st = structures[s]
            cache[key] = (solve(st, [g], OPTIMAL).returns[0], solve(st, [g], MYOPIC).returns[0])
        o, m = cache[key]
        r, c = int(start_cells[i, 0]), int(start_cells[i, 1])
        opt[i], myo[i] = o[r, c], m[r, c]
    ret = np.asarray(returns, dtype=np.float64)
    trapped = ~np.asarray(gold, dtype=bool) & (ret <= myo + 1e-9)
    return ZeroShotScores(opt, myo, ret / opt, trapped)


def score_zero_shot(structures: Sequence[Structure], result: Any) -> ZeroShotScores:
    """:func:`score_episodes` of a :class:`hdtsil.agents.hierarchical.ZeroShotResult` (or any
    result with the same fields)."""
    return score_episodes(
        structures,
        result.local_structure,
        result.start_cells,
        result.gold_cells,
        result.returns,
        result.gold,
    )

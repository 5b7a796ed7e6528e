"""Exact planner for Apple-Gold: best returns by backward dynamic programming.

The dynamics are those of docs/interfaces.md, "Apple-Gold dynamics" (``tasks/apple_gold.py``
implements the same rules). The state is (time, cell, set of apples eaten), solved backwards
over all cells and apple subsets at once; rewards are integers in units of 0.05 (apple 20,
gold 200, rock -1), so values and ties are exact, and among equal returns the shortest episode
wins. Queries, costs and checks: docs/maze_generator.md, "Planner".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

from maze_generator.structure import APPLE, ROCK, WALL, Structure

APPLE_REWARD = 1.0
"""Reward for entering a cell with an apple not yet eaten."""
GOLD_REWARD = 10.0
"""Reward for entering the gold cell (the episode terminates)."""
ROCK_PENALTY = 0.05
"""Cost of every step that lands on a rock cell."""

UNITS_PER_REWARD = 20
"""Integer reward units per 1.0 of reward: every reward is a whole number of 0.05 units."""
_APPLE_UNITS = 20
_GOLD_UNITS = 200
_ROCK_UNITS = -1
assert _APPLE_UNITS == APPLE_REWARD * UNITS_PER_REWARD
assert _GOLD_UNITS == GOLD_REWARD * UNITS_PER_REWARD
assert _ROCK_UNITS == -ROCK_PENALTY * UNITS_PER_REWARD

# (d_row, d_col) of actions 0 up, 1 down, 2 left, 3 right, 4 noop.
ACTION_DELTAS: tuple[tuple[int, int], ...] = ((-1, 0), (1, 0), (0, -1), (0, 1), (0, 0))
NUM_ACTIONS = len(ACTION_DELTAS)
MAX_APPLES = 12
"""Apples a structure may carry for the planner (its arrays hold 2**apples subsets)."""

# "Minus infinity" for infeasible states in the integer recursion: far below any reachable key,
# far above int64 overflow after adding a horizon of step rewards.
_NEG = -(1 << 50)
_FEASIBLE = _NEG // 2

Cell = tuple[int, int]


@dataclass(frozen=True)
class Query:
    """Which trajectories a solve ranges over (the default: all of them, i.e. the optimum)."""

    gold: Literal["may", "never", "must"] = "may"
    """"may" reach the gold; "never" enter it (myopic); "must" end the episode on it in time."""
    min_apples: int = 0
    """Entering the gold is allowed only after at least this many apples were eaten."""
    avoid_rock: bool = False
    """Forbid every step that lands on a rock cell."""

    def __post_init__(self) -> None:
        if self.gold not in ("may", "never", "must"):
            raise ValueError(f"Query.gold must be 'may', 'never' or 'must', got {self.gold!r}")
        if self.min_apples < 0:
            raise ValueError(f"Query.min_apples must be >= 0, got {self.min_apples}")


OPTIMAL = Query()
"""The unconstrained optimum."""
MYOPIC = Query(gold="never")
"""The best return of an agent that never reaches the gold (the apples' local optimum)."""


class Solution(NamedTuple):
    """Best returns from every start cell at time 0 (no apple eaten yet), per gold cell."""

    returns: np.ndarray
    """(G, H, W) float64 best return; -inf where infeasible or on a wall."""
    lengths: np.ndarray
    """(G, H, W) int64 episode length of the shortest best trajectory; -1 where infeasible."""


class Plan(NamedTuple):
    """One best trajectory from a start cell."""

    actions: np.ndarray
    """(T,) int64 actions; T <= horizon, shorter when the episode ends on the gold."""
    cells: np.ndarray
    """(T + 1, 2) int64 (row, col) the agent is on, start included."""
    ret: float
    """Return of the trajectory (equals the solve's value)."""
    terminated: bool
    """Whether the trajectory ends on the gold."""


class Rollout(NamedTuple):
    """Outcome of replaying an action sequence under the Apple-Gold rules."""

    rewards: np.ndarray
    """(T,) float64 reward of each step actually taken."""
    cells: np.ndarray
    """(T + 1, 2) int64 (row, col) the agent is on, start included."""
    terminated: bool
    """Whether the agent entered the gold (the remaining actions are ignored)."""

    @property
    def ret(self) -> float:
        return float(self.rewards.sum())


class _Model(NamedTuple):
    """Flat transition tables of a structure over its non-wall cells."""

    free: np.ndarray  # (C,) flat grid index of each free cell
    index: np.ndarray  # (H * W,) free-cell index of each grid cell, -1 on walls
    nxt: np.ndarray  # (C, A) free-cell index after each action
    is_rock: np.ndarray  # (C,) bool
    apple_bit: np.ndarray  # (C,) int64, 1 << i on the i-th apple, else 0


def _model(structure: Structure) -> _Model:
    grid = structure.grid
    h, w = grid.shape
    if len(structure.apple_cells) > MAX_APPLES:
        raise ValueError(
            f"structure {structure.name!r} has {len(structure.apple_cells)} apples; the planner "
            f"handles at most {MAX_APPLES}"
        )
    flat = grid.reshape(-1)
    free = np.flatnonzero(flat != WALL)
    index = np.full(h * w, -1, dtype=np.int64)
    index[free] = np.arange(free.size)
    rows, cols = np.divmod(free, w)
    nxt = np.empty((free.size, NUM_ACTIONS), dtype=np.int64)
    for a, (dr, dc) in enumerate(ACTION_DELTAS):
        r2 = np.clip(rows + dr, 0, h - 1)
        c2 = np.clip(cols + dc, 0, w - 1)
        target = index[r2 * w + c2]
        nxt[:, a] = np.where(target >= 0, target, np.arange(free.size))
    apple_bit = np.zeros(free.size, dtype=np.int64)
    for i, (r, c) in enumerate(structure.apple_cells):
        apple_bit[index[r * w + c]] = 1 << i
    return _Model(free, index, nxt, flat[free] == ROCK, apple_bit)


def _cell_index(model: _Model, structure: Structure, cell: Cell, what: str) -> int:
    r, c = int(cell[0]), int(cell[1])
    if not (0 <= r < structure.height and 0 <= c < structure.width):
        raise ValueError(f"{what} cell {cell} is outside the {structure.shape} grid")
    i = int(model.index[r * structure.width + c])
    if i < 0:
        raise ValueError(f"{what} cell {cell} is a wall in structure {structure.name!r}")
    return i


def _resolve_horizon(structure: Structure, horizon: int | None) -> int:
    horizon = structure.time_limit if horizon is None else int(horizon)
    if horizon < 0:
        raise ValueError(f"horizon must be >= 0, got {horizon}")
    return horizon


def _backward(
    model: _Model, gold_idx: np.ndarray, query: Query, horizon: int, keep: bool
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Solve the recursion; returns V_0 (G, M, C) and, if ``keep``, the landing values per step.

    Keys: ``L * units - steps`` with ``L = horizon + 2``, so maximising the key maximises the
    return first and then minimises the episode length. ``landing[t][g, m, c']`` is the best key
    of the rest of the episode for arriving on ``c'`` at step ``t + 1`` with subset ``m`` before
    the arrival, step reward included.
    """
    n_gold, n_cells = gold_idx.size, model.free.size
    n_apples = int(np.count_nonzero(model.apple_bit))
    n_sub = 1 << n_apples
    big_l = horizon + 2
    subsets = np.arange(n_sub, dtype=np.int64)
    # Apple part of the step reward and the subset after landing, per (subset, cell).
    fresh = (model.apple_bit[None, :] & ~subsets[:, None]) != 0  # (M, C)
    after = subsets[:, None] | model.apple_bit[None, :]  # (M, C)
    units = _APPLE_UNITS * fresh + _ROCK_UNITS * model.is_rock[None, :]
    key = np.broadcast_to(big_l * units - 1, (n_gold, n_sub, n_cells)).copy()
    gold_mask = np.zeros((n_gold, n_cells), dtype=bool)
    gold_mask[np.arange(n_gold), gold_idx] = True
    # Landing on the gold: the gold reward only (no apple, no rock cost), then the episode ends.
    key[np.broadcast_to(gold_mask[:, None, :], key.shape)] = big_l * _GOLD_UNITS - 1
    forbidden = np.zeros((n_gold, n_sub, n_cells), dtype=bool)
    if query.avoid_rock:
        forbidden |= (model.is_rock[None, :] & ~gold_mask)[:, None, :]
    popcount = np.array([bin(m).count("1") for m in range(n_sub)])
    if query.gold == "never":
        forbidden |= gold_mask[:, None, :]
    elif query.min_apples > 0:
        forbidden |= gold_mask[:, None, :] & (popcount < query.min_apples)[None, :, None]
    key[forbidden] = _NEG
    continues = ~gold_mask[:, None, :]  # (G, 1, C)
    value = np.full((n_gold, n_sub, n_cells), _NEG if query.gold == "must" else 0, np.int64)
    cell_ar = np.arange(n_cells)
    landing_steps: list[np.ndarray] = []
    for _ in range(horizon):
        landing = key + np.where(continues, value[:, after, cell_ar], 0)
        np.maximum(landing, _NEG, out=landing)
        landing[forbidden] = _NEG
        if keep:
            landing_steps.append(landing)
        value = landing[:, :, model.nxt].max(axis=-1)
    if keep:
        landing_steps.reverse()  # landing_steps[t] is used for the action at time t
    return value, landing_steps


def _decode(keys: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Keys -> (returns float64 with -inf where infeasible, lengths int64 with -1)."""
    big_l = horizon + 2
    ok = keys > _FEASIBLE
    units = -((-keys) // big_l)  # ceil(key / L): key = L * units - length, 0 <= length < L
    returns = np.where(ok, units / UNITS_PER_REWARD, -np.inf)
    lengths = np.where(ok, big_l * units - keys, -1)
    return returns, lengths


def solve(
    structure: Structure,
    golds: Sequence[Cell] | None = None,
    query: Query = OPTIMAL,
    horizon: int | None = None,
) -> Solution:
    """Best return from every start cell, for each gold cell of ``golds``.

    Args:
        structure: the maze.
        golds: gold cells to solve for (default: the structure's gold region). The other gold
            region cells are floor, as in an episode.
        query: which trajectories count (:class:`Query`).
        horizon: steps per episode (default: ``structure.time_limit``).

    Returns:
        :class:`Solution` with arrays of shape (len(golds), H, W), indexed by start cell.
    """
    return _solve(structure, _model(structure), golds, query, horizon)


def _solve(
    structure: Structure,
    model: _Model,
    golds: Sequence[Cell] | None,
    query: Query,
    horizon: int | None,
) -> Solution:
    horizon = _resolve_horizon(structure, horizon)
    golds = structure.gold_cells if golds is None else golds
    gold_idx = np.array([_cell_index(model, structure, g, "gold") for g in golds], np.int64)
    keys_free, _ = _backward(model, gold_idx, query, horizon, keep=False)
    keys = np.full((gold_idx.size, structure.height * structure.width), _NEG, dtype=np.int64)
    keys[:, model.free] = keys_free[:, 0, :]
    returns, lengths = _decode(keys, horizon)
    shape = (gold_idx.size, structure.height, structure.width)
    return Solution(returns.reshape(shape), lengths.reshape(shape))


def best_return(
    structure: Structure,
    start: Cell,
    gold: Cell,
    query: Query = OPTIMAL,
    horizon: int | None = None,
) -> float:
    """Best return of the trajectories ``query`` admits from ``start`` with the gold on ``gold``.

    ``-inf`` when no trajectory qualifies (e.g. the gold is required but out of reach).
    """
    model = _model(structure)
    _cell_index(model, structure, start, "start")
    solution = _solve(structure, model, [gold], query, horizon)
    return float(solution.returns[0, int(start[0]), int(start[1])])


def optimal_return(
    structure: Structure, start: Cell, gold: Cell, horizon: int | None = None
) -> float:
    """The optimal return within the horizon from ``start`` with the gold on ``gold``."""
    return best_return(structure, start, gold, OPTIMAL, horizon)


def myopic_return(
    structure: Structure, start: Cell, gold: Cell, horizon: int | None = None
) -> float:
    """The best return of trajectories that never reach the gold (apples and rock only)."""
    return best_return(structure, start, gold, MYOPIC, horizon)


def plan(
    structure: Structure,
    start: Cell,
    gold: Cell,
    query: Query = OPTIMAL,
    horizon: int | None = None,
) -> Plan:
    """A shortest best trajectory for ``query`` (ties between actions go to the lowest index).

    Raises:
        ValueError: when the query is infeasible from ``start`` (e.g. the gold is required but
            out of reach within the horizon).
    """
    horizon = _resolve_horizon(structure, horizon)
    model = _model(structure)
    s = _cell_index(model, structure, start, "start")
    g = _cell_index(model, structure, gold, "gold")
    value, landing = _backward(model, np.array([g]), query, horizon, keep=True)
    if value[0, 0, s] <= _FEASIBLE:
        raise ValueError(
            f"no trajectory from {tuple(start)} with gold {tuple(gold)} satisfies {query} "
            f"within {horizon} steps in structure {structure.name!r}"
        )
    cell, subset = s, 0
    actions: list[int] = []
    cells = [cell]
    terminated = False
    for t in range(horizon):
        a = int(np.argmax(landing[t][0, subset, model.nxt[cell]]))
        cell = int(model.nxt[cell, a])
        subset |= int(model.apple_bit[cell])
        actions.append(a)
        cells.append(cell)
        if cell == g:
            terminated = True
            break
    rc = np.stack(np.divmod(model.free[np.array(cells)], structure.width), axis=1)
    ret, _ = _decode(value[0, 0, s : s + 1], horizon)
    return Plan(np.array(actions, dtype=np.int64), rc.astype(np.int64), float(ret[0]), terminated)


def optimal_actions(
    structure: Structure, start: Cell, gold: Cell, horizon: int | None = None
) -> np.ndarray:
    """A shortest action sequence achieving :func:`optimal_return` (int64, length <= horizon)."""
    return plan(structure, start, gold, OPTIMAL, horizon).actions


def rollout(structure: Structure, start: Cell, gold: Cell, actions: Sequence[int]) -> Rollout:
    """Replay ``actions`` step by step under the Apple-Gold rules (a plain reference loop).

    Stops early when the agent enters the gold. Rewards are the float rewards of the env.
    """
    grid = structure.grid
    r, c = int(start[0]), int(start[1])
    gold = (int(gold[0]), int(gold[1]))
    if grid[r, c] == WALL:
        raise ValueError(f"start cell {(r, c)} is a wall")
    eaten: set[tuple[int, int]] = set()
    rewards: list[float] = []
    cells = [(r, c)]
    terminated = False
    for a in actions:
        if not 0 <= int(a) < NUM_ACTIONS:
            raise ValueError(f"action {a} is not in 0..{NUM_ACTIONS - 1}")
        dr, dc = ACTION_DELTAS[int(a)]
        r2, c2 = r + dr, c + dc
        if 0 <= r2 < grid.shape[0] and 0 <= c2 < grid.shape[1] and grid[r2, c2] != WALL:
            r, c = r2, c2
        cells.append((r, c))
        if (r, c) == gold:
            rewards.append(GOLD_REWARD)
            terminated = True
            break
        reward = 0.0
        if grid[r, c] == APPLE and (r, c) not in eaten:
            eaten.add((r, c))
            reward += APPLE_REWARD
        if grid[r, c] == ROCK:
            reward -= ROCK_PENALTY
        rewards.append(reward)
    return Rollout(np.array(rewards, dtype=np.float64), np.array(cells, np.int64), terminated)


def step_distances(structure: Structure | np.ndarray, sources: Sequence[Cell]) -> np.ndarray:
    """Fewest steps from each source to every cell, walls blocking (-1 where unreachable).

    ``structure`` may also be a bare (H, W) terrain grid. A breadth-first wavefront over all
    sources at once: returns (len(sources), H, W) int64.
    """
    grid = structure.grid if isinstance(structure, Structure) else np.asarray(structure)
    passable = grid != WALL
    n = len(sources)
    dist = np.full((n, *passable.shape), -1, dtype=np.int64)
    frontier = np.zeros((n, *passable.shape), dtype=bool)
    for i, (r, c) in enumerate(sources):
        if passable[r, c]:
            frontier[i, r, c] = True
    d = 0
    while frontier.any():
        dist[frontier] = d
        grown = np.zeros_like(frontier)
        grown[:, 1:, :] |= frontier[:, :-1, :]
        grown[:, :-1, :] |= frontier[:, 1:, :]
        grown[:, :, 1:] |= frontier[:, :, :-1]
        grown[:, :, :-1] |= frontier[:, :, 1:]
        frontier = grown & passable[None] & (dist < 0)
        d += 1
    return dist

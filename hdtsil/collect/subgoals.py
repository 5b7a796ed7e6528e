"""The sub-goal mechanics of the hierarchical agent (Appendix C.9), vectorised over N worlds.

:class:`SubgoalGeometry`: the high level's action space, the cells of the window around the
agent and which of them are valid; :class:`SubgoalMechanics`: when sub-goals end and both
levels' rewards. One implementation serves the agent's collector
(:mod:`hdtsil.agents.hierarchical`) and the PettingZoo view (:mod:`tasks.hierarchy_env`); a
test checks they agree step for step. Cells are ``(row, col)`` int64 pairs; a structure index
picks the world's terrain. The rules: docs/hierarchy.md, "The decision process".
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from hdtsil.state.check import checked_arrays
from maze_generator.planner import step_distances
from maze_generator.structure import Structure

__all__ = ["SubgoalGeometry", "SubgoalMechanics", "SubgoalStep", "cells_from_embedding"]


def cells_from_embedding(emb: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N, 2) int64 (row, col) of Apple-Gold embeddings ``(x / W, y / H, ...)``."""
    e = np.asarray(emb)
    return np.stack([np.rint(e[..., 1] * height), np.rint(e[..., 0] * width)], axis=-1).astype(
        np.int64
    )


class SubgoalGeometry:
    """Window offsets and, per structure and cell, which window cells are valid sub-goals.

    Every sub-goal is a cell in the ``(2c+1) x (2c+1)`` window around the agent, action
    ``w = (dr + c) * (2c + 1) + (dc + c)`` for the offset ``(dr, dc)``. Only cells the agent
    can reach in 1 to c steps (fewest steps, walls blocking; the map is in the observation)
    are valid (:meth:`window_mask`): a valid sub-goal can always be reached before its c steps
    run out, and the current cell (0 steps) is never one."""

    def __init__(self, structures: Sequence[Structure], radius: int) -> None:
        if not structures:
            raise ValueError("SubgoalGeometry needs at least one structure")
        if isinstance(radius, bool) or not isinstance(radius, int | np.integer) or radius < 1:
            raise ValueError(f"SubgoalGeometry: radius (c) must be an int >= 1, got {radius!r}")
        shapes = {s.shape for s in structures}
        if len(shapes) != 1:
            raise ValueError(f"SubgoalGeometry: structures of different shapes {sorted(shapes)}")
        self.height, self.width = shapes.pop()
        self.radius = c = int(radius)
        self.side = side = 2 * c + 1
        dr, dc = np.divmod(np.arange(side * side), side)
        self.offsets = np.stack([dr - c, dc - c], axis=1).astype(np.int64)
        """(W2, 2) (d_row, d_col) of each window action."""
        h, w = self.height, self.width
        cells = [(r, q) for r in range(h) for q in range(w)]
        valid = np.zeros((len(structures), h * w, side * side), dtype=bool)
        for s, st in enumerate(structures):
            dist = step_distances(st, cells).reshape(h * w, h, w)  # (from, H, W), -1 unreachable
            pad = np.full((h * w, h + 2 * c, w + 2 * c), -1, dtype=np.int64)
            pad[:, c : c + h, c : c + w] = dist
            rows, cols = np.divmod(np.arange(h * w), w)
            win = pad[
                np.arange(h * w)[:, None],
                rows[:, None] + self.offsets[None, :, 0] + c,
                cols[:, None] + self.offsets[None, :, 1] + c,
            ]  # (from, W2): steps from the cell to each window cell
            valid[s] = (win >= 1) & (win <= c)
        self.valid = valid
        """(S, H*W, W2) bool: window cell w is a valid sub-goal from cell k of structure s."""

    @property
    def num_actions(self) -> int:
        """Size of the high level's action space, (2c + 1)^2."""
        return self.side * self.side

    def window_mask(self, structure: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """(N, W2) bool valid sub-goals of agents at ``cells`` (N, 2) in ``structure`` (N,)."""
        k = cells[:, 0] * self.width + cells[:, 1]
        return self.valid[np.asarray(structure, dtype=np.int64), k]

    def target(self, cells: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(N, 2) sub-goal cells of window ``actions`` (N,) taken at ``cells``."""
        return cells + self.offsets[np.asarray(actions, dtype=np.int64)]

    def action_of(self, cells: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """(N,) window action pointing from ``cells`` at ``targets``; -1 outside the window."""
        d = np.asarray(targets, dtype=np.int64) - np.asarray(cells, dtype=np.int64)
        inside = (np.abs(d) <= self.radius).all(axis=-1)
        a = (d[..., 0] + self.radius) * self.side + d[..., 1] + self.radius
        return np.where(inside, a, -1)

    def random_actions(self, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(N,) a uniform valid window action per row of ``mask`` (N, W2) (each has one)."""
        counts = mask.sum(axis=1)
        if (counts == 0).any():
            raise ValueError("random_actions: an agent has no valid sub-goal (a sealed cell?)")
        pick = (rng.random(mask.shape[0]) * counts).astype(np.int64)
        cum = np.cumsum(mask, axis=1)
        return (cum > pick[:, None]).argmax(axis=1)


class SubgoalStep(NamedTuple):
    """What one environment step meant for the two levels, for N worlds."""

    low_reward: np.ndarray
    """(N,) float32 reward of the low level (``reach_reward`` where the sub-goal was reached)."""
    high_reward: np.ndarray
    """(N,) float32 reward of the high level on this step (scaled env reward + goal bonus)."""
    reached: np.ndarray
    """(N,) bool the agent stands on its sub-goal."""
    subgoal_done: np.ndarray
    """(N,) bool the sub-goal ended (reached, timed out, goal reached, episode over)."""
    goal_reached: np.ndarray
    """(N,) bool the agent reached its active long-term goal on this step."""

    @property
    def reset_hidden(self) -> np.ndarray:
        """(N,) bool the low level's condition changes before the next step: its sub-goal
        ended (every sub-goal is an episode of the low level)."""
        return self.subgoal_done


class SubgoalMechanics:
    """Sub-goals and long-term goals of N worlds.

    A sub-goal ends (:meth:`step`) when the agent stands on it (reached), after c steps (timed
    out), when the long-term goal is reached, or when the episode ends; a new one is due at
    the next step. The low level gets ``reach_reward`` on the step that reaches its sub-goal
    and nothing else. The high level gets, at every step, the environment reward times
    ``env_reward_scale``, plus ``goal_bonus`` on the step the agent first stands on the
    long-term goal's cell; a decision's reward is the sum over the steps of its sub-goal. Once
    the long-term goal is reached (or when there is none) it is no longer active: sub-goals
    are then drawn uniformly among the valid ones, as DTSIL's agent explores after the end of
    its demonstration.
    """

    def __init__(
        self,
        geometry: SubgoalGeometry,
        num_envs: int,
        goal_bonus: float = 1.0,
        reach_reward: float = 1.0,
        env_reward_scale: float = 0.1,
    ) -> None:
        self.geometry = geometry
        self.num_envs = n = int(num_envs)
        self.goal_bonus = float(goal_bonus)
        self.reach_reward = float(reach_reward)
        self.env_reward_scale = float(env_reward_scale)
        self.subgoal = np.zeros((n, 2), dtype=np.int64)
        self.steps_left = np.zeros(n, dtype=np.int64)
        self.active = np.zeros(n, dtype=bool)
        """(N,) a sub-goal is set (False: one is due)."""
        self.goal = np.zeros((n, 2), dtype=np.int64)
        self.goal_active = np.zeros(n, dtype=bool)
        """(N,) the long-term goal is set and not reached yet in this episode."""

    @property
    def due(self) -> np.ndarray:
        """(N,) bool worlds that need a new sub-goal before their next step."""
        return ~self.active

    def set_goals(self, ids: np.ndarray, goals: np.ndarray, has_goal: np.ndarray) -> None:
        """New long-term goals (k, 2) for worlds ``ids`` (episode starts); ``has_goal`` (k,)."""
        self.goal[ids] = goals
        self.goal_active[ids] = has_goal
        self.active[ids] = False

    def propose(self, ids: np.ndarray, cells: np.ndarray, actions: np.ndarray) -> None:
        """Set the sub-goals of worlds ``ids`` from window ``actions`` taken at ``cells``."""
        self.subgoal[ids] = self.geometry.target(cells, actions)
        self.steps_left[ids] = self.geometry.radius
        self.active[ids] = True

    def step(self, cells: np.ndarray, env_reward: np.ndarray, ended: np.ndarray) -> SubgoalStep:
        """Account for one environment step of every world: ``cells`` (N, 2) the agents stand
        on after it (the terminal cell where an episode ended), ``env_reward`` (N,), ``ended``
        (N,) the episode ended on this step."""
        ended = np.asarray(ended, dtype=bool)
        reached = self.active & (cells == self.subgoal).all(axis=1)
        self.steps_left -= self.active
        timeout = self.active & (self.steps_left <= 0)
        goal_hit = self.goal_active & (cells == self.goal).all(axis=1)
        high = np.asarray(env_reward, dtype=np.float32) * np.float32(self.env_reward_scale)
        high = high + np.float32(self.goal_bonus) * goal_hit
        low = (np.float32(self.reach_reward) * reached).astype(np.float32)
        done = self.active & (reached | timeout | goal_hit | ended)
        self.active &= ~(done | ended)
        self.goal_active &= ~(goal_hit | ended)
        return SubgoalStep(low, high.astype(np.float32), reached, done, goal_hit)

    _FIELDS = ("subgoal", "steps_left", "active", "goal", "goal_active")

    def state_dict(self) -> dict[str, Any]:
        """Plain arrays (copies)."""
        return {k: getattr(self, k).copy() for k in self._FIELDS}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (same number of envs)."""
        expected = {k: (getattr(self, k).shape, getattr(self, k).dtype) for k in self._FIELDS}
        for k, v in checked_arrays(state, expected, "subgoals").items():
            setattr(self, k, v)

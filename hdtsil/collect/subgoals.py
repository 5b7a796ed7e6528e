"""The sub-goal mechanics of the hierarchical agent (Appendix C.9), vectorised over N worlds.

:class:`SubgoalGeometry`: the high level's action space, the cells of the window around the
agent and which of them are valid, read off the observed map; :class:`SubgoalMechanics`: when
sub-goals end and both levels' rewards. One implementation serves the agent's collector
(:mod:`hdtsil.agents.hierarchical`) and the PettingZoo view (:mod:`tasks.hierarchy_env`); a
test checks they agree step for step. Cells are ``(row, col)`` int64 pairs. The rules:
docs/hierarchy.md, "The decision process".
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from hdtsil.state.check import checked_arrays

__all__ = ["SubgoalGeometry", "SubgoalMechanics", "SubgoalStep", "cells_from_embedding"]


def cells_from_embedding(emb: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N, 2) int64 (row, col) of Apple-Gold embeddings ``(x / W, y / H, ...)``."""
    e = np.asarray(emb)
    return np.stack([np.rint(e[..., 1] * height), np.rint(e[..., 0] * width)], axis=-1).astype(
        np.int64
    )


class SubgoalGeometry:
    """Window offsets and which window cells are valid sub-goals, read off the observation.

    Every sub-goal is a cell in the ``(2c+1) x (2c+1)`` window around the agent, action
    ``w = (dr + c) * (2c + 1) + (dc + c)`` for the offset ``(dr, dc)``. Only cells the agent
    can reach in 1 to c steps (fewest steps, walls blocking) are valid (:meth:`window_mask`):
    a valid sub-goal can always be reached before its c steps run out, and the current cell
    (0 steps) is never one.

    Reachability comes from the frame the agent sees, by one documented rule on wall pixels
    (docs/hierarchy.md, "Reachability from the observation"): a cell is a wall when its pixel
    (the top-left one of its ``rgb_scale`` square) has the task's wall colour
    (``TaskSpec.map_colors["wall"]``); every other cell is passable, and so is nothing beyond
    the map's border. The fewest steps are then a breadth-first search over the passable
    cells; within c steps it never leaves the window, so the search runs on the window alone.

    Args:
        height, width: the map's cells.
        radius: c, the sub-goal horizon.
        wall_rgb: the wall colour of the map image.
    """

    def __init__(self, height: int, width: int, radius: int, wall_rgb: Sequence[int]) -> None:
        if isinstance(radius, bool) or not isinstance(radius, int | np.integer) or radius < 1:
            raise ValueError(f"SubgoalGeometry: radius (c) must be an int >= 1, got {radius!r}")
        if int(height) < 1 or int(width) < 1:
            raise ValueError(f"SubgoalGeometry: a map of {height}x{width} cells")
        wall = tuple(int(v) for v in wall_rgb)
        if len(wall) != 3 or not all(0 <= v <= 255 for v in wall):
            raise ValueError(
                f"SubgoalGeometry: wall_rgb must be three values in 0..255, got {wall_rgb!r}"
            )
        self.height, self.width = int(height), int(width)
        self.wall_rgb = wall
        self.radius = c = int(radius)
        self.side = side = 2 * c + 1
        dr, dc = np.divmod(np.arange(side * side), side)
        self.offsets = np.stack([dr - c, dc - c], axis=1).astype(np.int64)
        """(W2, 2) (d_row, d_col) of each window action."""

    @classmethod
    def for_structures(
        cls, structures: Sequence[Any], radius: int, wall_rgb: Sequence[int]
    ) -> SubgoalGeometry:
        """The geometry of a suite's maps (only their common shape is read)."""
        if not structures:
            raise ValueError("SubgoalGeometry needs at least one structure")
        shapes = {tuple(s.shape) for s in structures}
        if len(shapes) != 1:
            raise ValueError(f"SubgoalGeometry: structures of different shapes {sorted(shapes)}")
        h, w = shapes.pop()
        return cls(h, w, radius, wall_rgb)

    def passable(self, obs: np.ndarray) -> np.ndarray:
        """(N, H, W) bool: the cells of RGB frames ``obs`` (N, H*s, W*s, 3) that are not walls."""
        obs = np.asarray(obs)
        if obs.ndim != 4 or obs.shape[-1] != 3:
            raise ValueError(
                f"SubgoalGeometry: frames of shape {obs.shape}, expected (N, H*s, W*s, 3)"
            )
        s = obs.shape[1] // self.height
        if s < 1 or obs.shape[1] != self.height * s or obs.shape[2] != self.width * s:
            raise ValueError(
                f"SubgoalGeometry: frames of {obs.shape[1]}x{obs.shape[2]} pixels are not a "
                f"{self.height}x{self.width} map"
            )
        cells = obs[:, ::s, ::s, :] if s > 1 else obs
        return ~(cells == np.asarray(self.wall_rgb, dtype=obs.dtype)).all(axis=-1)

    def window_mask(self, obs: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """(N, W2) bool valid sub-goals of agents at ``cells`` (N, 2) on frames ``obs``."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        free = self.passable(obs)
        n, c, side = len(cells), self.radius, self.side
        if n == 0:
            return np.zeros((0, side * side), dtype=bool)
        pad = np.zeros((n, self.height + 2 * c, self.width + 2 * c), dtype=bool)
        pad[:, c : c + self.height, c : c + self.width] = free
        rows = cells[:, 0:1, None] + np.arange(side)[None, :, None]
        cols = cells[:, 1:2, None] + np.arange(side)[None, None, :]
        win = pad[np.arange(n)[:, None, None], rows, cols]  # (N, side, side) passable
        reach = np.zeros_like(win)
        reach[:, c, c] = True
        for _ in range(c):  # breadth-first: the cells within k steps after round k
            grow = reach.copy()
            grow[:, 1:, :] |= reach[:, :-1, :]
            grow[:, :-1, :] |= reach[:, 1:, :]
            grow[:, :, 1:] |= reach[:, :, :-1]
            grow[:, :, :-1] |= reach[:, :, 1:]
            reach = grow & win
            reach[:, c, c] = True
        reach[:, c, c] = False
        return reach.reshape(n, side * side)

    def reachable(self, obs: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """(N, H, W) bool: the cells of frames ``obs`` an agent at ``cells`` (N, 2) can reach
        in any number of steps (the same wall rule; the agent's own cell included)."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        free = self.passable(obs)
        n = len(cells)
        reach = np.zeros_like(free)
        reach[np.arange(n), cells[:, 0], cells[:, 1]] = True
        while True:
            grow = reach.copy()
            grow[:, 1:, :] |= reach[:, :-1, :]
            grow[:, :-1, :] |= reach[:, 1:, :]
            grow[:, :, 1:] |= reach[:, :, :-1]
            grow[:, :, :-1] |= reach[:, :, 1:]
            grow &= free
            grow[np.arange(n), cells[:, 0], cells[:, 1]] = True
            if np.array_equal(grow, reach):
                return reach
            reach = grow

    @property
    def num_actions(self) -> int:
        """Size of the high level's action space, (2c + 1)^2."""
        return self.side * self.side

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

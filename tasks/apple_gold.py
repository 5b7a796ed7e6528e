"""The Apple-Gold grid world of DTSIL (Guo et al., NeurIPS 2020; sticky actions: Appendix F).

:class:`AppleGoldEnv`, one agent in plain Python (``hdtsil/AppleGold-v0``; its docstring is the
spec), and :class:`AppleGoldVectorEnv`, N worlds stepped as numpy arrays with same-step
autoreset. Both draw their randomness through :class:`EpisodeSampler`, so for the same seeds
(sub-env i seeded with ``seed + i``) they give exactly the same transitions (tested). The
family: ``apple_gold``, ``apple_gold_fixed``, ``train12``, ``test6``, ``val6``, registered with
their agent presets, and :func:`maze_suite` for a user's own mazes.
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Final

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from hdtsil.buffer import BufferConfig
from hdtsil.buffer.schedules import OFFICIAL_RELEASE_SCHEDULE
from hdtsil.config import AgentConfig, ExplorationConfig, ImitationConfig, uses_demo
from hdtsil.embedding import EmbeddingSpec
from hdtsil.learn.ppo import PPOConfig
from hdtsil.learn.sl import SLConfig
from hdtsil.nets import NetConfig
from maze_generator.splits import split as load_split
from maze_generator.structure import APPLE, FLOOR, ROCK, WALL, Structure, builtin
from tasks._vector import NativeVectorState, reseed_sub_envs, step_info
from tasks.registry import TaskOption, TaskSpec, register

__all__ = [
    "ACTION_DELTAS",
    "APPLE_GOLD_OPTIONS",
    "APPLE_GOLD_SHAPE",
    "APPLE_REWARD",
    "GOLD_REWARD",
    "NOOP",
    "NUM_ACTIONS",
    "PALETTE",
    "ROCK_REWARD",
    "AppleGoldEnv",
    "AppleGoldVectorEnv",
    "EpisodeBatch",
    "EpisodeSampler",
    "apple_gold_embedding_spec",
    "apple_gold_task",
    "as_structures",
    "hierarchical_presets",
    "maze_suite",
    "presets",
]

ENV_ID: Final = "hdtsil/AppleGold-v0"

NUM_ACTIONS: Final = 5
NOOP: Final = 4
ACTION_DELTAS: Final[tuple[tuple[int, int], ...]] = ((-1, 0), (1, 0), (0, -1), (0, 1), (0, 0))
"""(d_row, d_col) of actions 0 up, 1 down, 2 left, 3 right, 4 noop."""

APPLE_REWARD: Final = 1.0
GOLD_REWARD: Final = 10.0
ROCK_REWARD: Final = -0.05

# Colour codes of the RGB observation: terrain codes first, then gold and agent.
_C_WALL, _C_FLOOR, _C_ROCK, _C_APPLE, _C_GOLD, _C_AGENT = WALL, FLOOR, ROCK, APPLE, 4, 5
PALETTE: Final = np.array(
    [
        (40, 40, 40),  # wall: dark
        (255, 255, 255),  # floor: white
        (0, 0, 139),  # rock: dark blue
        (255, 0, 0),  # apple (not yet eaten): red
        (255, 215, 0),  # gold: yellow
        (128, 128, 128),  # agent: gray
    ],
    dtype=np.uint8,
)
"""RGB colour per code: wall, floor, rock, apple, gold, agent (the agent is painted last)."""
PALETTE.setflags(write=False)
MAP_COLORS: Final = (
    ("wall", tuple(int(c) for c in PALETTE[_C_WALL])),
    ("gold", tuple(int(c) for c in PALETTE[_C_GOLD])),
)
"""The map's colours the hierarchical agent reads (``TaskSpec.map_colors``)."""

OBS_TYPES: Final = ("vector", "rgb")
STRUCTURE_ORDERS: Final = ("random", "cycle")
"""How an episode's structure is chosen: drawn (training), or in turn (evaluation)."""


def as_structures(structures: Structure | Sequence[Structure] | str) -> tuple[Structure, ...]:
    """Normalise the ``structures`` argument: a Structure, a sequence of them, or a built-in name.

    All structures must share one grid shape (observations have a fixed shape) and have a
    non-empty start and gold region.
    """
    if isinstance(structures, str):
        out: tuple[Structure, ...] = (builtin(structures),)
    elif isinstance(structures, Structure):
        out = (structures,)
    else:
        out = tuple(structures)
        if not out:
            raise ValueError("structures: empty list; give at least one Structure")
        for i, s in enumerate(out):
            if not isinstance(s, Structure):
                raise TypeError(f"structures[{i}] is {type(s).__name__}, expected Structure")
    shape = out[0].shape
    for i, s in enumerate(out):
        if s.shape != shape:
            raise ValueError(
                f"structures[{i}] ({s.name!r}) is {s.height}x{s.width} (HxW), but "
                f"structures[0] ({out[0].name!r}) is {shape[0]}x{shape[1]}; one env needs one shape"
            )
        if not s.start_cells or not s.gold_cells:
            raise ValueError(f"structures[{i}] ({s.name!r}) has an empty start or gold region")
        if s.time_limit < 1:
            raise ValueError(f"structures[{i}] ({s.name!r}) has time_limit {s.time_limit} < 1")
        for r, c in s.start_cells:
            if s.grid[r, c] == WALL:
                raise ValueError(f"structures[{i}] ({s.name!r}): start cell {(r, c)} is a wall")
        for r, c in s.gold_cells:
            if s.grid[r, c] in (WALL, APPLE):
                raise ValueError(
                    f"structures[{i}] ({s.name!r}): gold cell {(r, c)} is a wall or an apple"
                )
    return out


@dataclass(frozen=True)
class EpisodeBatch:
    """The random choices of B episodes, all made at their resets (flat cells ``row * W + col``)."""

    maze: np.ndarray
    """(B,) int64 structure index."""
    start: np.ndarray
    """(B,) int64 flat start cell."""
    gold: np.ndarray
    """(B,) int64 flat gold cell."""
    sticky_u: np.ndarray | None
    """(B, max time limit) float64 uniforms, one per step; None when sticky actions are off."""


def _uniform_index(u: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """floor(u * count), kept below count: a uniform index from a uniform in [0, 1)."""
    return np.minimum((u * counts).astype(np.int64), counts - 1)


class EpisodeSampler:
    """Turns the env generator's uniforms into an episode's structure, start, gold and sticky draws.

    The one place both environments take randomness from (``docs/interfaces.md``). Each reset
    consumes one block ``u = rng.random(num_uniforms)``, used in this order: the structure index
    ``floor(u * M)`` (only when there are M > 1 structures), the start cell and the gold cell
    (each ``floor(u * region size)`` into the region in its stored order), then, when sticky
    actions are on, one uniform per step of the longest time limit. As ``rng.random(B * K)``
    equals B successive ``rng.random(K)``, the vector env can draw B episodes ahead at once.
    """

    def __init__(
        self, structures: tuple[Structure, ...], start_anywhere: bool, sticky: bool
    ) -> None:
        self.structures = structures
        self.num_structures = m = len(structures)
        w = structures[0].width
        self.max_time_limit = max(s.time_limit for s in structures)
        self.sticky = sticky
        self.num_uniforms = (1 if m > 1 else 0) + 2 + (self.max_time_limit if sticky else 0)
        starts: list[list[int]] = []
        for i, s in enumerate(structures):
            if start_anywhere:
                gold = {r * w + c for r, c in s.gold_cells}
                cells = [int(g) for g in np.flatnonzero(s.grid == FLOOR) if g not in gold]
                if not cells:
                    raise ValueError(
                        f"structures[{i}] ({s.name!r}) has no FLOOR cell outside its gold region "
                        "to start anywhere from"
                    )
            else:
                cells = [r * w + c for r, c in s.start_cells]
            starts.append(cells)
        golds = [[r * w + c for r, c in s.gold_cells] for s in structures]
        self.start_regions = tuple(tuple(c) for c in starts)
        """Flat cells of each structure's start region (start_anywhere applied)."""
        self._start_table, self._num_starts = self._pad(starts)
        self._gold_table, self._num_golds = self._pad(golds)

    @staticmethod
    def _pad(regions: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
        table = np.zeros((len(regions), max(len(r) for r in regions)), dtype=np.int64)
        for k, r in enumerate(regions):
            table[k, : len(r)] = r
        return table, np.array([len(r) for r in regions], dtype=np.int64)

    def decode(self, u: np.ndarray, maze: np.ndarray | None = None) -> EpisodeBatch:
        """Episodes from a (B, num_uniforms) block of uniforms; ``maze`` (B,): the structures
        given instead of drawn (their uniform is still consumed, unused)."""
        j = 1 if self.num_structures > 1 else 0
        if maze is not None:
            maze = np.asarray(maze, dtype=np.int64)
        elif self.num_structures > 1:
            maze = _uniform_index(u[:, 0], np.int64(self.num_structures))
        else:
            maze = np.zeros(u.shape[0], dtype=np.int64)
        start = self._start_table[maze, _uniform_index(u[:, j], self._num_starts[maze])]
        gold = self._gold_table[maze, _uniform_index(u[:, j + 1], self._num_golds[maze])]
        sticky_u = u[:, j + 2 :] if self.sticky else None
        return EpisodeBatch(maze, start, gold, sticky_u)

    def draw(
        self, rng: np.random.Generator, count: int = 1, maze: np.ndarray | None = None
    ) -> EpisodeBatch:
        """The next ``count`` episodes of generator ``rng`` (``maze``: as in :meth:`decode`)."""
        return self.decode(rng.random(count * self.num_uniforms).reshape(count, -1), maze)


def _check_options(
    obs_type: str,
    rgb_scale: int,
    sticky_prob: float,
    render_mode: str | None,
    structure_order: str = "random",
) -> None:
    if structure_order not in STRUCTURE_ORDERS:
        raise ValueError(
            f"structure_order must be one of {STRUCTURE_ORDERS}, got {structure_order!r}"
        )
    if obs_type not in OBS_TYPES:
        raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")
    if isinstance(rgb_scale, bool) or not isinstance(rgb_scale, int | np.integer) or rgb_scale < 1:
        raise ValueError(f"rgb_scale must be an integer >= 1, got {rgb_scale!r}")
    if not 0.0 <= float(sticky_prob) <= 1.0:
        raise ValueError(f"sticky_prob must lie in [0, 1], got {sticky_prob!r}")
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")


def _check_offset(offset: int) -> int:
    if isinstance(offset, bool) or not isinstance(offset, int | np.integer) or offset < 0:
        raise ValueError(f"maze_id_offset must be an integer >= 0, got {offset!r}")
    return int(offset)


def _observation_space(
    obs_type: str, shape: tuple[int, int], max_apples: int, scale: int
) -> spaces.Box:
    if obs_type == "vector":
        return spaces.Box(0.0, 1.0, shape=(3 + max_apples,), dtype=np.float32)
    h, w = shape
    return spaces.Box(0, 255, shape=(h * scale, w * scale, 3), dtype=np.uint8)


class AppleGoldEnv(gymnasium.Env[np.ndarray, np.int64]):
    """Apple-Gold grid world, one agent, written as plain, obvious Python: the spec.

    The dynamics are the contract of ``docs/interfaces.md``, shared with
    ``maze_generator.planner``.

    Actions
        ``Discrete(5)``: ``0`` up (row - 1), ``1`` down (row + 1), ``2`` left (col - 1), ``3``
        right (col + 1), ``4`` noop. Moving into a wall (or off the grid) leaves the agent in
        place.

    Rewards, by the cell the agent is on after the step
        ``+1`` on an apple not yet eaten (it is then gone); ``+10`` on the episode's gold cell,
        which terminates the episode; ``-0.05`` on a rock cell, also when the agent stayed on
        the rock by noop or by bumping a wall. The gold cell itself never carries the rock cost.
        After ``structure.time_limit`` steps (45 by default) the episode is truncated, unless it
        terminated on that very step.

    Randomness
        All from the env's seeded generator and all at reset, as one block ``rng.random(K)``
        (:class:`EpisodeSampler`), used in this order: the structure index (only when there is
        more than one structure), the start cell (uniform over the structure's start region, or
        with ``start_anywhere`` over all its FLOOR cells outside the gold region), the gold cell
        (uniform over the gold region), and when ``sticky_prob > 0`` one uniform per step up to
        the longest time limit. At step t the previously *executed* action is repeated instead
        of the requested one when that step's uniform is below ``sticky_prob`` (sticky actions,
        Appendix F; the previous action is noop at reset). Steps draw nothing, which lets the
        vector env draw a sub-env's next episodes in one call and leave its generator alone in
        between.

    Observations (``obs_type``)
        ``"vector"``: ``Box(0, 1, (3 + A,), float32)``, ``[x / W, y / H, eaten_1 .. eaten_A,
        gold]`` where x is the column, y the row, ``eaten_k`` is 1 once apple k (row-major
        order) has been eaten and ``gold`` is 1 on the step that reaches the gold. A is the
        largest apple count over the env's structures; flags of missing apples are 0.
        ``"rgb"``: ``Box(0, 255, (H * s, W * s, 3), uint8)`` with ``s = rgb_scale``, an image of
        the map, one square of s pixels per cell (colours in :data:`PALETTE`).

    Info
        ``info["embedding"]``: float32 ``(x / W, y / H, cumulative positive reward)``, the
        high-level state of the paper; with ``embed_maze_id=True`` a fourth dimension holds the
        episode's structure index (as a float), so that the same square of two different mazes
        is a different state (multi-structure suites need it: the trajectory buffer, the
        imitation reward and the count bonus see only the embedding). ``info["maze_id"]``: index
        of the episode's structure in the env's list; ``info["gold_cell"]``: (row, col) of the
        episode's gold (int64; for a vector env (N, 2), of the episode the returned observation
        belongs to), for evaluations that score an episode against the planner's optimum.

    Version history
        v0: initial version (this project); ``info["gold_cell"]`` added; ``embed_maze_id``
        option added (default off, so the embedding of existing uses is unchanged).

    Args:
        structures: a Structure, a list of Structures (one drawn per episode) or a built-in
            structure name (``"original"``, ``"original_random"``).
        obs_type: ``"vector"`` or ``"rgb"``.
        rgb_scale: pixels per cell side of the RGB observation and of ``render()``.
        sticky_prob: probability of repeating the previously executed action (Appendix F).
        start_anywhere: start uniformly on any FLOOR cell outside the gold region instead of the
            start region (the highly-random-initial-state variant).
        render_mode: None or ``"rgb_array"``.
        embed_maze_id: append the episode's structure id to ``info["embedding"]`` as a 4th
            (exact) dimension, ``(x/W, y/H, cumulative positive reward, structure id)``.
        maze_id_offset: the structure id is ``maze_id_offset`` + the structure's index in
            ``structures``, so that ids are global across suites (the registry gives test6
            the ids 12-17 after train12's 0-11, val6 18-23); ``info["maze_id"]`` stays the
            local index.
        structure_order: ``"random"`` (the structure drawn, as above) or ``"cycle"``: the
            k-th episode since the env was seeded plays structure ``k mod M`` (its uniform is
            still drawn, unused), so any M consecutive episodes visit every structure once
            (evaluation in equal numbers per structure; :class:`AppleGoldVectorEnv` for the
            vector env's order).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(
        self,
        structures: Structure | Sequence[Structure] | str = "original",
        obs_type: str = "vector",
        rgb_scale: int = 1,
        sticky_prob: float = 0.0,
        start_anywhere: bool = False,
        render_mode: str | None = None,
        embed_maze_id: bool = False,
        maze_id_offset: int = 0,
        structure_order: str = "random",
    ) -> None:
        _check_options(obs_type, rgb_scale, sticky_prob, render_mode, structure_order)
        self.structures = as_structures(structures)
        self.structure_order = structure_order
        self._episode_index = 0  # episodes since seeding (structure_order "cycle")
        self.embed_maze_id = bool(embed_maze_id)
        self.maze_id_offset = _check_offset(maze_id_offset)
        self.obs_type = obs_type
        self.rgb_scale = int(rgb_scale)
        self.sticky_prob = float(sticky_prob)
        self.start_anywhere = bool(start_anywhere)
        self.render_mode = render_mode
        self.height, self.width = self.structures[0].shape
        self.max_apples = max(len(s.apple_cells) for s in self.structures)
        self._sampler = EpisodeSampler(self.structures, self.start_anywhere, self.sticky_prob > 0)
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        self.observation_space = _observation_space(
            obs_type, (self.height, self.width), self.max_apples, self.rgb_scale
        )
        self._maze: int | None = None  # None until the first reset
        self._gold = (0, 0)
        self._sticky_u: np.ndarray | None = None
        self._agent = (0, 0)
        self._eaten: list[bool] = []
        self._t = 0
        self._cum_positive = 0.0
        self._prev_action = NOOP
        self._done = False

    # -- state accessors -------------------------------------------------------------------------
    @property
    def structure(self) -> Structure:
        """The structure of the current episode."""
        if self._maze is None:
            raise RuntimeError("AppleGoldEnv: call reset() first")
        return self.structures[self._maze]

    @property
    def agent_cell(self) -> tuple[int, int]:
        """(row, col) of the agent."""
        return self._agent

    @property
    def gold_cell(self) -> tuple[int, int]:
        """(row, col) of the current episode's gold."""
        if self._maze is None:
            raise RuntimeError("AppleGoldEnv: call reset() first")
        return self._gold

    # -- gymnasium API ---------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._episode_index = 0
        maze = None
        if self.structure_order == "cycle":
            maze = np.array([self._episode_index % len(self.structures)])
        self._episode_index += 1
        draw = self._sampler.draw(self.np_random, 1, maze)
        self._maze = int(draw.maze[0])
        self._agent = divmod(int(draw.start[0]), self.width)
        self._gold = divmod(int(draw.gold[0]), self.width)
        self._sticky_u = None if draw.sticky_u is None else draw.sticky_u[0]
        self._eaten = [False] * len(self.structure.apple_cells)
        self._t = 0
        self._cum_positive = 0.0
        self._prev_action = NOOP
        self._done = False
        return self._obs(gold=False), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._maze is None:
            raise RuntimeError("AppleGoldEnv.step: call reset() first")
        if self._done:
            raise RuntimeError("AppleGoldEnv.step: the episode is over; call reset()")
        a = np.asarray(action)
        if a.shape != () or a.dtype.kind not in "iu" or not 0 <= int(a) < NUM_ACTIONS:
            raise ValueError(f"AppleGoldEnv.step: action must be an int in [0, 5), got {action!r}")
        action = int(a)
        s = self.structure
        if self._sticky_u is not None and self._sticky_u[self._t] < self.sticky_prob:
            action = self._prev_action
        self._prev_action = action

        d_row, d_col = ACTION_DELTAS[action]
        row, col = self._agent[0] + d_row, self._agent[1] + d_col
        if 0 <= row < self.height and 0 <= col < self.width and s.grid[row, col] != WALL:
            self._agent = (row, col)
        self._t += 1

        reward = 0.0
        terminated = False
        if self._agent == self._gold:
            reward = GOLD_REWARD
            terminated = True
        elif s.grid[self._agent] == APPLE:
            k = s.apple_cells.index(self._agent)
            if not self._eaten[k]:
                self._eaten[k] = True
                reward = APPLE_REWARD
        elif s.grid[self._agent] == ROCK:
            reward = ROCK_REWARD
        if reward > 0:
            self._cum_positive += reward
        truncated = not terminated and self._t >= s.time_limit
        self._done = terminated or truncated
        return self._obs(gold=terminated), reward, terminated, truncated, self._info()

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._rgb()

    # -- observations ----------------------------------------------------------------------------
    def _obs(self, gold: bool) -> np.ndarray:
        if self.obs_type == "rgb":
            return self._rgb()
        obs = np.zeros(3 + self.max_apples, dtype=np.float32)
        obs[0] = self._agent[1] / self.width
        obs[1] = self._agent[0] / self.height
        obs[2 : 2 + len(self._eaten)] = self._eaten
        obs[-1] = float(gold)
        return obs

    def _rgb(self) -> np.ndarray:
        s = self.structure
        codes = s.grid.copy()
        codes[codes == APPLE] = _C_FLOOR
        for (r, c), eaten in zip(s.apple_cells, self._eaten, strict=True):
            if not eaten:
                codes[r, c] = _C_APPLE
        codes[self.gold_cell] = _C_GOLD
        codes[self._agent] = _C_AGENT
        image = PALETTE[codes]
        k = self.rgb_scale
        return np.repeat(np.repeat(image, k, axis=0), k, axis=1) if k > 1 else image

    def _info(self) -> dict[str, Any]:
        row, col = self._agent
        values = [col / self.width, row / self.height, self._cum_positive]
        if self.embed_maze_id:
            values.append(self._maze + self.maze_id_offset)
        return {
            "embedding": np.array(values, dtype=np.float32),
            "maze_id": self._maze,
            "gold_cell": np.array(self._gold, dtype=np.int64),
        }


_ROW_TABLE_MAX_ROWS = 1 << 18
"""Up to this many (cell, eaten apples) rows, observations and embeddings are one table lookup."""


class _Tables:
    """Lookup tables of the vector env, over keys ``k = 5 * g`` of global cells
    ``g = maze * C + row * W + col`` (M structures of C cells, A = most apples per structure).

    Cells are stored pre-multiplied by the number of actions so that ``k + a`` indexes the
    transition table directly: ``next_k[k + a]`` is the key of the cell reached by action a.
    Per-cell tables, read at k: ``apple_bit`` (``2 << j`` on apple j of the structure, else 0;
    bit 0 is the gold flag), ``cell_reward`` (-0.05 on rock, else 0), ``xy`` (float32
    ``(x / W, y / H)``) and ``row_base`` (``g << (A + 1)``). A row ``row_base[k] | eaten | gold``
    (``eaten`` the bitmask of eaten apples, ``gold`` whether the agent is on the gold) indexes
    ``obs_rows`` (the vector observation), ``embedding_rows`` (``(x, y, apples eaten + 10 *
    gold)``, then the structure index when ``embed_maze_id``) and, read with the apples eaten
    *before* the step, ``reward_rows`` (the step's reward: 10 on the gold, else 1 on an apple not
    yet eaten, else the rock cost). They are built when there are at most ``max_rows`` rows
    (``use_rows``); otherwise observation, embedding
    and reward are computed from ``xy``, ``cell_reward`` and the bits. ``base_codes[m]`` holds
    the colour codes of structure m without apples, gold or agent; ``base_code[k]`` and
    ``local_cell[k]`` the code and the in-structure cell index of one key.
    """

    def __init__(
        self,
        structures: tuple[Structure, ...],
        max_rows: int,
        embed_maze_id: bool = False,
        maze_id_offset: int = 0,
    ) -> None:
        h, w = structures[0].shape
        c = h * w
        self.height, self.width, self.num_cells = h, w, c
        self.max_apples = a_max = max(len(s.apple_cells) for s in structures)
        if a_max > 62:
            raise ValueError(f"at most 62 apples per structure, got {a_max}")
        m = len(structures)
        cells = np.arange(c)
        rows, cols = np.divmod(cells, w)
        xy = np.tile(np.stack([cols / w, rows / h], axis=1).astype(np.float32), (m, 1))
        next_cell = np.empty((m, c, NUM_ACTIONS), dtype=np.int64)
        apple_bit = np.zeros((m, c), dtype=np.int64)
        self.apple_cell = np.zeros((m, max(a_max, 1)), dtype=np.int64)
        self.full_bits = np.zeros(m, dtype=np.int64)
        terrain = np.stack([s.grid.reshape(-1) for s in structures])  # (M, C)
        for i, s in enumerate(structures):
            passable = np.pad(s.grid != WALL, 1, constant_values=False)  # (H+2, W+2)
            for a, (dr, dc) in enumerate(ACTION_DELTAS):
                ok = passable[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w].reshape(-1)
                next_cell[i, :, a] = i * c + np.where(ok, cells + dr * w + dc, cells)
            flat = [r * w + cc for r, cc in s.apple_cells]
            apple_bit[i, flat] = 2 << np.arange(len(flat), dtype=np.int64)
            self.apple_cell[i, : len(flat)] = flat
            self.full_bits[i] = ((1 << len(flat)) - 1) << 1
        rock_cost = np.where(terrain == ROCK, ROCK_REWARD, 0.0).reshape(-1)
        # Every per-cell table is repeated NUM_ACTIONS times so that it can be read at k.
        self.next_k = next_cell.reshape(-1) * NUM_ACTIONS
        self.apple_bit = np.repeat(apple_bit.reshape(-1), NUM_ACTIONS)
        self.cell_reward = np.repeat(rock_cost, NUM_ACTIONS)
        self.xy = np.repeat(xy, NUM_ACTIONS, axis=0)
        self.row_base = np.repeat(np.arange(m * c, dtype=np.int64) << (a_max + 1), NUM_ACTIONS)
        self.base_codes = np.where(terrain == APPLE, _C_FLOOR, terrain).astype(np.uint8)
        self.local_cell = np.repeat(np.tile(cells, m), NUM_ACTIONS)  # k -> row * W + col
        self.base_code = np.repeat(self.base_codes.reshape(-1), NUM_ACTIONS)  # k -> colour code
        self.time_limit = np.array([s.time_limit for s in structures], dtype=np.int64)
        self.shifts = np.arange(1, a_max + 1, dtype=np.int64)  # bit of each apple

        per_cell = 2 << a_max  # rows per cell: every eaten bitmask, with and without gold
        self.use_rows = m * c * per_cell <= max_rows
        if self.use_rows:
            bits = np.arange(per_cell, dtype=np.int64)
            flags = self.eaten_flags(bits)  # (per_cell, A)
            gold = (bits & 1).astype(np.float32)
            obs = np.empty((m * c, per_cell, 3 + a_max), dtype=np.float32)
            obs[:, :, :2] = xy[:, None]
            obs[:, :, 2:-1] = flags
            obs[:, :, -1] = gold
            self.obs_rows = obs.reshape(-1, 3 + a_max)
            d = 4 if embed_maze_id else 3
            self.embedding_rows = np.empty((m * c * per_cell, d), dtype=np.float32)
            self.embedding_rows[:, :2] = self.obs_rows[:, :2]
            self.embedding_rows[:, 2] = np.tile(flags.sum(axis=1) + GOLD_REWARD * gold, m * c)
            if embed_maze_id:  # rows are ordered by global cell, structure by structure
                self.embedding_rows[:, 3] = np.repeat(np.arange(m) + maze_id_offset, c * per_cell)
            fresh_apple = (apple_bit.reshape(-1, 1) & ~bits) != 0  # (M * C, per_cell)
            reward = np.where(fresh_apple, APPLE_REWARD, rock_cost[:, None])
            reward[:, bits & 1 == 1] = GOLD_REWARD
            self.reward_rows = reward.reshape(-1)

    def eaten_flags(self, eaten: np.ndarray) -> np.ndarray:
        """(n, A) float32 eaten-apple flags of (n,) bitmasks."""
        return ((eaten[:, None] >> self.shifts) & 1).astype(np.float32)


# Rows of AppleGoldVectorEnv's (8, N) integer state: agent key (5 * global cell), gold key,
# bitmask of eaten apples, steps taken, time limit, previous executed action, structure index,
# offset of the episode's sticky uniforms in the pre-drawn table.
_K, _GOLD, _EATEN, _T, _TLIM, _PREV, _MAZE, _STICKY = range(8)
_NUM_FIELDS = 8


class AppleGoldVectorEnv(NativeVectorState, VectorEnv):
    """N Apple-Gold worlds stepped as numpy arrays, same-step autoreset.

    The dynamics, spaces and arguments are those of :class:`AppleGoldEnv` (one sub-env each);
    sub-env i, seeded with ``seed + i``, gives exactly the transitions of ``AppleGoldEnv``
    seeded with ``seed + i`` and reset after every episode.

    How: a step is a handful of whole-array ops on precomputed tables (:class:`_Tables`) over an
    ``(8, N)`` integer state; the cumulative positive reward is not stored but read off the
    eaten apples (+1 each) and the gold (+10, the last step). The per-env generators are used
    only to pre-draw each sub-env's next ``episodes_ahead`` episodes in one call
    (:class:`EpisodeSampler`), with their initial state and observation; a reset copies columns
    of that table, and a sub-env's generator is touched again only when they run out.

    ``step`` returns ``(obs, rewards float64 (N,), terminated (N,), truncated (N,), info)`` where,
    for an env whose episode ended, ``obs`` is already the first observation of its next episode,
    and ``info`` holds (``docs/interfaces.md``, "Vector environments"): ``embedding`` (N, D),
    ``final_embedding`` (N, D) (D = 3, or 4 with ``embed_maze_id``), ``final_obs``, ``maze_id``
    (N,), ``episode_return`` (N,) and ``episode_length`` (N,) (valid where done, 0 elsewhere).

    ``structure_order="cycle"``: sub-env i's k-th episode since it was seeded plays structure
    ``(i + k * N) mod M`` instead of a drawn one (the uniform is still drawn, unused): taking
    the first P episodes of every sub-env, the N * P episodes are the numbers 0 .. N * P - 1
    (episode k of sub-env i is number i + k * N), so each structure gets exactly N * P / M of
    them when M divides N * P, and never one more than another. Sub-env i then no longer
    equals a single env seeded ``seed + i`` (whose k-th episode plays ``k mod M``).
    """

    metadata = {
        "render_modes": ["rgb_array"],
        "render_fps": 8,
        "autoreset_mode": AutoresetMode.SAME_STEP,
    }

    def __init__(
        self,
        num_envs: int,
        structures: Structure | Sequence[Structure] | str = "original",
        obs_type: str = "vector",
        rgb_scale: int = 1,
        sticky_prob: float = 0.0,
        start_anywhere: bool = False,
        render_mode: str | None = None,
        episodes_ahead: int = 64,
        embed_maze_id: bool = False,
        maze_id_offset: int = 0,
        structure_order: str = "random",
    ) -> None:
        for arg, value in (("num_envs", num_envs), ("episodes_ahead", episodes_ahead)):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{arg} must be a positive integer, got {value!r}")
        _check_options(obs_type, rgb_scale, sticky_prob, render_mode, structure_order)
        self.num_envs = n = int(num_envs)
        self.structures = as_structures(structures)
        self.structure_order = structure_order
        self._drawn = np.zeros(n, dtype=np.int64)  # episodes pre-drawn since seeding
        self.obs_type = obs_type
        self.rgb_scale = k = int(rgb_scale)
        self.sticky_prob = float(sticky_prob)
        self.start_anywhere = bool(start_anywhere)
        self.render_mode = render_mode
        self.embed_maze_id = bool(embed_maze_id)
        self._embed_dim = 4 if self.embed_maze_id else 3
        self.maze_id_offset = _check_offset(maze_id_offset)
        self._tables = tb = _Tables(
            self.structures, _ROW_TABLE_MAX_ROWS, self.embed_maze_id, self.maze_id_offset
        )
        self.height, self.width, self.max_apples = tb.height, tb.width, tb.max_apples
        self._sampler = EpisodeSampler(self.structures, self.start_anywhere, self.sticky_prob > 0)
        self.max_episode_steps = self._sampler.max_time_limit
        self._vector_obs = obs_type == "vector"

        self.single_action_space = spaces.Discrete(NUM_ACTIONS)
        self.action_space = batch_space(self.single_action_space, n)
        self.single_observation_space = _observation_space(
            obs_type, (self.height, self.width), self.max_apples, k
        )
        self.observation_space = batch_space(self.single_observation_space, n)
        # Pixel -> cell map of the upscaled image, so rendering is one gather, and the pixels of
        # each cell, so a step repaints only the two cells the agent left and entered.
        pr, pc = np.divmod(np.arange(self.height * k * self.width * k), self.width * k)
        self._pixel_cell = (pr // k) * self.width + pc // k
        self._cell_pixels = np.argsort(self._pixel_cell, kind="stable").reshape(-1, k * k)
        self._image = np.zeros((n if not self._vector_obs else 0, pr.size, 3), dtype=np.uint8)
        self._env_col = np.arange(n)[:, None]

        self._rngs: list[np.random.Generator] | None = None
        self._ahead = b = int(episodes_ahead)
        self._state = np.zeros((_NUM_FIELDS, n), dtype=np.int64)
        self._bind_state_rows()
        self._return = np.zeros(n, dtype=np.float64)
        self._ones = np.ones(n, dtype=np.int64)
        # Pre-drawn episodes: columns [i * b, (i + 1) * b) belong to sub-env i; _next_row[i] is
        # its next unused one (== (i + 1) * b when they are used up).
        tmax = self._sampler.max_time_limit
        self._pre_state = np.zeros((_NUM_FIELDS, n * b), dtype=np.int64)
        self._pre_state[_PREV] = NOOP
        self._pre_state[_STICKY] = np.arange(n * b) * tmax
        self._pre_embedding = np.zeros((n * b, self._embed_dim), dtype=np.float32)
        self._pre_obs = np.zeros((n * b, 3 + self.max_apples), dtype=np.float32)
        self._pre_sticky = np.zeros(n * b * tmax if self.sticky_prob > 0 else 0)
        self._next_row = np.zeros(n, dtype=np.int64)
        self._end_row = (np.arange(n) + 1) * b
        self._gold_cell = np.zeros((n, 2), dtype=np.int64)
        self._started = False

    # -- pickling --------------------------------------------------------------------------------
    def _bind_state_rows(self) -> None:
        """Row views of the state, updated in place (a reset rewrites columns of ``_state``)."""
        (self._k, self._gold, self._eaten, self._t, self._tlim, self._prev, self._maze,
         self._sticky_at) = self._state  # fmt: skip

    def __getstate__(self) -> dict[str, Any]:
        """Everything but the row views of ``_state``: pickle would store each view as a copy
        of its own, and the unpickled env's views would no longer follow its state."""
        return {
            name: value
            for name, value in self.__dict__.items()
            if not (isinstance(value, np.ndarray) and value.base is self._state)
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore a pickled env and bind new row views to its state (an env pickled before
        ``embed_maze_id`` existed had it off)."""
        state.setdefault("embed_maze_id", False)
        state.setdefault("_embed_dim", 3)
        state.setdefault("maze_id_offset", 0)
        state.setdefault("structure_order", "random")
        state.setdefault("_drawn", np.zeros(state["num_envs"], dtype=np.int64))
        self.__dict__.update(state)
        self._bind_state_rows()

    # -- checkpoints (NativeVectorState: state_dict, load_state_dict) ---------------------------
    _STATE_KIND = "AppleGoldVectorEnv"
    _STATE_ARRAYS = (
        "_state", "_return", "_pre_state", "_pre_embedding", "_pre_obs", "_pre_sticky",
        "_next_row", "_image",
    )  # fmt: skip

    def _layout(self) -> dict[str, Any]:
        """The constructor arguments that fix this env's state arrays and dynamics."""
        digest = hashlib.sha256()
        for s in self.structures:
            digest.update(repr((s.name, s.grid.shape, s.start_cells, s.gold_cells,
                                s.time_limit)).encode())  # fmt: skip
            digest.update(s.grid.tobytes())
        layout = {
            "num_envs": self.num_envs, "structures": digest.hexdigest(),
            "obs_type": self.obs_type, "rgb_scale": self.rgb_scale,
            "sticky_prob": self.sticky_prob, "start_anywhere": self.start_anywhere,
            "episodes_ahead": self._ahead, "embed_maze_id": self.embed_maze_id,
            "maze_id_offset": self.maze_id_offset,
        }  # fmt: skip
        if self.structure_order != "random":  # absent from the states of drawn structures
            layout["structure_order"] = self.structure_order
        return layout

    def _before_state(self) -> dict[str, Any]:
        return {"drawn": self._drawn.tolist()} if self.structure_order != "random" else {}

    def _after_state(self, extra: dict[str, Any]) -> None:
        self._gold_cell = self.gold_cells
        if self.structure_order != "random":
            self._drawn[:] = np.asarray(extra["drawn"], dtype=np.int64)

    # -- state accessors -------------------------------------------------------------------------
    def _local(self, keys: np.ndarray) -> np.ndarray:
        local = keys // NUM_ACTIONS % self._tables.num_cells
        return np.stack(np.divmod(local, self.width), axis=1)

    @property
    def agent_cells(self) -> np.ndarray:
        """(N, 2) int64 (row, col) of each agent."""
        return self._local(self._k)

    @property
    def gold_cells(self) -> np.ndarray:
        """(N, 2) int64 (row, col) of each episode's gold."""
        return self._local(self._gold)

    @property
    def maze_ids(self) -> np.ndarray:
        """(N,) int64 structure index of each current episode."""
        return self._maze.copy()

    # -- gymnasium API ---------------------------------------------------------------------------
    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start a new episode in every sub-env; an int seed seeds sub-env i with ``seed + i``.

        A sequence gives one seed per sub-env; ``None`` (or a None entry) continues the
        sub-env's generator (a fresh random one on the first reset).
        """
        n = self.num_envs
        self._rngs, fresh = reseed_sub_envs(self._rngs, seed, n)
        for i in fresh:
            self._drawn[i] = 0
            self._refill(i)
        rows = self._start_episodes(np.arange(n))
        self._started = True
        if self._vector_obs:
            obs = self._pre_obs[rows]
        else:
            self._image[:] = self._paint(None)
            obs = self._image.reshape(self.observation_space.shape).copy()
        self._gold_cell = self.gold_cells  # changes only when an episode starts
        return obs, {
            "embedding": self._pre_embedding[rows],
            "maze_id": self._maze.copy(),
            "gold_cell": self._gold_cell.copy(),
        }

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        # Hot path: locals instead of attribute look-ups, in-place ops on the state rows.
        if not self._started:
            raise RuntimeError("AppleGoldVectorEnv.step: call reset() first")
        n = self.num_envs
        a = np.asarray(actions)
        if a.shape != (n,) or a.dtype.kind not in "iu":
            raise ValueError(
                f"AppleGoldVectorEnv.step: actions must be an integer array of shape ({n},), "
                f"got {a.dtype} {a.shape}"
            )
        if a.dtype != np.int64:
            a = a.astype(np.int64)
        if a.view(np.uint64).max() >= NUM_ACTIONS:  # as unsigned, a negative action is huge
            raise ValueError(f"AppleGoldVectorEnv.step: actions must lie in [0, 5), got {a}")
        tb, k_now, eaten, t = self._tables, self._k, self._eaten, self._t
        if self.sticky_prob > 0:
            u = self._pre_sticky.take(self._sticky_at + t)
            a = np.where(u < self.sticky_prob, self._prev, a)
            self._prev[:] = a  # only sticky actions read it

        if self._vector_obs:
            k = tb.next_k.take(k_now + a, out=k_now)  # k is the state row itself
        else:
            k = tb.next_k.take(k_now + a)
            self._repaint(k_now, k)
            k_now[:] = k
        gold = k == self._gold
        apple = tb.apple_bit.take(k)
        if tb.use_rows:
            row = tb.row_base.take(k)
            row |= eaten  # apples eaten before this step
            row |= gold
            reward = tb.reward_rows.take(row)
            row |= apple  # and the one eaten now
            eaten |= apple
            final_embedding = tb.embedding_rows.take(row, axis=0)
            if self._vector_obs:
                final_obs = tb.obs_rows.take(row, axis=0)
        else:
            apple |= eaten
            reward = tb.cell_reward.take(k)
            np.copyto(reward, APPLE_REWARD, where=apple != eaten)
            np.copyto(reward, GOLD_REWARD, where=gold)
            eaten[:] = apple
            final_embedding, final_obs = self._assemble(k, eaten, gold)
        self._return += reward
        t += self._ones
        truncated = np.greater(t >= self._tlim, gold)  # time is up and not on the gold
        if not self._vector_obs:
            final_obs = self._image.reshape(self.observation_space.shape).copy()
        obs = final_obs.copy()
        embedding = final_embedding.copy()
        done = gold | truncated
        ended = done.nonzero()[0]
        if ended.size:
            episode_return = self._return * done
            episode_length = t * done
            rows = self._start_episodes(ended)
            self._gold_cell[ended] = self._local(self._gold.take(ended))
            embedding[ended] = self._pre_embedding.take(rows, axis=0)
            if self._vector_obs:
                obs[ended] = self._pre_obs.take(rows, axis=0)
            else:
                self._image[ended] = new = self._paint(ended)
                obs[ended] = new.reshape(-1, *self.single_observation_space.shape)
        else:
            episode_return = np.zeros(n)
            episode_length = np.zeros(n, dtype=np.int64)
        info = step_info(
            embedding, final_embedding, final_obs, episode_return, episode_length,
            maze_id=self._maze.copy(), gold_cell=self._gold_cell.copy(),
        )  # fmt: skip
        return obs, reward, gold, truncated, info

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One RGB frame per sub-env (``render_mode="rgb_array"``), else None."""
        if self.render_mode != "rgb_array":
            return None
        frames = self._paint(None).reshape(self.num_envs, *self._frame_shape)
        return tuple(frames)

    # -- internals -------------------------------------------------------------------------------
    def _assemble(
        self, k: np.ndarray, eaten: np.ndarray, gold: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Embeddings and vector observations computed without the row tables."""
        tb = self._tables
        obs = np.empty((k.size, 3 + self.max_apples), dtype=np.float32)
        obs[:, :2] = tb.xy.take(k, axis=0)
        obs[:, 2:-1] = tb.eaten_flags(eaten)
        obs[:, -1] = gold
        embedding = np.empty((k.size, self._embed_dim), dtype=np.float32)
        embedding[:, :2] = obs[:, :2]
        embedding[:, 2] = obs[:, 2:-1].sum(axis=1) + GOLD_REWARD * obs[:, -1]
        if self.embed_maze_id:
            # key -> structure index -> global structure id
            embedding[:, 3] = k // (NUM_ACTIONS * tb.num_cells) + self.maze_id_offset
        return embedding, obs

    def _refill(self, i: int) -> None:
        """Pre-draw sub-env i's next episodes from its generator."""
        assert self._rngs is not None
        tb, b = self._tables, self._ahead
        maze = None
        if self.structure_order == "cycle":  # episode k of sub-env i: number i + k * N
            k = self._drawn[i] + np.arange(b, dtype=np.int64)
            maze = (i + k * self.num_envs) % len(self.structures)
        self._drawn[i] += b
        ep = self._sampler.draw(self._rngs[i], b, maze)
        cols = slice(i * b, (i + 1) * b)
        base = ep.maze * tb.num_cells
        pre = self._pre_state[:, cols]
        pre[_K] = (base + ep.start) * NUM_ACTIONS
        pre[_GOLD] = (base + ep.gold) * NUM_ACTIONS
        pre[_TLIM] = tb.time_limit[ep.maze]
        pre[_MAZE] = ep.maze
        self._pre_embedding[cols, :2] = self._pre_obs[cols, :2] = tb.xy[pre[_K]]
        if self.embed_maze_id:
            self._pre_embedding[cols, 3] = ep.maze + self.maze_id_offset
        if ep.sticky_u is not None:
            tmax = self._sampler.max_time_limit
            self._pre_sticky[i * b * tmax : (i + 1) * b * tmax] = ep.sticky_u.reshape(-1)
        self._next_row[i] = i * b

    def _start_episodes(self, envs: np.ndarray) -> np.ndarray:
        """Begin the next pre-drawn episode of each sub-env in ``envs``; returns their rows."""
        rows = self._next_row.take(envs)
        used_up = rows == self._end_row.take(envs)
        if used_up.any():
            for i in envs[used_up].tolist():
                self._refill(i)
            rows = self._next_row.take(envs)
        self._next_row[envs] = rows + 1
        self._state[:, envs] = self._pre_state.take(rows, axis=1)
        self._return[envs] = 0.0
        return rows

    @property
    def _frame_shape(self) -> tuple[int, int, int]:
        return self.height * self.rgb_scale, self.width * self.rgb_scale, 3

    def _paint(self, envs: np.ndarray | None) -> np.ndarray:
        """(n, pixels, 3) RGB images of the sub-envs ``envs`` (all if None), from the state."""
        tb = self._tables
        st = self._state if envs is None else self._state[:, envs]
        n = st.shape[1]
        maze = st[_MAZE]
        codes = tb.base_codes[maze]  # (n, C) copy
        if self.max_apples:
            left = tb.full_bits[maze] & ~st[_EATEN]
            envs_with, slots = np.nonzero((left[:, None] >> tb.shifts) & 1)
            codes[envs_with, tb.apple_cell[maze[envs_with], slots]] = _C_APPLE
        local = np.arange(n)
        codes[local, tb.local_cell.take(st[_GOLD])] = _C_GOLD
        codes[local, tb.local_cell.take(st[_K])] = _C_AGENT
        if self.rgb_scale > 1:
            codes = codes[:, self._pixel_cell]
        return PALETTE.take(codes, axis=0)

    def _repaint(self, k_old: np.ndarray, k_new: np.ndarray) -> None:
        """Move every agent on the persistent image: restore the cell it left, paint the new one.

        The cell left shows its terrain (an apple there was eaten on entering it) or the gold.
        """
        tb = self._tables
        code = tb.base_code.take(k_old)
        np.copyto(code, _C_GOLD, where=k_old == self._gold)
        px = self._cell_pixels.take(tb.local_cell.take(k_old), axis=0)  # (N, scale^2)
        self._image[self._env_col, px] = PALETTE.take(code, axis=0)[:, None]
        px = self._cell_pixels.take(tb.local_cell.take(k_new), axis=0)
        self._image[self._env_col, px] = PALETTE[_C_AGENT]


def _goal_plane_option(kw: dict[str, Any]) -> bool:
    """Pop ``goal_plane`` from env keywords; refused without ``obs_type="rgb"``."""
    plane = bool(kw.pop("goal_plane", False))
    if plane and kw.get("obs_type", "vector") != "rgb":
        raise ValueError("goal_plane marks the gold on the map image: it needs obs_type='rgb'")
    return plane


def _plane_space(space: spaces.Box) -> spaces.Box:
    h, w, _ = space.shape
    return spaces.Box(0, 255, shape=(h, w, 4), dtype=np.uint8)


def _with_plane(frames: np.ndarray, gold: np.ndarray, scale: int) -> np.ndarray:
    """(N, H*s, W*s, 4) frames: the RGB ones and a channel of 255 on the cell ``gold`` (N, 2)."""
    n, hp, wp, _ = frames.shape
    out = np.zeros((n, hp, wp, 4), dtype=np.uint8)
    out[..., :3] = frames
    for i, (r, c) in enumerate(np.asarray(gold, dtype=np.int64).reshape(n, 2).tolist()):
        out[i, r * scale : (r + 1) * scale, c * scale : (c + 1) * scale, 3] = 255
    return out


class GoalPlane(gymnasium.Wrapper):
    """An :class:`AppleGoldEnv` with ``obs_type="rgb"`` whose frames carry a fourth channel,
    255 on the pixels of the episode's gold cell (0 elsewhere): the goal given to a
    goal-conditioned policy (task option ``goal_plane``; the given-goal protocol of
    docs/hierarchy.md, what a flat goal-conditioned baseline sees). The gold shows in the RGB
    channels as well; the plane states it as the goal."""

    def __init__(self, env: AppleGoldEnv) -> None:
        super().__init__(env)
        self.observation_space = _plane_space(env.observation_space)

    def _obs(self, obs: np.ndarray) -> np.ndarray:
        gold = np.asarray(self.env.unwrapped.gold_cell)[None]
        return _with_plane(obs[None], gold, self.env.unwrapped.rgb_scale)[0]

    def reset(self, **kw: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kw)
        return self._obs(obs), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._obs(obs), reward, terminated, truncated, info


class GoalPlaneVector:
    """:class:`GoalPlane` for an :class:`AppleGoldVectorEnv`: ``obs`` carries the plane of each
    sub-env's current episode, ``info["final_obs"]`` that of the episode that just ended.
    Everything else (spaces but the observation's, state, seeding) is the wrapped env's."""

    def __init__(self, env: AppleGoldVectorEnv) -> None:
        if env.obs_type != "rgb":
            raise ValueError("goal_plane needs obs_type='rgb'")
        self.env = env
        self.single_observation_space = _plane_space(env.single_observation_space)
        n = env.num_envs
        self.observation_space = spaces.Box(
            0, 255, shape=(n, *self.single_observation_space.shape), dtype=np.uint8
        )
        self._gold = np.zeros((n, 2), dtype=np.int64)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def reset(self, **kw: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kw)
        self._gold = np.asarray(info["gold_cell"], dtype=np.int64).copy()
        return _with_plane(obs, self._gold, self.env.rgb_scale), info

    def step(self, actions: Any) -> tuple[np.ndarray, Any, Any, Any, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(actions)
        k = self.env.rgb_scale
        if "final_obs" in info:
            info = dict(info)
            info["final_obs"] = _with_plane(np.asarray(info["final_obs"]), self._gold, k)
        self._gold = np.asarray(info["gold_cell"], dtype=np.int64).copy()
        return _with_plane(obs, self._gold, k), reward, terminated, truncated, info

    def state_dict(self) -> dict[str, Any]:
        return self.env.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.env.load_state_dict(state)
        self._gold = np.asarray(self.env.gold_cells, dtype=np.int64).copy()


if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="tasks.apple_gold:AppleGoldEnv",
        vector_entry_point="tasks.apple_gold:AppleGoldVectorEnv",
    )


# -- the family: its tasks and their agent presets -----------------------------------------------
APPLE_GOLD_SHAPE = (13, 17)
"""(H, W) of every Apple-Gold task: the original structure and the generated ones."""


SUITE_REWARD_SCALE = 0.1
"""Factor on the cumulative reward (0-12 on the generated mazes) before a policy network."""


def apple_gold_embedding_spec(height: int, width: int, maze_id: bool = False) -> EmbeddingSpec:
    """``(x/W, y/H, cumulative positive reward)``: one cell per grid square, reward exact.

    With ``maze_id`` the embedding has a 4th dimension, the structure id, also exact (the
    embedding of an env built with ``embed_maze_id=True``); networks then see the first three
    dimensions only, the reward scaled by :data:`SUITE_REWARD_SCALE`. The single-maze tasks
    give the network the embedding unchanged (the verified flat-agent results were made so).
    """
    if maze_id:
        return EmbeddingSpec(
            dim=4,
            location_dims=(0, 1),
            delta=(1.0 / width, 1.0 / height),
            net_dims=(0, 1, 2),
            net_scale=(1.0, 1.0, SUITE_REWARD_SCALE),
        )
    return EmbeddingSpec(dim=3, location_dims=(0, 1), delta=(1.0 / width, 1.0 / height))


APPLE_GOLD_OPTIONS = (
    TaskOption("obs_type", str, "vector", "observation: vector or rgb image", ("vector", "rgb")),
    TaskOption(
        "goal_plane",
        bool,
        False,
        "rgb only: a fourth channel, 255 on the episode's gold cell (a given goal)",
    ),  # fmt: skip
    TaskOption("rgb_scale", int, 1, "pixels per cell side of the rgb observation", low=1),
    TaskOption(
        "sticky_prob", float, 0.0, "repeat the previous action with this probability", (), 0, 1
    ),
    TaskOption("start_anywhere", bool, False, "start on any floor cell outside the gold region"),
    TaskOption(
        "cell_size",
        float,
        0.0,
        "cell side delta on the normalised location (0: one grid square; the paper's 0.1)",
        (),
        0,
        1,
        applies_to="cell",
    ),
)
"""Options of every Apple-Gold task (:class:`AppleGoldEnv` documents their semantics)."""


def presets(algo: str) -> AgentConfig:
    """Table 1 / official Apple-Gold release values (``run_ppo_diverse.py``, ``ppo_diverse.py``).

    Beyond the PPO numbers: PPO+EXP λ = 10, m = Δt = 10, K = 1, J = 10 while SL accuracy < 0.75
    (else 1), SL with the PPO learning rate (the release passes ``lr`` to its SL step) in 4
    minibatches of 8 segments, SL only once the buffer holds more than 32 trajectories, p
    reaching 1 at 87.5 % of training, and the buffer's prefixes starting at t = 1. The other
    families start from these values.
    """
    if algo == "hdtsil":
        return hierarchical_presets()
    demo = uses_demo(algo)
    return AgentConfig(
        algo=algo,  # type: ignore[arg-type]
        ppo=PPOConfig(
            gamma=0.99,
            lam=0.95,
            clip=0.1,
            epochs=4,
            minibatches=4,
            ent_coef=0.01,
            vf_coef=0.5,
            max_grad_norm=0.5,
            adam_eps=1e-5,
            lr=2.5e-4,
            num_envs=32,
            num_steps=128,
            # The release treats the 45-step time limit as the end of the task.
            bootstrap_truncated=False,
        ),
        net=replace(NetConfig(), encoder="none", use_demo=demo),
        sl=replace(
            SLConfig(),
            num_segments=32,
            num_minibatches=4,
            updates_below=10,
            updates_above=1,
            accuracy_threshold=0.75,
            lr=2.5e-4,
            min_demos=33,
        ),
        imitation=ImitationConfig(part_len=10, lookahead=10, r_im=0.1, reward_fn="identity"),
        buffer=replace(
            BufferConfig(), top_k=1, schedule=OFFICIAL_RELEASE_SCHEDULE, include_start=False
        ),
        # PPO+EXP: the paper's λ (its pick from {5, 10, 20, 50}); this project's search of the
        # same values is bench/results/studies/exp_coef (10 ties 20 for the best final average)
        exploration=ExplorationConfig(coef=10.0),
    )


def hierarchical_presets() -> AgentConfig:
    """The hierarchical agent on the Apple-Gold suites (C.9); the paper gives no numbers.

    The PPO numbers of :func:`presets` for both levels (32 envs x 128 steps, lr 2.5e-4,
    4 epochs x 4 minibatches, clip 0.1, entropy 0.01); the buffer grouped by structure id
    (embedding dimension 3 of the suites), top-1 exploitation with the release's schedule
    (p = 1 at 87.5 % of training), observations kept for the supervised objective; SL with
    J = 10 while accuracy < 0.75 else 1, once a structure holds a trajectory.
    """
    base = presets("dtsil")
    return replace(
        base,
        algo="hdtsil",
        net=replace(base.net, use_demo=False),
        sl=replace(base.sl, min_demos=1),
        buffer=replace(base.buffer, group_dims=(3,), store_obs=True),
    )


def _checked(structures: tuple[Structure, ...], task: str) -> tuple[Structure, ...]:
    for s in structures:
        if s.shape != APPLE_GOLD_SHAPE:
            raise ValueError(
                f"task {task!r}: structure {s.name!r} is {s.height}x{s.width}, the task's "
                f"embedding spec assumes {APPLE_GOLD_SHAPE[0]}x{APPLE_GOLD_SHAPE[1]} (HxW)"
            )
    return structures


@functools.cache
def _builtin_structures(name: str) -> tuple[Structure, ...]:
    return _checked((builtin(name),), name)


@functools.cache
def _split_structures(split: str) -> tuple[Structure, ...]:
    return _checked(tuple(load_split(split)), split)


USER_MAZE_FIRST_ID = 1000
"""First structure id of a suite built from a user's own maze files (:func:`maze_suite`)."""


def maze_suite(
    name: str, structures: tuple[Structure, ...], first_id: int = USER_MAZE_FIRST_ID
) -> TaskSpec:
    """An (unregistered) Apple-Gold suite of the given structures, ids from ``first_id``
    (far from the built-in suites' 0-17), e.g. a directory of a user's maze files."""
    structures = _checked(tuple(structures), name)
    if not structures:
        raise ValueError(f"task {name!r}: no structures")
    return apple_gold_task(
        name, f"{len(structures)} user structures", lambda: structures, True, first_id,
        len(structures),
    )  # fmt: skip


def apple_gold_task(
    name: str,
    description: str,
    structures: Callable[[], tuple[Structure, ...]],
    embed_maze_id: bool = False,
    first_id: int = 0,
    count: int = 1,
) -> TaskSpec:
    """The :class:`TaskSpec` of an Apple-Gold task; ``embed_maze_id`` for suites of several
    structures, whose ids are ``first_id`` .. ``first_id + count - 1``."""
    fixed = {"embed_maze_id": embed_maze_id, "maze_id_offset": first_id}

    def env_kwargs(kw: dict[str, Any]) -> dict[str, Any]:
        # The task's embedding spec fixes the embedding's width and its ids: not the caller's.
        for key, value in fixed.items():
            if kw.setdefault(key, value) != value:
                raise ValueError(f"task {name!r}: {key} is fixed to {value} by the task")
        return kw

    def make_env(**kw: Any) -> Any:
        plane = _goal_plane_option(kw)
        env = AppleGoldEnv(structures(), **env_kwargs(kw))
        return GoalPlane(env) if plane else env

    def make_vector_env(num_envs: int, **kw: Any) -> Any:
        plane = _goal_plane_option(kw)
        env = AppleGoldVectorEnv(num_envs, structures(), **env_kwargs(kw))
        return GoalPlaneVector(env) if plane else env

    return TaskSpec(
        name=name,
        description=description,
        family="apple_gold",
        embedding_spec=apple_gold_embedding_spec(*APPLE_GOLD_SHAPE, maze_id=embed_maze_id),
        env_factory=make_env,
        vector_env_factory=make_vector_env,
        structures_factory=structures,
        options=APPLE_GOLD_OPTIONS,
        # The release treats the 45-step limit as the end of the task (the observation
        # holds no clock); the learner's default follows (ppo.bootstrap_truncated).
        time_limit_terminal=True,
        # suites of mazes train the hierarchical agent by default (Appendix C.9)
        default_algo="hdtsil" if embed_maze_id else "dtsil",
        structure_ids=tuple(range(first_id, first_id + count)),
        presets=presets,
        map_colors=MAP_COLORS,
    )


register(
    apple_gold_task(
        "apple_gold",
        "Apple-Gold, the paper's structure; start drawn from the 3x3 block (rows 7-9, cols 1-3)",
        functools.partial(_builtin_structures, "original_random"),
    )
)
register(
    apple_gold_task(
        "apple_gold_fixed",
        "Apple-Gold, the paper's structure, fixed start S",
        functools.partial(_builtin_structures, "original"),
    )
)
register(
    apple_gold_task(
        "train12",
        "the 12 procedural training structures of maze_generator.splits",
        functools.partial(_split_structures, "train12"),
        embed_maze_id=True,
        first_id=0,
        count=12,
    )
)
register(
    apple_gold_task(
        "test6",
        "the 6 held-out procedural structures of maze_generator.splits",
        functools.partial(_split_structures, "test6"),
        embed_maze_id=True,
        first_id=12,
        count=6,
    )
)
register(
    apple_gold_task(
        "val6",
        "the 6 procedural validation structures of maze_generator.splits (choices, periodic "
        "evaluation)",
        functools.partial(_split_structures, "val6"),
        embed_maze_id=True,
        first_id=18,
        count=6,
    )
)

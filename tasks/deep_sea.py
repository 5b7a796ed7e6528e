"""Deep Sea (Osband et al., "Deep Exploration via Randomized Value Functions"; bsuite), the
hard-exploration chain of the DTSIL paper's Appendix C.6.

:class:`DeepSeaEnv`, one agent in plain Python (``hdtsil/DeepSea-v0``; its docstring is the
spec), and :class:`DeepSeaVectorEnv`, N worlds stepped as numpy arrays with same-step
autoreset; for the same seeds (sub-env i seeded with ``seed + i``) they give exactly the same
transitions (tested). The family: ``deepsea10``, ``deepsea30``, registered with their presets.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any, Final

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from hdtsil.config import AgentConfig, uses_demo
from hdtsil.embedding import EmbeddingSpec
from tasks import apple_gold
from tasks._vector import NativeVectorState, reseed_sub_envs, step_info
from tasks.registry import TaskOption, TaskSpec, register

__all__ = [
    "DEEP_SEA_OPTIONS",
    "ENV_ID",
    "GOAL_REWARD",
    "MOVE_COST",
    "NUM_ACTIONS",
    "DeepSeaEnv",
    "DeepSeaVectorEnv",
    "deep_sea_embedding_spec",
    "deep_sea_task",
    "presets",
    "right_actions",
]

ENV_ID: Final = "hdtsil/DeepSea-v0"

NUM_ACTIONS: Final = 2
GOAL_REWARD: Final = 1.0
"""Reward of the right move out of the bottom-right cell."""
MOVE_COST: Final = 0.01
"""Total cost of N right moves: one right move costs ``MOVE_COST / N``."""


def right_actions(size: int, mapping_seed: int) -> np.ndarray:
    """(size, size) int64: the action that moves right in each cell (row, column).

    Drawn from ``numpy.random.default_rng(mapping_seed)`` alone, so it depends on nothing but
    its two arguments.
    """
    table = np.random.default_rng(mapping_seed).integers(0, NUM_ACTIONS, size=(size, size))
    table.setflags(write=False)
    return table


def _check_args(size: Any, mapping_seed: Any) -> tuple[int, int]:
    for name, value, low in (("size", size, 1), ("mapping_seed", mapping_seed, 0)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(size), int(mapping_seed)


def _observation_space(size: int) -> spaces.Box:
    return spaces.Box(0.0, 1.0, shape=(size * size,), dtype=np.float32)


class DeepSeaEnv(gymnasium.Env[np.ndarray, np.int64]):
    """Deep Sea, one agent, written as plain, obvious Python: the spec.

    Dynamics (N = ``size``)
        The grid has N rows and N columns; the agent starts in the top-left cell (row 0, column
        0). Every step moves it one row down and one column left or right (the column is
        clipped to [0, N - 1]), so an episode lasts exactly N steps: the N-th step, taken from
        the last row, leaves the grid (row N) and ``terminated`` is set. It is never
        ``truncated``.

    Actions
        ``Discrete(2)``. Which of the two actions moves right differs from cell to cell: in cell
        (r, c) action ``right_actions[r, c]`` moves right and the other one left. The table is
        drawn once, from its own generator ``numpy.random.default_rng(mapping_seed)``
        (``integers(0, 2, (N, N))``), and is fixed for the env's life: the dynamics seed given
        to ``reset`` never changes it, and the same ``mapping_seed`` gives the same table in
        every env (this is the task's structure, like a maze).

    Rewards
        A right move (the action that moves right, whether the move then succeeds or not) costs
        ``0.01 / N``; the right move from the bottom-right cell (N - 1, N - 1) adds +1. Since a
        left move (or a failed right move) leaves the column at most ``row - 1`` for the rest of
        the episode, that cell is reached only by moving right at each of the first N - 1
        steps; the optimum, right at every step, is ``1 - 0.01 = 0.99``; everything else is at
        most 0.

    Stochastic variant (``stochastic=True``)
        A right move fails with probability 1/N (the agent then keeps its column; the cost is
        paid, and the +1 of the last step is paid too; the best expected return is
        ``(1 - 1/N) ** (N - 1) - 0.01``). Randomness comes from the env's seeded generator and
        only at reset, as one block ``rng.random(N)``: step t's right move fails when its
        uniform ``u[t] < 1 / N``. The deterministic env draws nothing.

    Observations
        ``Box(0, 1, (N * N,), float32)``: the one-hot of the cell ``row * N + column``; the
        state after the last step (row N, off the grid) is all zeros (as in bsuite).

    Info
        ``info["embedding"]``: float32 ``(row, column)`` as raw integers (0..N and 0..N-1), both
        exact dimensions of the task's :class:`~hdtsil.embedding.EmbeddingSpec` (no location
        dimensions: a cell of the buffer is one grid cell, the off-grid final state one cell per
        column); the network sees them scaled by 1/N (``net_scale``). Integers are exact in
        float32, and the spec compares exact dimensions after rounding to 1e-6 units, so no two
        cells can ever be merged or one cell split by float noise.

    Version history
        v0: initial version (this project).

    Args:
        size: N, the rows and columns of the grid and the steps of an episode.
        stochastic: a right move fails (the column stays) with probability 1/N.
        mapping_seed: seed of the per-cell action mapping (independent of the dynamics seed).
    """

    metadata = {"render_modes": []}

    def __init__(self, size: int = 10, stochastic: bool = False, mapping_seed: int = 0) -> None:
        self.size, self.mapping_seed = _check_args(size, mapping_seed)
        self.stochastic = bool(stochastic)
        self.right_actions = right_actions(self.size, self.mapping_seed)
        self.move_cost = MOVE_COST / self.size
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        self.observation_space = _observation_space(self.size)
        self._row = 0
        self._col = 0
        self._fail_u: np.ndarray | None = None
        self._started = False

    @property
    def agent_cell(self) -> tuple[int, int]:
        """(row, column) of the agent (row N after the last step)."""
        return self._row, self._col

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._row, self._col = 0, 0
        if self.stochastic:
            self._fail_u = self.np_random.random(self.size)
        self._started = True
        return self._obs(), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("DeepSeaEnv.step: call reset() first")
        if self._row >= self.size:
            raise RuntimeError("DeepSeaEnv.step: the episode is over; call reset()")
        a = np.asarray(action)
        if a.shape != () or a.dtype.kind not in "iu" or not 0 <= int(a) < NUM_ACTIONS:
            raise ValueError(f"DeepSeaEnv.step: action must be 0 or 1, got {action!r}")
        n = self.size
        right = int(a) == self.right_actions[self._row, self._col]
        reward = 0.0
        if right:
            if self._col == n - 1:
                reward += GOAL_REWARD
            reward -= self.move_cost
            failed = self._fail_u is not None and self._fail_u[self._row] < 1.0 / n
            if not failed:
                self._col = min(self._col + 1, n - 1)
        else:
            self._col = max(self._col - 1, 0)
        self._row += 1
        terminated = self._row == n
        return self._obs(), reward, terminated, False, self._info()

    def _obs(self) -> np.ndarray:
        obs = np.zeros(self.size * self.size, dtype=np.float32)
        if self._row < self.size:
            obs[self._row * self.size + self._col] = 1.0
        return obs

    def _info(self) -> dict[str, Any]:
        return {"embedding": np.array([self._row, self._col], dtype=np.float32)}


class DeepSeaVectorEnv(NativeVectorState, VectorEnv):
    """N Deep Sea worlds stepped as numpy arrays, same-step autoreset.

    The dynamics, spaces and arguments are those of :class:`DeepSeaEnv` (one sub-env each);
    sub-env i, seeded with ``seed + i``, gives exactly the transitions of ``DeepSeaEnv`` seeded
    with ``seed + i`` and reset after every episode.

    How: the state is two int64 rows (row, column); a step is a lookup of the right action in
    the flat mapping table and a few whole-array ops. In the stochastic variant each sub-env
    pre-draws the failure uniforms of its next ``episodes_ahead`` episodes in one call of its
    generator (the same numbers, in the same order, as that many resets of ``DeepSeaEnv``).

    ``step`` returns ``(obs, rewards float64 (N,), terminated (N,), truncated (N,), info)`` where,
    for an env whose episode ended, ``obs`` is already the first observation of its next episode,
    and ``info`` holds (``docs/interfaces.md``, "Vector environments"): ``embedding`` (N, 2),
    ``final_embedding`` (N, 2), ``final_obs`` (N, size * size), ``episode_return`` (N,) and
    ``episode_length`` (N,) (valid where done, 0 elsewhere).
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int,
        size: int = 10,
        stochastic: bool = False,
        mapping_seed: int = 0,
        episodes_ahead: int = 64,
    ) -> None:
        for arg, value in (("num_envs", num_envs), ("episodes_ahead", episodes_ahead)):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{arg} must be a positive integer, got {value!r}")
        self.size, self.mapping_seed = _check_args(size, mapping_seed)
        self.num_envs = n = int(num_envs)
        self.stochastic = bool(stochastic)
        self.max_episode_steps = self.size  # one row per step
        self.right_actions = right_actions(self.size, self.mapping_seed)
        self._right_flat = self.right_actions.reshape(-1)
        self.move_cost = MOVE_COST / self.size
        self.single_action_space = spaces.Discrete(NUM_ACTIONS)
        self.action_space = batch_space(self.single_action_space, n)
        self.single_observation_space = _observation_space(self.size)
        self.observation_space = batch_space(self.single_observation_space, n)

        self._rngs: list[np.random.Generator] | None = None
        self._row = np.zeros(n, dtype=np.int64)
        self._col = np.zeros(n, dtype=np.int64)
        self._return = np.zeros(n, dtype=np.float64)
        self._envs = np.arange(n)
        # Stochastic variant: (n, ahead, size) pre-drawn uniforms, _next[i] the next unused
        # episode of sub-env i, _fails (n, size) whether each step's right move fails in the
        # current episode.
        self._ahead = int(episodes_ahead)
        self._pre_u = np.zeros((n, self._ahead, self.size) if self.stochastic else (0, 0, 0))
        self._next = np.zeros(n, dtype=np.int64)
        self._fails = np.zeros((n, self.size), dtype=bool)
        self._started = False

    @property
    def agent_cells(self) -> np.ndarray:
        """(N, 2) int64 (row, column) of each agent."""
        return np.stack([self._row, self._col], axis=1)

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
        if self.stochastic:
            for i in fresh:
                self._refill(i)
        self._start_episodes(self._envs)
        self._started = True
        return self._obs(self._row, self._col), {"embedding": self._embedding()}

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("DeepSeaVectorEnv.step: call reset() first")
        n, size = self.num_envs, self.size
        a = np.asarray(actions)
        if a.shape != (n,) or a.dtype.kind not in "iu":
            raise ValueError(
                f"DeepSeaVectorEnv.step: actions must be an integer array of shape ({n},), "
                f"got {a.dtype} {a.shape}"
            )
        if a.dtype != np.int64:
            a = a.astype(np.int64)
        if a.view(np.uint64).max() >= NUM_ACTIONS:  # as unsigned, a negative action is huge
            raise ValueError(f"DeepSeaVectorEnv.step: actions must be 0 or 1, got {a}")
        row, col = self._row, self._col
        right = a == self._right_flat.take(row * size + col)
        # The same float operations as DeepSeaEnv: (0 or +1) - cost where right, else 0.
        reward = (right & (col == size - 1)) * GOAL_REWARD
        reward -= right * self.move_cost
        moves = right.astype(np.int64)
        if self.stochastic:
            moves &= ~self._fails[self._envs, row]
        moves -= ~right
        col += moves
        np.clip(col, 0, size - 1, out=col)
        row += 1
        self._return += reward
        final_obs = self._obs(row, col)
        final_embedding = self._embedding()
        terminated = row == size
        truncated = np.zeros(n, dtype=bool)
        ended = terminated.nonzero()[0]
        if ended.size:
            episode_return = self._return * terminated
            episode_length = row * terminated
            self._start_episodes(ended)
            # Built from the state (a scatter into zeros) rather than copied and patched.
            obs, embedding = self._obs(row, col), self._embedding()
        else:
            episode_return = np.zeros(n)
            episode_length = np.zeros(n, dtype=np.int64)
            obs, embedding = final_obs.copy(), final_embedding.copy()
        info = step_info(embedding, final_embedding, final_obs, episode_return, episode_length)
        return obs, reward, terminated, truncated, info

    # -- checkpoints (NativeVectorState: state_dict, load_state_dict) ---------------------------
    _STATE_KIND = "DeepSeaVectorEnv"
    _STATE_ARRAYS = ("_row", "_col", "_return", "_pre_u", "_next", "_fails")

    def _layout(self) -> dict[str, Any]:
        return {
            "num_envs": self.num_envs, "size": self.size, "stochastic": self.stochastic,
            "mapping_seed": self.mapping_seed, "episodes_ahead": self._ahead,
        }  # fmt: skip

    # -- internals -------------------------------------------------------------------------------
    def _obs(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """One-hot observations of the cells (row, col); zeros where row == size."""
        size = self.size
        obs = np.zeros((row.size, size * size), dtype=np.float32)
        on = row < size
        obs[on.nonzero()[0], (row * size + col)[on]] = 1.0
        return obs

    def _embedding(self, envs: np.ndarray | None = None) -> np.ndarray:
        if envs is None:
            return np.stack([self._row, self._col], axis=1).astype(np.float32)
        return np.stack([self._row[envs], self._col[envs]], axis=1).astype(np.float32)

    def _refill(self, i: int) -> None:
        """Pre-draw sub-env i's failure uniforms for its next episodes."""
        assert self._rngs is not None
        self._pre_u[i] = self._rngs[i].random((self._ahead, self.size))
        self._next[i] = 0

    def _start_episodes(self, envs: np.ndarray) -> None:
        """Put the sub-envs ``envs`` at the start of their next episode."""
        self._row[envs] = 0
        self._col[envs] = 0
        self._return[envs] = 0.0
        if self.stochastic:
            for i in envs[self._next[envs] == self._ahead].tolist():
                self._refill(i)
            rows = self._next[envs]
            self._fails[envs] = self._pre_u[envs, rows] < 1.0 / self.size
            self._next[envs] = rows + 1


if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="tasks.deep_sea:DeepSeaEnv",
        vector_entry_point="tasks.deep_sea:DeepSeaVectorEnv",
    )


# -- the family: its tasks and their agent presets -----------------------------------------------
def deep_sea_embedding_spec(size: int) -> EmbeddingSpec:
    """``(row, column)`` as raw integers, both exact: one cell per grid cell (and per column of
    the off-grid final row); the network sees them scaled by ``1 / size``, about [0, 1]."""
    return EmbeddingSpec(dim=2, location_dims=(), net_scale=1.0 / size)


DEEP_SEA_OPTIONS = (
    TaskOption("stochastic", bool, False, "a right move fails with probability 1/N"),
    TaskOption("mapping_seed", int, 0, "seed of the per-cell action mapping", low=0),
)
"""Options of every Deep Sea task (:class:`DeepSeaEnv` documents their semantics)."""


def presets(algo: str) -> AgentConfig:
    """Deep Sea (Appendix C.6, Table 1): m = Δt = 10, top-1, lr 2.5e-4, PPO+EXP λ = 0.2.

    The paper's values: m = Δt = 10 (``imitation.part_len``, ``lookahead``), K = 1
    (``buffer.top_k``), lr 2.5e-4 for PPO and SL, and the count bonus λ = 0.2 of PPO+EXP (the
    paper's pick from {0.1, 0.2, 0.5, 1}). The rest is this project's choice for episodes of
    exactly N = 10 or 30 steps that always end by termination:

    - ``ppo.num_steps = 30``, a multiple of both suites' episode length: every env starts a
      rollout at an episode start and it holds whole episodes only (3 on deepsea10, 1 on
      deepsea30), so the recurrent policy is always unrolled from a fresh state and no
      rollout ends mid-episode; with 32 envs an iteration is 960 steps (about 2,100 PPO
      updates in 2M steps, where 128 steps would give about 490).
    - ``bootstrap_truncated = False``: nothing is ever truncated (the task declares
      ``time_limit_terminal``), so it changes nothing; set for clarity.
    - ``net.encoder = "mlp"``: the policy also sees the one-hot observation, so the random
      per-cell action mapping is a lookup of the cell; from the embedding (row/N, column/N)
      alone the network would have to fit up to 900 random bits as a smooth function of two
      numbers. The paper's network read "the observation itself" as its embedding.
    - Everything else is Apple-Gold's (:func:`tasks.apple_gold.presets`): 32 envs, the same
      PPO numbers, SL's adaptive J = 10 / 1 around 0.75 accuracy in 4 minibatches of 32
      segments, SL only once the buffer holds more than 32 trajectories (deepsea10 has 66
      reachable cells), r_im 0.1, the release's exploitation schedule reaching p = 1 at
      87.5 % of training, prefixes from t = 1. Untuned on Deep Sea so far.
    """
    demo = uses_demo(algo)
    base = apple_gold.presets(algo)
    return replace(
        base,
        ppo=replace(base.ppo, lr=2.5e-4, num_steps=30, bootstrap_truncated=False),
        net=replace(base.net, encoder="mlp", use_demo=demo),
        sl=replace(base.sl, lr=2.5e-4),
        imitation=replace(base.imitation, part_len=10, lookahead=10),
        buffer=replace(base.buffer, top_k=1),
        exploration=replace(base.exploration, coef=0.2),
    )


def deep_sea_task(size: int) -> TaskSpec:
    """``deepsea<size>``: the N x N Deep Sea of the paper's Appendix C.6."""
    name = f"deepsea{size}"

    def env_kwargs(kw: dict[str, Any]) -> dict[str, Any]:
        # The embedding spec's net_scale is 1 / size: the size is the task's, not the caller's.
        if kw.setdefault("size", size) != size:
            raise ValueError(f"task {name!r}: size is fixed to {size} by the task")
        return kw

    def make_env(**kw: Any) -> DeepSeaEnv:
        return DeepSeaEnv(**env_kwargs(kw))

    def make_vector_env(num_envs: int, **kw: Any) -> DeepSeaVectorEnv:
        return DeepSeaVectorEnv(num_envs, **env_kwargs(kw))

    return TaskSpec(
        name=name,
        description=f"Deep Sea {size}x{size}: +1 only by moving right at every one of the "
        f"{size} steps (optimum 0.99)",
        family="deep_sea",
        embedding_spec=deep_sea_embedding_spec(size),
        env_factory=make_env,
        vector_env_factory=make_vector_env,
        options=DEEP_SEA_OPTIONS,
        # Every episode lasts exactly `size` steps and ends by termination (the agent
        # leaves the grid); nothing is ever truncated.
        time_limit_terminal=True,
        default_algo="dtsil",
        presets=presets,
    )


register(deep_sea_task(10))
register(deep_sea_task(30))

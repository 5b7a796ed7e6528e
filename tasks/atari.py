"""Atari hard-exploration games (Appendix C.2, C.3): Montezuma's Revenge, Pitfall, Venture.

Built on ``ale_py.ALEInterface`` (the ``atari`` extra; its wheel ships the ROMs): the games'
RAM maps (:data:`GAMES`), :class:`AtariEnv` (one game; its docstring is the spec) and
:class:`AtariVectorEnv` (N emulators in one process, same-step autoreset). Checkpoints carry
each game through ALE's own state serialisation (``ALEState.serialize``), not pickled objects.
The family: the three games and their ``-sticky`` variants, registered with their agent presets
(``ale_py`` is imported when a game is built).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Final

import cv2
import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from hdtsil.buffer.schedules import OFFICIAL_RELEASE_SCHEDULE, StepSchedule
from hdtsil.config import AgentConfig, uses_demo
from hdtsil.embedding import EmbeddingSpec
from tasks import apple_gold
from tasks._vector import NativeVectorState, reseed_sub_envs, step_info
from tasks.registry import TaskSpec, optional_module, register

if TYPE_CHECKING:
    from ale_py import ALEInterface

__all__ = [
    "ATARI_SPEC",
    "FRAME_SKIP",
    "GAMES",
    "TIME_LIMIT",
    "AtariEnv",
    "AtariVectorEnv",
    "atari_reward",
    "atari_task",
    "presets",
    "sticky_presets",
]

ENV_ID: Final = "hdtsil/Atari-v0"
FRAME_SKIP: Final = 4
STACK: Final = 4
SIZE: Final = 84
TIME_LIMIT: Final = 4500
NOOP_MAX: Final = 30
STICKY: Final = 0.25


@dataclass(frozen=True)
class Game:
    """A game's ROM and how its RAM gives the embedding."""

    rom: str
    room: Callable[[np.ndarray], int]
    x: Callable[[np.ndarray], float]
    y: Callable[[np.ndarray], float]


def _screen(addr: int, slope: float, offset: float, pixels: int) -> Callable[[np.ndarray], float]:
    """RAM[addr] as a screen coordinate (``slope * RAM + offset`` pixels, fitted on the
    screens: tests/tasks/test_atari.py) scaled onto the 84-cell grid of that axis."""
    return lambda ram: (slope * float(ram[addr]) + offset) * SIZE / pixels


GAMES: Final[dict[str, Game]] = {
    # Fitted against the agent's sprite on the screen (column = 0.97 x + 4.8, row = 326.8 -
    # 1.038 y for Montezuma; column = x + 3.5, row = 1.056 y + 72.5 for Pitfall). Venture's
    # sprite flickers: its directions are checked (RIGHT raises x, DOWN raises y), the scale
    # is the RAM's own, one unit per pixel.
    "montezuma": Game(
        "montezuma_revenge",
        room=lambda ram: int(ram[3]) + 24 * int(ram[57]),
        x=_screen(42, 0.97, 4.8, 160),
        y=_screen(43, -1.038, 326.8, 210),
    ),
    "pitfall": Game(
        "pitfall",
        room=lambda ram: int(ram[1]),
        x=_screen(97, 1.0, 3.5, 160),
        y=_screen(105, 1.056, 72.5, 210),
    ),
    "venture": Game(
        "venture",
        room=lambda ram: int(ram[90]),
        x=_screen(85, 1.0, 0.0, 160),
        y=_screen(26, 1.0, 0.0, 210),
    ),
}


def _ale_py() -> Any:
    """The ``ale_py`` module (the ``atari`` extra), imported when a game is first built."""
    return optional_module("ale_py", "atari", "the Atari games")


def _ale(game: Game, sticky: float, seed: int) -> ALEInterface:
    ale_py = _ale_py()
    ale = ale_py.ALEInterface()
    ale.setLoggerMode(ale_py.LoggerMode.Error)
    ale.setInt("random_seed", int(seed) % (2**31))
    ale.setFloat("repeat_action_probability", float(sticky))
    ale.setInt("frame_skip", 1)
    ale.setInt("max_num_frames_per_episode", 0)
    ale.loadROM(ale_py.roms.get_rom_path(game.rom))
    return ale


class _Game:
    """One running game: the emulator, its frame stack, episode counters."""

    def __init__(self, game: Game, sticky: float, noop_max: int, seed: int) -> None:
        self.game = game
        self.sticky, self.noop_max = float(sticky), int(noop_max)
        self.ale = _ale(game, sticky, seed)
        self.actions = self.ale.getLegalActionSet()  # the full set of 18
        self.h, self.w = self.ale.getScreenDims()
        self.frames = np.zeros((2, self.h, self.w), dtype=np.uint8)
        self.stack = np.zeros((STACK, SIZE, SIZE), dtype=np.uint8)
        self.t = 0
        self.cum = 0.0

    def _image(self) -> np.ndarray:
        top = np.maximum(self.frames[0], self.frames[1])
        return cv2.resize(top, (SIZE, SIZE), interpolation=cv2.INTER_AREA)

    def _act(self, a: int) -> tuple[float, bool]:
        reward = 0.0
        for k in range(FRAME_SKIP):
            reward += self.ale.act(self.actions[a])
            if k >= FRAME_SKIP - 2:
                self.ale.getScreenGrayscale(self.frames[k - (FRAME_SKIP - 2)])
            if self.ale.game_over():
                self.ale.getScreenGrayscale(self.frames[1])
                break
        return reward, self.ale.game_over()

    def reset(self, rng: np.random.Generator) -> None:
        self.ale.reset_game()
        noops = int(rng.integers(0, self.noop_max + 1)) if self.noop_max else 0
        self.ale.getScreenGrayscale(self.frames[0])
        self.frames[1] = self.frames[0]
        for _ in range(noops):
            _, over = self._act(0)
            if over:
                self.ale.reset_game()
        img = self._image()
        self.stack[:] = img
        self.t, self.cum = 0, 0.0

    def step(self, a: int) -> tuple[float, bool, bool]:
        reward, over = self._act(a)
        self.stack[:-1] = self.stack[1:]
        self.stack[-1] = self._image()
        self.t += 1
        self.cum += max(reward, 0.0)
        return reward, over, (not over) and self.t >= TIME_LIMIT

    def embedding(self) -> np.ndarray:
        ram = self.ale.getRAM()
        g = self.game
        return np.array([g.room(ram), g.x(ram), g.y(ram), self.cum], dtype=np.float32)


class AtariEnv(gymnasium.Env[np.ndarray, np.int64]):
    """One game: the spec.

    Actions
        ``Discrete(18)``, the full action set. One agent step repeats the action for 4 frames.

    Observations
        ``Box(0, 255, (4, 84, 84), uint8)``: the pixel-wise maximum of the last two frames'
        grayscale screens, resized to 84 x 84 (opencv, area interpolation), the last 4 such
        images stacked.

    Rewards and episode
        The reward is the sum over the 4 frames; the episode terminates at game over and is
        truncated after 4,500 agent steps.

    Randomness (a task option)
        Either a random initial delay of 0 to 30 no-op agent steps drawn per episode from the
        env's generator (``noop_max=30``, C.2), or sticky actions, ALE's own
        ``repeat_action_probability=0.25`` (C.3).

    Info
        ``info["embedding"]``: ``(room, x, y, cumulative positive reward)`` read from the
        console's RAM, x and y on the 84 x 84 grid (the screen is 160 x 210 pixels; the RAM's
        own coordinate is mapped affinely onto the screen, per game, y pointing down as on the
        screen): Montezuma's Revenge room RAM[3] plus 24 x level (RAM[57]), x RAM[42], y
        RAM[43]; Pitfall screen RAM[1], x RAM[97], y RAM[105]; Venture room RAM[90], x RAM[85],
        y RAM[26]. ``tests/tasks/test_atari.py`` drives scripted actions and checks the
        embedding against the screen.

    Version history
        v0: initial version.

    Args:
        game: ``"montezuma"``, ``"pitfall"`` or ``"venture"``.
        sticky: sticky actions with probability 0.25 (else a 0-30 no-op delay).
    """

    metadata = {"render_modes": []}

    def __init__(self, game: str = "montezuma", sticky: bool = False) -> None:
        if game not in GAMES:
            raise ValueError(f"game must be one of {sorted(GAMES)}, got {game!r}")
        self.game_name, self.sticky = game, bool(sticky)
        self._seed = 0
        self._g = _Game(GAMES[game], STICKY if sticky else 0.0, 0 if sticky else NOOP_MAX, 0)
        self.action_space = spaces.Discrete(len(self._g.actions))
        self.observation_space = spaces.Box(0, 255, (STACK, SIZE, SIZE), dtype=np.uint8)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:  # the emulator's own generator (sticky actions) follows the seed
            self._g.ale.setInt("random_seed", int(seed) % (2**31))
            self._g.ale.loadROM(_ale_py().roms.get_rom_path(self._g.game.rom))
        self._g.reset(self.np_random)
        return self._g.stack.copy(), {"embedding": self._g.embedding()}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        reward, term, trunc = self._g.step(int(action))
        return self._g.stack.copy(), reward, term, trunc, {"embedding": self._g.embedding()}

    @property
    def ale(self) -> ALEInterface:
        return self._g.ale


class AtariVectorEnv(NativeVectorState, VectorEnv):
    """N games stepped in one process, same-step autoreset; sub-env i seeded ``seed + i``
    gives the transitions of :class:`AtariEnv` seeded ``seed + i`` and reset after every
    episode."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int, game: str = "montezuma", sticky: bool = False) -> None:
        if game not in GAMES:
            raise ValueError(f"game must be one of {sorted(GAMES)}, got {game!r}")
        self.num_envs = n = int(num_envs)
        self.max_episode_steps = TIME_LIMIT
        self.game_name, self.sticky = game, bool(sticky)
        self._games = [
            _Game(GAMES[game], STICKY if sticky else 0.0, 0 if sticky else NOOP_MAX, 0)
            for _ in range(n)
        ]
        self.single_action_space = spaces.Discrete(len(self._games[0].actions))
        self.action_space = batch_space(self.single_action_space, n)
        self.single_observation_space = spaces.Box(0, 255, (STACK, SIZE, SIZE), dtype=np.uint8)
        self.observation_space = batch_space(self.single_observation_space, n)
        self._rngs: list[np.random.Generator] | None = None
        self._started = False
        self._stacks = np.zeros((n, STACK, SIZE, SIZE), dtype=np.uint8)
        self._frames = np.zeros((n, 2, *self._games[0].frames.shape[1:]), dtype=np.uint8)
        self._counters = np.zeros((n, 2), dtype=np.float64)

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        self._rngs, fresh = reseed_sub_envs(self._rngs, seed, self.num_envs)
        if seed is not None:
            for i in fresh:
                g = self._games[i]
                g.ale.setInt("random_seed", int(self._seed_of(seed, i)) % (2**31))
                g.ale.loadROM(_ale_py().roms.get_rom_path(g.game.rom))
        for i, g in enumerate(self._games):
            g.reset(self._rngs[i])
        self._started = True
        return self._obs(), {"embedding": self._embedding()}

    @staticmethod
    def _seed_of(seed: int | Sequence[int | None], i: int) -> int:
        if isinstance(seed, int | np.integer):
            return int(seed) + i
        s = list(seed)[i]
        return 0 if s is None else int(s)

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("AtariVectorEnv.step: call reset() first")
        a = np.asarray(actions)
        n = self.num_envs
        if a.shape != (n,):
            raise ValueError(f"AtariVectorEnv.step: actions must have shape ({n},), got {a.shape}")
        reward = np.zeros(n)
        term = np.zeros(n, dtype=bool)
        trunc = np.zeros(n, dtype=bool)
        for i, g in enumerate(self._games):
            reward[i], term[i], trunc[i] = g.step(int(a[i]))
        final_obs, final_embedding = self._obs(), self._embedding()
        done = term | trunc
        episode_return = np.zeros(n)
        episode_length = np.zeros(n, dtype=np.int64)
        for i in np.flatnonzero(done).tolist():
            g = self._games[i]
            episode_return[i], episode_length[i] = g.cum, g.t
            assert self._rngs is not None
            g.reset(self._rngs[i])
        if done.any():
            obs, embedding = self._obs(), self._embedding()
        else:
            obs, embedding = final_obs.copy(), final_embedding.copy()
        info = step_info(embedding, final_embedding, final_obs, episode_return, episode_length)
        return obs, reward, term, trunc, info

    def _obs(self) -> np.ndarray:
        return np.stack([g.stack for g in self._games])

    def _embedding(self) -> np.ndarray:
        return np.stack([g.embedding() for g in self._games])

    # -- checkpoints (NativeVectorState) -----------------------------------------------------------
    _STATE_KIND = "AtariVectorEnv"
    _STATE_ARRAYS = ("_stacks", "_frames", "_counters")

    def _layout(self) -> dict[str, Any]:
        return {"num_envs": self.num_envs, "game": self.game_name, "sticky": self.sticky,
                "ale_py": _ale_py().__version__}  # fmt: skip

    def _before_state(self) -> dict[str, Any]:
        for i, g in enumerate(self._games):
            self._stacks[i], self._frames[i] = g.stack, g.frames
            self._counters[i] = (g.t, g.cum)
        # each emulator through ALE's own serialisation (its generator included)
        return {"emulators": [g.ale.cloneState(include_rng=True).serialize() for g in self._games]}

    def _after_state(self, extra: dict[str, Any]) -> None:
        blobs = extra.get("emulators")
        if not isinstance(blobs, list) or len(blobs) != self.num_envs:
            raise ValueError(f"env state: expected {self.num_envs} serialised emulators")
        for g, blob, stack, frames, (t, cum) in zip(
            self._games, blobs, self._stacks, self._frames, self._counters, strict=True
        ):
            g.ale.restoreState(_ale_py().ALEState(blob))
            g.stack[:], g.frames[:] = stack, frames
            g.t, g.cum = int(t), float(cum)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="tasks.atari:AtariEnv",
        vector_entry_point="tasks.atari:AtariVectorEnv",
    )


# -- the family: its tasks and their agent presets -----------------------------------------------
ATARI_SPEC = EmbeddingSpec(
    dim=4,
    location_dims=(1, 2),
    low=(0.0, 0.0),
    high=(84.0, 84.0),
    delta=0.1,
    net_dims=(1, 2, 3),
    net_scale=(1.0 / 84.0, 1.0 / 84.0, 1.0 / 1000.0),
)
"""``(room, x, y, cumulative positive reward)`` of the Atari games: cells of 0.1 of the
normalised 84 x 84 location (8.4 grid units, the paper's), room and reward exact; the network
is not given the room number (neighbouring numbers are not neighbouring rooms)."""


def atari_reward(rewards: np.ndarray) -> np.ndarray:
    """f(r) = 2 * clip(r, 0, 1) of Eq. 1 on Atari (``imitation.reward_fn = "atari"``)."""
    return 2.0 * np.clip(np.asarray(rewards, dtype=np.float64), 0.0, 1.0)


def presets(algo: str, sticky: bool = False) -> AgentConfig:
    """Atari hard-exploration games (Appendix C.2, C.3, Table 1): the CNN encoder,
    f(r) = 2 clip(r, 0, 1), m = Δt = 20, top-10, lr 2.5e-4, PPO+EXP λ = 1; with sticky actions
    exploration only for the first 7/8 of training, then exploitation (``StepSchedule``).

    This project's choices: 32 envs x 128 steps and the other PPO numbers as Apple-Gold's,
    bootstrapped truncation at the 4,500-step limit, SL as Apple-Gold's. Observations (B.3:
    kept only for rarely visited cells) are kept while an entry's visit count n is below 100,
    where its exploration weight 1 / sqrt(n) has fallen to a tenth of a new cell's
    (``bench/bench_atari_memory.py`` measures the memory this takes). The CNN computes in
    bfloat16 where the CPU has bfloat16 instructions (``net.cnn_dtype = "auto"``; parameters
    and features float32): 1.6x the training throughput on the Intel 2-core machine; float32
    elsewhere, where bfloat16 is emulated and over ten times slower (docs/tasks.md,
    departures).
    """
    demo = uses_demo(algo)
    base = apple_gold.presets(algo)
    schedule = StepSchedule(0.875) if sticky else OFFICIAL_RELEASE_SCHEDULE
    return replace(
        base,
        ppo=replace(base.ppo, lr=2.5e-4, bootstrap_truncated=True),
        net=replace(base.net, encoder="cnn", use_demo=demo, cnn_dtype="auto"),
        imitation=replace(base.imitation, part_len=20, lookahead=20, reward_fn="atari"),
        buffer=replace(base.buffer, top_k=10, schedule=schedule, obs_max_visits=100),
        exploration=replace(base.exploration, coef=1.0),
    )


def sticky_presets(algo: str) -> AgentConfig:
    """:func:`presets` of the ``-sticky`` variants."""
    return presets(algo, sticky=True)


def atari_task(name: str, game: str, sticky: bool) -> TaskSpec:
    """The :class:`TaskSpec` of ``game`` (its envs need the ``atari`` extra, imported when
    they are built); ``sticky``: sticky actions instead of the no-op delay."""

    def make_env(**kw: Any) -> AtariEnv:
        return AtariEnv(game=game, sticky=sticky, **kw)

    def make_vector_env(num_envs: int, **kw: Any) -> AtariVectorEnv:
        return AtariVectorEnv(num_envs, game=game, sticky=sticky, **kw)

    variant = "sticky actions p = 0.25" if sticky else "random 0-30 no-op start"
    return TaskSpec(
        name=name,
        description=f"Atari {game} ({variant}; 4,500-step limit, bootstrapped)",
        family="atari_sticky" if sticky else "atari",
        embedding_spec=ATARI_SPEC,
        env_factory=make_env,
        vector_env_factory=make_vector_env,
        time_limit_terminal=False,
        default_algo="dtsil",
        room_dim=0,
        fps=15,  # 4 emulator frames of 60 Hz per agent step
        frame_stack=STACK,
        presets=sticky_presets if sticky else presets,
        frames_per_step=FRAME_SKIP,
        imitation_rewards=(("atari", atari_reward),),
    )


for _game in ("montezuma", "pitfall", "venture"):
    register(atari_task(_game, _game, False))
    register(atari_task(f"{_game}-sticky", _game, True))

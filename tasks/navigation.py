"""First-person navigation with highly random starts (Appendix C.4), on MiniWorld.

A house of six rooms built with MiniWorld's own API (:data:`ROOMS`, :data:`DOORS`), a fixed
red box as the target (+10 on reaching it, the episode ends), the start drawn anywhere in the
upper two rooms, first-person RGB frames. :class:`NavigationEnv` (one agent; its docstring is
the spec) and :class:`NavigationVectorEnv` (N agents in one MiniWorld world, same-step
autoreset; ``tests/tasks/test_navigation.py`` checks the two agree). The family:
``navigation``, registered with its agent presets (``miniworld`` and headless EGL rendering,
the ``navigation`` extra, are needed only when an env is built).
"""

from __future__ import annotations

import contextlib
import io
import math
import os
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
from tasks.registry import TaskOption, TaskSpec, optional_module, register

__all__ = [
    "ACTIONS",
    "DOORS",
    "ENV_ID",
    "NAVIGATION_OPTIONS",
    "NAVIGATION_SPEC",
    "ROOMS",
    "START_ROOMS",
    "TARGET",
    "NavigationEnv",
    "NavigationVectorEnv",
    "embedding_of",
    "presets",
    "reached_target",
]

ENV_ID: Final = "hdtsil/Navigation-v0"

TIME_LIMIT: Final = 250
OBS_HEIGHT: Final = 60
OBS_WIDTH: Final = 80
TARGET_REWARD: Final = 10.0
FORWARD_STEP: Final = 0.15  # MiniWorld's default forward step (units)
TURN_STEP: Final = 15.0  # MiniWorld's default turn (degrees)
START_MARGIN: Final = 0.5  # start positions keep this far from a room's walls (radius 0.4)
ACTIONS: Final = ("forward", "backward", "turn left", "turn right")
TWO_PI: Final = 2.0 * math.pi
_YAW_MAX: Final = 1.0 - 1e-5  # a yaw just below 2 pi stays in the last cell after float32

# (name, min_x, max_x, min_z, max_z, wall texture, floor texture); x to the east, z to the
# south in MiniWorld's top view (north = smaller z)
ROOMS: Final[tuple[tuple[str, float, float, float, float, str, str], ...]] = (
    ("A0", 0.0, 4.0, 0.0, 4.0, "brick_wall", "floor_tiles_bw"),
    ("A1", 5.0, 9.0, 0.0, 4.0, "wood", "asphalt"),
    ("A2", 10.0, 14.0, 0.0, 4.0, "marble", "wood_planks"),
    ("B0", 0.0, 4.0, 5.0, 9.0, "stucco", "floor_tiles_bw"),
    ("B1", 5.0, 9.0, 5.0, 9.0, "cinder_blocks", "asphalt"),
    ("B2", 10.0, 14.0, 5.0, 9.0, "drywall", "wood_planks"),
)
"""The six rooms: an upper row A0-A2 and a lower row B0-B2, each 4 x 4 units, 1 unit apart."""

DOORS: Final[tuple[tuple[str, str], ...]] = (
    ("A0", "A1"),
    ("A1", "A2"),
    ("A0", "B0"),
    ("B0", "B1"),
    ("B1", "B2"),
)
"""Doorways (2 units wide, in the middle of the facing walls, joined by a 1-unit passage). A2
is a dead end and A1 / B1 are not joined: the way from the upper row to the target runs
through A0, B0 and B1."""

START_ROOMS: Final = ("A0", "A1")
"""The start region: anywhere in these rooms (``START_MARGIN`` from their walls), any heading."""

TARGET: Final = (12.5, 7.5)
"""(x, z) of the target box, in B2."""
TARGET_SIZE: Final = 0.8


def _room(name: str) -> tuple[float, float, float, float]:
    for r in ROOMS:
        if r[0] == name:
            return r[1], r[2], r[3], r[4]
    raise KeyError(name)


EXTENT: Final = (
    min(r[1] for r in ROOMS),
    max(r[2] for r in ROOMS),
    min(r[3] for r in ROOMS),
    max(r[4] for r in ROOMS),
)
"""(min_x, max_x, min_z, max_z) of the house: the embedding's ranges."""


def _start_rects() -> tuple[np.ndarray, np.ndarray]:
    """(R, 4) start rectangles (min_x, max_x, min_z, max_z) and (R,) cumulative area shares."""
    rects = np.array(
        [[x0 + START_MARGIN, x1 - START_MARGIN, z0 + START_MARGIN, z1 - START_MARGIN]
         for x0, x1, z0, z1 in (_room(n) for n in START_ROOMS)]
    )  # fmt: skip
    area = (rects[:, 1] - rects[:, 0]) * (rects[:, 3] - rects[:, 2])
    return rects, np.cumsum(area) / area.sum()


_START_RECTS, _START_CUM = _start_rects()


def draw_start(rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """A start (position (3,) with y = 0, heading in [0, 2 pi)): one block of 4 uniforms from
    ``rng`` (the room by area, x, z, heading)."""
    u = rng.random(4)
    r = min(int(np.searchsorted(_START_CUM, u[0], side="right")), len(_START_CUM) - 1)
    x0, x1, z0, z1 = _START_RECTS[r]
    pos = np.array([x0 + u[1] * (x1 - x0), 0.0, z0 + u[2] * (z1 - z0)])
    return pos, float(u[3] * TWO_PI)


def embedding_of(pos: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(..., 3) float32 ``(x, z, yaw)`` normalised to [0, 1]: x and z over the house's extent,
    yaw = (heading mod 2 pi) / 2 pi; from positions (..., 3) (MiniWorld's x, y, z) and
    headings (...)."""
    pos = np.asarray(pos, dtype=np.float64)
    x0, x1, z0, z1 = EXTENT
    yaw = np.mod(np.asarray(heading, dtype=np.float64), TWO_PI) / TWO_PI
    out = np.stack(
        [(pos[..., 0] - x0) / (x1 - x0), (pos[..., 2] - z0) / (z1 - z0), yaw], axis=-1
    ).astype(np.float32)
    np.clip(out, 0.0, _YAW_MAX, out=out)
    return out


def reached_target(pos: np.ndarray, reach: float) -> np.ndarray:
    """(...,) bool: the agent at ``pos`` (..., 3) is within ``reach`` of the target's centre
    (MiniWorld's ``near``: the box's and the agent's radii plus 1.1 x its largest forward
    step)."""
    pos = np.asarray(pos, dtype=np.float64)
    d = np.hypot(pos[..., 0] - TARGET[0], pos[..., 2] - TARGET[1])
    return d < reach


# -- the simulator --------------------------------------------------------------------------------


def _miniworld() -> Any:
    """MiniWorld (the ``navigation`` extra) with pyglet headless through EGL, imported when a
    house is first built."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    pyglet = optional_module("pyglet", "navigation", "the navigation task's envs")
    pyglet.options["headless"] = True
    return optional_module("miniworld.miniworld", "navigation", "the navigation task's envs")


_WORLD_CLASS: list[Any] = []


def _world_class() -> Any:
    if _WORLD_CLASS:
        return _WORLD_CLASS[0]
    mw = _miniworld()
    from miniworld.entity import Box

    class House(mw.MiniWorldEnv):
        """The house: rooms, doorways and the target box, built once; the agent is moved and
        rendered per sub-env by :class:`_Sim` (MiniWorld's ``reset`` is never called again)."""

        def _gen_world(self) -> None:
            rooms = {}
            for name, x0, x1, z0, z1, wall, floor in ROOMS:
                rooms[name] = self.add_rect_room(
                    min_x=x0, max_x=x1, min_z=z0, max_z=z1, wall_tex=wall, floor_tex=floor
                )
            for a, b in DOORS:
                ra, rb = _room(a), _room(b)
                if ra[2] == rb[2]:  # side by side: a doorway in z
                    mid = (ra[2] + ra[3]) / 2
                    self.connect_rooms(rooms[a], rooms[b], min_z=mid - 1, max_z=mid + 1, max_y=2.2)
                else:  # one above the other: a doorway in x
                    mid = (ra[0] + ra[1]) / 2
                    self.connect_rooms(rooms[a], rooms[b], min_x=mid - 1, max_x=mid + 1, max_y=2.2)
            self.box = self.place_entity(
                Box(color="red", size=TARGET_SIZE), pos=np.array([TARGET[0], 0.0, TARGET[1]]),
                dir=0.0,
            )  # fmt: skip
            start, heading = draw_start(np.random.default_rng(0))
            self.place_agent(pos=start, dir=heading)

    _WORLD_CLASS.append(House)
    return House


class _Sim:
    """One MiniWorld house: MiniWorld's own movement and collision for any agent state, and the
    first-person frame from it.

    MiniWorld compiles a world's static geometry into GL display list 1, which the GL contexts
    of a process share: every house here compiles the same geometry, so any number of them
    render alike in one process, but another MiniWorld env built in the same process
    replaces it (a limitation of MiniWorld between its own envs)."""

    def __init__(self, obs_height: int, obs_width: int) -> None:
        house = _world_class()
        with contextlib.redirect_stdout(io.StringIO()):  # MiniWorld prints its GL fallbacks
            self.world = house(
                obs_width=obs_width, obs_height=obs_height, window_width=obs_width,
                window_height=obs_height, max_episode_steps=10**9,
            )  # fmt: skip
        w = self.world
        self.reach = float(w.box.radius + w.agent.radius + 1.1 * w.max_forward_step)
        self.shape = (obs_height, obs_width, 3)

    def move(self, pos: np.ndarray, heading: float, action: int) -> tuple[np.ndarray, float]:
        """The agent state after ``action`` (0 forward, 1 backward, 2 left, 3 right) from
        (pos, heading): MiniWorld's ``move_agent`` (blocked by walls and the target box: the
        agent stays) and ``turn_agent``; the heading kept in [0, 2 pi)."""
        agent = self.world.agent
        agent.pos = np.array(pos, dtype=np.float64)
        agent.dir = float(heading)
        if action == 0:
            self.world.move_agent(FORWARD_STEP, 0.0)
        elif action == 1:
            self.world.move_agent(-FORWARD_STEP, 0.0)
        elif action == 2:
            self.world.turn_agent(TURN_STEP)
        else:
            self.world.turn_agent(-TURN_STEP)
        agent.dir = float(np.mod(agent.dir, TWO_PI))
        return np.array(agent.pos, dtype=np.float64), agent.dir

    def render(self, pos: np.ndarray, heading: float, out: np.ndarray | None = None) -> np.ndarray:
        """The (H, W, 3) uint8 first-person frame of an agent at (pos, heading)."""
        w = self.world
        w.agent.pos = np.array(pos, dtype=np.float64)
        w.agent.dir = float(heading)
        frame = w.render_obs()
        if out is None:
            return np.array(frame, dtype=np.uint8, copy=True)
        out[...] = frame
        return out

    def close(self) -> None:
        self.world.close()
        self.world.shadow_window.close()


def _check_frame(obs_height: Any, obs_width: Any) -> tuple[int, int]:
    for name, v in (("obs_height", obs_height), ("obs_width", obs_width)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 8 <= v <= 512:
            raise ValueError(f"{name} must be an integer in [8, 512], got {v!r}")
    return int(obs_height), int(obs_width)


def _check_time_limit(time_limit: Any) -> int:
    if isinstance(time_limit, bool) or not isinstance(time_limit, int | np.integer):
        raise ValueError(f"time_limit must be a positive integer, got {time_limit!r}")
    if time_limit < 1:
        raise ValueError(f"time_limit must be a positive integer, got {time_limit!r}")
    return int(time_limit)


def _spaces(h: int, w: int) -> tuple[spaces.Discrete, spaces.Box]:
    return spaces.Discrete(len(ACTIONS)), spaces.Box(0, 255, shape=(h, w, 3), dtype=np.uint8)


class NavigationEnv(gymnasium.Env[np.ndarray, np.int64]):
    """First-person navigation to a fixed target in a house of six rooms: the spec.

    House
        Six rooms of 4 x 4 units built with MiniWorld's ``add_rect_room`` / ``connect_rooms``
        (:data:`ROOMS`): an upper row A0, A1, A2 and a lower row B0, B1, B2, each room with its
        own wall texture, 2-unit doorways (:data:`DOORS`) A0-A1, A1-A2, A0-B0, B0-B1, B1-B2 (A2
        a dead end). The target, a red box of side 0.8, stands at (12.5, 7.5) in B2.

    Actions
        ``Discrete(4)``: 0 forward, 1 backward (0.15 units, MiniWorld's ``move_agent``: a move
        into a wall or the box leaves the agent where it was), 2 turn left, 3 turn right (15
        degrees, ``turn_agent``). MiniWorld's defaults, no domain randomisation.

    Reward and episode
        +10 when the step ends within MiniWorld's ``near`` distance of the box (the two radii
        plus 1.1 x 0.17, its largest forward step: 1.15 units from the box's centre), and the
        episode terminates; no other reward. Truncated after ``time_limit`` steps (250), a
        task end for the learner (the frame holds no clock: ``time_limit_terminal``).

    Start
        Uniform over the floor of A0 and A1 (by area, 0.5 units from their walls), heading
        uniform in [0, 2 pi): one block of 4 uniforms from the env's generator per reset
        (:func:`draw_start`); steps draw nothing.

    Observations
        ``Box(0, 255, (obs_height, obs_width, 3), uint8)``: the agent's first-person RGB frame
        (MiniWorld's ``render_obs``, 60 x 80 by default).

    Info
        ``info["embedding"]``: float32 ``(x, z, yaw)`` normalised to [0, 1] (x over 0-14, z
        over 0-9, yaw = heading mod 2 pi over 2 pi; cells: ``NAVIGATION_SPEC``).

    Version history
        v0: initial version.

    Args:
        time_limit: steps per episode.
        obs_height, obs_width: the frame's size.
    """

    metadata = {"render_modes": []}

    def __init__(
        self, time_limit: int = TIME_LIMIT, obs_height: int = OBS_HEIGHT, obs_width: int = OBS_WIDTH
    ) -> None:
        self.time_limit = _check_time_limit(time_limit)
        h, w = _check_frame(obs_height, obs_width)
        self._sim = _Sim(h, w)
        self.action_space, self.observation_space = _spaces(h, w)
        self._pos = np.zeros(3)
        self._dir = 0.0
        self._t = 0
        self._started = False

    @property
    def world(self) -> Any:
        """The MiniWorld env holding the house; ``world.agent`` is this env's agent after a
        step (the simulator's own state: ``pos``, ``dir``)."""
        return self._sim.world

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._pos, self._dir = draw_start(self.np_random)
        self._t = 0
        self._started = True
        return self._obs(), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("NavigationEnv.step: call reset() first")
        if not self.action_space.contains(np.int64(action) if np.ndim(action) == 0 else action):
            raise ValueError(f"NavigationEnv.step: action must be in 0..3, got {action!r}")
        self._pos, self._dir = self._sim.move(self._pos, self._dir, int(action))
        self._t += 1
        terminated = bool(reached_target(self._pos, self._sim.reach))
        reward = TARGET_REWARD if terminated else 0.0
        truncated = not terminated and self._t >= self.time_limit
        return self._obs(), reward, terminated, truncated, self._info()

    def _obs(self) -> np.ndarray:
        return self._sim.render(self._pos, self._dir)

    def _info(self) -> dict[str, Any]:
        return {"embedding": embedding_of(self._pos, self._dir)}

    def close(self) -> None:
        sim = self.__dict__.pop("_sim", None)
        if sim is not None:
            sim.close()


class NavigationVectorEnv(NativeVectorState, VectorEnv):
    """N agents in one MiniWorld house, same-step autoreset.

    Sub-env i, seeded with ``seed + i``, gives the transitions of :class:`NavigationEnv`
    seeded with ``seed + i`` and reset after every episode. The agents' states are arrays
    (position, heading, step, return); each step moves every agent with MiniWorld's own
    movement and renders its frame from the one house. ``step`` returns ``(obs, rewards
    float64 (N,), terminated, truncated, info)``; for an env whose episode ended, ``obs`` is
    already the first frame of its next episode, and ``info`` holds ``embedding``,
    ``final_embedding``, ``final_obs``, ``episode_return`` and ``episode_length``. Its
    checkpoint state is the arrays and the generators (the frames are rendered from them).
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int,
        time_limit: int = TIME_LIMIT,
        obs_height: int = OBS_HEIGHT,
        obs_width: int = OBS_WIDTH,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.num_envs = n = int(num_envs)
        self.time_limit = _check_time_limit(time_limit)
        self.max_episode_steps = self.time_limit
        h, w = _check_frame(obs_height, obs_width)
        self._sim = _Sim(h, w)
        self.single_action_space, self.single_observation_space = _spaces(h, w)
        self.action_space = batch_space(self.single_action_space, n)
        self.observation_space = batch_space(self.single_observation_space, n)
        self._rngs: list[np.random.Generator] | None = None
        self._pos = np.zeros((n, 3))
        self._dir = np.zeros(n)
        self._t = np.zeros(n, dtype=np.int64)
        self._cum = np.zeros(n)
        self._started = False

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        self._rngs, _ = reseed_sub_envs(self._rngs, seed, self.num_envs)
        self._start_episodes(np.arange(self.num_envs))
        self._started = True
        return self._frames(np.arange(self.num_envs)), {"embedding": self._embedding()}

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("NavigationVectorEnv.step: call reset() first")
        n = self.num_envs
        a = np.asarray(actions)
        if a.shape != (n,) or a.dtype.kind not in "iu" or ((a < 0) | (a >= len(ACTIONS))).any():
            raise ValueError(
                f"NavigationVectorEnv.step: actions must be ({n},) integers in 0..3, got "
                f"shape {a.shape}, dtype {a.dtype}"
            )
        move = self._sim.move
        for i, act in enumerate(a.tolist()):
            self._pos[i], self._dir[i] = move(self._pos[i], float(self._dir[i]), act)
        self._t += 1
        terminated = reached_target(self._pos, self._sim.reach)
        reward = np.where(terminated, TARGET_REWARD, 0.0)
        self._cum += reward
        truncated = ~terminated & (self._t >= self.time_limit)
        everyone = np.arange(n)
        final_obs = self._frames(everyone)
        final_embedding = self._embedding()
        done = terminated | truncated
        ended = np.flatnonzero(done)
        episode_return = np.where(done, self._cum, 0.0)
        episode_length = np.where(done, self._t, 0)
        obs = final_obs.copy()
        if ended.size:
            self._start_episodes(ended)
            obs[ended] = self._frames(ended)
            embedding = self._embedding()
        else:
            embedding = final_embedding.copy()
        info = step_info(embedding, final_embedding, final_obs, episode_return, episode_length)
        return obs, reward, terminated, truncated, info

    def close(self, **kwargs: Any) -> None:
        sim = self.__dict__.pop("_sim", None)
        if sim is not None:
            sim.close()

    # -- checkpoints (NativeVectorState: state_dict, load_state_dict) ---------------------------
    _STATE_KIND = "NavigationVectorEnv"
    _STATE_ARRAYS = ("_pos", "_dir", "_t", "_cum")

    def _layout(self) -> dict[str, Any]:
        h, w, _ = self._sim.shape
        return {
            "num_envs": self.num_envs, "time_limit": self.time_limit, "obs_height": h,
            "obs_width": w,
        }  # fmt: skip

    # -- internals -------------------------------------------------------------------------------
    def _start_episodes(self, envs: np.ndarray) -> None:
        assert self._rngs is not None
        for i in envs.tolist():
            self._pos[i], self._dir[i] = draw_start(self._rngs[i])
        self._t[envs] = 0
        self._cum[envs] = 0.0

    def _frames(self, envs: np.ndarray) -> np.ndarray:
        out = np.empty((len(envs), *self._sim.shape), dtype=np.uint8)
        for k, i in enumerate(envs.tolist()):
            self._sim.render(self._pos[i], float(self._dir[i]), out[k])
        return out

    def _embedding(self) -> np.ndarray:
        return embedding_of(self._pos, self._dir)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="tasks.navigation:NavigationEnv",
        vector_entry_point="tasks.navigation:NavigationVectorEnv",
    )


# -- the family: its task and its agent presets ---------------------------------------------------
NAVIGATION_SPEC = EmbeddingSpec(dim=3, location_dims=(0, 1, 2), delta=0.1)
"""``(x, z, yaw)``, each normalised to [0, 1] by the env: cells of 0.1 per dimension (C.4's
δ): 1.4 x 0.9 units of the house and 36 degrees of heading."""

NAVIGATION_OPTIONS: Final = (
    TaskOption("time_limit", int, TIME_LIMIT, "steps per episode (C.4: 250)", low=1),
    TaskOption("obs_height", int, OBS_HEIGHT, "height of the RGB frame", low=8, high=512),
    TaskOption("obs_width", int, OBS_WIDTH, "width of the RGB frame", low=8, high=512),
)


def presets(algo: str) -> AgentConfig:
    """Navigation (Appendix C.4, Table 1): lr 2.5e-4, m = Δt = 10, J = 10 while SL accuracy
    < 0.75 (else 1), top-10, f(r) = r, PPO+EXP λ = 10, and the buffer's highly-random-initial
    mode (Alg. 4-5).

    The paper's values: lr 2.5e-4, m = Δt = 10 (``imitation``), adaptive J (Apple-Gold's
    ``sl``), K = 10 (``buffer.top_k``), the identity reward transform, λ = 10 (Table 1's
    pick from {5, 10, 20, 50}; this project has not searched it on this house yet), DTSIL's
    buffer keyed by (start cell, end cell) and concatenating rewarding episodes onto other
    starts' trajectories (``buffer.random_initial``, Alg. 4-5, for the methods that follow
    demonstrations; the baselines' buffers only count the states reached, by end cell, as
    Figure 7's "number of states"). This project's choices: the CNN encoder over the RGB
    frame (C.4's three convolutional layers: the Nature CNN, in float32: on this AMD machine,
    without AVX512-BF16, Atari's bfloat16 autocast made its forward + backward 13 times
    slower, bench/results/cnn_encoder_amd.json), observations kept while an entry's visit
    count is below 100 (``buffer.obs_max_visits``, as on Atari: B.3's "rarely visited"),
    exploitation only among a start's trajectories with its best total
    (``buffer.exploit_gap = 0``, Alg. 4's "reaching the near-optimal score": each start holds
    many 0-reward entries and few or no rewarding ones), the other numbers (32 envs x 128
    steps, the release's exploitation schedule, SL's batches) Apple-Gold's.
    """
    demo = uses_demo(algo)
    base = apple_gold.presets(algo)
    return replace(
        base,
        ppo=replace(base.ppo, lr=2.5e-4),
        net=replace(base.net, encoder="cnn", use_demo=demo),
        imitation=replace(base.imitation, part_len=10, lookahead=10, reward_fn="identity"),
        buffer=replace(
            base.buffer, top_k=10, random_initial=demo, exploit_gap=0.0, obs_max_visits=100
        ),
        exploration=replace(base.exploration, coef=10.0),
    )


def _make_env(**kw: Any) -> NavigationEnv:
    return NavigationEnv(**kw)


def _make_vector_env(num_envs: int, **kw: Any) -> NavigationVectorEnv:
    return NavigationVectorEnv(num_envs, **kw)


register(
    TaskSpec(
        name="navigation",
        description="MiniWorld house of six rooms, first-person RGB, a fixed target (+10), "
        "starts anywhere in the upper rooms (250-step limit)",
        family="navigation",
        embedding_spec=NAVIGATION_SPEC,
        env_factory=_make_env,
        vector_env_factory=_make_vector_env,
        options=NAVIGATION_OPTIONS,
        # the frame holds no clock: the limit ends the task, as Apple-Gold's release treats it
        time_limit_terminal=True,
        default_algo="dtsil",
        presets=presets,
    )
)

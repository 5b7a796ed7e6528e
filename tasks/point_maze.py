"""MuJoCo key/door mazes (Appendix C.7): a point mass, coloured keys and doors, a treasure.

The maze layouts (:data:`MAZES`, text), the MJCF model built from them, the range sensor,
:class:`PointMazeEnv` (one agent; its docstring is the spec) and :class:`PointMazeVectorEnv`
(N MuJoCo data of one model, the rules applied to all N with numpy;
``tests/tasks/test_point_maze.py`` checks the two agree). The family: ``pointmaze1`` and
``pointmaze2``, registered with their agent presets (``mujoco`` is imported when an env is built).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Final

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from hdtsil.config import AgentConfig, algo_spec, uses_demo
from hdtsil.embedding import EmbeddingSpec
from tasks import apple_gold
from tasks._vector import NativeVectorState, reseed_sub_envs, step_info
from tasks.registry import TaskSpec, optional_module, register

if TYPE_CHECKING:
    import mujoco

__all__ = [
    "ENV_ID",
    "MAZES",
    "POINT_MAZE_SPEC",
    "TIME_LIMIT",
    "PointMazeEnv",
    "PointMazeVectorEnv",
    "layout",
    "point_maze_task",
    "presets",
    "two_key_presets",
]

ENV_ID: Final = "hdtsil/PointMaze-v0"

CELL: Final = 2.0
RADIUS: Final = 0.4
VMAX: Final = 3.0
TIME_LIMIT: Final = 1000
FRAME_SKIP: Final = 10
PICK_RADIUS: Final = 0.8
TOUCH: Final = 0.05
START_NOISE: Final = 0.1
RAY_MAX: Final = 6.0
KEY_REWARD: Final = 1.0
DOOR_REWARD: Final = 2.0
TREASURE_REWARD: Final = 6.0
COLORS: Final = ("blue", "green")
HIT_TYPES: Final = ("wall", "blue door", "green door", "blue key", "green key", "treasure")
NUM_RAYS: Final = 8
OBS_DIM: Final = 6 + NUM_RAYS * (1 + len(HIT_TYPES))

MAZES: Final[dict[str, tuple[str, ...]]] = {
    "pointmaze1": (
        "###########",
        "#.........#",
        "#.........#",
        "#####B#####",
        "#...S.b...#",
        "#.........#",
        "#####B#####",
        "#.........#",
        "#....T....#",
        "#.........#",
        "###########",
    ),
    "pointmaze2": (
        "###########",
        "#.........#",
        "#.........#",
        "#####B#####",
        "#.b.S...g.#",
        "#.........#",
        "#####G#####",
        "#.........#",
        "#####B#####",
        "#....T....#",
        "###########",
    ),
}
"""The two mazes of the paper's Appendix C.7, as text (top row first)."""


@dataclass(frozen=True)
class Layout:
    """A maze parsed: cell centres of every object, wall boxes."""

    name: str
    rows: tuple[str, ...]
    start: tuple[float, float]
    walls: np.ndarray
    """(W, 2) centres of the wall cells."""
    keys: np.ndarray
    """(K, 2) key centres; ``key_color`` (K,) 0 blue, 1 green."""
    key_color: np.ndarray
    doors: np.ndarray
    """(D, 2) door centres; ``door_color`` (D,)."""
    door_color: np.ndarray
    treasure: tuple[float, float]
    size: float


def _centre(row: int, col: int, height: int) -> tuple[float, float]:
    return ((col + 0.5) * CELL, (height - row - 0.5) * CELL)


def layout(name: str) -> Layout:
    """The :class:`Layout` of ``MAZES[name]``."""
    rows = MAZES[name]
    h = len(rows)
    walls, keys, kc, doors, dc = [], [], [], [], []
    start = treasure = None
    for r, line in enumerate(rows):
        for c, ch in enumerate(line):
            xy = _centre(r, c, h)
            if ch == "#":
                walls.append(xy)
            elif ch in "bg":
                keys.append(xy)
                kc.append("bg".index(ch))
            elif ch in "BG":
                doors.append(xy)
                dc.append("BG".index(ch))
            elif ch == "S":
                start = xy
            elif ch == "T":
                treasure = xy
    assert start is not None and treasure is not None
    return Layout(
        name, rows, start, np.array(walls), np.array(keys).reshape(-1, 2),
        np.array(kc, dtype=np.int64), np.array(doors).reshape(-1, 2),
        np.array(dc, dtype=np.int64), treasure, h * CELL,
    )  # fmt: skip


def _xml(lay: Layout) -> str:
    walls = "".join(
        f'<geom type="box" pos="{x} {y} 0" size="{CELL / 2} {CELL / 2} 0.5" rgba=".4 .4 .4 1"/>'
        for x, y in lay.walls
    )
    rgba = {0: "0.2 0.3 0.9 1", 1: "0.2 0.8 0.3 1"}
    doors = "".join(
        f'<body name="door{i}" mocap="true" pos="{x} {y} 0"><geom type="box" '
        f'size="{CELL / 2} {CELL / 2} 0.5" rgba="{rgba[int(c)]}"/></body>'
        for i, ((x, y), c) in enumerate(zip(lay.doors, lay.door_color, strict=True))
    )
    sx, sy = lay.start
    return f"""<mujoco model="{lay.name}">
  <option timestep="0.01" gravity="0 0 0"/>
  <default><geom condim="1" friction="0 0 0"/></default>
  <worldbody>
    {walls}{doors}
    <body name="agent" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <geom name="agent" type="sphere" size="{RADIUS}" mass="1" rgba="0.9 0.3 0.2 1"/>
    </body>
  </worldbody>
  <actuator>
    <velocity joint="x" kv="20" ctrlrange="-{VMAX} {VMAX}"/>
    <velocity joint="y" kv="20" ctrlrange="-{VMAX} {VMAX}"/>
  </actuator>
</mujoco>"""


_MODELS: dict[str, mujoco.MjModel] = {}


def _mujoco() -> Any:
    """The ``mujoco`` module (the ``mujoco`` extra), imported when a maze is first built."""
    return optional_module("mujoco", "mujoco", "the point mazes")


def _model(name: str) -> mujoco.MjModel:
    if name not in _MODELS:
        _MODELS[name] = _mujoco().MjModel.from_xml_string(_xml(layout(name)))
    return _MODELS[name]


_DIRS = np.stack(
    [np.cos(np.arange(NUM_RAYS) * np.pi / 4), np.sin(np.arange(NUM_RAYS) * np.pi / 4)], axis=1
)


def _slab(pos: np.ndarray, boxes: np.ndarray, a: int) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit distances (N, R, K) of every ray into every box's slab along axis ``a``
    (0 * inf = nan where a ray lies on a slab's edge without moving along ``a``: that axis
    then does not bound it, -inf / +inf)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / _DIRS[None, :, a, None]  # inf where the ray does not move along a
        p = pos[:, a, None, None]
        lo, hi = (boxes[:, a] - p) * inv, (boxes[:, 2 + a] - p) * inv
        near = np.nan_to_num(np.minimum(lo, hi), copy=False, nan=-np.inf)
        far = np.nan_to_num(np.maximum(lo, hi, out=lo), copy=False, nan=np.inf)
    return near, far


def ray_readings(
    pos: np.ndarray, boxes: np.ndarray, kinds: np.ndarray, present: np.ndarray
) -> np.ndarray:
    """The range sensor for N agents: (N, 8 * 7) float32.

    ``boxes`` (K, 4) axis-aligned boxes (xmin, ymin, xmax, ymax), ``kinds`` (K,) their index in
    :data:`HIT_TYPES`, ``present`` (N, K) which boxes each env still has (open doors and
    picked keys are gone). Slab intersection of every ray with every box, all at once.
    """
    n = pos.shape[0]
    (near_x, far_x), (near_y, far_y) = _slab(pos, boxes, 0), _slab(pos, boxes, 1)
    near = np.maximum(near_x, near_y, out=near_x)  # (N, R, K)
    far = np.minimum(far_x, far_y, out=far_x)
    hit = (far >= np.maximum(near, 0.0)) & present[:, None, :]
    t = np.where(hit, np.maximum(near, 0.0), np.inf)
    first = t.argmin(axis=-1)  # (N, R)
    dist = np.take_along_axis(t, first[..., None], axis=-1)[..., 0]
    seen = dist <= RAY_MAX
    out = np.zeros((n, NUM_RAYS, 1 + len(HIT_TYPES)), dtype=np.float32)
    out[..., 0] = np.where(seen, dist / RAY_MAX, 1.0)
    rows, rays = np.nonzero(seen)
    out[rows, rays, 1 + kinds[first[rows, rays]]] = 1.0
    return out.reshape(n, -1)


def _boxes(lay: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Every box the range sensor sees: walls, doors, keys, treasure; and their kinds."""
    half = CELL / 2
    parts = [
        (lay.walls, half, np.zeros(len(lay.walls), dtype=np.int64)),
        (lay.doors, half, 1 + lay.door_color),
        (lay.keys, 0.3, 3 + lay.key_color),
        (np.array([lay.treasure]), 0.4, np.array([5])),
    ]
    boxes = np.concatenate([np.concatenate([c - h, c + h], axis=1) for c, h, _ in parts])
    return boxes, np.concatenate([k for _, _, k in parts])


def observations(
    lay: Layout,
    qpos: np.ndarray,
    qvel: np.ndarray,
    held: np.ndarray,
    doors_closed: np.ndarray,
    keys_left: np.ndarray,
    boxes: np.ndarray,
    kinds: np.ndarray,
) -> np.ndarray:
    """(N, 62) float32 observations of N agents (the layout in :class:`PointMazeEnv`):
    position / 22, velocity / 3 clipped to +-2, keys held, the range sensor seeing the walls,
    the closed doors, the keys left and the treasure."""
    n = qpos.shape[0]
    present = np.concatenate(
        [np.ones((n, len(lay.walls)), bool), doors_closed, keys_left, np.ones((n, 1), bool)],
        axis=1,
    )
    head = np.concatenate([qpos / lay.size, np.clip(qvel / VMAX, -2, 2), held], axis=1)
    rays = ray_readings(qpos, boxes, kinds, present)
    return np.concatenate([head, rays], axis=1).astype(np.float32)


def _observation_space() -> spaces.Box:
    low = np.zeros(OBS_DIM, dtype=np.float32)
    high = np.ones(OBS_DIM, dtype=np.float32)
    low[2:4], high[2:4] = -2.0, 2.0  # velocity / 3, clipped
    high[4:6] = 2.0  # keys held per colour
    return spaces.Box(low, high, dtype=np.float32)


class _Physics:
    """N MuJoCo data of one maze model, stepped in a loop (the point mass and the doors)."""

    def __init__(self, name: str, n: int) -> None:
        self.mj = mujoco = _mujoco()
        self.model = _model(name)
        self.data = [mujoco.MjData(self.model) for _ in range(n)]
        self.spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self.state_size = mujoco.mj_stateSize(self.model, self.spec)
        self.ndoors = self.model.nmocap

    def reset(self, i: int, start: np.ndarray, door_pos: np.ndarray) -> None:
        d = self.data[i]
        self.mj.mj_resetData(self.model, d)
        d.qpos[:] = start
        d.mocap_pos[:] = door_pos
        self.mj.mj_forward(self.model, d)

    def step(self, i: int, velocity: np.ndarray) -> None:
        d = self.data[i]
        d.ctrl[:] = velocity
        mj_step = self.mj.mj_step
        for _ in range(FRAME_SKIP):
            mj_step(self.model, d)

    def open_door(self, i: int, k: int) -> None:
        self.data[i].mocap_pos[k, 2] = 50.0  # out of the plane: blocks nothing any more

    def get_states(self) -> np.ndarray:
        out = np.zeros((len(self.data), self.state_size))
        for i, d in enumerate(self.data):
            self.mj.mj_getState(self.model, d, out[i], self.spec)
        return out

    def set_states(self, states: np.ndarray) -> None:
        for i, d in enumerate(self.data):
            self.mj.mj_setState(self.model, d, states[i], self.spec)
            self.mj.mj_forward(self.model, d)


def _start(lay: Layout, rng: np.random.Generator) -> np.ndarray:
    noise = np.clip(rng.normal(0.0, START_NOISE, size=2), -0.5, 0.5)
    return np.asarray(lay.start) + noise


def _door_positions(lay: Layout) -> np.ndarray:
    return np.concatenate([lay.doors, np.zeros((len(lay.doors), 1))], axis=1)


class PointMazeEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """One key/door maze, the rules written for one agent: the spec.

    Maze
        A grid of 2 x 2 cells (11 x 11 cells: a 22 x 22 space, x to the right, y up), written
        as text: ``#`` wall, ``.`` floor, ``S`` start, ``b``/``g`` a blue / green key,
        ``B``/``G`` a blue / green door, ``T`` the treasure. ``pointmaze1``: a blue key near the
        start; the blue door above it leads to an empty room and wastes the key; the treasure
        lies behind the blue door below (optimum 1 + 2 + 6 = 9; the trap, the upper door, ends
        at 3). ``pointmaze2``: the blue key and a green key in the start room, a blue door above
        (the trap), and below a green door then a blue door before the treasure (optimum 1 + 1 +
        2 + 2 + 6 = 12).

    Actions
        ``Box(-1, 1, (2,), float32)``. A point mass (a sphere of radius 0.4 on two slide joints,
        MuJoCo's contacts against frictionless wall and door boxes) is driven by a velocity
        actuator per axis: the action ``(dx, dy)`` asks for velocity ``3 * (dx, dy)`` units/s,
        held for one agent step of 0.1 s (10 physics steps of 0.01 s).

    Rewards, checked after every agent step in this order
        A key is picked up when the mass's centre comes within 0.8 of the key's centre: +1, and
        one key of that colour is held. A closed door opens when the mass touches it (its
        surface within 0.05 of the door's box) while holding a key of the door's colour: +2,
        the key is used up, and the door stops blocking (its box leaves the plane; it is a
        MuJoCo mocap body, so each env has its own); a closed door blocks the mass in the
        physics. The treasure, reached within 0.8 of its centre: +6, and the episode
        terminates.

    Episode
        Truncated after 1,000 agent steps (not a task end: the learner bootstraps it). The start
        is the centre of the ``S`` cell plus Gaussian noise (standard deviation 0.1 per axis,
        clipped to +-0.5), drawn from the env's generator.

    Observations
        ``Box((62,), float32)``: position / 22, velocity / 3 (clipped to +-2), keys held (blue,
        green), and a range sensor of 8 rays (every 45 degrees from +x) from the centre of the
        mass: per ray the distance to the first wall, closed door, key or treasure it meets
        (/ 6, 1 when nothing within 6), and a one-hot of what it met (wall, blue door, green
        door, blue key, green key, treasure).

    Info
        ``info["embedding"]``: float32 ``(x, y, cumulative reward)`` (cells:
        ``POINT_MAZE_SPEC``).

    Version history
        v0: initial version.

    Args:
        maze: ``"pointmaze1"`` or ``"pointmaze2"``.
    """

    metadata = {"render_modes": []}

    def __init__(self, maze: str = "pointmaze1") -> None:
        if maze not in MAZES:
            raise ValueError(f"maze must be one of {sorted(MAZES)}, got {maze!r}")
        self.maze = maze
        self.layout = lay = layout(maze)
        self._phys = _Physics(maze, 1)
        self._boxes, self._kinds = _boxes(lay)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = _observation_space()
        self._started = False

    @property
    def position(self) -> np.ndarray:
        return self._phys.data[0].qpos[:2].copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        lay = self.layout
        self._phys.reset(0, _start(lay, self.np_random), _door_positions(lay))
        self._keys_left = [True] * len(lay.keys)
        self._doors_closed = [True] * len(lay.doors)
        self._held = [0, 0]
        self._t = 0
        self._cum = 0.0
        self._started = True
        return self._obs(), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("PointMazeEnv.step: call reset() first")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        self._phys.step(0, a * VMAX)
        lay, pos = self.layout, self.position
        reward = 0.0
        for k, (centre, colour) in enumerate(zip(lay.keys, lay.key_color, strict=True)):
            if self._keys_left[k] and np.linalg.norm(pos - centre) <= PICK_RADIUS:
                self._keys_left[k] = False
                self._held[colour] += 1
                reward += KEY_REWARD
        for k, (centre, colour) in enumerate(zip(lay.doors, lay.door_color, strict=True)):
            gap = np.maximum(np.abs(pos - centre) - CELL / 2, 0.0)  # to the door's box
            touching = np.linalg.norm(gap) <= RADIUS + TOUCH
            if self._doors_closed[k] and touching and self._held[colour] > 0:
                self._doors_closed[k] = False
                self._held[colour] -= 1
                self._phys.open_door(0, k)
                reward += DOOR_REWARD
        terminated = bool(np.linalg.norm(pos - np.asarray(lay.treasure)) <= PICK_RADIUS)
        if terminated:
            reward += TREASURE_REWARD
        self._t += 1
        self._cum += reward
        truncated = not terminated and self._t >= TIME_LIMIT
        return self._obs(), reward, terminated, truncated, self._info()

    def _obs(self) -> np.ndarray:
        d = self._phys.data[0]
        return observations(
            self.layout, d.qpos[None, :2].copy(), d.qvel[None, :2].copy(),
            np.array([self._held]), np.array([self._doors_closed]),
            np.array([self._keys_left]), self._boxes, self._kinds,
        )[0]  # fmt: skip

    def _info(self) -> dict[str, Any]:
        x, y = self.position
        return {"embedding": np.array([x, y, self._cum], dtype=np.float32)}


class PointMazeVectorEnv(NativeVectorState, VectorEnv):
    """N key/door mazes, same-step autoreset; the rules applied to all N with numpy.

    Sub-env i, seeded with ``seed + i``, gives the transitions of :class:`PointMazeEnv` seeded
    with ``seed + i`` and reset after every episode. ``step`` returns ``(obs, rewards float64
    (N,), terminated, truncated, info)``; for an env whose episode ended, ``obs`` is already
    the first observation of its next episode, and ``info`` holds ``embedding``,
    ``final_embedding``, ``final_obs``, ``episode_return`` and ``episode_length``.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int, maze: str = "pointmaze1") -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if maze not in MAZES:
            raise ValueError(f"maze must be one of {sorted(MAZES)}, got {maze!r}")
        self.num_envs = n = int(num_envs)
        self.maze = maze
        self.max_episode_steps = TIME_LIMIT
        self.layout = lay = layout(maze)
        self._phys = _Physics(maze, n)
        self._boxes, self._kinds = _boxes(lay)
        self._nw, self._nd, self._nk = len(lay.walls), len(lay.doors), len(lay.keys)
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.action_space = batch_space(self.single_action_space, n)
        self.single_observation_space = _observation_space()
        self.observation_space = batch_space(self.single_observation_space, n)
        self._rngs: list[np.random.Generator] | None = None
        self._keys_left = np.ones((n, self._nk), dtype=bool)
        self._doors_closed = np.ones((n, self._nd), dtype=bool)
        self._held = np.zeros((n, 2), dtype=np.int64)
        self._t = np.zeros(n, dtype=np.int64)
        self._cum = np.zeros(n, dtype=np.float64)
        self._phys_state = np.zeros((n, self._phys.state_size))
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
        return self._obs(), {"embedding": self._embedding()}

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("PointMazeVectorEnv.step: call reset() first")
        n, lay = self.num_envs, self.layout
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (n, 2):
            raise ValueError(
                f"PointMazeVectorEnv.step: actions must have shape ({n}, 2), got {a.shape}"
            )
        a = np.clip(a, -1.0, 1.0) * VMAX
        for i in range(n):
            self._phys.step(i, a[i])
        pos = self._positions()
        reward = np.zeros(n)
        if self._nk:
            near = np.linalg.norm(pos[:, None] - lay.keys[None], axis=-1) <= PICK_RADIUS
            picked = near & self._keys_left
            self._keys_left &= ~picked
            np.add.at(self._held, (np.nonzero(picked)[0], lay.key_color[np.nonzero(picked)[1]]), 1)
            reward += KEY_REWARD * picked.sum(axis=1)
        if self._nd:
            gap = np.maximum(np.abs(pos[:, None] - lay.doors[None]) - CELL / 2, 0.0)
            touching = np.linalg.norm(gap, axis=-1) <= RADIUS + TOUCH
            for k in range(self._nd):  # doors in order, as the single env: a key opens one
                colour = lay.door_color[k]
                opens = self._doors_closed[:, k] & touching[:, k] & (self._held[:, colour] > 0)
                if opens.any():
                    self._doors_closed[opens, k] = False
                    self._held[opens, colour] -= 1
                    for i in np.flatnonzero(opens).tolist():
                        self._phys.open_door(i, k)
                    reward += DOOR_REWARD * opens
        terminated = np.linalg.norm(pos - np.asarray(lay.treasure), axis=-1) <= PICK_RADIUS
        reward += TREASURE_REWARD * terminated
        self._t += 1
        self._cum += reward
        truncated = ~terminated & (self._t >= TIME_LIMIT)
        final_obs = self._obs(pos)  # the positions read once after the physics step
        final_embedding = self._embedding(pos)
        done = terminated | truncated
        ended = np.flatnonzero(done)
        episode_return = np.where(done, self._cum, 0.0)
        episode_length = np.where(done, self._t, 0)
        if ended.size:
            self._start_episodes(ended)
            start = self._positions()
            obs, embedding = self._obs(start), self._embedding(start)
        else:
            obs, embedding = final_obs.copy(), final_embedding.copy()
        info = step_info(embedding, final_embedding, final_obs, episode_return, episode_length)
        return obs, reward, terminated, truncated, info

    # -- checkpoints (NativeVectorState: state_dict, load_state_dict) ---------------------------
    _STATE_KIND = "PointMazeVectorEnv"
    _STATE_ARRAYS = ("_keys_left", "_doors_closed", "_held", "_t", "_cum", "_phys_state")

    def _layout(self) -> dict[str, Any]:
        return {"num_envs": self.num_envs, "maze": self.maze, "mujoco": self._phys.mj.__version__}

    def _before_state(self) -> dict[str, Any]:
        self._phys_state[:] = self._phys.get_states()  # MuJoCo's integration state, every env
        return {}

    def _after_state(self, extra: dict[str, Any]) -> None:
        self._phys.set_states(self._phys_state)

    # -- internals -------------------------------------------------------------------------------
    def _positions(self) -> np.ndarray:
        return np.array([d.qpos[:2] for d in self._phys.data])

    def _start_episodes(self, envs: np.ndarray) -> None:
        assert self._rngs is not None
        lay = self.layout
        doors = _door_positions(lay)
        for i in envs.tolist():
            self._phys.reset(i, _start(lay, self._rngs[i]), doors)
        self._keys_left[envs] = True
        self._doors_closed[envs] = True
        self._held[envs] = 0
        self._t[envs] = 0
        self._cum[envs] = 0.0

    def _obs(self, qpos: np.ndarray | None = None) -> np.ndarray:
        qpos = self._positions() if qpos is None else qpos
        qvel = np.array([d.qvel[:2] for d in self._phys.data])
        return observations(
            self.layout, qpos, qvel, self._held, self._doors_closed, self._keys_left,
            self._boxes, self._kinds,
        )  # fmt: skip

    def _embedding(self, qpos: np.ndarray | None = None) -> np.ndarray:
        qpos = self._positions() if qpos is None else qpos
        return np.concatenate([qpos, self._cum[:, None]], axis=1).astype(np.float32)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="tasks.point_maze:PointMazeEnv",
        vector_entry_point="tasks.point_maze:PointMazeVectorEnv",
    )


# -- the family: its tasks and their agent presets -----------------------------------------------
POINT_MAZE_SPEC = EmbeddingSpec(
    dim=3,
    location_dims=(0, 1),
    low=(0.0, 0.0),
    high=(22.0, 22.0),
    delta=0.1,
    net_scale=(1.0 / 22.0, 1.0 / 22.0, 1.0 / 12.0),
)
"""``(x, y, cumulative reward)`` of the point mazes: cells of 0.1 of the normalised location
(2.2 x 2.2 units of the 22 x 22 space, the paper's δ; the first runs, in
bench/results/point_maze/, used 1 x 1 units), the reward exact; the network sees x / 22,
y / 22 and the reward / 12."""

_OPTIMUM = {"pointmaze1": 9, "pointmaze2": 12}


def presets(algo: str, two_keys: bool = False) -> AgentConfig:
    """MuJoCo key/door mazes (Appendix C.7, Table 1): lr 1e-4, m = Δt = 10, J = 0, top-10,
    PPO+EXP λ = 1.

    The paper's values: lr 1e-4 (``ppo.lr``), m = Δt = 10, no supervised updates (J = 0:
    ``sl.updates_below = sl.updates_above = 0``), K = 10 (``buffer.top_k``) and the count
    bonus λ = 1. The policy's action head is a diagonal Gaussian (the action space is a
    ``Box``). This project's choices: the policy sees the 62-value observation through the MLP
    encoder (position, velocity, keys held, the range sensor); truncation at the 1,000-step
    limit is bootstrapped (``ppo.bootstrap_truncated``, the task is not time-limit terminal);
    no entropy bonus (``ppo.ent_coef = 0``, PPO's own setting for MuJoCo: with 0.01 the
    Gaussian's standard deviation grew from 1.0 to 1.2 in 3.4M steps, actions clipped to the
    box, and the exploitation return fell back from 7.5 to 3.0, docs/tasks.md);
    32 envs x 128 steps and the other PPO numbers as Apple-Gold's; the release's exploitation
    schedule; once a demonstration is completed the agent acts uniformly at random
    (``imitation.after_demo = "random"``, the paper's "random exploration" after the
    demonstration: the policy's own noise there kept the trap's drift, docs/tasks.md); the
    top-10 exploitation candidates are only trajectories with the buffer's best total
    (``buffer.exploit_gap = 0``, Alg. 2's "reaching the near-optimal score": without it the
    ten best hold trajectories that end in the trap, whatever the agent has found); the demo
    states enter the network as offsets from the agent's own embedding, times 10 (a cell of
    the 0.1 grid is then 1 unit of input), attended directly (``net.demo_offset_scale = 10``,
    ``net.demo_encoder = "fc"``): with the absolute states and J = 0 a seed's success ratio
    averaged 0.13 over 1.8M steps, its policy ignoring which demonstration it was shown
    (bench/results/point_maze/README.md).

    ``two_keys`` (pointmaze2, the family label ``point_maze2``): each random action after the
    demonstration is held for 10 steps (``imitation.random_hold = 10``: a 10-step push crosses
    about a cell, where a new draw every step mostly jitters in place), and the
    demo-conditioned algorithms' advantages are not normalised (``ppo.norm_adv = False``):
    while the policy follows little of its demonstrations most minibatches hold no imitation
    reward, their advantages are only the value function's errors (value loss near 1e-6), and
    normalised to unit scale they drove one seed's policy away from every demonstration.
    pointmaze1 keeps a draw every step and the normalisation: with both changes its three
    seeds ended at 8.78 / 7.8 / 8.35 after 3M steps against 9.0 in all three without them
    (docs/tasks.md, bench/results/point_maze/README.md).

    DTSIL+EXP (``dtsil_exp``) keeps the policy acting after the demonstration
    (``imitation.after_demo = "policy"``, no hold): its count bonus is paid there, and on
    random actions, left out of the policy loss, it could shape only the value function.
    """
    demo = uses_demo(algo)
    held_raw = two_keys and demo  # held random actions, unnormalised advantages
    # DTSIL+EXP: the policy explores after the demonstration, where its count bonus is paid
    policy_after = demo and algo_spec(algo).count_bonus
    base = apple_gold.presets(algo)
    return replace(
        base,
        ppo=replace(
            base.ppo,
            lr=1e-4,
            bootstrap_truncated=True,
            ent_coef=0.0,
            norm_adv=not held_raw,
        ),
        net=replace(
            base.net,
            encoder="mlp",
            use_demo=demo,
            demo_encoder="fc",
            demo_offset_scale=10.0 if demo else 0.0,
        ),
        sl=replace(base.sl, updates_below=0, updates_above=0, lr=1e-4),
        imitation=replace(
            base.imitation,
            part_len=10,
            lookahead=10,
            after_demo="policy" if policy_after else "random",
            random_hold=10 if held_raw and not policy_after else 1,
        ),
        buffer=replace(base.buffer, top_k=10, exploit_gap=0.0),
        exploration=replace(base.exploration, coef=1.0),
    )


def two_key_presets(algo: str) -> AgentConfig:
    """:func:`presets` of pointmaze2 (``two_keys``)."""
    return presets(algo, two_keys=True)


def point_maze_task(name: str) -> TaskSpec:
    """The :class:`TaskSpec` of the maze ``name`` of :data:`MAZES` (its envs need the
    ``mujoco`` extra, imported when they are built)."""

    def make_env(**kw: Any) -> PointMazeEnv:
        return PointMazeEnv(maze=name, **kw)

    def make_vector_env(num_envs: int, **kw: Any) -> PointMazeVectorEnv:
        return PointMazeVectorEnv(num_envs, maze=name, **kw)

    two_keys = name == "pointmaze2"
    return TaskSpec(
        name=name,
        description=f"MuJoCo point mass, coloured keys and doors, a treasure (optimum "
        f"{_OPTIMUM[name]}; 1,000-step limit, bootstrapped)",
        # pointmaze2's defaults hold random actions and leave advantages unnormalised
        family="point_maze2" if two_keys else "point_maze",
        embedding_spec=POINT_MAZE_SPEC,
        env_factory=make_env,
        vector_env_factory=make_vector_env,
        time_limit_terminal=False,
        default_algo="dtsil",
        fps=10,  # 10 MuJoCo steps of 0.01 s per agent step
        presets=two_key_presets if two_keys else presets,
    )


register(point_maze_task("pointmaze1"))
register(point_maze_task("pointmaze2"))

"""Named tasks: what an agent trains on, by name (``--tasks train12``).

A :class:`TaskSpec` bundles the env factories of a task with its :class:`EmbeddingSpec` (which
embedding dimensions are locations and the cell size used by the buffer and the imitation
reward) and its ``family``, which the config uses to pick its defaults (Table 1 of the paper).
Adding a task is one :func:`register` call::

    register(TaskSpec(name="deepsea30", description="...", family="deep_sea",
                      embedding_spec=..., env_factory=..., vector_env_factory=...))

A task also declares the options a run may set (``--set task.obs_type=rgb``; each a
:class:`TaskOption` with its type, default and allowed values, checked by
:meth:`TaskSpec.check_options`), whether reaching its time limit ends the task
(``time_limit_terminal``: the learner then does not bootstrap a truncated step) and the agent
that trains on it by default. Agents take the :class:`TaskSpec` object itself; only the
command line resolves names.

Built in: ``apple_gold`` (the original structure, random start in the 3x3 block),
``apple_gold_fixed`` (original structure, fixed start S), and the procedural suites ``train12``
and ``test6`` (structures from ``maze_generator.splits``, imported only when they are used),
and Deep Sea ``deepsea10`` and ``deepsea30`` (``tasks.deep_sea``, family ``deep_sea``), the
MuJoCo key/door mazes ``pointmaze1`` and ``pointmaze2`` (``tasks.point_maze``, family
``point_maze``, the ``mujoco`` extra, imported when their envs are built), and the Atari games
``montezuma``, ``pitfall``, ``venture`` and their ``-sticky`` variants (``tasks.atari``, the
``atari`` extra).
The suites' envs append a structure id to the embedding (``embed_maze_id``), so their
embedding spec has 4 dimensions and a cell never spans two mazes. The ids are global across
the suites (train12: 0-11, test6: 12-17), so a test maze is never taken for a training one, and
the policy networks are not given the id (``EmbeddingSpec.net_dims``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium
from gymnasium.vector import VectorEnv

from hdtsil.config.scalars import parse_scalar
from hdtsil.embedding import EmbeddingSpec
from maze_generator.structure import Structure, builtin
from tasks.apple_gold import AppleGoldEnv, AppleGoldVectorEnv
from tasks.deep_sea import DeepSeaEnv, DeepSeaVectorEnv

__all__ = [
    "REGISTRY",
    "Registry",
    "TaskOption",
    "TaskOptionError",
    "TaskSpec",
    "UnknownTaskError",
    "get",
    "names",
    "register",
]


class UnknownTaskError(KeyError):
    """A task name that is not registered; the message lists the known names."""

    def __str__(self) -> str:  # KeyError would print the message quoted
        return str(self.args[0])


def _no_structures() -> tuple[Structure, ...]:
    return ()


class TaskOptionError(ValueError):
    """A task option that the task does not declare, or a value it does not accept."""


@dataclass(frozen=True)
class TaskOption:
    """One option a task's environments take, as a run's config may set it."""

    name: str
    """Keyword of the env factories (``obs_type``)."""
    type: type
    """bool, int, float or str; values from the command line are converted to it."""
    default: Any
    """Value when the run does not set it."""
    doc: str
    """One line on what it does."""
    choices: tuple[Any, ...] = ()
    """Allowed values (empty: any value of ``type``)."""
    low: float | None = None
    """Smallest allowed value of a number."""
    high: float | None = None
    """Largest allowed value of a number."""
    applies_to: str = "env"
    """``"env"``: a keyword of the env factories; ``"cell"``: the cell side δ of the
    embedding's location dimensions (:meth:`TaskSpec.embedding_for`; 0 keeps the task's)."""

    def convert(self, raw: Any, task: str) -> Any:
        """``raw`` (a string from the command line, or JSON data) as a checked value."""
        where = f"task {task!r}: option {self.name}"
        value = parse_scalar(raw, self.type, where, TaskOptionError)
        if self.choices and value not in self.choices:
            raise TaskOptionError(f"{where} must be one of {list(self.choices)}, got {raw!r}")
        if self.low is not None and value < self.low:
            raise TaskOptionError(f"{where} must be >= {self.low}, got {raw!r}")
        if self.high is not None and value > self.high:
            raise TaskOptionError(f"{where} must be <= {self.high}, got {raw!r}")
        return value


@dataclass(frozen=True)
class TaskSpec:
    """A named task: env factories, embedding spec, family and (for mazes) its structures."""

    name: str
    """Registry key, as given to ``--tasks``."""
    description: str
    """One line on what the task is."""
    family: str
    """Task family (``"apple_gold"``, ``"deep_sea"``, ...): picks the config defaults."""
    embedding_spec: EmbeddingSpec
    """Location/exact dimensions of ``info["embedding"]`` and the cell size."""
    env_factory: Callable[..., gymnasium.Env]
    """``env_factory(**kw)`` -> one environment."""
    vector_env_factory: Callable[..., VectorEnv]
    """``vector_env_factory(num_envs, **kw)`` -> a vector env keeping docs/interfaces.md."""
    structures_factory: Callable[[], tuple[Structure, ...]] = field(default=_no_structures)
    """Zero-argument loader of the task's maze structures (empty for non-maze tasks)."""
    options: tuple[TaskOption, ...] = ()
    """Options a run may set (``task_options`` of the run config, ``--set task.NAME=V``)."""
    time_limit_terminal: bool = False
    """Reaching the time limit ends the task (its observation may hold no clock): the learner
    treats a truncated step as terminal, the default of ``ppo.bootstrap_truncated``."""
    default_algo: str = "dtsil"
    """The method ``python -m hdtsil.train --tasks NAME`` trains when ``--algo`` is not given."""
    structure_ids: tuple[int, ...] = ()
    """Global id of each structure (``structures`` order), the same across suites."""
    default_steps: int | None = None
    """Training horizon of a run that does not set ``total_steps`` (None: the run config's
    default, 10M); also the exploitation schedule's horizon."""
    room_dim: int | None = None
    """Embedding dimension holding the room (Atari): the flat agent then logs
    ``rooms_visited`` and ``cells_per_room`` from its buffer's cells."""
    fps: int = 10
    """Agent steps per second of simulated time, stated in exports (LeRobot datasets): the
    MuJoCo mazes step 0.1 s, Atari 4 frames of 60 Hz (15); grid worlds have no clock (10)."""
    frame_stack: int = 0
    """K > 1: an observation (K, H, W) is the episode's last K frames, oldest first, an
    episode's first observation being its first frame repeated K times (Atari: 4). Finished
    episodes then keep only each step's newest frame, and stacks are rebuilt from them where a
    network needs one (``hdtsil.nets.framestack``): a quarter of the memory. 0: observations as
    they are."""

    def option(self, name: str) -> TaskOption:
        """The declared option ``name``; :class:`TaskOptionError` lists the declared ones."""
        for opt in self.options:
            if opt.name == name:
                return opt
        known = ", ".join(o.name for o in self.options) or "none"
        raise TaskOptionError(f"task {self.name!r} has no option {name!r}; its options: {known}")

    def check_options(self, options: Mapping[str, Any] | None) -> dict[str, Any]:
        """Options converted and checked against the declarations (unset ones left out);
        :class:`TaskOptionError` names the first bad one."""
        return {k: self.option(k).convert(v, self.name) for k, v in (options or {}).items()}

    def resolved_options(self, options: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Every declared option's value: the given ones checked, the rest their defaults."""
        out = {o.name: o.default for o in self.options}
        out.update(self.check_options(options))
        return out

    def env_options(self, options: Mapping[str, Any] | None) -> dict[str, Any]:
        """The checked options that go to the env factories (not the cell-size option)."""
        checked = self.check_options(options)
        return {k: v for k, v in checked.items() if self.option(k).applies_to == "env"}

    def embedding_for(self, options: Mapping[str, Any] | None = None) -> EmbeddingSpec:
        """The embedding spec a run with these options uses: the task's, with the cell side
        δ of the location dimensions from a ``"cell"`` option when it is set above 0."""
        spec = self.embedding_spec
        values = self.resolved_options(options)
        for opt in self.options:
            if opt.applies_to == "cell" and values[opt.name]:
                spec = dataclasses.replace(spec, delta=float(values[opt.name]))
        return spec

    def make_env(self, **kw: Any) -> gymnasium.Env:
        """One environment of the task; ``kw`` goes to the env (e.g. ``obs_type="rgb"``)."""
        return self.env_factory(**kw)

    def make_vector_env(self, num_envs: int, **kw: Any) -> VectorEnv:
        """``num_envs`` environments of the task as one vector env."""
        return self.vector_env_factory(num_envs, **kw)

    @property
    def structures(self) -> tuple[Structure, ...]:
        """The task's structures (loaded on first use), in ``maze_id`` order."""
        return self.structures_factory()


class Registry:
    """A name -> :class:`TaskSpec` table."""

    def __init__(self) -> None:
        self._specs: dict[str, TaskSpec] = {}

    def register(self, spec: TaskSpec) -> TaskSpec:
        """Add a task; a name may be registered only once."""
        if not isinstance(spec, TaskSpec):
            raise TypeError(f"register: expected a TaskSpec, got {type(spec).__name__}")
        if spec.name in self._specs:
            raise ValueError(f"task {spec.name!r} is already registered")
        self._specs[spec.name] = spec
        return spec

    def get(self, name: str) -> TaskSpec:
        """The task called ``name``; :class:`UnknownTaskError` lists the known names."""
        try:
            return self._specs[name]
        except KeyError:
            raise UnknownTaskError(
                f"unknown task {name!r}; known tasks: {', '.join(self.names())}"
            ) from None

    def names(self) -> list[str]:
        """Registered task names, sorted."""
        return sorted(self._specs)

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __iter__(self) -> Iterator[TaskSpec]:
        return iter(self._specs[n] for n in self.names())


REGISTRY = Registry()
"""The registry behind ``tasks.get`` / ``tasks.names`` / ``tasks.register``."""
register = REGISTRY.register
get = REGISTRY.get
names = REGISTRY.names


# -- Apple-Gold ----------------------------------------------------------------------------------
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
"""Options of every Apple-Gold task (tasks/apple_gold.py documents their semantics)."""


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
    # Imported here: the registry must import without the generator module.
    from maze_generator.splits import split as load_split

    return _checked(tuple(load_split(split)), split)


def _register_apple_gold(*args: Any, **kwargs: Any) -> None:
    """Register an Apple-Gold task (arguments of :func:`apple_gold_task`)."""
    register(apple_gold_task(*args, **kwargs))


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

    def make_env(**kw: Any) -> AppleGoldEnv:
        return AppleGoldEnv(structures(), **env_kwargs(kw))

    def make_vector_env(num_envs: int, **kw: Any) -> AppleGoldVectorEnv:
        return AppleGoldVectorEnv(num_envs, structures(), **env_kwargs(kw))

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
    )


_register_apple_gold(
    "apple_gold",
    "Apple-Gold, the paper's structure; start drawn from the 3x3 block (rows 7-9, cols 1-3)",
    functools.partial(_builtin_structures, "original_random"),
)
_register_apple_gold(
    "apple_gold_fixed",
    "Apple-Gold, the paper's structure, fixed start S",
    functools.partial(_builtin_structures, "original"),
)
_register_apple_gold(
    "train12",
    "the 12 procedural training structures of maze_generator.splits",
    functools.partial(_split_structures, "train12"),
    embed_maze_id=True,
    first_id=0,
    count=12,
)
_register_apple_gold(
    "test6",
    "the 6 held-out procedural structures of maze_generator.splits",
    functools.partial(_split_structures, "test6"),
    embed_maze_id=True,
    first_id=12,
    count=6,
)


# -- Deep Sea ------------------------------------------------------------------------------------
def deep_sea_embedding_spec(size: int) -> EmbeddingSpec:
    """``(row, column)`` as raw integers, both exact: one cell per grid cell (and per column of
    the off-grid final row); the network sees them scaled by ``1 / size``, about [0, 1]."""
    return EmbeddingSpec(dim=2, location_dims=(), net_scale=1.0 / size)


DEEP_SEA_OPTIONS = (
    TaskOption("stochastic", bool, False, "a right move fails with probability 1/N"),
    TaskOption("mapping_seed", int, 0, "seed of the per-cell action mapping", low=0),
)
"""Options of every Deep Sea task (tasks/deep_sea.py documents their semantics)."""


def _register_deep_sea(size: int) -> None:
    """Register ``deepsea<size>``: the N x N Deep Sea of the paper's Appendix C.6."""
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

    register(
        TaskSpec(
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
        )
    )


_register_deep_sea(10)
_register_deep_sea(30)


# -- MuJoCo key/door mazes -----------------------------------------------------------------------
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

_POINT_MAZE_OPTIMUM = {"pointmaze1": 9, "pointmaze2": 12}


def _register_point_maze(name: str) -> None:
    """Register a MuJoCo key/door maze (``tasks.point_maze``, the ``mujoco`` extra; imported
    only when the task's envs are built)."""

    def make_env(**kw: Any) -> gymnasium.Env:
        from tasks.point_maze import PointMazeEnv

        return PointMazeEnv(maze=name, **kw)

    def make_vector_env(num_envs: int, **kw: Any) -> VectorEnv:
        from tasks.point_maze import PointMazeVectorEnv

        return PointMazeVectorEnv(num_envs, maze=name, **kw)

    register(
        TaskSpec(
            name=name,
            description=f"MuJoCo point mass, coloured keys and doors, a treasure (optimum "
            f"{_POINT_MAZE_OPTIMUM[name]}; 1,000-step limit, bootstrapped)",
            # pointmaze2's defaults hold random actions and leave advantages unnormalised
            family="point_maze2" if name == "pointmaze2" else "point_maze",
            embedding_spec=POINT_MAZE_SPEC,
            env_factory=make_env,
            vector_env_factory=make_vector_env,
            time_limit_terminal=False,
            default_algo="dtsil",
            fps=10,  # 10 MuJoCo steps of 0.01 s per agent step
        )
    )


_register_point_maze("pointmaze1")
_register_point_maze("pointmaze2")


# -- Atari hard-exploration games ----------------------------------------------------------------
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


def _register_atari(name: str, game: str, sticky: bool) -> None:
    """Register an Atari game (``tasks.atari``, the ``atari`` extra, imported when its envs are
    built); ``-sticky`` variants use sticky actions instead of the no-op delay."""

    def make_env(**kw: Any) -> gymnasium.Env:
        from tasks.atari import AtariEnv

        return AtariEnv(game=game, sticky=sticky, **kw)

    def make_vector_env(num_envs: int, **kw: Any) -> VectorEnv:
        from tasks.atari import AtariVectorEnv

        return AtariVectorEnv(num_envs, game=game, sticky=sticky, **kw)

    variant = "sticky actions p = 0.25" if sticky else "random 0-30 no-op start"
    register(
        TaskSpec(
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
            frame_stack=4,
        )
    )


for _game in ("montezuma", "pitfall", "venture"):
    _register_atari(_game, _game, False)
    _register_atari(f"{_game}-sticky", _game, True)

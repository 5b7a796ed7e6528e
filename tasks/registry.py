"""The task registry: :class:`TaskSpec`, :class:`TaskOption`, :class:`Registry`, the name lookup.

Each task family registers its tasks from its own module (``tasks/apple_gold.py``, ...); a
:class:`TaskSpec` carries everything the library asks of a task, its agent presets included.
Design and the steps to add a family: docs/tasks.md.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np
from gymnasium.vector import VectorEnv

from hdtsil.config import AgentConfig, ConfigError, RunConfig, default_config_for
from hdtsil.config.scalars import parse_scalar
from hdtsil.embedding import EmbeddingSpec
from maze_generator.structure import Structure

__all__ = [
    "REGISTRY",
    "Presets",
    "Registry",
    "RewardFn",
    "TaskOption",
    "TaskOptionError",
    "TaskSpec",
    "UnknownTaskError",
    "default_config",
    "get",
    "names",
    "optional_module",
    "register",
    "resolve",
]


def optional_module(name: str, extra: str, needed_by: str) -> Any:
    """The module ``name`` of the optional extra ``extra``, imported on first use by a family
    whose envs need it (``needed_by``); an ImportError saying how to install it otherwise."""
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise ImportError(
            f"{needed_by} need the `{extra}` extra: pip install -e '.[{extra}]'"
        ) from exc


Presets = Callable[[str], AgentConfig]
"""A family's agent defaults (Table 1) as a function of the method (``algo``)."""
RewardFn = Callable[[np.ndarray], np.ndarray]
"""f of Eq. 1: the (N,) environment rewards -> the (N,) rewards the imitation reward adds."""


class UnknownTaskError(KeyError):
    """A task name that is not registered; the message lists the known names."""

    def __str__(self) -> str:  # KeyError would print the message quoted
        return str(self.args[0])


def _no_structures() -> tuple[Structure, ...]:
    return ()


class TaskOptionError(ConfigError):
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
    """Task family label (``"apple_gold"``, ``"point_maze2"``, ...), recorded in datasets; what
    the family decides is in fields (``presets``, ``imitation_rewards``, ...), not this name."""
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
    presets: Presets | None = None
    """The family's agent defaults as a function of ``algo`` (Table 1), read by
    :func:`hdtsil.config.default_config_for`; None: the generic defaults."""
    frames_per_step: int | None = None
    """Emulator frames per agent step, for learning curves drawn over frames (Atari: 4, the
    action repeat); None: the task has no frames (curves over agent steps only)."""
    map_colors: tuple[tuple[str, tuple[int, int, int]], ...] = ()
    """``(part, RGB)`` pairs: the colours of the parts of an RGB map observation the
    hierarchical agent reads: ``wall`` (what the low level's window shows beyond the map) and
    ``gold`` (the cell the zero-shot goal and the relabelled exploitation goals aim at,
    docs/hierarchy.md); empty for other tasks."""
    imitation_rewards: tuple[tuple[str, RewardFn], ...] = ()
    """``(name, f)`` pairs: the transforms f(r) of Eq. 1 this task offers beyond ``identity``
    (f(r) = r), by the name ``imitation.reward_fn`` gives (Atari: ``atari``, 2 clip(r, 0, 1))."""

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

    def imitation_reward(self, name: str) -> RewardFn | None:
        """f of Eq. 1 called ``name``: None for ``identity`` (the DemoFollower's own), else
        the task's (:attr:`imitation_rewards`); :class:`~hdtsil.config.ConfigError` names the
        ones the task offers."""
        if name == "identity":
            return None
        for key, fn in self.imitation_rewards:
            if key == name:
                return fn
        known = ", ".join(["identity", *(key for key, _ in self.imitation_rewards)])
        raise ConfigError(
            f"task {self.name!r} has no imitation reward {name!r} (ImitationConfig.reward_fn); "
            f"its: {known}"
        )

    def check_config(self, config: RunConfig) -> RunConfig:
        """``config`` with its task options checked and converted (:meth:`check_options`) and
        its imitation reward checked (:meth:`imitation_reward`): the one check of a run
        config against its task; :class:`~hdtsil.config.ConfigError` names the first bad
        value."""
        options = self.check_options(config.task_options)
        self.imitation_reward(config.agent.imitation.reward_fn)
        return dataclasses.replace(config, task_options=options)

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


def resolve(task: TaskSpec | str) -> TaskSpec:
    """The :class:`TaskSpec` itself, or the one registered under a name (:class:`UnknownTaskError`
    lists the known names): the one name lookup of the library."""
    if isinstance(task, str):
        return REGISTRY.get(task)
    if not isinstance(task, TaskSpec):
        raise TypeError(f"task must be a TaskSpec or a task name, got {type(task).__name__}")
    return task


def default_config(task: TaskSpec | str, algo: str | None = None) -> RunConfig:
    """The default run config of a task (or task name) for ``algo`` (default: the task's
    method): :func:`hdtsil.config.default_config_for` of the resolved task."""
    return default_config_for(resolve(task), algo)

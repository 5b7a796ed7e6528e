"""Public records of the trajectory buffer: episodes in, demos out, entries, stats, settings."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, Literal, NamedTuple

import numpy as np

from hdtsil.buffer.schedules import (
    ExploitSchedule,
    LinearSchedule,
    schedule_from_dict,
    schedule_to_dict,
)


class BufferFormatError(ValueError):
    """A buffer file or state that cannot be loaded; the message names the file and problem."""


@dataclass(frozen=True, eq=False)
class Episode:
    """A finished episode: states e_0 .. e_T, actions and rewards 0 .. T-1, optional obs."""

    embeddings: np.ndarray
    """(T+1, D) high-level state embeddings e_0 .. e_T."""
    actions: np.ndarray
    """(T, ...) actions a_0 .. a_{T-1} (integers, or vectors for continuous control)."""
    rewards: np.ndarray
    """(T,) environment rewards r_0 .. r_{T-1}, r_t received on the step from e_t."""
    obs: np.ndarray | None = None
    """(T+1, ...) observations aligned with the embeddings, or None."""

    def __post_init__(self) -> None:
        emb = np.asarray(self.embeddings)
        act = np.asarray(self.actions)
        rew = np.asarray(self.rewards)
        if emb.ndim != 2 or emb.shape[0] < 1:
            raise ValueError(f"Episode.embeddings must be (T+1, D) with T >= 0, got {emb.shape}")
        t = emb.shape[0] - 1
        if rew.shape != (t,):
            raise ValueError(f"Episode.rewards has shape {rew.shape}, expected ({t},)")
        if act.ndim == 0 or act.shape[0] != t:
            raise ValueError(f"Episode.actions has shape {act.shape}, expected ({t}, ...)")
        object.__setattr__(self, "embeddings", emb)
        object.__setattr__(self, "actions", act)
        object.__setattr__(self, "rewards", rew)
        if self.obs is not None:
            obs = np.asarray(self.obs)
            if obs.ndim == 0 or obs.shape[0] != t + 1:
                raise ValueError(f"Episode.obs has shape {obs.shape}, expected ({t + 1}, ...)")
            object.__setattr__(self, "obs", obs)

    @property
    def length(self) -> int:
        """Number of steps T."""
        return self.embeddings.shape[0] - 1


@dataclass(frozen=True, eq=False)
class Demo:
    """A demonstration handed to the DemoFollower: a stored trajectory, or the all-zero one."""

    embeddings: np.ndarray
    """(L+1, D) float32 states of the trajectory."""
    actions: np.ndarray
    """(L, ...) actions along it."""
    rewards: np.ndarray
    """(L,) float32 environment rewards along it."""
    obs: np.ndarray | None
    """(L+1, ...) observations, or None where not kept (B.3) or never given."""
    exploit: bool
    """Drawn as exploitation (top-K) rather than exploration; False for the all-zero demo."""
    is_zero: bool = False
    """The all-zero demonstration of B.2 (empty buffer, or no entry for this start)."""
    total_reward: float = 0.0
    """Total environment reward of the trajectory (in units of reward_resolution, exact)."""
    visits: int = 0
    """Visit count n of the entry it came from (0 for the all-zero demo)."""
    concatenated: bool = False
    """The trajectory is a concatenation of Alg. 5 (a stored trajectory from its start, then
    part of a rewarding episode from another start), not one episode's prefix."""

    @property
    def length(self) -> int:
        """Number of steps L."""
        return self.embeddings.shape[0] - 1


class BufferEntry(NamedTuple):
    """One cell of the buffer as :meth:`TrajectoryBuffer.entries` reports it."""

    key: tuple[int, ...]
    """Cell key of the end state (:meth:`EmbeddingSpec.cell_keys` row)."""
    start_key: tuple[int, ...] | None
    """Cell key of the start state in random-initial mode, else None."""
    visits: int
    """Visit count n."""
    demo: Demo
    """The stored trajectory (``exploit`` False)."""


@dataclass(frozen=True)
class BufferStats:
    """Numbers for the logs."""

    num_cells: int
    """Number of entries (cells, or (start, end) cell pairs in random-initial mode)."""
    num_starts: int
    """Number of distinct start cells seen (1 outside random-initial mode once non-empty)."""
    best_total_reward: float
    """Highest total reward of a stored trajectory (NaN when empty)."""
    mean_visit_count: float
    """Mean visit count n over entries (NaN when empty)."""
    nbytes: int
    """Memory the buffer holds: allocated arrays plus an estimate of its index dicts."""
    num_stored_steps: int
    """States held in the episode store (live and not yet compacted)."""
    num_obs_steps: int
    """Observations held in the episode store."""
    num_episodes: int
    """Episodes (or their kept prefixes) in the store."""


GRAFT_ENDS = ("final", "every")
"""The values of :attr:`BufferConfig.graft_ends`."""


def _legacy_graft_ends(random_initial: bool) -> str:
    """``graft_ends`` of a file written before the field: grafts ended at every state then
    (random-initial mode); elsewhere the field means nothing and reads as the default."""
    return "every" if random_initial else "final"


@dataclass(frozen=True)
class BufferConfig:
    """Settings of a TrajectoryBuffer (Table 1, Appendix B.2-B.3 of the paper)."""

    top_k: int = 1
    """K: exploitation draws uniformly among the K best trajectories (official Apple-Gold: 1)."""
    exploit_gap: float | None = None
    """Exploitation candidates are only trajectories whose total reward is within this of the
    buffer's best (Alg. 2: "the top-K trajectories reaching the near-optimal score"), the
    top-K of those; fewer than K when fewer reach it. None: the K best whatever their totals
    (the official release; the same as any gap with K = 1)."""
    schedule: ExploitSchedule = LinearSchedule()
    """Exploitation probability p(progress); LinearSchedule(0.875) is the official release's."""
    random_initial: bool = False
    """Key entries by (start cell, end cell) and graft rewarding episodes (Alg. 4, 5)."""
    graft_ends: Literal["final", "every"] = "final"
    """Random-initial mode: where a concatenation (Alg. 5) ends. ``"final"``: at the
    episode's last state e_T only, as Alg. 5 states it; ``"every"``: at every state from the
    junction on (each suffix end offered to its cell), what this buffer did before the field
    existed (files without the field read as ``"every"`` in random-initial mode)."""
    include_start: bool = True
    """Offer the prefix of length 0 (e_0 alone) too; the official release starts at t = 1."""
    store_obs: bool = True
    """Keep observations of episodes that carry them (needed for SL with an obs encoder)."""
    obs_max_visits: int | None = None
    """Keep an entry's observations only while its visit count is below this (B.3); None: always."""
    reward_resolution: float = 1e-6
    """Totals are compared exactly as integer multiples of this (rewards rounded to it)."""
    group_dims: tuple[int, ...] = ()
    """Embedding dimensions that split the entries into groups (the structure id of a suite of
    mazes): sampling and ``top`` draw only among the entries of the group of the given start
    embeddings, each group with its own top-K and visit counts. Empty: one group. Not
    together with ``random_initial`` (which groups by the whole start cell)."""
    seed_dataset: str | None = field(default=None, compare=False)
    """A LeRobot dataset directory whose episodes seed a new run's buffer
    (:mod:`hdtsil.datasets.lerobot`,
    the LeRobot environment): read once when the agent is built at step 0, never on resume.
    An instruction to the agent, not a setting of the buffer: not compared; kept in files (as
    where the run's first trajectories came from) only when set."""

    def __post_init__(self) -> None:
        dims = self.group_dims
        if isinstance(dims, int | np.integer) or not all(
            isinstance(d, int | np.integer) and not isinstance(d, bool) and d >= 0 for d in dims
        ):
            raise ValueError(
                f"BufferConfig.group_dims must be a tuple of dimension indices, got {dims!r}"
            )
        object.__setattr__(self, "group_dims", tuple(sorted({int(d) for d in dims})))
        if self.group_dims and self.random_initial:
            raise ValueError("BufferConfig.group_dims cannot be combined with random_initial")
        if self.graft_ends not in GRAFT_ENDS:
            raise ValueError(
                f"BufferConfig.graft_ends must be one of {list(GRAFT_ENDS)}, "
                f"got {self.graft_ends!r}"
            )
        if isinstance(self.top_k, bool) or not isinstance(self.top_k, int) or self.top_k < 1:
            raise ValueError(f"BufferConfig.top_k must be an int >= 1, got {self.top_k!r}")
        if not callable(self.schedule):
            raise ValueError(f"BufferConfig.schedule must be callable, got {self.schedule!r}")
        if self.obs_max_visits is not None and (
            isinstance(self.obs_max_visits, bool)
            or not isinstance(self.obs_max_visits, int)
            or self.obs_max_visits < 1
        ):
            raise ValueError(
                f"BufferConfig.obs_max_visits must be None or an int >= 1, "
                f"got {self.obs_max_visits!r}"
            )
        if self.seed_dataset is not None and not (
            isinstance(self.seed_dataset, str) and self.seed_dataset
        ):
            raise ValueError(
                f"BufferConfig.seed_dataset must be None or a directory path, "
                f"got {self.seed_dataset!r}"
            )
        if self.exploit_gap is not None and (
            isinstance(self.exploit_gap, bool)
            or not isinstance(self.exploit_gap, int | float)
            or not (math.isfinite(self.exploit_gap) and self.exploit_gap >= 0)
        ):
            raise ValueError(
                f"BufferConfig.exploit_gap must be None or a finite number >= 0, "
                f"got {self.exploit_gap!r}"
            )
        if not (math.isfinite(self.reward_resolution) and self.reward_resolution > 0):
            raise ValueError(
                f"BufferConfig.reward_resolution must be positive, got {self.reward_resolution}"
            )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (schedule through :func:`schedule_to_dict`)."""
        out: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self)}
        out["schedule"] = schedule_to_dict(self.schedule)
        if self.seed_dataset is None:
            del out["seed_dataset"]
        if self.exploit_gap is None:  # files stay as they were before it
            del out["exploit_gap"]
        if self.graft_ends == _legacy_graft_ends(self.random_initial):
            del out["graft_ends"]  # files written before the field read it back the same
        if not self.group_dims:  # files of ungrouped buffers stay as they were before it
            del out["group_dims"]
        else:
            out["group_dims"] = list(self.group_dims)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BufferConfig:
        """Inverse of :meth:`to_dict`; ValueError naming an unknown or bad field."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"BufferConfig has no fields {sorted(unknown)}")
        kw = dict(data)
        kw.setdefault("graft_ends", _legacy_graft_ends(bool(kw.get("random_initial", False))))
        if "schedule" in kw:
            kw["schedule"] = schedule_from_dict(kw["schedule"])
        return cls(**kw)

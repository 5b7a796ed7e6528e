"""TrajectoryBuffer: the tables, reading entries back, statistics; the jobs come from mixins.

Alg. 3 / Alg. 5 updates are in :mod:`hdtsil.buffer.update`, the episode store and compaction in
:mod:`hdtsil.buffer.store`, sampling in :mod:`hdtsil.buffer.sampling`, the file format in
:mod:`hdtsil.buffer.fileformat`; the layout of every parallel array in
:mod:`hdtsil.buffer.table`.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator
from typing import Any

import numpy as np

from hdtsil.buffer.fileformat import _FileMixin
from hdtsil.buffer.index import _KeyIndex
from hdtsil.buffer.sampling import _SamplingMixin, _SamplingTables
from hdtsil.buffer.store import _StoreMixin
from hdtsil.buffer.table import (
    Table,
    entry_table,
    episode_table,
    obs_table,
    row_table,
    start_table,
)
from hdtsil.buffer.types import BufferConfig, BufferEntry, BufferStats, Demo
from hdtsil.buffer.update import _UpdateMixin
from hdtsil.embedding import EmbeddingSpec


class TrajectoryBuffer(_UpdateMixin, _StoreMixin, _SamplingMixin, _FileMixin):
    """DTSIL's trajectory buffer (Alg. 2-5); the rules: :mod:`hdtsil.buffer`'s docstring."""

    def __init__(
        self, spec: EmbeddingSpec, config: BufferConfig | None = None, seed: int = 0
    ) -> None:
        if not isinstance(spec, EmbeddingSpec):
            raise TypeError(f"spec must be an EmbeddingSpec, got {type(spec).__name__}")
        self.spec = spec
        self.config = BufferConfig() if config is None else config
        self._rng = np.random.default_rng(seed)
        self._init_storage()

    # -- storage layout ------------------------------------------------------------------------

    def _init_storage(self) -> None:
        d = self.spec.dim
        w = 2 * d if self.config.random_initial else d
        # entry table
        self._index = _KeyIndex()
        self._entries = entry_table(w)
        # start cells (one start, id 0, outside random-initial mode)
        self._starts: dict[bytes, int] = {}
        self._start_keys = start_table(d)
        self._by_end: dict[bytes, list[int]] = {}  # end cell -> entries (random-initial only)
        # episode store: per-episode offsets, per-state rows (actions: dtype and shape fixed by
        # the first episode), observations
        self._episodes = episode_table()
        self._rows = row_table(d)
        self._obs = obs_table()
        self._reset_checks()
        self._tables: _SamplingTables | None = None

    def reseed(self, seed: int | dict[str, Any]) -> None:
        """Give sampling a fresh generator from ``seed`` (a replica that draws its own demos),
        or restore a generator state from :meth:`rng_state`."""
        if isinstance(seed, dict):
            self._rng.bit_generator.state = seed
        else:
            self._rng = np.random.default_rng(seed)

    def rng_state(self) -> dict[str, Any]:
        """The sampling generator's state (for :meth:`reseed`)."""
        return self._rng.bit_generator.state

    def _storage(self) -> tuple[Table, ...]:
        """Every table of parallel arrays, in file order."""
        return (self._entries, self._start_keys, self._episodes, self._rows, self._obs)

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def nbytes(self) -> int:
        """Bytes the buffer holds: allocated arrays plus an estimate of its Python dicts."""
        total = sum(t.nbytes for t in self._storage())
        total += self._index.nbytes
        # Python dicts by their lengths (sys.getsizeof of a dict depends on how it was filled,
        # so a restored buffer would report another size for the same content)
        total += len(self._starts) * (sys.getsizeof(b"") + 8 * 4 + 16)
        total += sum(64 + 8 * len(v) + 16 for v in self._by_end.values())
        return int(total)

    # -- reading -------------------------------------------------------------------------------

    def _demo(self, i: int, exploit: bool) -> Demo:
        e, rows = self._entries, self._rows
        ep, ln = int(e["ep"][i]), int(e["step"][i])
        off = int(self._episodes["off"][ep])
        assert rows.has("act")
        obs = None
        if e["obs"][i]:
            assert self._obs.has("obs")
            ooff = int(self._episodes["obs_off"][ep])
            obs = self._obs["obs"][ooff : ooff + ln + 1].copy()
        return Demo(
            embeddings=rows["emb"][off : off + ln + 1].copy(),
            actions=rows["act"][off : off + ln].copy(),
            rewards=rows["rew"][off : off + ln].copy(),
            obs=obs,
            exploit=exploit,
            total_reward=self._reward(int(e["ret"][i])),
            visits=int(e["count"][i]),
            concatenated=bool(e["graft"][i]),
        )

    def _reward(self, units: Any) -> Any:
        """A total in reward_resolution units as a float (exact decimals for 1e-6); an array
        of totals gives an array."""
        inv = 1.0 / self.config.reward_resolution
        if abs(inv - round(inv)) < 1e-6:
            return units / round(inv)
        return units * self.config.reward_resolution

    def zero_demo(self) -> Demo:
        """The all-zero demonstration of B.2: L = 0, one zero state."""
        act = self._rows.grow("act")
        tail = () if act is None else act.data.shape[1:]
        dtype = np.int64 if act is None else act.data.dtype
        return Demo(
            embeddings=np.zeros((1, self.spec.dim), dtype=np.float32),
            actions=np.zeros((0, *tail), dtype=dtype),
            rewards=np.zeros(0, dtype=np.float32),
            obs=None,
            exploit=False,
            is_zero=True,
        )

    def entries(self, order: str = "created") -> Iterator[BufferEntry]:
        """Every entry with its trajectory (for tests, logs and export), in ``order``:
        ``"created"`` (when its cell was first reached) or ``"stored"`` (when its present
        trajectory was stored: the store keeps episodes in arrival order). Offered again to an
        empty buffer in stored order, the trajectories rebuild the same entries, ties included
        (Alg. 3 keeps the first of equal trajectories)."""
        d = self.spec.dim
        if order == "created":
            indices: Any = range(len(self))
        elif order == "stored":
            n = len(self)
            indices = np.lexsort((self._entries["step"][:n], self._entries["ep"][:n])).tolist()
        else:
            raise ValueError(f"order must be 'created' or 'stored', got {order!r}")
        for i in indices:
            key = tuple(int(v) for v in self._entries["key"][i])
            count = int(self._entries["count"][i])
            if self.config.random_initial:
                yield BufferEntry(key[d:], key[:d], count, self._demo(i, False))
            else:
                yield BufferEntry(key, None, count, self._demo(i, False))

    def end_keys(self) -> np.ndarray:
        """(n, D) int64 cell keys of every entry's end state, in creation order (a copy): the
        cells the buffer holds, for statistics such as rooms visited."""
        keys = self._entries["key"][: len(self)]
        d = self.spec.dim
        return np.array(keys[:, d:] if self.config.random_initial else keys, dtype=np.int64)

    def lookup(self, end: np.ndarray, start: np.ndarray | None = None) -> BufferEntry | None:
        """The entry of the cell of embedding ``end`` (and of ``start`` in random-initial mode)."""
        k = self.spec.cell_keys(np.asarray(end).reshape(1, -1))
        if self.config.random_initial:
            if start is None:
                raise ValueError("lookup in random-initial mode needs the start embedding")
            k = np.concatenate([self.spec.cell_keys(np.asarray(start).reshape(1, -1)), k], 1)
        i = int(self._index.find(k, self._entries["key"])[0][0])
        if i < 0:
            return None
        d = self.spec.dim
        key = tuple(int(v) for v in self._entries["key"][i])
        return BufferEntry(
            key[d:] if self.config.random_initial else key,
            key[:d] if self.config.random_initial else None,
            int(self._entries["count"][i]),
            self._demo(i, False),
        )

    # -- statistics ----------------------------------------------------------------------------

    def entry_arrays(self) -> dict[str, np.ndarray]:
        """Per entry, in creation order (copies): ``length`` (steps of its trajectory),
        ``visits`` (n), ``holds_obs`` (its observations are kept), ``concatenated`` (its
        trajectory is an Alg. 5 concatenation) and ``total_reward``."""
        e = self._entries
        return {
            "length": e["step"].astype(np.int64),
            "visits": e["count"].astype(np.int64),
            "holds_obs": e["obs"].astype(bool),
            "concatenated": e["graft"].astype(bool),
            "total_reward": np.asarray(self._reward(e["ret"].astype(np.float64))),
        }

    def stats(self) -> BufferStats:
        """Statistics for the logs."""
        n = len(self)
        return BufferStats(
            num_cells=n,
            num_starts=len(self._starts) if n else 0,
            best_total_reward=self._reward(int(self._entries["ret"].max())) if n else math.nan,
            mean_visit_count=float(self._entries["count"].mean()) if n else math.nan,
            nbytes=self.nbytes,
            num_stored_steps=len(self._rows),
            num_obs_steps=len(self._obs),
            num_episodes=len(self._episodes),
        )

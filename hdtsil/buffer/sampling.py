"""Sampling demonstrations (Alg. 2; Alg. 4 in random-initial mode), methods of TrajectoryBuffer.

Per demo, two uniform draws from the buffer's generator: with probability p = schedule(progress)
exploitation, uniformly one of the top-K entries ordered by (total reward desc, length asc, age
asc), with ``exploit_gap`` among those within the gap of the best total only; otherwise
exploration, an entry with probability proportional to 1 / sqrt(n). The tables this needs
(:class:`_SamplingTables`) are rebuilt lazily after each update.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from hdtsil.buffer.types import Demo

if TYPE_CHECKING:
    from hdtsil.buffer.table import Table
    from hdtsil.buffer.types import BufferConfig
    from hdtsil.embedding import EmbeddingSpec


# ----------------------------------------------------------------------------------------------
# Sampling tables (rebuilt lazily after each update)
# ----------------------------------------------------------------------------------------------


class _SamplingTables:
    """Entries grouped by start, cumulative 1/sqrt(n) weights, cached top-K per start."""

    def __init__(self, order, bounds, cum, ret, step, top_k, gap=None) -> None:  # type: ignore[no-untyped-def]
        self.order = order
        self.bounds = bounds
        self.cum = cum
        self._ret = ret
        self._step = step
        self._k = top_k
        self._gap = gap
        """Exploitation candidates within this many reward units of the group's best (None:
        any)."""
        self._top: dict[tuple[int, int], np.ndarray] = {}

    @classmethod
    def build(cls, start, count, ret, step, n_starts, top_k, gap=None) -> _SamplingTables:  # type: ignore[no-untyped-def]
        order = np.arange(len(start)) if n_starts == 1 else np.argsort(start, kind="stable")
        bounds = np.searchsorted(start[order], np.arange(n_starts + 1))
        cum = np.cumsum(1.0 / np.sqrt(count[order].astype(np.float64)))
        return cls(order, bounds, cum, ret.copy(), step.copy(), top_k, gap)

    def top(self, s: int, k: int | None = None) -> np.ndarray:
        k = self._k if k is None else k
        got = self._top.get((s, k))
        if got is None:
            ids = self.order[self.bounds[s] : self.bounds[s + 1]]
            if self._gap is not None and len(ids):
                ids = ids[self._ret[ids] >= self._ret[ids].max() - self._gap]
            best = np.lexsort((ids, self._step[ids], -self._ret[ids]))[:k]
            got = self._top[(s, k)] = ids[best]
        return got


class _SamplingMixin:
    """sample, sample_uniform and top."""

    spec: EmbeddingSpec
    config: BufferConfig
    _entries: Table
    _starts: dict[bytes, int]
    _rng: np.random.Generator
    _tables: _SamplingTables | None

    def _sampling(self) -> _SamplingTables:
        if self._tables is None:
            e = self._entries
            gap = self.config.exploit_gap
            self._tables = _SamplingTables.build(
                e["start"], e["count"], e["ret"], e["step"],
                max(len(self._starts), 1), self.config.top_k,
                None if gap is None else int(np.floor(gap / self.config.reward_resolution + 1e-9)),
            )  # fmt: skip
        return self._tables

    def sample(
        self,
        n: int,
        progress: float,
        start_embeddings: np.ndarray | None = None,
        exploit_prob: float | None = None,
    ) -> list[Demo]:
        """n demonstrations for new episodes (Alg. 2; Alg. 4 in random-initial mode).

        Each is exploitation with probability p = schedule(progress): uniformly one of the
        top-K entries by (total reward desc, length asc, age asc); otherwise exploration: an
        entry with probability proportional to 1 / sqrt(n_visits). In random-initial mode
        ``start_embeddings`` (n, D) are the new episodes' first embeddings and each demo is
        drawn among the entries with the same start cell; elsewhere they are ignored. With no
        entry to draw from, the demo is the all-zero one (``is_zero``). ``exploit_prob``, when
        given, is p in place of the schedule's (1.0: exploitation only). Random numbers: two
        uniform draws per demo (exploit decision, then the pick), from the buffer's generator.
        """
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
            raise ValueError(f"sample: n must be a non-negative int, got {n!r}")
        if exploit_prob is None:
            p = float(self.config.schedule(progress))
        elif 0.0 <= exploit_prob <= 1.0:
            p = float(exploit_prob)
        else:
            raise ValueError(f"sample: exploit_prob must lie in [0, 1], got {exploit_prob!r}")
        sid = self._start_groups(start_embeddings, n, "sample")
        u = self._rng.random(n)
        v = self._rng.random(n)
        if len(self) == 0:
            return [self.zero_demo() for _ in range(n)]
        tab = self._sampling()
        exploit = u < p
        known = sid >= 0
        lo = np.where(known, tab.bounds[np.maximum(sid, 0)], 0)
        hi = np.where(known, tab.bounds[np.maximum(sid, 0) + 1], 0)
        c0 = np.where(lo > 0, tab.cum[np.maximum(lo - 1, 0)], 0.0)
        c1 = tab.cum[np.maximum(hi - 1, 0)]
        pos = np.searchsorted(tab.cum, c0 + v * (c1 - c0), side="right")
        pos = np.clip(pos, lo, np.maximum(hi - 1, lo))
        out = []
        for i in range(n):
            if hi[i] <= lo[i]:
                out.append(self.zero_demo())
            elif exploit[i]:
                top = tab.top(int(sid[i]))
                out.append(self._demo(int(top[min(int(v[i] * len(top)), len(top) - 1)]), True))
            else:
                out.append(self._demo(int(tab.order[pos[i]]), False))
        return out

    def _start_groups(self, embeddings: np.ndarray | None, n: int, caller: str) -> np.ndarray:
        """The id of the entry group each of n start embeddings draws from: its start cell in
        random-initial mode, the cell's ``group_dims`` with groups, else the one group 0;
        -1 for a start or group not seen yet."""
        if not (self.config.random_initial or self.config.group_dims):
            return np.zeros(n, dtype=np.int64)
        mode = "random-initial mode" if self.config.random_initial else "a buffer with group_dims"
        if embeddings is None:
            raise ValueError(f"{caller}: {mode} needs start_embeddings ({n}, D)")
        e = np.asarray(embeddings)
        if e.shape != (n, self.spec.dim):
            raise ValueError(
                f"{caller}: start_embeddings has shape {e.shape}, expected ({n}, {self.spec.dim})"
            )
        keys = self.spec.cell_keys(e)
        if self.config.group_dims:
            keys = self._group_keys(keys)
        return self._start_ids(keys, insert=False)

    def sample_uniform(self, n: int, with_obs: bool = False) -> list[Demo]:
        """n entries drawn uniformly (with replacement), e.g. for supervised imitation.

        ``with_obs`` draws only among entries that hold observations. Empty list when there is
        nothing to draw from.
        """
        pool = np.flatnonzero(self._entries["obs"]) if with_obs else np.arange(len(self))
        if not len(pool):
            return []
        pick = self._rng.integers(0, len(pool), size=n)
        return [self._demo(int(pool[i]), False) for i in pick]

    def top(self, k: int | None = None, start_embedding: np.ndarray | None = None) -> list[Demo]:
        """The best k (default top_k) trajectories, best first (exploitation candidates)."""
        if len(self) == 0:
            return []
        e = None if start_embedding is None else np.asarray(start_embedding)[None]
        s = int(self._start_groups(e, 1, "top")[0])
        if s < 0:
            return []
        tab = self._sampling()
        ids = tab.top(s, k)
        return [self._demo(int(i), True) for i in ids]

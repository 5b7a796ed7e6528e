"""Growable columns and the tables of parallel arrays the buffer keeps (entry table included).

Every group of parallel arrays (one row per cell, per start cell, per stored episode, per
stored state, per stored observation) is a :class:`Table`: a tuple of :class:`Column` specs
(name, file name, dtype, per-row shape, default for new rows) and one growable array per
column. The layouts, written once, are the functions at the end of this module
(:func:`entry_table` and the others); creation, growth, compaction, ``nbytes``, the file's
array directory and its checks on load all iterate over them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

_INT_MIN = np.iinfo(np.int64).min


class _Grow:
    """A numpy array with amortised O(1) appends along axis 0 (capacity grows geometrically,
    by ``growth``: 2 for small rows, less for large ones such as observations)."""

    __slots__ = ("data", "size", "growth")

    def __init__(self, dtype: Any, tail: tuple[int, ...] = (), growth: float = 2.0) -> None:
        self.data = np.empty((0, *tail), dtype=dtype)
        self.size = 0
        self.growth = float(growth)

    @property
    def v(self) -> np.ndarray:
        """The used part (a view)."""
        return self.data[: self.size]

    def extend(self, values: np.ndarray) -> None:
        n = len(values)
        need = self.size + n
        if need > len(self.data):
            self.reserve(max(need, int(self.growth * len(self.data)), 64))
        self.data[self.size : need] = values
        self.size = need

    def set(self, values: np.ndarray) -> None:
        """Replace the content by a copy of values (exact capacity)."""
        self.data = np.array(values, dtype=self.data.dtype, copy=True)
        self.size = len(self.data)

    def reserve(self, capacity: int) -> None:
        """Allocate room for ``capacity`` rows (never less than the rows held)."""
        if capacity > len(self.data):
            new = np.empty((capacity, *self.data.shape[1:]), dtype=self.data.dtype)
            new[: self.size] = self.data[: self.size]
            self.data = new


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenation of arange(s, s + l) over (s, l) pairs, without a Python loop."""
    lengths = np.asarray(lengths, dtype=np.int64)
    ends = np.cumsum(lengths)
    return np.repeat(np.asarray(starts, dtype=np.int64) - ends + lengths, lengths) + np.arange(
        ends[-1] if len(ends) else 0, dtype=np.int64
    )


@dataclass(frozen=True)
class Column:
    """One per-row field of a :class:`Table`."""

    name: str
    """Attribute-like name inside the buffer (``table["step"]``)."""
    file: str
    """Name of the array in the file's directory."""
    dtype: np.dtype | None
    """Element type; None: fixed by the first data stored (actions, observations)."""
    tail: tuple[int, ...] = ()
    """Shape of one row (after the row axis); ignored where ``dtype`` is None."""
    default: Any = 0
    """Value of the field in rows added without it (:meth:`Table.append`)."""
    placeholder: Any = np.int64
    """dtype of the empty array written in place of a not yet fixed column."""
    optional: bool = False
    """Left out of a file while every row holds ``default``, and read as ``default`` from a
    file without it (a column added after files were written: those files stay valid and are
    written back to the same bytes). Only for columns with a declared dtype."""


class Table:
    """Parallel growable arrays, one row per item, all columns always of the same length."""

    __slots__ = ("columns", "grows", "row", "mismatch", "growth")

    def __init__(
        self,
        columns: tuple[Column, ...],
        row: str = "row",
        mismatch: str | None = None,
        growth: float = 2.0,
    ) -> None:
        self.columns = columns
        """The layout: column specs in file order."""
        self.growth = float(growth)
        """Capacity growth factor of every column."""
        self.grows: dict[str, _Grow | None] = {
            c.name: None if c.dtype is None else _Grow(c.dtype, c.tail, growth) for c in columns
        }
        """Storage per column (None for a column whose dtype is not fixed yet)."""
        self.row = row
        """What one row is (for messages)."""
        self.mismatch = mismatch
        """Message for a shape mismatch of a declared-dtype column on load (None: generic)."""

    # -- access --------------------------------------------------------------------------------

    def __len__(self) -> int:
        g = self.grows[self.columns[0].name]
        return 0 if g is None else g.size

    def __getitem__(self, name: str) -> np.ndarray:
        """The used part of a column (a view, writable in place)."""
        g = self.grows[name]  # None (AttributeError) for a column not fixed yet
        return g.data[: g.size]  # type: ignore[union-attr]

    def has(self, name: str) -> bool:
        """Whether the column's dtype is fixed (always for a column with a declared dtype)."""
        return self.grows[name] is not None

    def grow(self, name: str) -> _Grow | None:
        return self.grows[name]

    def fix(self, name: str, dtype: Any, tail: tuple[int, ...]) -> None:
        """Fix the dtype and row shape of a column declared without one (once)."""
        if self.grows[name] is None:
            self.grows[name] = _Grow(dtype, tail, self.growth)

    @property
    def nbytes(self) -> int:
        """Bytes allocated (capacity, not only the used part)."""
        return sum(g.data.nbytes for g in self.grows.values() if g is not None)

    # -- growth and compaction -----------------------------------------------------------------

    def extend(self, **values: np.ndarray) -> None:
        """Append rows: one array per column (every column given, same length)."""
        for c in self.columns:
            g = self.grows[c.name]
            if g is not None:
                g.extend(values[c.name])

    def append(self, n: int, **values: np.ndarray) -> None:
        """Append n rows; columns not given take their default."""
        for c in self.columns:
            g = self.grows[c.name]
            if g is None:
                continue
            v = values.get(c.name)
            g.extend(np.full((n, *c.tail), c.default, dtype=g.data.dtype) if v is None else v)

    def take(self, rows: np.ndarray) -> None:
        """Keep only the given rows, in that order (exact capacity)."""
        for g in self.grows.values():
            if g is not None:
                g.set(g.v[rows])

    def assign(self, **values: np.ndarray) -> None:
        """Replace the content of every column (exact capacity)."""
        for c in self.columns:
            g = self.grows[c.name]
            if g is not None:
                g.set(values[c.name])

    # -- file form -----------------------------------------------------------------------------

    def arrays(self) -> Iterator[tuple[str, np.ndarray]]:
        """(file name, used part) per column, in layout order; placeholder if not fixed; an
        optional column only where some row differs from its default."""
        for c in self.columns:
            g = self.grows[c.name]
            if c.optional and g is not None and bool((g.v == c.default).all()):
                continue
            yield c.file, (np.zeros((0,), c.placeholder) if g is None else g.v)

    def fill_optional(self, a: dict[str, np.ndarray], n: int) -> None:
        """Give ``a`` every optional column it lacks: ``n`` rows of the column's default."""
        for c in self.columns:
            if c.optional and c.file not in a:
                assert c.dtype is not None
                a[c.file] = np.full((n, *c.tail), c.default, dtype=c.dtype)

    def check_dtypes(self, a: dict[str, np.ndarray], fail: Callable[[str], Exception]) -> None:
        """Every column with a declared dtype is present with exactly that dtype."""
        for c in self.columns:
            if c.dtype is None:
                continue
            if c.file not in a:
                raise fail(f"missing array {c.file!r}")
            if a[c.file].dtype != c.dtype:
                raise fail(f"array {c.file!r} has dtype {a[c.file].dtype}, expected {c.dtype}")

    def check_present(self, a: dict[str, np.ndarray], fail: Callable[[str], Exception]) -> None:
        """Columns without a declared dtype are present (possibly as empty placeholders)."""
        for c in self.columns:
            if c.dtype is None and c.file not in a:
                raise fail(f"missing array {c.file!r}")

    def check_shapes(
        self, a: dict[str, np.ndarray], has: dict[str, bool], fail: Callable[[str], Exception]
    ) -> int:
        """Every column has one row per row of the first, of the declared row shape.

        ``has[file]`` says whether a column without declared dtype holds data. Returns the
        number of rows.
        """
        n = len(a[self.columns[0].file])
        for c in self.columns:  # declared columns first, then those whose dtype data fixes
            want = (n, *c.tail)
            if c.dtype is not None and a[c.file].shape != want:
                raise fail(
                    self.mismatch or f"{c.file} has shape {a[c.file].shape}, expected {want}"
                )
        for c in self.columns:
            if c.dtype is None and has[c.file] and len(a[c.file]) != n:
                raise fail(f"{c.file} do not have one row per {self.row}")
        return n

    def restore(self, a: dict[str, np.ndarray], has: dict[str, bool]) -> None:
        """Set every column from checked arrays (those without declared dtype where ``has``)."""
        for c in self.columns:
            arr = a[c.file]
            if c.dtype is None:
                if not has[c.file]:
                    continue
                self.grows[c.name] = _Grow(arr.dtype, arr.shape[1:], self.growth)
            g = self.grows[c.name]
            assert g is not None
            g.set(arr)


# ----------------------------------------------------------------------------------------------
# The layouts: every parallel array of the buffer, in file order
# ----------------------------------------------------------------------------------------------


def entry_table(width: int) -> Table:
    """The entry table, one row per cell (or (start, end) cell pair in random-initial mode)."""
    return Table(
        (
            Column("key", "entry_key", np.dtype(np.int64), (width,)),  # cell key row
            Column("start", "entry_start", np.dtype(np.int64)),  # start id
            Column("ep", "entry_episode", np.dtype(np.int64), default=-1),  # episode in store
            Column("step", "entry_step", np.dtype(np.int64)),  # trajectory is e_0 .. e_step
            Column("count", "entry_count", np.dtype(np.int64)),  # visit count n
            Column("ret", "entry_return", np.dtype(np.int64), default=_INT_MIN),  # total, units
            Column("obs", "entry_obs", np.dtype(np.bool_), default=False),  # holds observations
            # its trajectory is a concatenation (Alg. 5); files without it hold none
            Column("graft", "entry_graft", np.dtype(np.bool_), default=False, optional=True),
        ),
        row="entry",
    )


def start_table(dim: int) -> Table:
    """Key rows of the start cells, one row per start id."""
    return Table(
        (Column("key", "start_keys", np.dtype(np.int64), (dim,)),),
        row="start cell",
        mismatch="start_keys do not match the spec",
    )


def episode_table() -> Table:
    """The episode store's directory, one row per stored episode (or kept prefix)."""
    return Table(
        (
            Column("off", "episode_offset", np.dtype(np.int64)),  # first row in the row table
            Column("len", "episode_length", np.dtype(np.int64)),  # states stored
            Column("obs_off", "episode_obs_offset", np.dtype(np.int64)),  # first obs row
            Column("obs_len", "episode_obs_length", np.dtype(np.int64)),  # observations stored
        ),
        row="episode",
    )


def row_table(dim: int) -> Table:
    """The episode store's states, one row per stored state (action and reward taken there)."""
    return Table(
        (
            Column("emb", "embeddings", np.dtype(np.float32), (dim,)),
            Column("act", "actions", None, placeholder=np.int64),  # fixed by the first episode
            Column("rew", "rewards", np.dtype(np.float32)),
        ),
        row="stored state",
        mismatch="embeddings / rewards do not match the spec and each other",
    )


def obs_table() -> Table:
    """The episode store's observations, one row per stored observation (capacity grows by
    1.25: an Atari row is 28 KB, and doubling would leave up to half the table unused)."""
    return Table(
        (Column("obs", "obs", None, placeholder=np.uint8),), row="observation", growth=1.25
    )

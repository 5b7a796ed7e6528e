"""The hash index of cell keys: exact, vectorised lookups of key rows (int64, width W).

A 64-bit row hash (:func:`_row_hash`) groups rows (:func:`_group_sorted`, exact even after a
collision) and addresses an open-addressing table (:class:`_KeyIndex`); every hit is checked
against the stored key row, and a key whose hash another key holds goes to a small exact dict.
"""

from __future__ import annotations

import math

import numpy as np

from hdtsil.embedding import key_rows_to_bytes

# odd 64-bit multipliers, one per key column (fixed: the index is rebuilt from keys on load)
_HASH_COLS = np.random.default_rng(0x5EED).integers(0, 2**63, 64, dtype=np.uint64) * np.uint64(
    2
) + np.uint64(1)
_HASH_MIX = np.uint64(0xBF58476D1CE4E5B9)


def _row_hash(keys: np.ndarray) -> np.ndarray:
    """A 64-bit mixing hash per row of an int64 (N, W) array (collisions are checked later).

    sum over columns of key * odd constant (mod 2**64), then an xor-shift-multiply finaliser.
    """
    u = np.ascontiguousarray(keys).view(np.uint64)
    w = u.shape[1]
    cols = _HASH_COLS[:w] if w <= len(_HASH_COLS) else np.resize(_HASH_COLS, w)
    h = (u * cols).sum(axis=1, dtype=np.uint64)
    h ^= h >> np.uint64(31)
    h *= _HASH_MIX
    h ^= h >> np.uint64(29)
    return h


def _exact_group_ids(keys: np.ndarray) -> np.ndarray:
    """Group ids of rows by exact equality (slow path, used only after a hash collision)."""
    k = np.ascontiguousarray(keys)
    void = k.view(np.dtype((np.void, k.dtype.itemsize * k.shape[1]))).ravel()
    return np.unique(void, return_inverse=True)[1].astype(np.uint64)


def _group_sorted(
    keys: np.ndarray, *sort_keys: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Group rows of keys (N, W) and order each group by sort_keys (first most significant).

    Returns (order, bounds, hashes): ``order`` lists row indices group by group, each group
    sorted by sort_keys with ties kept in input order (stable), ``bounds`` the start of every
    group in ``order``, ``hashes`` the :func:`_row_hash` of each group (None after a
    collision). Grouping is exact: a hash groups rows, and if two different rows share a hash
    the grouping is redone on the rows themselves.
    """
    h = _row_hash(keys)
    for attempt in range(2):
        order = np.lexsort((*reversed(sort_keys), h))
        hs = h[order]
        starts = np.empty(len(hs), dtype=bool)
        if len(hs):
            starts[0] = True
            np.not_equal(hs[1:], hs[:-1], out=starts[1:])
        bounds = np.flatnonzero(starts)
        ks = keys[order]
        gid = np.cumsum(starts) - 1
        if attempt == 1:
            return order, bounds, None
        if np.array_equal(ks, ks[bounds][gid]):
            return order, bounds, hs[bounds]
        h = _exact_group_ids(keys)
    raise AssertionError("unreachable")


class _KeyIndex:
    """Exact map from key rows (int64, width W) to entry ids, vectorised.

    An open-addressing hash table in numpy arrays (linear probing, load at most 1/2) maps the
    64-bit row hash to an entry id; every hit is checked against the entry's stored key row.
    A key whose hash is already taken by a different key (a true 64-bit collision) lives in a
    small Python dict keyed by the row's bytes instead, so lookups stay exact. Whole batches
    are looked up and inserted with a few array operations per probe round, not one Python
    dict operation per key.
    """

    def __init__(self) -> None:
        self.t_hash = np.zeros(0, dtype=np.uint64)
        self.t_id = np.zeros(0, dtype=np.int64)
        self.used = 0
        self.overflow: dict[bytes, int] = {}

    @classmethod
    def from_keys(cls, keys: np.ndarray, capacity: int = 0) -> _KeyIndex:
        """An index of distinct key rows, row i mapped to entry id i (rebuilt on load), in a
        table of ``capacity`` slots when that is a power of two holding them at load <= 1/2
        (a checkpoint's, so the restored index has the running one's size), else the size
        inserting them all at once gives."""
        index = cls()
        n = len(keys)
        if capacity >= max(2 * n, 1) and not capacity & (capacity - 1):
            index.t_hash = np.zeros(capacity, dtype=np.uint64)
            index.t_id = np.full(capacity, -1, dtype=np.int64)
        index.insert(keys, _row_hash(keys), np.arange(n, dtype=np.int64), np.zeros(n, bool))
        return index

    @property
    def nbytes(self) -> int:
        # the overflow dict by its length (not sys.getsizeof, which depends on its history)
        return self.t_hash.nbytes + self.t_id.nbytes + 100 * len(self.overflow)

    def _probe(self, h: np.ndarray) -> np.ndarray:
        """Table id stored under each hash, -1 where the hash is absent."""
        out = np.full(len(h), -1, dtype=np.int64)
        if not len(self.t_id) or not len(h):
            return out
        mask = len(self.t_id) - 1
        slot = (h & np.uint64(mask)).astype(np.int64)
        pend = np.arange(len(h))
        while pend.size:
            s = slot[pend]
            tid = self.t_id[s]
            full = tid >= 0
            hit = full & (self.t_hash[s] == h[pend])
            out[pend[hit]] = tid[hit]
            go = full & ~hit
            pend = pend[go]
            slot[pend] = (s[go] + 1) & mask
        return out

    def _put(self, h: np.ndarray, ids: np.ndarray) -> None:
        """Insert distinct hashes absent from the table."""
        need = self.used + len(h)
        if 2 * need > len(self.t_id):
            cap = max(1024, 1 << int(math.ceil(math.log2(4 * need))))
            live = self.t_id >= 0
            old_h, old_id = self.t_hash[live], self.t_id[live]
            self.t_hash = np.zeros(cap, dtype=np.uint64)
            self.t_id = np.full(cap, -1, dtype=np.int64)
            self.used = 0
            self._place(old_h, old_id)
        self._place(h, ids)

    def _place(self, h: np.ndarray, ids: np.ndarray) -> None:
        mask = len(self.t_id) - 1
        slot = (h & np.uint64(mask)).astype(np.int64)
        pend = np.arange(len(h))
        placed = np.zeros(len(h), dtype=bool)
        while pend.size:
            s = slot[pend]
            free = self.t_id[s] < 0
            if free.any():
                fs, fp = s[free], pend[free]
                self.t_id[fs] = ids[fp]  # several keys may aim at one slot: one write lands
                win = fp[self.t_id[fs] == ids[fp]]
                self.t_hash[slot[win]] = h[win]
                placed[win] = True
            pend = pend[~placed[pend]]
            slot[pend] = (slot[pend] + 1) & mask
        self.used += len(h)

    def find(
        self, rows: np.ndarray, keys: np.ndarray, h: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ids, hashes, hash_taken) of key rows; id -1 where absent.

        ``keys`` are the entries' key rows (to check hits); ``h`` the rows' hashes if known.
        """
        if h is None:
            h = _row_hash(rows)
        tid = self._probe(h)
        taken = tid >= 0
        found = np.flatnonzero(taken)
        if len(found):
            bad = found[~(keys[tid[found]] == rows[found]).all(axis=1)]
            if len(bad):  # hash taken by another key: the exact dict decides
                kb = key_rows_to_bytes(rows[bad])
                tid[bad] = [self.overflow.get(k, -1) for k in kb]
        return tid, h, taken

    def insert(self, rows: np.ndarray, h: np.ndarray, ids: np.ndarray, taken: np.ndarray) -> None:
        """Add new distinct keys (absent, as find reported) with hashes, ids, hash_taken."""
        if not len(ids):
            return
        to_table = ~taken
        if len(h) > 1:  # among new keys sharing a hash, the first goes to the table
            _, first = np.unique(h, return_index=True)
            once = np.zeros(len(h), dtype=bool)
            once[first] = True
            to_table &= once
        self._put(h[to_table], ids[to_table])
        rest = np.flatnonzero(~to_table)
        if len(rest):
            kb = key_rows_to_bytes(rows[rest])
            self.overflow.update(zip(kb, ids[rest].tolist(), strict=True))

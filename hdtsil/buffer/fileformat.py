"""The buffer's file format: to_bytes / from_bytes, save / load, state_dict (TrajectoryBuffer).

One file, little-endian: magic ``b"HDTSILTB"``, u32 format version, u32 reserved, u64 header
length, the JSON header (format, spec, config, random generator state, flags and a directory
of arrays {name, dtype, shape, offset, nbytes}), the arrays' raw bytes (the buffer's tables in
layout order, :mod:`hdtsil.buffer.table`, the store compacted first), SHA-256 of everything
before. Loading checks size, magic, version and checksum, then every array's dtype (plain
numbers only), shape and bounds, and the consistency of the entry table with the store before
anything is built; any failure raises :class:`BufferFormatError` naming the file and problem.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self, TypeVar

import numpy as np

from hdtsil.buffer.index import _exact_group_ids, _KeyIndex
from hdtsil.buffer.types import BufferConfig, BufferFormatError
from hdtsil.embedding import EmbeddingSpec, key_rows_to_bytes
from hdtsil.state.files import atomic_write_bytes

if TYPE_CHECKING:
    from hdtsil.buffer.table import Table

_B = TypeVar("_B", bound="_FileMixin")
"""A buffer class (the mixin is part of :class:`TrajectoryBuffer`)."""

FORMAT_VERSION = 1
"""Version of the file layout written by :meth:`TrajectoryBuffer.save`."""
_MAGIC = b"HDTSILTB"
_PREAMBLE = struct.Struct("<8sIIQ")  # magic, format version, reserved, header length
_DIGEST = 32  # SHA-256
_STATE_FORMAT = "hdtsil.TrajectoryBuffer"


class _FileMixin:
    """Serialisation of the buffer's state (tables, spec, config, random generator)."""

    spec: EmbeddingSpec
    config: BufferConfig
    _rng: np.random.Generator
    _rows: Table
    _obs: Table
    _storage: Callable[[], tuple[Table, ...]]

    def _arrays(self) -> dict[str, np.ndarray]:
        """Every column of every table by file name, in file order."""
        return {name: arr for table in self._storage() for name, arr in table.arrays()}

    def to_bytes(self, compact: bool = True) -> bytes:
        """The file format of :meth:`save`, in memory. Compacts the store first unless
        ``compact`` is False (checkpoints keep the store as it is, so that a restored buffer
        equals the running one in its allocations too)."""
        if compact:
            self.compact()
        arrays = self._arrays()
        directory = []
        payload = []
        offset = 0
        for name, arr in arrays.items():
            a = np.ascontiguousarray(arr)
            if a.dtype.byteorder == ">":
                a = a.astype(a.dtype.newbyteorder("<"))
            raw = a.tobytes()
            directory.append(
                {
                    "name": name,
                    "dtype": a.dtype.str,
                    "shape": list(a.shape),
                    "offset": offset,
                    "nbytes": len(raw),
                }
            )
            payload.append(raw)
            offset += len(raw)
        header = {
            "format": _STATE_FORMAT,
            "spec": _spec_to_dict(self.spec),
            "config": self.config.to_dict(),
            "rng": _jsonable_rng_state(self._rng.bit_generator.state),
            "has_actions": self._rows.has("act"),
            "has_obs": self._obs.has("obs"),
            "arrays": directory,
        }
        hbytes = json.dumps(header, sort_keys=True).encode("utf-8")
        body = b"".join([_PREAMBLE.pack(_MAGIC, FORMAT_VERSION, 0, len(hbytes)), hbytes, *payload])
        return body + hashlib.sha256(body).digest()

    @classmethod
    def from_bytes(cls, data: bytes, source: str = "<bytes>") -> Self:
        """Inverse of :meth:`to_bytes`; :class:`BufferFormatError` naming ``source`` if bad."""
        return _decode(cls, bytes(data), source)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the buffer to one file atomically (temp file in the same dir, fsync, rename).

        A crash mid-write leaves any previous file at ``path`` intact.
        """
        atomic_write_bytes(path, self.to_bytes())

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        spec: EmbeddingSpec | None = None,
        config: BufferConfig | None = None,
    ) -> Self:
        """Read a file written by :meth:`save`; refuses bad files with BufferFormatError.

        If ``spec`` / ``config`` are given they must equal the saved ones.
        """
        p = Path(path)
        try:
            data = p.read_bytes()
        except OSError as err:
            raise BufferFormatError(f"{p}: cannot read buffer file: {err}") from err
        buf = _decode(cls, data, str(p))
        _check_same(buf, spec, config, str(p))
        return buf

    def state_dict(self) -> dict[str, Any]:
        """Checkpoint state, plain data: ``data`` is the file format with the store as it is
        (not compacted: taking a checkpoint does not change the buffer); ``capacity`` the
        allocated rows of every column and the hash index's slots, ``checks`` when the store
        is next considered for compaction, so that a restored buffer also allocates (and
        reports in ``nbytes``) exactly what this one would have."""
        data = self.to_bytes(compact=False)
        capacity = {
            f"{i}.{name}": len(g.data)
            for i, table in enumerate(self._storage())
            for name, g in table.grows.items()
            if g is not None
        }
        capacity["index"] = len(self._index.t_id)  # type: ignore[attr-defined]
        checks = [int(self._check_rows)]  # type: ignore[attr-defined]
        return {"format": _STATE_FORMAT, "version": FORMAT_VERSION, "data": data,
                "capacity": capacity, "checks": checks}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`; all or nothing. Spec and config must match."""
        if not isinstance(state, dict) or state.get("format") != _STATE_FORMAT:
            raise BufferFormatError("state dict is not a TrajectoryBuffer state")
        if state.get("version") != FORMAT_VERSION:
            raise BufferFormatError(
                f"state dict has format version {state.get('version')}, this build reads "
                f"{FORMAT_VERSION}"
            )
        capacity = state.get("capacity", {})
        if not isinstance(capacity, dict) or not all(
            isinstance(v, int) and 0 <= v < 1 << 40 for v in capacity.values()
        ):
            raise BufferFormatError("state dict has a malformed capacity record")
        # the hash table at the running buffer's size, built once
        new = _decode(type(self), bytes(state["data"]), "<state dict>", capacity.get("index", 0))
        _check_same(new, self.spec, self.config, "<state dict>")
        for i, table in enumerate(new._storage()):
            for name, g in table.grows.items():
                if g is not None and f"{i}.{name}" in capacity:
                    g.reserve(capacity[f"{i}.{name}"])
        checks = state.get("checks")
        if checks is not None:  # when the store's states are next considered for compaction
            # (states written before observations were checked after every update also carry
            # an observation threshold, no longer used)
            if not (isinstance(checks, list) and len(checks) in (1, 2)
                    and all(isinstance(c, int) and c >= 0 for c in checks)):  # fmt: skip
                raise BufferFormatError("state dict has a malformed compaction record")
            new._check_rows = checks[0]
        self.__dict__.update(new.__dict__)

    def copy(self) -> Self:
        """An independent buffer equal to this one (same entries, store and generator state)."""
        new = type(self)(self.spec, self.config)  # type: ignore[call-arg]
        new.load_state_dict(self.state_dict())
        return new


# ----------------------------------------------------------------------------------------------
# File format helpers
# ----------------------------------------------------------------------------------------------


def _spec_to_dict(spec: EmbeddingSpec) -> dict[str, Any]:
    return {
        "dim": spec.dim,
        "location_dims": list(spec.location_dims),
        "low": list(spec.low or ()),
        "high": list(spec.high or ()),
        "delta": list(spec.delta) if isinstance(spec.delta, tuple) else spec.delta,
    }


def _spec_from_dict(d: dict[str, Any]) -> EmbeddingSpec:
    return EmbeddingSpec(
        dim=int(d["dim"]),
        location_dims=tuple(int(v) for v in d["location_dims"]),
        low=tuple(float(v) for v in d["low"]),
        high=tuple(float(v) for v in d["high"]),
        delta=tuple(float(v) for v in d["delta"]),
    )


def _jsonable_rng_state(state: dict[str, Any]) -> dict[str, Any]:
    json.dumps(state)  # PCG64 state is ints and strings; fail loudly on anything else
    return state


def _check_same(
    buf: Any, spec: EmbeddingSpec | None, config: BufferConfig | None, source: str
) -> None:
    if spec is not None and buf.spec != spec:
        raise BufferFormatError(f"{source}: saved spec {buf.spec} differs from {spec}")
    if config is not None and buf.config != config:
        diff = [
            f.name
            for f in fields(BufferConfig)
            if getattr(buf.config, f.name) != getattr(config, f.name)
        ]
        raise BufferFormatError(f"{source}: saved config differs in {diff}")


_ALLOWED_KINDS = set("biuf")


def _decode(cls: type[_B], data: bytes, source: str, index_capacity: int = 0) -> _B:
    def fail(msg: str) -> BufferFormatError:
        return BufferFormatError(f"{source}: {msg}")

    if len(data) < _PREAMBLE.size + _DIGEST:
        raise fail(f"file too short ({len(data)} bytes) to be a trajectory buffer")
    magic, version, _, hlen = _PREAMBLE.unpack_from(data, 0)
    if magic != _MAGIC:
        raise fail("not a trajectory buffer file (bad magic)")
    if version != FORMAT_VERSION:
        raise fail(f"format version {version}, this build reads version {FORMAT_VERSION}")
    body, digest = data[:-_DIGEST], data[-_DIGEST:]
    if hashlib.sha256(body).digest() != digest:
        raise fail("checksum mismatch: the file is truncated or corrupt")
    start = _PREAMBLE.size
    if start + hlen > len(body):
        raise fail("header length runs past the end of the file")
    try:
        header = json.loads(body[start : start + hlen].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise fail(f"unreadable header: {err}") from err
    payload = memoryview(body)[start + hlen :]
    try:
        if header.get("format") != _STATE_FORMAT:
            raise fail(f"header format is {header.get('format')!r}")
        spec = _spec_from_dict(header["spec"])
        config = BufferConfig.from_dict(header["config"])
        arrays: dict[str, np.ndarray] = {}
        for item in header["arrays"]:
            dt = np.dtype(item["dtype"])
            if dt.kind not in _ALLOWED_KINDS or dt.fields is not None:
                raise fail(f"array {item['name']!r} has unsupported dtype {dt}")
            shape = tuple(int(v) for v in item["shape"])
            off, nb = int(item["offset"]), int(item["nbytes"])
            if nb != math.prod(shape) * dt.itemsize or off < 0 or off + nb > len(payload):
                raise fail(f"array {item['name']!r} does not fit the payload")
            arrays[item["name"]] = (
                np.frombuffer(payload[off : off + nb], dtype=dt).reshape(shape).copy()
            )
        buf = cls(spec, config)
        buf._rng.bit_generator.state = header["rng"]
        _restore(
            buf, arrays, bool(header["has_actions"]), bool(header["has_obs"]), fail,
            index_capacity,
        )  # fmt: skip
    except BufferFormatError:
        raise
    except (KeyError, TypeError, ValueError) as err:
        raise fail(f"invalid content: {err!r}") from err
    return buf


def _restore(  # type: ignore[no-untyped-def]
    buf: Any,
    a: dict[str, np.ndarray],
    has_act: bool,
    has_obs: bool,
    fail,
    index_capacity: int = 0,
) -> None:
    """Fill a fresh buffer from decoded arrays after checking they are consistent (the key
    index in a table of ``index_capacity`` slots when that holds it, see ``from_keys``)."""
    d = buf.spec.dim
    tables = buf._storage()
    entries, start_keys, episodes, rows_table, obs_table = tables
    has = {"actions": has_act, "obs": has_obs}
    if "entry_key" in a:  # columns added after a file was written: their defaults
        entries.fill_optional(a, len(a["entry_key"]))
    for t in tables:  # names and dtypes, then the arrays whose dtype the data fixes
        t.check_dtypes(a, fail)
    for t in tables:
        t.check_present(a, fail)
    # one row per row of the table's first array, of the declared row shapes
    n = entries.check_shapes(a, has, fail)
    n_starts = start_keys.check_shapes(a, has, fail)
    n_eps = episodes.check_shapes(a, has, fail)
    rows = rows_table.check_shapes(a, has, fail)
    obs_table.check_shapes(a, has, fail)
    off, ln = a["episode_offset"], a["episode_length"]
    if n_eps and ((off < 0).any() or (ln < 1).any() or (off + ln > rows).any()):
        raise fail("an episode lies outside the stored states")
    ooff, oln = a["episode_obs_offset"], a["episode_obs_length"]
    n_obs = len(a["obs"]) if has_obs else 0
    if n_eps and ((ooff < 0).any() or (oln < 0).any() or (ooff + oln > n_obs).any()):
        raise fail("an episode's observations lie outside the stored observations")
    if (oln > ln).any():
        raise fail("an episode has more observations than states")
    ep, st = a["entry_episode"], a["entry_step"]
    if n and ((ep < 0).any() or (ep >= n_eps).any()):
        raise fail("an entry points at a missing episode")
    if n and ((st < 0).any() or (st >= ln[ep]).any()):
        raise fail("an entry points past the end of its episode")
    if n and (a["entry_count"] < 1).any():
        raise fail("an entry has a visit count below 1")
    held = a["entry_obs"]
    if n and (held & (st >= oln[ep])).any():
        raise fail("an entry holding observations points past its episode's observations")
    if n and ((a["entry_start"] < 0).any() or (a["entry_start"] >= max(n_starts, 1)).any()):
        raise fail("an entry has an unknown start")
    if n and not buf.config.random_initial and a["entry_graft"].any():
        raise fail("an entry holds a concatenation outside random-initial mode")
    if buf.config.random_initial and n:
        if not np.array_equal(a["entry_key"][:, :d], a["start_keys"][a["entry_start"]]):
            raise fail("entry keys disagree with their start cells")
    if n and len(np.unique(_exact_group_ids(a["entry_key"]))) != n:
        raise fail("two entries share a cell key")
    index = _KeyIndex.from_keys(a["entry_key"], index_capacity)
    starts = dict(zip(key_rows_to_bytes(a["start_keys"]), range(n_starts), strict=True))
    if len(starts) != n_starts:
        raise fail("two start cells share a key")
    # all checks passed: fill the buffer
    buf._index = index
    buf._starts = starts
    for t in tables:
        t.restore(a, has)
    if buf.config.random_initial:
        ends = key_rows_to_bytes(a["entry_key"][:, d:])
        for i, e in enumerate(ends):
            buf._by_end.setdefault(e, []).append(i)

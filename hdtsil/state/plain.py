"""Plain-data state: what checkpoints and agent files hold, and the only way they are read.

A state is a tree of ``dict`` (str or int keys), ``list``, ``tuple``, ``str``, ``bytes``,
``int``, ``float``, ``bool``, ``None``, numpy arrays and torch tensors; :func:`encode` names the
path of anything else (``state.collector.env: cannot store a Foo``). Files are read with
``torch.load(weights_only=True)``, so a crafted file cannot run code (docs/training.md, "What a
checkpoint holds"). The stamps and generator checks live in :mod:`hdtsil.state.check` (numpy
only, so ``tasks/`` uses them without torch) and are re-exported here.
"""

from __future__ import annotations

import io
import os
import pickle
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hdtsil.state.check import (
    StateError,
    check_stamp,
    new_generator,
    restore_generator,
    stamp,
)
from hdtsil.state.files import atomic_write_bytes

__all__ = [
    "StateError",
    "check_stamp",
    "decode",
    "encode",
    "from_bytes",
    "load_file",
    "new_generator",
    "restore_generator",
    "save_file",
    "stamp",
    "to_bytes",
]

_ARRAY = "__ndarray__"
_BYTES = "__bytes__"


def _check_dtype(dtype: np.dtype, where: str) -> None:
    if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None:
        raise StateError(f"{where}: arrays of dtype {dtype} cannot be stored")


def _raw(data: bytes | np.ndarray) -> torch.Tensor:
    """A uint8 tensor holding a copy of the raw bytes (stored as a tensor record of its own)."""
    flat = np.frombuffer(data, dtype=np.uint8) if isinstance(data, bytes) else data
    return torch.from_numpy(flat.copy())


def encode(obj: Any, where: str = "state") -> Any:
    """``obj`` with every numpy array and ``bytes`` replaced by a tagged record around a uint8
    tensor of its raw bytes (with dtype and shape; torch stores each tensor as a record of its
    own, fast to write and read); refuses every other kind of object, and arrays of object or
    structured dtype (as :func:`decode` does)."""
    if obj is None or isinstance(obj, bool | int | float | str | torch.Tensor):
        return obj
    if isinstance(obj, bytes):
        return {_BYTES: _raw(obj)}
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, where)
        return {
            _ARRAY: _raw(np.ascontiguousarray(obj).reshape(-1).view(np.uint8)),
            "dtype": obj.dtype.str,
            "shape": tuple(int(s) for s in obj.shape),
        }
    if isinstance(obj, np.generic):
        if isinstance(obj, np.void | np.object_):
            raise StateError(f"{where}: numpy scalars of dtype {obj.dtype} cannot be stored")
        return obj.item()
    if isinstance(obj, Mapping):
        out: dict[Any, Any] = {}
        for k, v in obj.items():
            if isinstance(k, bool) or not isinstance(k, str | int):
                raise StateError(f"{where}: key {k!r} is not a str or int")
            if k in (_ARRAY, _BYTES):
                raise StateError(f"{where}: key {k!r} is reserved")
            out[k] = encode(v, f"{where}.{k}")
        return out
    if isinstance(obj, list | tuple):
        items = [encode(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        return items if isinstance(obj, list) else tuple(items)
    raise StateError(
        f"{where}: cannot store a {type(obj).__module__}.{type(obj).__qualname__} (states hold "
        "plain values, arrays and tensors only; give the component a state_dict())"
    )


def _raw_bytes(t: Any, where: str) -> np.ndarray:
    if not isinstance(t, torch.Tensor) or t.dtype != torch.uint8 or t.dim() != 1:
        raise StateError(f"{where}: malformed record (raw bytes must be a 1-D uint8 tensor)")
    return t.numpy()


def decode(obj: Any, where: str = "state") -> Any:
    """Inverse of :func:`encode`: tagged records back to ``bytes`` and writable numpy arrays."""
    if isinstance(obj, dict):
        if _BYTES in obj:
            if set(obj) != {_BYTES}:
                raise StateError(f"{where}: malformed bytes record (keys {sorted(obj)})")
            return _raw_bytes(obj[_BYTES], where).tobytes()
        if _ARRAY in obj:
            if set(obj) != {_ARRAY, "dtype", "shape"}:
                raise StateError(f"{where}: malformed array record (keys {sorted(obj)})")
            raw, dtype, shape = _raw_bytes(obj[_ARRAY], where), obj["dtype"], obj["shape"]
            if not isinstance(dtype, str):
                raise StateError(f"{where}: malformed array record (dtype {dtype!r})")
            if not isinstance(shape, tuple | list) or not all(
                isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape
            ):
                raise StateError(f"{where}: malformed array shape {shape!r}")
            try:
                dt = np.dtype(dtype)
            except TypeError as exc:
                raise StateError(f"{where}: unknown dtype {dtype!r}") from exc
            _check_dtype(dt, where)
            count = int(np.prod(shape, dtype=np.int64))
            if count * dt.itemsize != raw.size:
                raise StateError(
                    f"{where}: {raw.size} bytes do not hold a {dt} array of shape {tuple(shape)}"
                )
            return np.frombuffer(raw.tobytes(), dtype=dt).reshape(shape).copy()
        return {k: decode(v, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, list):
        return [decode(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, tuple):
        return tuple(decode(v, f"{where}[{i}]") for i, v in enumerate(obj))
    return obj


def to_bytes(tree: Any, where: str = "state") -> bytes:
    """A plain-data tree serialised (torch's zip format, readable by :func:`from_bytes`)."""
    buf = io.BytesIO()
    torch.save(encode(tree, where), buf)
    return buf.getvalue()


def from_bytes(data: bytes, source: str) -> Any:
    """Read what :func:`to_bytes` wrote; anything but plain data is refused (``source`` names
    the file in the message). ``torch.load(weights_only=True)`` is PyTorch's restricted
    unpickler: it rebuilds only containers, primitive values and tensors and refuses every
    other global (tests/hdtsil/test_safestate.py: a payload that would create a directory on
    unpickling is refused and nothing appears)."""
    if not zipfile.is_zipfile(io.BytesIO(data)):
        raise StateError(f"{source}: not a readable state file (not a zip archive)")
    try:
        tree = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(
            r"(Unsupported (global|operand):( GLOBAL)?|unsupported GLOBAL) \S+", str(exc)
        )
        raise StateError(
            f"{source}: refused: it holds objects other than plain values, arrays and tensors"
            f" (nothing in it was run){': ' + found.group(0) if found else ''}"
        ) from exc
    except Exception as exc:  # a damaged zip or pickle stream raises many kinds
        raise StateError(
            f"{source}: not a readable state file ({type(exc).__name__}: {exc})"
        ) from exc
    return decode(tree, source)


def save_file(path: str | os.PathLike[str], tree: Any) -> None:
    """Write a plain-data tree to ``path`` atomically."""
    atomic_write_bytes(path, to_bytes(tree, str(path)))


def load_file(path: str | os.PathLike[str]) -> Any:
    """Read a file written by :func:`save_file` (refusing anything else, see :func:`from_bytes`)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise StateError(f"{p}: cannot read ({exc.strerror or exc})") from exc
    return from_bytes(data, str(p))

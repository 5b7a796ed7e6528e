"""Checks every component's state shares: the error, kind/version stamps, generator states.

Numpy only (no torch), so the environments of ``tasks/`` use the same checks as the agents
without importing torch; :mod:`hdtsil.state.plain` re-exports them beside the file format.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "StateError",
    "checked_arrays",
    "check_stamp",
    "new_generator",
    "restore_generator",
    "stamp",
]


class StateError(ValueError):
    """A state that cannot be stored or restored; the message names where and why."""


def stamp(kind: str, version: int, **fields: Any) -> dict[str, Any]:
    """A component's state: ``fields`` with its kind and layout version."""
    return {"kind": kind, "version": int(version), **fields}


def check_stamp(state: Any, kind: str, version: int, where: str = "state") -> dict[str, Any]:
    """``state`` if it is a :func:`stamp` of ``kind`` at ``version``, else a StateError."""
    if not isinstance(state, dict) or "kind" not in state:
        raise StateError(f"{where}: not a {kind} state")
    if state["kind"] != kind:
        raise StateError(f"{where}: a {state['kind']} state, expected {kind}")
    if state.get("version") != version:
        raise StateError(
            f"{where}: {kind} state version {state.get('version')}, this code reads {version}"
        )
    return state


def restore_generator(rng: np.random.Generator, state: Any, where: str = "rng") -> None:
    """Set a numpy Generator to ``state`` (``rng.bit_generator.state``), checked."""
    name = type(rng.bit_generator).__name__
    if not isinstance(state, dict) or state.get("bit_generator") != name:
        got = state.get("bit_generator") if isinstance(state, dict) else type(state).__name__
        raise StateError(f"{where}: a {got} generator state, expected {name}")
    try:
        rng.bit_generator.state = state
    except (TypeError, ValueError, KeyError) as exc:
        raise StateError(f"{where}: invalid generator state ({exc})") from exc


def new_generator(state: Any, where: str = "rng") -> np.random.Generator:
    """A fresh PCG64 Generator (numpy's default, gymnasium's too) set to ``state``."""
    rng = np.random.Generator(np.random.PCG64())
    restore_generator(rng, state, where)
    return rng


def checked_arrays(
    values: Any, expected: dict[str, tuple[tuple[int, ...], Any]], where: str = "state"
) -> dict[str, np.ndarray]:
    """Copies of ``values[name]`` for every ``name`` of ``expected``, each checked to have the
    expected ``(shape, dtype)``; a StateError names the first that does not (nothing is
    returned half-checked, so a caller can assign them all or none)."""
    if not isinstance(values, dict):
        raise StateError(f"{where}: not a dict of arrays")
    out: dict[str, np.ndarray] = {}
    for name, (shape, dtype) in expected.items():
        if name not in values:
            raise StateError(f"{where}.{name}: missing")
        a = np.asarray(values[name])
        if a.shape != tuple(shape) or a.dtype != np.dtype(dtype):
            raise StateError(
                f"{where}.{name}: {a.dtype} {a.shape} in the state, expected "
                f"{np.dtype(dtype)} {tuple(shape)}"
            )
        out[name] = a.copy()
    return out

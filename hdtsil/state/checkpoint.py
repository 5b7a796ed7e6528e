"""Training checkpoints: :class:`Checkpoint`, its atomic writer and checked reader, and the
random generators' states.

A checkpoint holds plain data only (:mod:`hdtsil.state.plain`): loading a checkpoint or a
shared agent file never runs code from it, and a file that is not a checkpoint, is truncated,
of another version or crafted is refused with a :class:`CheckpointError` naming it. What it
holds and guarantees: docs/training.md, "What a checkpoint holds".
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hdtsil.state.check import restore_generator
from hdtsil.state.files import atomic_write_bytes
from hdtsil.state.plain import StateError, from_bytes, to_bytes

CHECKPOINT_VERSION = 2
"""Bumped whenever the layout of :class:`Checkpoint` changes incompatibly (2: plain data, no
pickled objects)."""

CHECKPOINT_FORMAT = "hdtsil-checkpoint"
"""The ``format`` field every checkpoint file carries."""


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read: missing, truncated, or of another version."""


# ----------------------------------------------------------------------------- random states


def numpy_rng_state(rng: np.random.Generator) -> dict[str, Any]:
    """The complete state of a numpy Generator (a plain dict)."""
    return rng.bit_generator.state


def set_numpy_rng_state(rng: np.random.Generator, state: dict[str, Any]) -> None:
    """Restore a state from :func:`numpy_rng_state` in place (checked:
    :func:`hdtsil.state.check.restore_generator`)."""
    restore_generator(rng, state)


def torch_rng_state(gen: torch.Generator) -> torch.Tensor:
    """The complete state of a torch Generator."""
    return gen.get_state()


def set_torch_rng_state(gen: torch.Generator, state: torch.Tensor) -> None:
    """Restore a state from :func:`torch_rng_state` in place."""
    gen.set_state(state)


# ----------------------------------------------------------------------------- checkpoints


@dataclass
class Checkpoint:
    """What a training run saves: everything it needs to continue as if it had never stopped.

    The policy and optimiser state, the state of the collector (vector environment,
    demonstration follower, unfinished episodes, recurrent state), the trajectory buffer,
    every random generator and the counters. Same seed, same run: a run of N steps equals a
    run of N/2 steps, a resume, and N/2 more (tests/hdtsil/test_checkpoint.py and
    test_train.py).
    """

    config: dict[str, Any]
    """The run's configuration as JSON-ready data (``hdtsil.config.to_dict``)."""
    counters: dict[str, int]
    """Progress counters: environment steps, updates, episodes, ..."""
    policy: dict[str, Any]
    """``policy.state_dict()``."""
    optimizer: dict[str, Any]
    """``optimizer.state_dict()`` (empty for agents that do not learn)."""
    torch_rng: dict[str, torch.Tensor] = field(default_factory=dict)
    """Torch generator states by component name."""
    numpy_rng: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Numpy generator states by component name."""
    state: dict[str, Any] = field(default_factory=dict)
    """Collector, buffer and learner state (environment included), as plain data."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Anything else an agent wants back (e.g. adaptive SL accuracy, metric windows)."""
    version: int = CHECKPOINT_VERSION
    """Layout version of this record."""


def save_checkpoint(path: str | os.PathLike[str], ckpt: Checkpoint) -> None:
    """Write a checkpoint atomically (a crash leaves the old file or the new one, never half of
    one); a component state that is not plain data is refused
    (:class:`CheckpointError` naming where) before anything is written."""
    payload = {name: getattr(ckpt, name) for name in Checkpoint.__dataclass_fields__}
    payload["format"] = CHECKPOINT_FORMAT
    try:
        data = to_bytes(payload, "checkpoint")
    except StateError as exc:
        raise CheckpointError(f"{path}: {exc}") from exc
    atomic_write_bytes(path, data)


def load_checkpoint(path: str | os.PathLike[str]) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint` (plain data only,
    :func:`hdtsil.state.plain.from_bytes`); any other file is refused with a
    :class:`CheckpointError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint there")
    try:
        payload = from_bytes(path.read_bytes(), str(path))
    except StateError as exc:
        raise CheckpointError(str(exc)) from exc
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read checkpoint ({exc})") from exc
    if not isinstance(payload, dict) or payload.pop("format", None) != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not an hdtsil checkpoint")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {payload.get('version')}, this code reads "
            f"{CHECKPOINT_VERSION}"
        )
    unknown = set(payload) - set(Checkpoint.__dataclass_fields__)
    missing = {"config", "counters", "policy", "optimizer"} - set(payload)
    if unknown or missing:
        raise CheckpointError(
            f"{path}: not an hdtsil checkpoint (unknown fields {sorted(unknown)}, missing "
            f"{sorted(missing)})"
        )
    return Checkpoint(**payload)

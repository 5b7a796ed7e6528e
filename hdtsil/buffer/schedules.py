"""Schedules of the exploitation probability p used when sampling demonstrations (Alg. 2).

DTSIL picks, for every new episode, either an exploitation demonstration (one of the top-K
trajectories of the buffer) with probability p or an exploration demonstration otherwise. The
paper sets p = i / I at iteration i of I; the official Apple-Gold release reaches p = 1 already
at 87.5 % of training (``p = progress / 0.875``). Both are :class:`LinearSchedule`s; a
:class:`ConstantSchedule` fixes p (0 gives pure exploration, as the ablations use).

A schedule maps training progress in [0, 1] (fraction of the training budget spent) to p in
[0, 1]. Schedules are frozen dataclasses so they can sit in frozen configs, compare equal by
value and be written to a buffer file by :func:`schedule_to_dict`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Protocol, runtime_checkable


@runtime_checkable
class ExploitSchedule(Protocol):
    """Maps training progress in [0, 1] to the exploitation probability p in [0, 1]."""

    def __call__(self, progress: float) -> float: ...


def _check_progress(progress: float) -> float:
    progress = float(progress)
    if not math.isfinite(progress):
        raise ValueError(f"training progress must be finite, got {progress}")
    return min(max(progress, 0.0), 1.0)


@dataclass(frozen=True)
class LinearSchedule:
    """p rises linearly from 0 at progress 0 to 1 at progress ``end``, then stays at 1.

    ``end=1.0`` is the paper's p = i / I (Alg. 2); ``end=0.875`` is the official release's.
    Progress outside [0, 1] is clipped into it.
    """

    end: float = 1.0
    """Progress at which p reaches 1 (in (0, 1])."""

    def __post_init__(self) -> None:
        if not 0.0 < self.end <= 1.0:
            raise ValueError(f"LinearSchedule.end must be in (0, 1], got {self.end}")

    def __call__(self, progress: float) -> float:
        return min(_check_progress(progress) / self.end, 1.0)


@dataclass(frozen=True)
class ConstantSchedule:
    """p fixed at ``value`` whatever the progress."""

    value: float = 0.0
    """The exploitation probability (in [0, 1])."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.value <= 1.0:
            raise ValueError(f"ConstantSchedule.value must be in [0, 1], got {self.value}")

    def __call__(self, progress: float) -> float:
        _check_progress(progress)
        return float(self.value)


@dataclass(frozen=True)
class StepSchedule:
    """p = 0 (exploration only) before progress ``at``, then 1 (exploitation only): the
    paper's schedule with sticky actions (Appendix C.3: exploration for the first 7/8 of
    training)."""

    at: float = 0.875
    """Progress at which exploitation takes over (in [0, 1])."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.at <= 1.0:
            raise ValueError(f"StepSchedule.at must be in [0, 1], got {self.at}")

    def __call__(self, progress: float) -> float:
        return 1.0 if _check_progress(progress) >= self.at else 0.0


PAPER_SCHEDULE = LinearSchedule(end=1.0)
"""p = i / I, Alg. 2 of the paper."""
OFFICIAL_RELEASE_SCHEDULE = LinearSchedule(end=0.875)
"""p = i / (0.875 I), the official Apple-Gold release."""

_SCHEDULES: dict[str, type] = {
    "linear": LinearSchedule,
    "constant": ConstantSchedule,
    "step": StepSchedule,
}


def schedule_to_dict(schedule: ExploitSchedule) -> dict[str, object]:
    """A JSON-ready description ``{"type": name, **fields}`` of a built-in schedule."""
    for name, cls in _SCHEDULES.items():
        if type(schedule) is cls:
            return {"type": name, **{f.name: getattr(schedule, f.name) for f in fields(cls)}}
    raise TypeError(
        f"cannot serialise schedule {schedule!r}: only {sorted(_SCHEDULES)} schedules are "
        "written to files"
    )


def schedule_from_dict(data: dict[str, object]) -> ExploitSchedule:
    """Inverse of :func:`schedule_to_dict`; a clear ``ValueError`` on an unknown description."""
    if not isinstance(data, dict) or "type" not in data:
        raise ValueError(f"schedule description must be a dict with a 'type', got {data!r}")
    name = data["type"]
    cls = _SCHEDULES.get(name)  # type: ignore[arg-type]
    if cls is None:
        raise ValueError(f"unknown schedule type {name!r}; known: {sorted(_SCHEDULES)}")
    params = {k: v for k, v in data.items() if k != "type"}
    allowed = {f.name for f in fields(cls)}
    if set(params) - allowed:
        raise ValueError(f"schedule {name!r} has unknown fields {sorted(set(params) - allowed)}")
    return cls(**params)

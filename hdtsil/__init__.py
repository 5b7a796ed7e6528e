"""hdtsil: Diverse Trajectory-conditioned Self-Imitation Learning, flat and hierarchical.

Public surface: :class:`EmbeddingSpec`, :class:`TrajectoryBuffer`, :class:`FlatDTSIL` (DTSIL
and its baselines on one task) and :class:`HierarchicalDTSIL` (the two-level agent on suites of
mazes). The agents are imported on first use, so ``import hdtsil``
stays light and ``tasks`` can import ``hdtsil.embedding`` without a cycle.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from hdtsil.embedding import EmbeddingSpec

if TYPE_CHECKING:
    from hdtsil.agents.flat import FlatDTSIL
    from hdtsil.agents.hierarchical import HierarchicalDTSIL
    from hdtsil.buffer import TrajectoryBuffer

__all__ = ["EmbeddingSpec", "FlatDTSIL", "HierarchicalDTSIL", "TrajectoryBuffer"]
__version__ = "0.1.0"

_LAZY = {
    "FlatDTSIL": "hdtsil.agents.flat",
    "HierarchicalDTSIL": "hdtsil.agents.hierarchical",
    "TrajectoryBuffer": "hdtsil.buffer",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'hdtsil' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

"""TrajectoryBuffer: DTSIL's memory of diverse past trajectories, one per cell (Appendix A).

The package's public names, re-exported from its modules (one per job: types, table, index,
store, update, sampling, fileformat, core; the explore/exploit schedules in schedules). The
rules (Alg. 2-5, B.2, B.3), the layout and the file format are in docs/buffer.md.
"""

from __future__ import annotations

from hdtsil.buffer.core import TrajectoryBuffer
from hdtsil.buffer.fileformat import FORMAT_VERSION
from hdtsil.buffer.types import (
    BufferConfig,
    BufferEntry,
    BufferFormatError,
    BufferStats,
    Demo,
    Episode,
)

__all__ = [
    "FORMAT_VERSION",
    "BufferConfig",
    "BufferEntry",
    "BufferFormatError",
    "BufferStats",
    "Demo",
    "Episode",
    "TrajectoryBuffer",
]

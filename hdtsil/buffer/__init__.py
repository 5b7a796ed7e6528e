"""TrajectoryBuffer: DTSIL's memory of diverse past trajectories, one per cell (Appendix A).

What it stores
    One entry per *cell* (:meth:`EmbeddingSpec.cell_keys`, the project's one definition of
    "similar"): the best trajectory found so far that ends in the cell and the cell's visit
    count n. In random-initial mode (Alg. 4, 5) entries are keyed by the pair (start cell, end
    cell) instead. Trajectories are not copied per entry: finished episodes go into an
    append-only episode store (embeddings, actions, rewards, optional observations) and an
    entry points at (episode, step), so its trajectory is the prefix ``e_0 .. e_step`` of a
    stored episode. Only the part of an episode that some entry points into is kept, episodes
    no one points at any more are freed by an amortised compaction, and memory grows with the
    number of stored steps, never with their squares.

Update (Alg. 3), :meth:`TrajectoryBuffer.add_episodes`
    For every step t = 0 .. T of a finished episode (t = 0 included unless
    ``BufferConfig.include_start`` is off; the official release starts at t = 1) the prefix
    ``e_0 .. e_t`` is offered to the cell of ``e_t``. A new cell takes it with n = 1. An
    existing cell gets n += 1 and takes it when its total environment reward is higher than the
    stored one, or equal with fewer steps. Each visit counts: an episode that passes through a
    cell three times adds 3 to n, and of its visits the best prefix by the same rule is offered
    (for equal totals the earliest, shortest one). Totals are compared exactly, in integer units
    of ``reward_resolution``, so equal totals stay equal whatever the order of summation. The
    result is exactly that of offering the prefixes one at a time in stream order; a batch of
    episodes gives the same buffer as adding them one by one.

Sampling (Alg. 2), :meth:`TrajectoryBuffer.sample`
    With probability p = schedule(progress) exploitation: uniformly one of the top-K entries by
    (total reward descending, length ascending, age ascending). Otherwise exploration: an entry
    drawn with probability proportional to 1 / sqrt(n). Before anything is stored (or, in
    random-initial mode, when nothing is stored for the episode's start cell) the demonstration
    is the all-zero one of B.2 (L = 0, one zero state), flagged ``Demo.is_zero``.

Observations (B.3)
    With ``store_obs`` the observations of an entry's trajectory are kept only while the
    entry's visit count is below ``obs_max_visits``; frequently visited cells are rarely
    sampled for exploration and their observations are dropped.

Highly random initial states (Alg. 4, 5), ``BufferConfig.random_initial``
    Entries are keyed by (cell of e_0, cell of e_t); :meth:`sample` takes the current
    episodes' start embeddings and draws only among entries with the same start cell. After the
    ordinary update, an episode with positive total reward is also grafted onto trajectories
    stored from *other* starts: where a stored trajectory tau from start s' ends in the cell of
    the episode's state e_t, ``tau + e_{t+1} .. e_{t'}`` is a trajectory from s' to the cell of
    e_{t'} with total R(tau) + (rewards of the episode from t to t'), and it is offered to the
    entry (s', cell of e_{t'}) for every t' >= t: added when that entry is new (n = 1), and
    replacing the stored trajectory when better by the rule above (n unchanged: it is not a
    visit). Junctions are the entries as they were before this episode's grafts (each graft is
    one stored trajectory plus one contiguous piece of the episode); among equally good grafts
    to the same entry the one ending earliest in the episode, then joining earliest, wins.

Persistence
    :meth:`save` writes one file (magic, format version, JSON header, raw little-endian arrays,
    SHA-256 of everything before it) atomically; :meth:`load` refuses a truncated, corrupt or
    wrong-version file with :class:`BufferFormatError` and never returns a half-built buffer.
    :meth:`state_dict` / :meth:`load_state_dict` carry the same bytes, random generator
    included, for trainer checkpoints.

Package layout (one module per job)
    :mod:`~hdtsil.buffer.types` the public records (Episode, Demo, BufferEntry, BufferStats,
    BufferConfig, BufferFormatError); :mod:`~hdtsil.buffer.table` the tables of parallel
    arrays, the entry table's fields and every other layout written once;
    :mod:`~hdtsil.buffer.index` the hash index of cell keys; :mod:`~hdtsil.buffer.store` the
    episode store and its compaction; :mod:`~hdtsil.buffer.update` Alg. 3 and Alg. 5;
    :mod:`~hdtsil.buffer.sampling` Alg. 2 / 4 sampling; :mod:`~hdtsil.buffer.fileformat` the
    file format; :mod:`~hdtsil.buffer.core` the TrajectoryBuffer class that joins them.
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

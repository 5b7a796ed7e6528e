"""The append-only episode store and its compaction (methods of TrajectoryBuffer).

An entry points at (episode, step) of the store; only the prefixes some entry needs are
written, and dead rows and observations are compacted away, amortised O(1) per stored step
(the thresholds: docs/buffer.md, "What is stored" and "Observations").
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from hdtsil.buffer.table import _ranges

if TYPE_CHECKING:
    from hdtsil.buffer.table import Table

_MIN_CHECK = 1 << 15  # stored rows below which compaction is never considered
_OBS_SLACK = 1.25  # observations: compact once they exceed the live ones by a quarter
_MIN_OBS_CHECK_BYTES = 16 << 20


class _StoreMixin:
    """Appending to the episode store and compacting it."""

    _entries: Table
    _episodes: Table
    _rows: Table
    _obs: Table
    _check_rows: int

    def _reset_checks(self) -> None:
        """Stored states above which the next compaction check happens."""
        self._check_rows = _MIN_CHECK

    def _append_episodes(
        self,
        emb: np.ndarray,
        act: np.ndarray,
        rew: np.ndarray,
        lengths: np.ndarray,
        obs: np.ndarray | None,
        obs_lengths: np.ndarray,
    ) -> None:
        offs = len(self._rows) + np.cumsum(lengths) - lengths
        assert self._rows.has("act")
        self._rows.extend(emb=emb, act=act, rew=rew)
        if obs is not None and len(obs):
            assert self._obs.has("obs")
            obs_offs = len(self._obs) + np.cumsum(obs_lengths) - obs_lengths
            self._obs.extend(obs=obs)
        else:
            obs_offs = np.zeros(len(lengths), dtype=np.int64)
        self._episodes.extend(off=offs, len=lengths, obs_off=obs_offs, obs_len=obs_lengths)

    # -- compaction ----------------------------------------------------------------------------

    def _maybe_compact(self) -> None:
        obs_rows = len(self._obs)
        rows_due = len(self._rows) > self._check_rows
        # observations: checked after every update once they pass 16 MB, over the entries that
        # hold some only (few: the rarely visited), compacted once a fifth is dead
        if not (rows_due or obs_rows > self._min_obs_check()):
            return
        need_obs = self._needed_obs()
        obs_over = obs_rows > _OBS_SLACK * need_obs.sum()
        if not (rows_due or obs_over):
            return
        need = self._needed_rows()
        if len(self._rows) > 2 * need.sum() or obs_over:
            self._compact(need, need_obs)
        if rows_due:
            self._check_rows = max(2 * len(self._rows), _MIN_CHECK)

    def _min_obs_check(self) -> int:
        """Observation rows below which compaction is never considered: 16 MB of them."""
        g = self._obs.grow("obs")
        if g is None:
            return _MIN_CHECK
        row = int(np.prod(g.data.shape[1:], dtype=np.int64)) * g.data.itemsize
        return max(_MIN_OBS_CHECK_BYTES // max(row, 1), 1)

    def _needed_obs(self) -> np.ndarray:
        """Observations of each stored episode that some entry holding them points into."""
        e = self._entries
        need_obs = np.zeros(len(self._episodes), dtype=np.int64)
        held = e["obs"]
        np.maximum.at(need_obs, e["ep"][held], e["step"][held] + 1)
        return need_obs

    def _needed_rows(self) -> np.ndarray:
        """States of each stored episode that some entry points into."""
        e = self._entries
        need = np.zeros(len(self._episodes), dtype=np.int64)
        np.maximum.at(need, e["ep"], e["step"] + 1)
        return need

    def _needed(self) -> tuple[np.ndarray, np.ndarray]:
        """States and observations of each stored episode that some entry points into."""
        return self._needed_rows(), self._needed_obs()

    def drop_observations(self) -> None:
        """Release every entry's observations and free them (the entries, counts and
        trajectories stay): a replica that only samples demonstrations needs no frames."""
        self._entries["obs"][:] = False
        self.compact()

    def compact(self) -> None:
        """Free stored episodes (and their parts) no entry points into; renumbers episodes."""
        self._compact(*self._needed())

    def _compact(self, need: np.ndarray, need_obs: np.ndarray) -> None:
        if not self._rows.has("act"):  # nothing stored yet
            return
        live = np.flatnonzero(need)
        remap = np.full(len(need), -1, dtype=np.int64)
        remap[live] = np.arange(len(live))
        ep = self._episodes
        lens = need[live]
        olens = need_obs[live]
        self._rows.take(_ranges(ep["off"][live], lens))
        self._obs.take(_ranges(ep["obs_off"][live], olens))
        ep.assign(off=np.cumsum(lens) - lens, len=lens, obs_off=np.cumsum(olens) - olens,
                  obs_len=olens)  # fmt: skip
        self._entries["ep"][:] = remap[self._entries["ep"]]

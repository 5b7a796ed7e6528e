"""Alg. 3 (update) and Alg. 5 (grafts) of the trajectory buffer (methods of TrajectoryBuffer).

Update, :meth:`add_episodes`: cell keys for the whole batch, prefix totals by cumsum, one
stable sort groups the states by cell (best first), one hash-table pass, array updates; the
result equals offering the prefixes one at a time in stream order. Grafts, :meth:`_graft`:
junction ranks per other start; the best one per start gives the graft ending at e_T (Alg. 5;
with ``graft_ends="every"`` a running minimum along t gives the best junction for every t'),
one sort picks the best graft per target, and the grafted trajectories are assembled with
gathers into one store append.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from hdtsil.buffer.index import _group_sorted
from hdtsil.buffer.table import _INT_MIN, _ranges
from hdtsil.buffer.types import Episode
from hdtsil.embedding import key_rows_to_bytes

if TYPE_CHECKING:
    from hdtsil.buffer.index import _KeyIndex
    from hdtsil.buffer.sampling import _SamplingTables
    from hdtsil.buffer.table import Table
    from hdtsil.buffer.types import BufferConfig
    from hdtsil.embedding import EmbeddingSpec


# ----------------------------------------------------------------------------------------------
# Prepared batch of episodes
# ----------------------------------------------------------------------------------------------


class _Batch(NamedTuple):
    """Flat arrays of a batch of episodes, one row per state."""

    num: int  # episodes
    first: np.ndarray  # (n,) first state row of each episode
    ep_of: np.ndarray  # (S,) episode of each state
    step: np.ndarray  # (S,) t of each state
    emb: np.ndarray  # (S, D) float32
    keys: np.ndarray  # (S, D) int64 cell keys
    act: np.ndarray  # (S, ...) action taken from the state (pad after the last state)
    rew: np.ndarray  # (S,) float32 reward of that action (0 after the last state)
    ret: np.ndarray  # (S,) int64 prefix total in reward units, sum r_0 .. r_{t-1}
    obs: np.ndarray | None  # (S_obs, ...) observations of the episodes that carry them
    obs_row: np.ndarray | None  # (S,) row into obs, -1 where none


class _UpdateMixin:
    """Alg. 3 and Alg. 5: offering the prefixes of finished episodes (and grafts) to cells."""

    spec: EmbeddingSpec
    config: BufferConfig
    _index: _KeyIndex
    _entries: Table
    _starts: dict[bytes, int]
    _start_keys: Table
    _by_end: dict[bytes, list[int]]
    _episodes: Table
    _rows: Table
    _obs: Table
    _tables: _SamplingTables | None

    # -- update --------------------------------------------------------------------------------

    def add_episode(self, episode: Episode) -> None:
        """Offer every prefix of a finished episode to the buffer (Alg. 3; Alg. 5 if enabled)."""
        self.add_episodes((episode,))

    def add_episodes(self, episodes: Iterable[Episode], graft: bool = True) -> None:
        """Add finished episodes in order; same result as calling add_episode on each.

        Ordinary updates of consecutive episodes are done in one vectorised pass; in
        random-initial mode an episode with positive total reward is handled on its own
        (its grafts depend on the buffer as the episodes before it left it). ``graft=False``
        offers the prefixes only (Alg. 3, no Alg. 5): for trajectories that already include
        their grafts, such as a buffer's own stored trajectories offered again.
        """
        eps = list(episodes)
        for i, ep in enumerate(eps):
            if not isinstance(ep, Episode):
                raise TypeError(f"episode {i} is a {type(ep).__name__}, expected Episode")
            if ep.embeddings.shape[1] != self.spec.dim:
                raise ValueError(
                    f"episode {i}: embeddings have {ep.embeddings.shape[1]} dims, "
                    f"the spec has {self.spec.dim}"
                )
        if not eps:
            return
        self._tables = None
        if not (self.config.random_initial and graft):
            self._offer(self._prepare(eps))
        else:
            res = self.config.reward_resolution
            run: list[Episode] = []
            for ep in eps:
                total = int(np.rint(np.asarray(ep.rewards, dtype=np.float64) / res).sum())
                if total > 0:
                    if run:
                        self._offer(self._prepare(run))
                        run = []
                    batch = self._prepare([ep])
                    self._offer(batch)
                    self._graft(batch)
                else:
                    run.append(ep)
            if run:
                self._offer(self._prepare(run))
        self._maybe_compact()

    def _prepare(self, eps: Sequence[Episode]) -> _Batch:
        """Validate and flatten episodes; cell keys and prefix totals for every state."""
        n = len(eps)
        if n == 1:
            total = eps[0].embeddings.shape[0]
            first = np.zeros(1, dtype=np.int64)
        else:
            nstates = np.fromiter((e.embeddings.shape[0] for e in eps), np.int64, n)
            first = np.zeros(n, dtype=np.int64)
            np.cumsum(nstates[:-1], out=first[1:])
            total = int(nstates.sum())
        if n == 1:
            emb = eps[0].embeddings.astype(np.float32, copy=False)
            rew_in = eps[0].rewards.astype(np.float64, copy=False)
        else:
            emb = np.concatenate([e.embeddings for e in eps]).astype(np.float32, copy=False)
            rew_in = np.concatenate([e.rewards for e in eps]).astype(np.float64, copy=False)
        if not np.isfinite(emb).all():
            bad = int(np.flatnonzero(~np.isfinite(emb).all(axis=1))[0])
            raise ValueError(f"episode {self._episode_of(first, bad)}: non-finite embedding")
        scaled = rew_in / self.config.reward_resolution
        if not (np.isfinite(scaled).all() and (np.abs(scaled) < 2.0**52).all()):
            raise ValueError(
                "episode rewards must be finite and below 2**52 reward_resolution units"
            )
        if n == 1:  # fast path: one episode, slices instead of masks
            ep_of = np.zeros(total, dtype=np.int64)
            step = np.arange(total, dtype=np.int64)
            ret = np.zeros(total, dtype=np.int64)
            np.cumsum(np.rint(scaled).astype(np.int64), out=ret[1:])
            not_first = not_last = None
        else:
            is_first = np.zeros(total, dtype=bool)
            is_first[first] = True
            is_last = np.zeros(total, dtype=bool)
            is_last[first + nstates - 1] = True
            not_first, not_last = ~is_first, ~is_last
            ep_of = np.cumsum(is_first) - 1
            step = np.arange(total, dtype=np.int64) - first[ep_of]
            # prefix totals: state t carries sum of r_0 .. r_{t-1}
            q = np.zeros(total, dtype=np.int64)
            q[not_first] = np.rint(scaled).astype(np.int64)
            ret = np.cumsum(q)
            ret -= ret[first][ep_of]
        # actions and rewards aligned with the state they are taken from
        acts = [e.actions for e in eps]
        act_g = self._rows.grow("act")
        if act_g is None:
            a0 = np.asarray(acts[0])
            if a0.dtype.kind not in "iuf":
                raise ValueError(f"actions must be integers or floats, got dtype {a0.dtype}")
            act_dtype = np.dtype(np.int64 if a0.dtype.kind in "iu" else a0.dtype)
            tail = a0.shape[1:]
        else:
            act_dtype, tail = act_g.data.dtype, act_g.data.shape[1:]
        int_actions = act_dtype.kind in "iu"
        for i, a in enumerate(acts):
            if a.shape[1:] != tail:
                raise ValueError(
                    f"episode {i}: actions have shape {a.shape}, expected (T, *{tail})"
                )
            if a.size and (a.dtype.kind in "iu") != int_actions:
                raise ValueError(
                    f"episode {i}: actions of dtype {a.dtype}, the buffer stores "
                    f"{act_dtype} actions"
                )
        act = np.zeros((total, *tail), dtype=act_dtype)
        rew = np.zeros(total, dtype=np.float32)
        if not_last is None:
            act[:-1] = acts[0]
            rew[:-1] = rew_in
        else:
            act[not_last] = np.concatenate(acts)
            rew[not_last] = rew_in
        # observations (episodes without them are simply not given any)
        obs = obs_row = None
        if self.config.store_obs and any(e.obs is not None for e in eps):
            have = [e.obs for e in eps if e.obs is not None]
            obs_g = self._obs.grow("obs")
            if obs_g is None:
                obs_dtype, obs_tail = have[0].dtype, have[0].shape[1:]
            else:
                obs_dtype, obs_tail = obs_g.data.dtype, obs_g.data.shape[1:]
            for o in have:
                if o.shape[1:] != obs_tail:
                    raise ValueError(
                        f"episode observations have shape {o.shape}, expected (T+1, *{obs_tail})"
                    )
            obs = np.concatenate(have).astype(obs_dtype, copy=False)
            has = np.fromiter((e.obs is not None for e in eps), bool, n)
            has_state = has[ep_of]
            obs_row = np.full(total, -1, dtype=np.int64)
            obs_row[has_state] = np.arange(len(obs), dtype=np.int64)
            self._obs.fix("obs", obs_dtype, obs_tail)
        self._rows.fix("act", act_dtype, tail)
        keys = self.spec.cell_keys(emb)
        return _Batch(n, first, ep_of, step, emb, keys, act, rew, ret, obs, obs_row)

    @staticmethod
    def _episode_of(first: np.ndarray, row: int) -> int:
        return int(np.searchsorted(first, row, side="right") - 1)

    def _start_ids(self, start_keys: np.ndarray, insert: bool) -> np.ndarray:
        """Ids of start cells (rows of start_keys); unknown ones are added or get -1."""
        kb = key_rows_to_bytes(start_keys)
        ids = np.empty(len(kb), dtype=np.int64)
        for i, b in enumerate(kb):
            s = self._starts.get(b)
            if s is None:
                if not insert:
                    ids[i] = -1
                    continue
                s = len(self._starts)
                self._starts[b] = s
                self._start_keys.extend(key=start_keys[i : i + 1])
            ids[i] = s
        return ids

    def _group_keys(self, keys: np.ndarray) -> np.ndarray:
        """Cell keys with every dimension outside ``config.group_dims`` zeroed: the group."""
        out = np.zeros_like(keys)
        dims = list(self.config.group_dims)
        out[:, dims] = keys[:, dims]
        return out

    def _offer(self, b: _Batch) -> None:
        """Alg. 3 for a batch: every (chosen) state offers its prefix to its cell."""
        d = self.spec.dim
        if self.config.random_initial:
            start_of_ep = self._start_ids(b.keys[b.first], insert=True)
            start = start_of_ep[b.ep_of]
            keys = np.concatenate([b.keys[b.first][b.ep_of], b.keys], axis=1)
        elif self.config.group_dims:
            start = self._start_ids(self._group_keys(b.keys), insert=True)
            keys = b.keys
        else:
            if not self._starts:
                self._start_ids(np.zeros((1, d), dtype=np.int64), insert=True)
            start = None
            keys = b.keys
        cand = None if self.config.include_start else np.flatnonzero(b.step > 0)
        if cand is not None:
            keys = keys[cand]
        step = b.step if cand is None else b.step[cand]
        ret = b.ret if cand is None else b.ret[cand]
        if len(keys) == 0:
            return
        # group the states by cell, each group ordered best first (higher total, then shorter,
        # then earlier in the stream: the stable sort keeps input order)
        order, bounds, hashes = _group_sorted(keys, -ret, step)
        best = order[bounds]
        visits = np.diff(np.append(bounds, len(order)))
        best_rows = best if cand is None else cand[best]
        rep = keys[best]
        ids, h, taken = self._index.find(rep, self._entries["key"], hashes)
        new = np.flatnonzero(ids < 0)
        n_new = len(new)
        if n_new:
            # new cells get ids in the order the stream first reaches them
            first_visit = np.minimum.reduceat(order, bounds)[new]
            new = new[np.argsort(first_visit, kind="stable")]
            new_ids = np.arange(len(self), len(self) + n_new, dtype=np.int64)
            ids[new] = new_ids
            new_list = new_ids.tolist()
            self._index.insert(rep[new], h[new], new_ids, taken[new])
            self._entries.append(
                n_new, key=rep[new], start=None if start is None else start[best_rows[new]]
            )  # visit count 0 here, the visits are added below
            if self.config.random_initial:
                ends = key_rows_to_bytes(rep[new][:, d:])
                for e, i in zip(ends, new_list, strict=True):
                    self._by_end.setdefault(e, []).append(i)
        self._entries["count"][ids] += visits
        cand_ret = b.ret[best_rows]
        cand_len = b.step[best_rows]
        old_ret = self._entries["ret"][ids]
        better = (cand_ret > old_ret) | (
            (cand_ret == old_ret) & (cand_len < self._entries["step"][ids])
        )
        self._release_crossed(ids[~better])
        win = ids[better]
        win_rows = best_rows[better]
        self._point(win, b, win_rows, cand_len[better], cand_ret[better])

    def _release_crossed(self, ids: np.ndarray) -> None:
        """Entries that keep their trajectory stop holding obs once n reaches the threshold."""
        limit = self.config.obs_max_visits
        if limit is None or not len(ids):
            return
        held = self._entries["obs"][ids]
        crossed = ids[held & (self._entries["count"][ids] >= limit)]
        self._entries["obs"][crossed] = False

    def _point(
        self, ids: np.ndarray, b: _Batch, rows: np.ndarray, length: np.ndarray, ret: np.ndarray
    ) -> None:
        """Point entries at the prefixes ending at batch rows; store the episodes they need."""
        if not len(ids):
            return
        wants_obs = np.zeros(len(ids), dtype=bool)
        if b.obs_row is not None:
            wants_obs = b.obs_row[rows] >= 0
            limit = self.config.obs_max_visits
            if limit is not None:
                wants_obs &= self._entries["count"][ids] < limit
        if b.num == 1:  # fast path: keep the prefix up to the furthest winner
            k = int(length.max()) + 1
            k_obs = int(length[wants_obs].max()) + 1 if wants_obs.any() else 0
            self._append_episodes(
                b.emb[:k],
                b.act[:k],
                b.rew[:k],
                np.array([k], dtype=np.int64),
                None if b.obs is None or not k_obs else b.obs[:k_obs],
                np.array([k_obs], dtype=np.int64),
            )
            self._entries["ep"][ids] = len(self._episodes) - 1
            self._entries["step"][ids] = length
            self._entries["ret"][ids] = ret
            self._entries["obs"][ids] = wants_obs
            self._entries["graft"][ids] = False
            return
        ep_local = b.ep_of[rows]
        keep = np.zeros(b.num, dtype=np.int64)
        np.maximum.at(keep, ep_local, length + 1)
        keep_obs = np.zeros(b.num, dtype=np.int64)
        np.maximum.at(keep_obs, ep_local[wants_obs], length[wants_obs] + 1)
        kept = np.flatnonzero(keep)
        glob = np.full(b.num, -1, dtype=np.int64)
        glob[kept] = len(self._episodes) + np.arange(len(kept))
        rows_keep = _ranges(b.first[kept], keep[kept])
        self._append_episodes(
            b.emb[rows_keep],
            b.act[rows_keep],
            b.rew[rows_keep],
            keep[kept],
            None if b.obs is None else b.obs[b.obs_row[_ranges(b.first[kept], keep_obs[kept])]],
            keep_obs[kept],
        )
        self._entries["ep"][ids] = glob[ep_local]
        self._entries["step"][ids] = length
        self._entries["ret"][ids] = ret
        self._entries["obs"][ids] = wants_obs
        self._entries["graft"][ids] = False

    # -- Alg. 5: grafting a rewarding episode onto trajectories from other starts -------------

    def _graft(self, b: _Batch) -> None:
        """Offer stored-trajectory + episode-suffix concatenations to other starts' entries:
        per other start the best one ending at e_T (``graft_ends="final"``, Alg. 5), or the
        best one ending at each state from its junction on (``"every"``)."""
        keys, ret, t1 = b.keys, b.ret, len(b.keys)
        s = int(self._start_ids(keys[:1], insert=False)[0])
        order, bounds, _ = _group_sorted(keys)
        n_cells = len(bounds)
        cell_of = np.empty(t1, dtype=np.int64)
        cell_of[order] = np.repeat(np.arange(n_cells), np.diff(np.append(bounds, t1)))
        cell_bytes = key_rows_to_bytes(keys[order[bounds]])
        # junctions: entries of other starts ending in a cell the episode visits
        pg: list[int] = []
        pj: list[int] = []
        for g, cb in enumerate(cell_bytes):
            lst = self._by_end.get(cb)
            if lst:
                pg.extend([g] * len(lst))
                pj.extend(lst)
        if not pj:
            return
        pair_g = np.array(pg, dtype=np.int64)
        pair_e = np.array(pj, dtype=np.int64)
        other = self._entries["start"][pair_e] != s
        pair_g, pair_e = pair_g[other], pair_e[other]
        if not len(pair_e):
            return
        # every visit t of the junction cell in the episode is a junction (e, t)
        visits = np.diff(np.append(bounds, t1))
        jt = order[_ranges(bounds[pair_g], visits[pair_g])]
        je = np.repeat(pair_e, visits[pair_g])
        a = self._entries["ret"][je] - ret[jt]  # graft total at t' is a + ret[t']
        c = self._entries["step"][je] - jt  # graft length at t' is c + t'
        m = len(je)
        rank_order = np.lexsort((jt, c, -a))  # best junction first: a desc, c asc, t asc
        rank = np.empty(m, dtype=np.int64)
        rank[rank_order] = np.arange(m)
        starts, row = np.unique(self._entries["start"][je], return_inverse=True)
        if self.config.graft_ends == "final":  # Alg. 5: one graft per start, ending at e_T
            best = np.full(len(starts), m, dtype=np.int64)
            np.minimum.at(best, row, rank)  # every start has a junction
            rr = np.arange(len(starts))
            tt = np.full(len(starts), t1 - 1, dtype=np.int64)
            pick = rank_order[best]
        else:  # a graft ending at every t' from the junction on
            grid = np.full((len(starts), t1), m, dtype=np.int64)
            grid[row, jt] = rank
            np.minimum.accumulate(grid, axis=1, out=grid)  # best junction at or before t'
            rr, tt = np.nonzero(grid < m)
            pick = rank_order[grid[rr, tt]]
        g_ret = a[pick] + ret[tt]
        g_len = c[pick] + tt
        target = rr * n_cells + cell_of[tt]
        o = np.lexsort((tt, g_len, -g_ret, target))
        first_of = np.ones(len(o), dtype=bool)
        first_of[1:] = target[o][1:] != target[o][:-1]
        w = o[first_of]  # best graft per target entry
        w_row, w_t, w_pick = rr[w], tt[w], pick[w]
        w_ret, w_len = g_ret[w], g_len[w]
        w_start = starts[w_row]
        w_cell = cell_of[w_t]
        end_rows = keys[order[bounds]]
        target_rows = np.concatenate([self._start_keys["key"][w_start], end_rows[w_cell]], axis=1)
        ids, target_h, target_taken = self._index.find(target_rows, self._entries["key"])
        is_new = ids < 0
        old_ret = np.where(is_new, _INT_MIN, self._entries["ret"][np.maximum(ids, 0)])
        old_len = np.where(is_new, 0, self._entries["step"][np.maximum(ids, 0)])
        better = (w_ret > old_ret) | ((w_ret == old_ret) & (w_len < old_len))
        if not better.any():
            return
        # new entries (visit count 1: a graft is not a visit, but a new cell has been reached),
        # created in order of (start id, step t' of the episode where the graft ends)
        new_sel = np.flatnonzero(is_new & better)
        new_sel = new_sel[np.lexsort((w_t[new_sel], w_start[new_sel]))]
        if len(new_sel):
            new_ids = np.arange(len(self), len(self) + len(new_sel), dtype=np.int64)
            ids[new_sel] = new_ids
            self._index.insert(
                target_rows[new_sel], target_h[new_sel], new_ids, target_taken[new_sel]
            )
            for i, g in zip(new_ids.tolist(), w_cell[new_sel].tolist(), strict=True):
                self._by_end.setdefault(cell_bytes[g], []).append(i)
            self._entries.append(
                len(new_sel),
                key=target_rows[new_sel],
                start=w_start[new_sel],
                count=np.ones(len(new_sel), np.int64),
            )
        sel = np.flatnonzero(better)
        ids, w_pick, w_t = ids[sel], w_pick[sel], w_t[sel]
        w_ret, w_len = w_ret[sel], w_len[sel]
        # one stored episode per junction used: stored prefix + episode states t+1 .. max t',
        # assembled for all junctions at once (gathers into precomputed positions)
        junctions, jinv = np.unique(w_pick, return_inverse=True)
        end_t = np.zeros(len(junctions), dtype=np.int64)
        np.maximum.at(end_t, jinv, w_t)
        jj, j_t = je[junctions], jt[junctions]
        j_ep, j_len, j_obs = (
            self._entries["ep"][jj],
            self._entries["step"][jj],
            self._entries["obs"][jj],
        )
        head = j_len + 1  # states of the stored trajectory, junction state included
        tail = end_t - j_t  # episode states t+1 .. end_t
        lengths = head + tail
        out_off = np.cumsum(lengths) - lengths
        pos_head, pos_tail = _ranges(out_off, head), _ranges(out_off + head, tail)
        src_head, src_tail = _ranges(self._episodes["off"][j_ep], head), _ranges(j_t + 1, tail)
        assert self._rows.has("act")
        n_rows = int(lengths.sum())
        emb = np.empty((n_rows, *b.emb.shape[1:]), dtype=b.emb.dtype)
        act = np.empty((n_rows, *b.act.shape[1:]), dtype=b.act.dtype)
        rew = np.empty(n_rows, dtype=b.rew.dtype)
        junction_rows = out_off + j_len  # from here on the episode's actions and rewards
        for out, col, mine in ((emb, "emb", b.emb), (act, "act", b.act), (rew, "rew", b.rew)):
            out[pos_head] = self._rows[col][src_head]
            out[pos_tail] = mine[src_tail]
            if out is not emb:
                out[junction_rows] = mine[j_t]
        # observations: where the junction entry holds them and some grafted entry keeps them
        wants = np.zeros(len(ids), dtype=bool)
        if b.obs_row is not None and b.obs_row[0] >= 0:
            wants = j_obs[jinv].copy()
            limit = self.config.obs_max_visits
            if limit is not None:
                wants &= self._entries["count"][ids] < limit
        keep_obs = np.zeros(len(junctions), dtype=bool)
        keep_obs[jinv[wants]] = True
        obs_len = np.where(keep_obs, lengths, 0)
        obs = None
        if keep_obs.any():
            assert self._obs.has("obs") and b.obs is not None and b.obs_row is not None
            k = np.flatnonzero(keep_obs)
            oh, ot = head[k], tail[k]
            ooff = np.cumsum(oh + ot) - (oh + ot)
            obs = np.empty((int((oh + ot).sum()), *b.obs.shape[1:]), dtype=b.obs.dtype)
            stored = _ranges(self._episodes["obs_off"][j_ep[k]], oh)
            obs[_ranges(ooff, oh)] = self._obs["obs"][stored]
            obs[_ranges(ooff + oh, ot)] = b.obs[b.obs_row[_ranges(j_t[k] + 1, ot)]]
        first_new_ep = len(self._episodes)
        self._append_episodes(emb, act, rew, lengths, obs, obs_len)
        self._entries["ep"][ids] = first_new_ep + jinv
        self._entries["step"][ids] = w_len
        self._entries["ret"][ids] = w_ret
        self._entries["obs"][ids] = wants
        self._entries["graft"][ids] = True

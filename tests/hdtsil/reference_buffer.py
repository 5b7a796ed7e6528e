"""A slow, obvious TrajectoryBuffer update used as the oracle of the property tests.

A list of entries found by linear scan; every stored trajectory is a copied prefix; prefixes
are offered one at a time in stream order (Alg. 3), and grafts (Alg. 5) are found by trying
every (junction entry, junction step, end step) triple (the end step T alone with
``graft_ends="final"``, Alg. 5 as the paper states it). It implements the rules written in
docs/buffer.md and nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hdtsil.embedding import EmbeddingSpec


@dataclass
class RefEntry:
    start: tuple[int, ...] | None
    end: tuple[int, ...]
    embeddings: list[np.ndarray]
    actions: list[np.ndarray]
    rewards: list[float]
    obs: list[np.ndarray] | None
    total: int  # in reward_resolution units
    count: int
    holds_obs: bool = False
    concatenated: bool = False  # the trajectory came from a graft (Alg. 5)

    @property
    def length(self) -> int:
        return len(self.embeddings) - 1


class ReferenceBuffer:
    def __init__(
        self,
        spec: EmbeddingSpec,
        random_initial: bool = False,
        include_start: bool = True,
        store_obs: bool = True,
        obs_max_visits: int | None = None,
        resolution: float = 1e-6,
        graft_ends: str = "final",
    ) -> None:
        self.spec = spec
        self.graft_ends = graft_ends
        self.random_initial = random_initial
        self.include_start = include_start
        self.store_obs = store_obs
        self.obs_max_visits = obs_max_visits
        self.resolution = resolution
        self.entries: list[RefEntry] = []
        self.start_order: list[tuple[int, ...] | None] = []  # starts in order first seen

    # linear scan
    def find(self, start: tuple[int, ...] | None, end: tuple[int, ...]) -> RefEntry | None:
        for e in self.entries:
            if e.end == end and (not self.random_initial or e.start == start):
                return e
        return None

    def _below(self, count: int) -> bool:
        return self.obs_max_visits is None or count < self.obs_max_visits

    def _visit(self, start, end, emb, act, rew, obs, total) -> None:  # type: ignore[no-untyped-def]
        e = self.find(start, end)
        copy = [x.copy() for x in emb], [x.copy() for x in act], list(rew)
        obs_copy = None if obs is None else [x.copy() for x in obs]
        if e is None:
            e = RefEntry(start, end, *copy, obs_copy, total, 1, obs is not None)
            self.entries.append(e)
        else:
            e.count += 1
            if total > e.total or (total == e.total and len(emb) - 1 < e.length):
                e.embeddings, e.actions, e.rewards = copy
                e.obs, e.total, e.holds_obs = obs_copy, total, obs is not None
                e.concatenated = False
        if e.holds_obs and not self._below(e.count):
            e.holds_obs = False

    def add_episode(self, emb, act, rew, obs=None) -> None:  # type: ignore[no-untyped-def]
        emb = np.asarray(emb, dtype=np.float32)
        keys = [tuple(int(v) for v in self.spec.cell_keys(row)) for row in emb]
        q = [round(float(r) / self.resolution) for r in rew]
        if not self.store_obs:
            obs = None
        start = keys[0] if self.random_initial else None
        if start not in self.start_order:
            self.start_order.append(start)
        prefix = [0]
        for x in q:
            prefix.append(prefix[-1] + x)
        for t in range(len(emb)):
            if t == 0 and not self.include_start:
                continue
            self._visit(
                start,
                keys[t],
                list(emb[: t + 1]),
                list(np.asarray(act)[:t]),
                [float(np.float32(r)) for r in rew[:t]],
                None if obs is None else list(obs[: t + 1]),
                prefix[t],
            )
        if self.random_initial and prefix[-1] > 0:
            self._graft(emb, act, rew, obs, keys, prefix)

    def _graft(self, emb, act, rew, obs, keys, prefix) -> None:  # type: ignore[no-untyped-def]
        s = keys[0]
        snapshot = [
            (e.start, e.end, list(e.embeddings), list(e.actions), list(e.rewards),
             None if e.obs is None else list(e.obs), e.total, e.holds_obs)
            for e in self.entries if e.start != s
        ]  # fmt: skip
        best: dict[tuple, tuple] = {}
        n = len(emb)
        for j_start, j_end, j_emb, j_act, j_rew, j_obs, j_total, j_holds in snapshot:
            for t in range(n):
                if keys[t] != j_end:
                    continue
                # Alg. 5: the concatenation ends at e_T; "every": at each state from t on
                ends = range(n - 1, n) if self.graft_ends == "final" else range(t, n)
                for t2 in ends:
                    total = j_total + prefix[t2] - prefix[t]
                    length = len(j_emb) - 1 + t2 - t
                    target = (j_start, keys[t2])
                    rank = (-total, length, t2, t)
                    if target not in best or rank < best[target][0]:
                        traj_obs = None
                        if obs is not None and j_holds:
                            traj_obs = j_obs + list(obs[t + 1 : t2 + 1])
                        best[target] = (
                            rank,
                            j_emb + list(emb[t + 1 : t2 + 1]),
                            j_act + list(np.asarray(act)[t:t2]),
                            j_rew + [float(np.float32(r)) for r in rew[t:t2]],
                            traj_obs,
                            total,
                            t2,
                        )
        created = []
        for target, (_rank, g_emb, g_act, g_rew, g_obs, total, t2) in best.items():
            e = self.find(*target)
            length = len(g_emb) - 1
            if e is None:
                created.append((self.start_order.index(target[0]), t2, target, g_emb, g_act,
                                g_rew, g_obs, total))  # fmt: skip
            elif total > e.total or (total == e.total and length < e.length):
                e.embeddings, e.actions, e.rewards, e.obs, e.total = (
                    g_emb,
                    g_act,
                    g_rew,
                    g_obs,
                    total,
                )
                e.holds_obs = g_obs is not None and self._below(e.count)
                e.concatenated = True
        for _, _, target, g_emb, g_act, g_rew, g_obs, total in sorted(created, key=lambda c: c[:2]):
            e = RefEntry(target[0], target[1], g_emb, g_act, g_rew, g_obs, total, 1)
            e.concatenated = True
            e.holds_obs = g_obs is not None and self._below(1)
            self.entries.append(e)

    def top(self, k: int, start: tuple[int, ...] | None = None) -> list[RefEntry]:
        pool = [
            (i, e)
            for i, e in enumerate(self.entries)
            if not self.random_initial or e.start == start
        ]
        pool.sort(key=lambda ie: (-ie[1].total, ie[1].length, ie[0]))
        return [e for _, e in pool[:k]]

"""Following a demonstration: the imitation reward (Eq. 1) and demonstration parts (B.1, B.2).

:class:`DemoFollower` keeps, for N environments at once (arrays, no Python loop over the envs
in :meth:`~DemoFollower.step`), the index ``u`` of the last demo state visited (0: the start
state ``g[0]``) and the start ``p`` of the part ``g[p .. p+m]`` shown to the policy. A step
whose state has the cell of one of ``g[u+1 .. u+Δt]`` pays ``f(r_t) + r_im`` (Eq. 1) and may
switch the part (B.2); ``f`` is per task: :func:`identity`, or one the task offers
(``TaskSpec.imitation_rewards``: Atari's ``tasks.atari.atari_reward``).
The rules, the order of calls and where they depart from the official release:
docs/interfaces.md, "DemoFollower".
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from hdtsil.embedding import EmbeddingSpec
from hdtsil.state.check import StateError, check_stamp, checked_arrays, stamp

RewardFn = Callable[[np.ndarray], np.ndarray]
"""Maps environment rewards (N,) to the f(r) of Eq. 1, elementwise."""


def identity(rewards: np.ndarray) -> np.ndarray:
    """f(r) = r: the environment reward as it is (Apple-Gold)."""
    return np.asarray(rewards, dtype=np.float64)


@runtime_checkable
class HasEmbeddings(Protocol):
    """Anything carrying a demonstration's embeddings (L+1, D), such as ``buffer.Demo``."""

    embeddings: np.ndarray


DemoLike = np.ndarray | HasEmbeddings


class StepResult(NamedTuple):
    """What one :meth:`DemoFollower.step` returns, one entry per environment."""

    reward: np.ndarray
    """(N,) float32 imitation reward of Eq. 1: f(r_t) + r_im on a match, else 0."""
    reset_hidden: np.ndarray
    """(N,) bool: the part shown to the policy changed (switch or completion)."""
    matched: np.ndarray
    """(N,) bool: e_{t+1} matched a demo state in the look-ahead window (u moved)."""
    after_demo: np.ndarray
    """(N,) bool: nothing was left to follow before this step (u == L: the demo completed on
    an earlier step, or empty); the step that completes it is not one of them."""
    exploit: np.ndarray | None = None
    """(N,) bool: the demonstration is an exploitation draw (a demo source's account of the
    step, :class:`hdtsil.collect.control.DemoSource`); None from the follower alone."""


class DemoFollower:
    """Imitation reward and demonstration parts for N environments (Eq. 1, B.1, B.2).

    All demonstrations live in one padded array of cell keys, stored dimension-major as
    ``(D, N, capacity)`` so that the per-step window gather and compare run on contiguous
    ``(N, Δt)`` arrays, one per dimension; and one ``(N, capacity, D)`` array of the raw
    float32 embeddings, for the parts; with per-env lengths. Capacity grows when a longer
    demo arrives. Every environment starts with the empty demonstration (``L = 0``).
    """

    def __init__(
        self,
        spec: EmbeddingSpec,
        num_envs: int,
        part_len: int = 10,
        lookahead: int = 10,
        r_im: float = 0.1,
        reward_fn: RewardFn = identity,
        switch_margin: int = 0,
        capacity: int = 64,
    ) -> None:
        """Args:
        spec: the embedding spec whose cells define "same state".
        num_envs: N.
        part_len: m; the policy sees m + 1 demo states (Apple-Gold release: 10).
        lookahead: Δt; how many demo states past u are compared (Apple-Gold release: 10).
        r_im: imitation bonus added on a match (0.1 in the paper).
        reward_fn: f of Eq. 1, applied elementwise to the (N,) environment rewards.
        switch_margin: the part switches once u >= p + m - switch_margin (0 <= it < m).
        capacity: initial number of demo states stored per env (grows as needed).
        """
        if num_envs <= 0:
            raise ValueError(f"DemoFollower.num_envs must be positive, got {num_envs}")
        if part_len < 1:
            raise ValueError(f"DemoFollower.part_len must be >= 1, got {part_len}")
        if lookahead < 1:
            raise ValueError(f"DemoFollower.lookahead must be >= 1, got {lookahead}")
        if not 0 <= switch_margin < part_len:
            raise ValueError(
                f"DemoFollower.switch_margin must be in [0, part_len={part_len}), "
                f"got {switch_margin}"
            )
        if capacity < 1:
            raise ValueError(f"DemoFollower.capacity must be >= 1, got {capacity}")
        self.spec = spec
        self.num_envs = int(num_envs)
        self.part_len = int(part_len)
        self.lookahead = int(lookahead)
        self.r_im = float(r_im)
        self.reward_fn = reward_fn
        self.switch_margin = int(switch_margin)

        n, d = self.num_envs, spec.dim
        self._cap = int(capacity)
        self._keys = np.zeros((d, n, self._cap), dtype=np.int64)
        self._row_base = np.arange(n, dtype=np.int64)[:, None] * self._cap
        self._emb = np.zeros((n, self._cap, d), dtype=np.float32)
        self._length = np.zeros(n, dtype=np.int64)
        self._u = np.zeros(n, dtype=np.int64)
        self._p = np.zeros(n, dtype=np.int64)
        self._part = np.zeros((n, self.part_len + 1, d), dtype=np.float32)
        self._mask = np.zeros((n, self.part_len + 1), dtype=bool)
        self._window = np.arange(1, self.lookahead + 1, dtype=np.int64)
        self._part_offsets = np.arange(self.part_len + 1, dtype=np.int64)

    # ----------------------------------------------------------------- state, read-only

    @property
    def u(self) -> np.ndarray:
        """(N,) int64 index of the last visited demo state (0 = the start state)."""
        return self._u.copy()

    @property
    def length(self) -> np.ndarray:
        """(N,) int64 L, the number of steps of each env's demo (demo states 0 .. L)."""
        return self._length.copy()

    @property
    def part_start(self) -> np.ndarray:
        """(N,) int64 p, the demo index of the first state of the part shown."""
        return self._p.copy()

    @property
    def completed(self) -> np.ndarray:
        """(N,) bool: u == L, nothing left to follow (always True for the empty demo)."""
        return self._u == self._length

    @property
    def success_ratio(self) -> np.ndarray:
        """(N,) float64 u / L; 1.0 for the empty demo (L = 0), so it is 1 iff completed."""
        length = self._length
        return np.where(length > 0, self._u / np.maximum(length, 1), 1.0)

    def part(self) -> np.ndarray:
        """(N, m+1, D) float32 demo states g[p .. p+m], zeros past g[L] and once completed."""
        return self._part.copy()

    @property
    def part_mask(self) -> np.ndarray:
        """(N, m+1) bool: True where :meth:`part` holds a real demo state."""
        return self._mask.copy()

    # ----------------------------------------------------------------- demos

    def _embeddings_of(self, demo: DemoLike, k: int) -> np.ndarray:
        raw = demo.embeddings if isinstance(demo, HasEmbeddings) else demo
        emb = np.asarray(raw, dtype=np.float64)
        if emb.ndim != 2 or emb.shape[1] != self.spec.dim or emb.shape[0] < 1:
            raise ValueError(
                f"DemoFollower.set_demo: demos[{k}] embeddings have shape {emb.shape}, "
                f"expected (L+1, {self.spec.dim}) with L >= 0"
            )
        if not np.all(np.isfinite(emb)):
            raise ValueError(f"DemoFollower.set_demo: demos[{k}] embeddings are not all finite")
        return emb

    def _grow(self, states: int) -> None:
        cap = max(states, 2 * self._cap)
        n, d = self.num_envs, self.spec.dim
        keys = np.zeros((d, n, cap), dtype=np.int64)
        emb = np.zeros((n, cap, d), dtype=np.float32)
        keys[:, :, : self._cap] = self._keys
        emb[:, : self._cap] = self._emb
        self._keys, self._emb, self._cap = keys, emb, cap
        self._row_base = np.arange(n, dtype=np.int64)[:, None] * cap

    def set_demo(self, env_ids: Sequence[int] | np.ndarray, demos: Sequence[DemoLike]) -> None:
        """Give the listed envs new demonstrations (at episode start): u = 0, p = 0.

        ``demos[k]`` is an (L+1, D) embedding array or an object with ``.embeddings``; the
        all-zero (1, D) array is the empty demo. Loops over the envs being reset only.
        """
        ids = np.asarray(env_ids, dtype=np.int64)
        if ids.ndim != 1:
            raise ValueError(f"DemoFollower.set_demo: env_ids must be 1-D, got shape {ids.shape}")
        if len(demos) != ids.size:
            raise ValueError(f"DemoFollower.set_demo: {ids.size} env_ids but {len(demos)} demos")
        if ids.size == 0:
            return
        if ids.min() < 0 or ids.max() >= self.num_envs:
            raise ValueError(
                f"DemoFollower.set_demo: env_ids {ids.tolist()} outside [0, {self.num_envs})"
            )
        if np.unique(ids).size != ids.size:
            raise ValueError(f"DemoFollower.set_demo: env_ids {ids.tolist()} repeat an env")
        embs = [self._embeddings_of(demo, k) for k, demo in enumerate(demos)]
        longest = max(e.shape[0] for e in embs)
        if longest > self._cap:
            self._grow(longest)
        for i, emb in zip(ids.tolist(), embs, strict=True):
            n = emb.shape[0]
            self._keys[:, i, :n] = self.spec.cell_keys(emb).T
            self._emb[i, :n] = emb
            self._length[i] = n - 1
        self._u[ids] = 0
        self._p[ids] = 0
        self._refresh_parts(ids)

    def _refresh_parts(self, ids: np.ndarray) -> None:
        """Recompute the shown part and mask of envs ``ids`` from p, L and completion."""
        idx = self._p[ids, None] + self._part_offsets  # (k, m+1)
        length = self._length[ids, None]
        mask = (idx <= length) & (self._u[ids, None] < length)
        part = self._emb[ids[:, None], np.minimum(idx, self._cap - 1)]  # (k, m+1, D)
        part[~mask] = 0.0
        self._part[ids] = part
        self._mask[ids] = mask

    # ----------------------------------------------------------------- checkpoints

    _ARRAYS = ("_keys", "_emb", "_length", "_u", "_p", "_part", "_mask")

    def state_dict(self) -> dict[str, Any]:
        """Every env's demo, position and shown part (copies), as plain data."""
        return stamp(
            "DemoFollower", 1, capacity=self._cap,
            **{k.lstrip("_"): getattr(self, k).copy() for k in self._ARRAYS},
        )  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` of a follower built with the same arguments."""
        state = check_stamp(state, "DemoFollower", 1, "follower")
        cap, n, d = int(state["capacity"]), self.num_envs, self.spec.dim
        shapes = {
            "_keys": (d, n, cap), "_emb": (n, cap, d), "_length": (n,), "_u": (n,), "_p": (n,),
            "_part": (n, self.part_len + 1, d), "_mask": (n, self.part_len + 1),
        }  # fmt: skip
        expected = {k.lstrip("_"): (shapes[k], getattr(self, k).dtype) for k in self._ARRAYS}
        new = {f"_{k}": v for k, v in checked_arrays(state, expected, "follower").items()}
        if (new["_length"] >= cap).any() or (new["_u"] > new["_length"]).any():
            raise StateError("follower: demo lengths or positions outside the stored demos")
        for k, v in new.items():
            setattr(self, k, v)
        self._cap = cap
        self._row_base = np.arange(n, dtype=np.int64)[:, None] * cap

    # ----------------------------------------------------------------- the hot path

    def step(self, next_embeddings: np.ndarray, env_rewards: np.ndarray) -> StepResult:
        """Eq. 1 reward and part switching for one vector-env step, all envs at once.

        ``next_embeddings`` (N, D) are the states the step arrived at (``final_embedding``),
        ``env_rewards`` (N,) the environment rewards r_t of that step.
        """
        n, d = self.num_envs, self.spec.dim
        e = np.asarray(next_embeddings)
        if e.shape != (n, d):
            raise ValueError(
                f"DemoFollower.step: next_embeddings has shape {e.shape}, expected ({n}, {d})"
            )
        r = np.asarray(env_rewards, dtype=np.float64)
        if r.shape != (n,):
            raise ValueError(f"DemoFollower.step: env_rewards has shape {r.shape}, expected ({n},)")
        if not np.all(np.isfinite(e)):
            raise ValueError("DemoFollower.step: next_embeddings are not all finite")
        query = self.spec.cell_keys(e)  # (N, D)

        u, length = self._u, self._length
        after_demo = u == length
        idx = u[:, None] + self._window  # (N, Δt): demo states u+1 .. u+Δt
        hit = idx <= length[:, None]
        flat = self._row_base + np.minimum(idx, self._cap - 1)  # into each (N * capacity,)
        keys = self._keys.reshape(d, -1)
        for k in range(d):  # dims, not envs: D contiguous (N, Δt) gathers and compares
            hit &= keys[k].take(flat) == query[:, k, None]
        matched = hit.any(axis=1)
        furthest = self.lookahead - 1 - np.argmax(hit[:, ::-1], axis=1)
        new_u = np.where(matched, u + 1 + furthest, u)

        f = np.asarray(self.reward_fn(r), dtype=np.float64)
        if f.shape != (n,):
            raise ValueError(
                f"DemoFollower.step: reward_fn returned shape {f.shape}, expected ({n},)"
            )
        reward = np.where(matched, f + self.r_im, 0.0).astype(np.float32)

        now_completed = matched & (new_u == length)
        switch = matched & ~now_completed & (new_u >= self._p + self.part_len - self.switch_margin)
        self._u = new_u
        self._p = np.where(switch, new_u, self._p)
        reset_hidden = switch | now_completed
        changed = np.flatnonzero(reset_hidden)
        if changed.size:
            self._refresh_parts(changed)
        return StepResult(
            reward=reward, reset_hidden=reset_hidden, matched=matched, after_demo=after_demo
        )

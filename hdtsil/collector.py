"""Collection: stepping the vector environment with the agent, separate from learning.

:class:`Collector` runs Alg. 1's inner loop for a fixed number of steps on a vector env and
returns a :class:`CollectResult`: the time-major :class:`Rollout` PPO learns from, the episodes
that finished during it (already added to the trajectory buffer), and their statistics. It holds
the state that lives across rollouts (current observations, recurrent state, demonstrations,
unfinished episodes), so a rollout boundary changes nothing about what the agent does.

One step, for all N environments at once (no loop over environments except over those whose
episode just ended):

1. the policy acts on (obs_t, e_t, demo part, reset_t, h) -> a_t, log pi, V (or DTRA's
   replay-then-random rule picks a_t);
2. the env steps; the DemoFollower scores the state reached, ``final_embedding``, giving the
   imitation reward of Eq. 1 and whether the demo part switched;
3. the learning reward is picked by the algorithm (imitation, env, env + count bonus);
4. the step is appended to each env's running episode arrays;
5. envs whose episode ended: the episode goes to the buffer, a new demonstration is sampled
   for the new episode (explore or exploit, the buffer decides) and handed to the follower;
6. ``reset_{t+1} = done_t | part_switched_t``: the recurrent state is zeroed before the next
   step of those envs (episode end, demo-part switch; B.2).

Truncated episodes are treated as terminal by GAE (as the official release does: Apple-Gold's
observation holds no clock, so bootstrapping from a time-limited state would be ill-defined).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
from gymnasium import spaces

from hdtsil.agents.baselines import AlgoSpec
from hdtsil.buffer import Episode, TrajectoryBuffer
from hdtsil.embedding import EmbeddingSpec
from hdtsil.imitation import DemoFollower
from hdtsil.nets import TrajectoryPolicy


class Rollout(NamedTuple):
    """One rollout of T steps of N envs, time-major numpy arrays (``h0`` a tensor)."""

    obs: np.ndarray | None
    """(T, N, ...) observations o_t, or None when the policy has no observation encoder."""
    emb: np.ndarray
    """(T, N, D) float32 own embeddings e_t."""
    demo: np.ndarray | None
    """(T, N, m+1, D) float32 demo part shown at step t (None when not demo-conditioned)."""
    demo_mask: np.ndarray | None
    """(T, N, m+1) bool mask of ``demo``."""
    reset: np.ndarray
    """(T, N) bool: hidden state zeroed before step t."""
    h0: torch.Tensor
    """(N, H) recurrent state carried into step 0 (before its reset)."""
    actions: np.ndarray
    """(T, N) int64 or (T, N, A) float32 actions a_t."""
    log_probs: np.ndarray
    """(T, N) float32 log pi(a_t) under the rollout policy."""
    values: np.ndarray
    """(T, N) float32 V(s_t)."""
    rewards: np.ndarray
    """(T, N) float32 learning reward (imitation, env, or env + bonus)."""
    env_rewards: np.ndarray
    """(T, N) float32 environment rewards r_t."""
    terminated: np.ndarray
    """(T, N) bool."""
    truncated: np.ndarray
    """(T, N) bool."""
    last_values: np.ndarray
    """(N,) float32 V of the state after the rollout (for GAE)."""


class FinishedEpisode(NamedTuple):
    """An episode that ended during a rollout, with what the learners and metrics need."""

    episode: Episode
    """Embeddings (T+1, D), actions (T,), env rewards (T,), obs or None."""
    hidden: np.ndarray | None
    """(T, H) GRU state fed into each step (after resets), for the SIL replay; else None."""
    env_return: float
    """Sum of environment rewards."""
    exploit: bool
    """The episode followed an exploitation demonstration."""
    demo_len: int
    """L of the demonstration it followed (0: none / empty)."""
    success_ratio: float
    """Fraction u / L of the demonstration followed (NaN when L = 0)."""


@dataclass
class CollectResult:
    """What :meth:`Collector.collect` returns."""

    rollout: Rollout | None
    """The PPO batch (None for an agent that does not learn)."""
    episodes: list[FinishedEpisode]
    """Episodes that finished in this rollout, in order of finishing (env id within a step)."""
    steps: int
    """Environment steps taken (T * N)."""


class CellCounter:
    """Exact visit counts N(cell) of cell-key rows, vectorised (the PPO+EXP bonus).

    Keys are (..., D) int64 rows; each row is viewed as one fixed-size byte string, kept in a
    sorted array next to its count. :meth:`visit` adds a batch of visits and returns every
    row's count *after* the batch (two envs in one cell in one step both see both visits).
    """

    def __init__(self, dim: int) -> None:
        self.dim = int(dim)
        self._dtype = np.dtype((np.void, 8 * self.dim))
        self._keys = np.empty(0, dtype=self._dtype)
        self._counts = np.empty(0, dtype=np.int64)

    def _rows(self, keys: np.ndarray) -> np.ndarray:
        keys = np.ascontiguousarray(keys, dtype=np.int64)
        if keys.shape[-1:] != (self.dim,):
            raise ValueError(
                f"CellCounter: keys have shape {keys.shape}, expected (..., {self.dim})"
            )
        return keys.reshape(-1, self.dim).view(self._dtype).ravel()

    def __len__(self) -> int:
        return int(self._keys.size)

    def visit(self, keys: np.ndarray) -> np.ndarray:
        """Count one visit per row of ``keys`` (N, D); returns (N,) counts after the visits."""
        rows = self._rows(keys)
        uniq, inverse, counts = np.unique(rows, return_inverse=True, return_counts=True)
        pos = np.searchsorted(self._keys, uniq)
        known = pos < self._keys.size
        known[known] = self._keys[pos[known]] == uniq[known]
        if not known.all():
            self._keys = np.insert(self._keys, pos[~known], uniq[~known])
            self._counts = np.insert(self._counts, pos[~known], 0)
            pos = np.searchsorted(self._keys, uniq)
        self._counts[pos] += counts
        return self._counts[pos][inverse]

    def count(self, keys: np.ndarray) -> np.ndarray:
        """Current counts of the rows of ``keys`` (0 for unseen), without visiting."""
        rows = self._rows(keys)
        pos = np.minimum(np.searchsorted(self._keys, rows), max(self._keys.size - 1, 0))
        if self._keys.size == 0:
            return np.zeros(rows.size, dtype=np.int64)
        return np.where(self._keys[pos] == rows, self._counts[pos], 0)


class EpisodeRecorder:
    """Per-env running episodes as padded arrays, appended to once per step for all envs.

    Env i's running episode is ``emb[i, :t[i]+1]``, ``actions[i, :t[i]]``,
    ``rewards[i, :t[i]]`` (and ``obs``/``hidden`` when recorded). Capacity doubles when an
    episode outgrows it.
    """

    def __init__(
        self,
        num_envs: int,
        emb_dim: int,
        action_shape: tuple[int, ...],
        action_dtype: np.dtype,
        obs_shape: tuple[int, ...] | None = None,
        obs_dtype: np.dtype | None = None,
        hidden_size: int = 0,
        capacity: int = 64,
    ) -> None:
        self.num_envs = n = int(num_envs)
        self.capacity = c = int(capacity)
        self.t = np.zeros(n, dtype=np.int64)
        self.emb = np.zeros((n, c + 1, emb_dim), dtype=np.float32)
        self.actions = np.zeros((n, c, *action_shape), dtype=action_dtype)
        self.rewards = np.zeros((n, c), dtype=np.float32)
        self.returns = np.zeros(n, dtype=np.float64)
        self.obs = (
            np.zeros((n, c + 1, *obs_shape), dtype=obs_dtype) if obs_shape is not None else None
        )
        self.hidden = np.zeros((n, c, hidden_size), dtype=np.float32) if hidden_size else None
        self._rows = np.arange(n)

    def _grow(self) -> None:
        c = self.capacity

        def bigger(a: np.ndarray | None, extra: int) -> np.ndarray | None:
            if a is None:
                return None
            out = np.zeros((a.shape[0], 2 * c + extra, *a.shape[2:]), dtype=a.dtype)
            out[:, : a.shape[1]] = a
            return out

        self.emb = bigger(self.emb, 1)
        self.actions = bigger(self.actions, 0)
        self.rewards = bigger(self.rewards, 0)
        self.obs = bigger(self.obs, 1)
        self.hidden = bigger(self.hidden, 0)
        self.capacity = 2 * c

    def start(self, ids: np.ndarray, emb: np.ndarray, obs: np.ndarray | None = None) -> None:
        """Begin new episodes in envs ``ids`` at embeddings ``emb`` (k, D) (and ``obs``)."""
        self.t[ids] = 0
        self.returns[ids] = 0.0
        self.emb[ids, 0] = emb
        if self.obs is not None and obs is not None:
            self.obs[ids, 0] = obs

    def append(
        self,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_emb: np.ndarray,
        next_obs: np.ndarray | None = None,
        hidden: np.ndarray | None = None,
    ) -> None:
        """Record one step of every env: a_t, r_t, e_{t+1} (and o_{t+1}, h fed into step t)."""
        if int(self.t.max()) >= self.capacity:
            self._grow()
        rows, t = self._rows, self.t
        self.actions[rows, t] = actions
        self.rewards[rows, t] = rewards
        self.emb[rows, t + 1] = next_emb
        if self.obs is not None and next_obs is not None:
            self.obs[rows, t + 1] = next_obs
        if self.hidden is not None and hidden is not None:
            self.hidden[rows, t] = hidden
        self.returns += rewards
        self.t += 1

    def episode(self, i: int) -> tuple[Episode, np.ndarray | None]:
        """Copy out env i's running episode (and its hidden states)."""
        t = int(self.t[i])
        obs = self.obs[i, : t + 1].copy() if self.obs is not None else None
        ep = Episode(
            embeddings=self.emb[i, : t + 1].copy(),
            actions=self.actions[i, :t].copy(),
            rewards=self.rewards[i, :t].copy(),
            obs=obs,
        )
        hidden = self.hidden[i, :t].copy() if self.hidden is not None else None
        return ep, hidden


def _action_layout(space: spaces.Space) -> tuple[tuple[int, ...], np.dtype]:
    if isinstance(space, spaces.Discrete):
        return (), np.dtype(np.int64)
    if isinstance(space, spaces.Box) and len(space.shape) == 1:
        return tuple(space.shape), np.dtype(np.float32)
    raise ValueError(f"unsupported action space {space}; need Discrete or a 1-D Box")


class Collector:
    """Steps a vector env with the agent and records rollouts and finished episodes.

    Args:
        env: a vector env keeping docs/interfaces.md (same-step autoreset, info keys).
        spec: the task's embedding spec.
        algo: the method (:mod:`hdtsil.agents.baselines`).
        buffer: the trajectory buffer: demonstrations are sampled from it, finished episodes
            added to it as they end.
        policy: the network (None for DTRA, which does not use one).
        follower: the DemoFollower (required when ``algo.uses_demo``).
        num_steps: T, steps per env per rollout.
        count_coef: λ of the PPO+EXP bonus.
        record_obs: keep observations in the episodes (for an observation encoder).
        env_seed: env i is reset with seed ``env_seed + i``.
        action_seed: seed of the torch generator that samples actions.
        random_seed: seed of the numpy generator of DTRA's random actions.
    """

    def __init__(
        self,
        env: Any,
        spec: EmbeddingSpec,
        algo: AlgoSpec,
        buffer: TrajectoryBuffer,
        policy: TrajectoryPolicy | None,
        follower: DemoFollower | None,
        num_steps: int,
        count_coef: float = 0.0,
        record_obs: bool = False,
        env_seed: int = 0,
        action_seed: int = 0,
        random_seed: int = 0,
    ) -> None:
        if algo.uses_demo and follower is None:
            raise ValueError(f"algo {algo.name} follows demonstrations: a DemoFollower is needed")
        if algo.actor == "policy" and policy is None:
            raise ValueError(f"algo {algo.name} acts with a policy: none given")
        self.env = env
        self.spec = spec
        self.algo = algo
        self.buffer = buffer
        self.policy = policy
        self.follower = follower
        self.num_envs = int(env.num_envs)
        self.num_steps = int(num_steps)
        self.count_coef = float(count_coef)
        self.record_obs = bool(record_obs)
        self.action_space = env.single_action_space
        action_shape, action_dtype = _action_layout(self.action_space)
        self.action_shape, self.action_dtype = action_shape, action_dtype
        self.generator = torch.Generator().manual_seed(int(action_seed))
        self.random = np.random.default_rng(random_seed)
        self.counter = CellCounter(spec.dim) if algo.reward == "env_count" else None
        hidden_size = policy.hidden_size if policy is not None else 0
        self.hidden_size = hidden_size
        obs_space = env.single_observation_space
        self.recorder = EpisodeRecorder(
            self.num_envs,
            spec.dim,
            action_shape,
            action_dtype,
            obs_shape=tuple(obs_space.shape) if record_obs else None,
            obs_dtype=obs_space.dtype if record_obs else None,
            hidden_size=hidden_size if algo.sil else 0,
        )
        n = self.num_envs
        self.exploit = np.zeros(n, dtype=bool)
        self._demo_actions = np.zeros((n, 64, *action_shape), dtype=action_dtype)
        self._demo_len = np.zeros(n, dtype=np.int64)
        self._rows = np.arange(n)
        self.progress = 0.0

        obs, info = env.reset(seed=int(env_seed))
        self.obs = obs
        self.emb = np.asarray(info["embedding"], dtype=np.float32)
        self.reset = np.ones(n, dtype=bool)
        self.h = policy.initial_state(n) if policy is not None else torch.zeros(n, 0)
        all_ids = np.arange(n)
        self.recorder.start(all_ids, self.emb, obs if record_obs else None)
        self._new_demos(all_ids, self.emb)

    # ------------------------------------------------------------------ demonstrations

    def _new_demos(self, ids: np.ndarray, start_emb: np.ndarray) -> None:
        """Sample demonstrations for the episodes starting in envs ``ids``."""
        if not self.algo.uses_demo or ids.size == 0:
            return
        demos = self.buffer.sample(int(ids.size), self.progress, start_embeddings=start_emb)
        assert self.follower is not None
        self.follower.set_demo(ids, demos)
        self.exploit[ids] = [bool(d.exploit) for d in demos]
        if self.algo.actor == "replay_random":
            longest = max(len(d.actions) for d in demos)
            if longest > self._demo_actions.shape[1]:
                grown = np.zeros(
                    (self.num_envs, 2 * longest, *self.action_shape), dtype=self.action_dtype
                )
                grown[:, : self._demo_actions.shape[1]] = self._demo_actions
                self._demo_actions = grown
            for i, d in zip(ids.tolist(), demos, strict=True):
                self._demo_actions[i, : len(d.actions)] = d.actions
                self._demo_len[i] = len(d.actions)

    def resample_demos(self, progress: float) -> None:
        """Replace every env's demonstration by a fresh sample at ``progress`` (the episodes
        in progress go on; used to start an evaluation in exploitation mode).

        Every env's demo part changes, so every recurrent state is reset before the next step
        (B.2: the hidden state resets exactly when the episode or the part changes); an algo
        without demonstrations is left untouched.
        """
        self.progress = float(progress)
        if not self.algo.uses_demo:
            return
        self._new_demos(np.arange(self.num_envs), self.emb)
        self.reset[:] = True

    # ------------------------------------------------------------------ acting

    def _random_actions(self) -> np.ndarray:
        space = self.action_space
        if isinstance(space, spaces.Discrete):
            return space.start + self.random.integers(0, space.n, size=self.num_envs)
        low, high = space.low, space.high
        return self.random.uniform(low, high, size=(self.num_envs, *space.shape)).astype(np.float32)

    def _replay_actions(self) -> np.ndarray:
        """DTRA: the demo's stored action at this step of the episode, then uniform random."""
        t = self.recorder.t
        random = self._random_actions()
        stored = self._demo_actions[self._rows, np.minimum(t, self._demo_actions.shape[1] - 1)]
        replay = t < self._demo_len
        if self.action_shape:
            replay = replay[:, None]
        return np.where(replay, stored, random).astype(self.action_dtype)

    def _policy_obs(self, obs: np.ndarray) -> np.ndarray | None:
        return obs if self.record_obs else None

    # ------------------------------------------------------------------ the loop

    def collect(self, progress: float = 0.0) -> CollectResult:
        """Run ``num_steps`` steps of every env; ``progress`` in [0, 1] drives the buffer's
        explore/exploit schedule for demonstrations sampled during this rollout. The policy
        keeps its demo encodings between steps (``TrajectoryPolicy.demo_cache``)."""
        if self.policy is None:
            return self._collect(progress)
        with self.policy.demo_cache():
            return self._collect(progress)

    def _collect(self, progress: float) -> CollectResult:
        self.progress = float(progress)
        T, n = self.num_steps, self.num_envs
        algo = self.algo
        learns = algo.learns
        sees_demo = algo.policy_sees_demo
        m1 = self.follower.part_len + 1 if self.follower is not None else 0
        d = self.spec.dim

        emb_buf = np.empty((T, n, d), dtype=np.float32)
        obs_buf = (
            np.empty((T, n, *self.obs.shape[1:]), dtype=self.obs.dtype)
            if (learns and self.record_obs)
            else None
        )
        demo_buf = np.empty((T, n, m1, d), dtype=np.float32) if sees_demo else None
        mask_buf = np.empty((T, n, m1), dtype=bool) if sees_demo else None
        reset_buf = np.empty((T, n), dtype=bool)
        act_buf = np.empty((T, n, *self.action_shape), dtype=self.action_dtype)
        logp_buf = np.zeros((T, n), dtype=np.float32)
        val_buf = np.zeros((T, n), dtype=np.float32)
        rew_buf = np.empty((T, n), dtype=np.float32)
        env_rew_buf = np.empty((T, n), dtype=np.float32)
        term_buf = np.empty((T, n), dtype=bool)
        trunc_buf = np.empty((T, n), dtype=bool)
        h0 = self.h.clone()
        finished: list[FinishedEpisode] = []
        record_hidden = self.recorder.hidden is not None

        for t in range(T):
            emb_buf[t] = self.emb
            reset_buf[t] = self.reset
            if obs_buf is not None:
                obs_buf[t] = self.obs
            demo = mask = None
            if sees_demo:
                assert self.follower is not None
                demo = self.follower.part()
                mask = self.follower.part_mask
                demo_buf[t] = demo  # type: ignore[index]
                mask_buf[t] = mask  # type: ignore[index]
            hidden_in = None
            if learns:
                assert self.policy is not None
                if record_hidden:
                    hidden_in = np.where(self.reset[:, None], 0.0, self.h.numpy())
                out = self.policy.act(
                    self._policy_obs(self.obs),
                    self.emb,
                    demo,
                    mask,
                    self.reset,
                    self.h,
                    generator=self.generator,
                )
                actions = out.action.numpy()
                logp_buf[t] = out.log_prob.numpy()
                val_buf[t] = out.value.numpy()
                self.h = out.h
            else:
                actions = self._replay_actions()
            act_buf[t] = actions
            env_actions = self._env_actions(actions)

            obs, reward, terminated, truncated, info = self.env.step(env_actions)
            reward = np.asarray(reward, dtype=np.float32)
            final_emb = np.asarray(info["final_embedding"], dtype=np.float32)
            switched = None
            if algo.uses_demo:
                assert self.follower is not None
                res = self.follower.step(final_emb, reward)
                switched = res.reset_hidden
                im_reward = res.reward
            if algo.reward == "imitation":
                learn_reward = im_reward
            elif algo.reward == "env_count":
                assert self.counter is not None
                visits = self.counter.visit(self.spec.cell_keys(final_emb))
                learn_reward = reward + self.count_coef / np.sqrt(visits)
            else:
                learn_reward = reward
            rew_buf[t] = learn_reward
            env_rew_buf[t] = reward
            term_buf[t] = terminated
            trunc_buf[t] = truncated

            final_obs = None
            if self.record_obs:
                final_obs = info.get("final_obs", obs)
            self.recorder.append(actions, reward, final_emb, final_obs, hidden_in)

            done = np.logical_or(terminated, truncated)
            emb = np.asarray(info["embedding"], dtype=np.float32)
            if done.any():
                ids = np.flatnonzero(done)
                finished.extend(self._finish(ids))
                self.recorder.start(ids, emb[ids], obs[ids] if self.record_obs else None)
                self._new_demos(ids, emb[ids])
            self.reset = done if switched is None else (done | switched)
            self.obs = obs
            self.emb = emb

        rollout = None
        if learns:
            assert self.policy is not None
            demo = self.follower.part() if sees_demo else None  # type: ignore[union-attr]
            mask = self.follower.part_mask if sees_demo else None  # type: ignore[union-attr]
            last_values = self.policy.value(
                self._policy_obs(self.obs), self.emb, demo, mask, self.reset, self.h
            ).numpy()
            rollout = Rollout(
                obs=obs_buf,
                emb=emb_buf,
                demo=demo_buf,
                demo_mask=mask_buf,
                reset=reset_buf,
                h0=h0,
                actions=act_buf,
                log_probs=logp_buf,
                values=val_buf,
                rewards=rew_buf,
                env_rewards=env_rew_buf,
                terminated=term_buf,
                truncated=trunc_buf,
                last_values=last_values.astype(np.float32),
            )
        return CollectResult(rollout=rollout, episodes=finished, steps=T * n)

    def rollouts(self, progress: Callable[[], float]) -> Iterator[CollectResult]:
        """An endless stream of :meth:`collect` results; ``progress()`` is read before each."""
        while True:
            yield self.collect(progress())

    def _env_actions(self, actions: np.ndarray) -> np.ndarray:
        """Actions as the env takes them: Gaussian samples clipped to the Box."""
        if isinstance(self.action_space, spaces.Box):
            return np.clip(actions, self.action_space.low, self.action_space.high)
        return actions

    def _finish(self, ids: np.ndarray) -> Sequence[FinishedEpisode]:
        """Close the episodes of envs ``ids``: to the buffer, and out as FinishedEpisode."""
        if self.follower is not None and self.algo.uses_demo:
            lengths = self.follower.length[ids]
            ratios = self.follower.success_ratio[ids]
        else:
            lengths = np.zeros(ids.size, dtype=np.int64)
            ratios = np.zeros(ids.size)
        out = []
        for k, i in enumerate(ids.tolist()):
            ep, hidden = self.recorder.episode(i)
            length = int(lengths[k])
            out.append(
                FinishedEpisode(
                    episode=ep,
                    hidden=hidden,
                    env_return=float(self.recorder.returns[i]),
                    exploit=bool(self.exploit[i]) and self.algo.uses_demo,
                    demo_len=length,
                    success_ratio=float(ratios[k]) if length > 0 else float("nan"),
                )
            )
        # One vectorised buffer update for all episodes that ended on this step.
        self.buffer.add_episodes(fe.episode for fe in out)
        return out

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict[str, Any]:
        """Everything that lives across rollouts except the policy and the buffer."""
        return {
            "env": self.env,
            "follower": self.follower,
            "recorder": self.recorder,
            "counter": self.counter,
            "obs": self.obs,
            "emb": self.emb,
            "reset": self.reset,
            "h": self.h.clone(),
            "exploit": self.exploit,
            "demo_actions": self._demo_actions,
            "demo_len": self._demo_len,
            "generator": self.generator.get_state(),
            "random": self.random.bit_generator.state,
            "progress": self.progress,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (the env and follower objects are replaced)."""
        self.env = state["env"]
        self.follower = state["follower"]
        self.recorder = state["recorder"]
        self.counter = state["counter"]
        self.obs = state["obs"]
        self.emb = state["emb"]
        self.reset = state["reset"]
        self.h = state["h"].clone()
        self.exploit = state["exploit"]
        self._demo_actions = state["demo_actions"]
        self._demo_len = state["demo_len"]
        self.generator.set_state(state["generator"])
        self.random.bit_generator.state = state["random"]
        self.progress = state["progress"]

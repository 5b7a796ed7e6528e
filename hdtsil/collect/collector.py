"""The one collector of every agent: :class:`Collector` steps a vector env with a controller and
records the PPO :class:`Rollout` and the finished episodes (:class:`CollectResult`); the running
episodes live in an :class:`EpisodeRecorder`. The step order is in docs/training.md ("One
iteration"), the fields in docs/interfaces.md.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np
import torch
from gymnasium import spaces

from hdtsil.buffer import Episode
from hdtsil.collect.control import (
    NO_CONDITION,
    CellCounter,
    ConditionSource,
    Controller,
    EpisodeStarts,
    LearningReward,
    StepOutcome,
    action_layout,
)
from hdtsil.embedding import EmbeddingSpec
from hdtsil.nets.framestack import newest_frames
from hdtsil.state.plain import StateError, check_stamp, stamp

__all__ = [
    "CellCounter",
    "CollectResult",
    "Collector",
    "EpisodeRecorder",
    "EpisodeSink",
    "FinishedEpisode",
    "Rollout",
]


class EpisodeSink(Protocol):
    """Anything finished episodes are handed to (the trajectory buffer)."""

    def add_episodes(self, episodes: Iterable[Episode]) -> None: ...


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
    final_values: np.ndarray | None = None
    """(T, N) float32 V of the state a truncated step arrived at (read where truncated and
    not terminated, 0 elsewhere); None when truncation is treated as termination."""
    acted: np.ndarray | None = None
    """(T, N) bool: the policy chose a_t (PPO's policy loss counts only those steps); None
    when it chose every action (see ``ControlStep.acted``)."""
    subgoal: np.ndarray | None = None
    """(T, N, 5) float32 the low level's condition at step t (two-level controller: agent
    cell, sub-goal cell, 1); None for a one-level controller."""
    subgoal_done: np.ndarray | None = None
    """(T, N) bool the low level's sub-goal ended on step t (every sub-goal is an episode of
    the low level); None for a one-level controller."""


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
    env_id: int = -1
    """Index of the vector env's sub-env the episode ran in."""
    structure: int = -1
    """``info["maze_id"]`` of the episode (index of its structure in the env), -1 if none."""
    goal: np.ndarray | None = None
    """(2,) int64 long-term goal cell the episode started with (a goal source), else None."""
    concatenated: bool = False
    """The demonstration it followed was an Alg. 5 concatenation (``Demo.concatenated``)."""


@dataclass
class CollectResult:
    """What :meth:`Collector.collect` returns."""

    rollout: Rollout | None
    """The PPO batch (None for an agent that does not learn)."""
    episodes: list[FinishedEpisode]
    """Episodes that finished in this rollout, in order of finishing (env id within a step)."""
    steps: int
    """Environment steps taken (T * N)."""
    decisions: Any = None
    """The high level's decisions that finished in this rollout
    (:class:`hdtsil.collect.hierarchy.Decisions`, two-level controller while learning), else
    None."""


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
        max_len: int | None = None,
    ) -> None:
        self.num_envs = n = int(num_envs)
        self.max_len = None if max_len is None else int(max_len)
        """Longest episode the env can give (its time limit); capacity never grows past it."""
        if self.max_len is not None:
            capacity = min(int(capacity), self.max_len)
        self.capacity = c = max(int(capacity), 1)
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
        new = 2 * c if self.max_len is None else min(2 * c, self.max_len)
        if new <= c:
            raise ValueError(
                f"EpisodeRecorder: an episode ran past {self.max_len} steps, the env's "
                "declared max_episode_steps"
            )

        def bigger(a: np.ndarray | None, extra: int) -> np.ndarray | None:
            if a is None:
                return None
            out = np.zeros((a.shape[0], new + extra, *a.shape[2:]), dtype=a.dtype)
            out[:, : a.shape[1]] = a
            return out

        self.emb = bigger(self.emb, 1)
        self.actions = bigger(self.actions, 0)
        self.rewards = bigger(self.rewards, 0)
        self.obs = bigger(self.obs, 1)
        self.hidden = bigger(self.hidden, 0)
        self.capacity = new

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

    _FIELDS = ("t", "emb", "actions", "rewards", "returns", "obs", "hidden")

    _TIME_AXIS = {"emb": 1, "actions": 0, "rewards": 0, "obs": 1, "hidden": 0}
    """Arrays with a time axis (axis 1), and the extra slots past the capacity they hold."""

    def state_dict(self) -> dict[str, Any]:
        """The running episodes: copies of the arrays up to the longest running episode (at
        least 64 steps), so a checkpoint does not carry the unused capacity."""
        used = min(self.capacity, max(int(self.t.max()) if self.t.size else 0, 64))
        out = {}
        for k in self._FIELDS:
            a = getattr(self, k)
            extra = self._TIME_AXIS.get(k)
            out[k] = _copy(a if extra is None or a is None else a[:, : used + extra])
        return stamp("EpisodeRecorder", 1, **out)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` of a recorder built with the same arguments."""
        state = check_stamp(state, "EpisodeRecorder", 1, "recorder")
        for k in self._FIELDS:
            mine, theirs = getattr(self, k), state[k]
            if (mine is None) != (theirs is None):
                raise StateError(
                    f"recorder.{k}: {'absent' if theirs is None else 'present'} in the state, "
                    f"{'absent' if mine is None else 'present'} in this recorder"
                )
            if mine is None:
                continue
            theirs = np.asarray(theirs)
            # the time axis (capacity) may have grown; every other axis and the dtype must match
            if theirs.dtype != mine.dtype or theirs.shape[:1] + theirs.shape[2:] != (
                mine.shape[:1] + mine.shape[2:]
            ):
                raise StateError(
                    f"recorder.{k}: {theirs.dtype} {theirs.shape} in the state, this recorder "
                    f"holds {mine.dtype} {mine.shape}"
                )
        t = np.asarray(state["t"])
        cap = np.asarray(state["rewards"]).shape[1]
        if t.size and (t.min() < 0 or t.max() > cap):
            raise StateError(f"recorder.t: steps outside the capacity {cap}")
        for k in self._FIELDS:
            setattr(self, k, _copy(state[k]))
        self.capacity = int(cap)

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


class Collector:
    """Steps a vector env with a controller and records rollouts and finished episodes.

    Args:
        env: a vector env keeping docs/interfaces.md (same-step autoreset, info keys).
        spec: the task's embedding spec.
        controller: what acts (:mod:`hdtsil.collect.control`).
        reward: the learning reward component.
        demos: the demo source (None for methods without demonstrations).
        sinks: where finished episodes go (the trajectory buffer), in this order.
        num_steps: T, steps per env per rollout.
        obs_input: the controller acts on observations (they go into the rollout too).
        record_obs: keep observations in the finished episodes: only where the sinks keep
            them (the buffer's ``store_obs``, for an observation encoder's supervised
            imitation); default ``obs_input``.
        bootstrap_truncated: record V(final state) of truncated steps for GAE.
        env_seed: env i is reset with seed ``env_seed + i``.
        frame_stack: K > 1: observations are stacks of the last K frames
            (``TaskSpec.frame_stack``); finished episodes keep each step's newest frame only,
            (T + 1, 1, H, W) (:mod:`hdtsil.nets.framestack`).
    """

    def __init__(
        self,
        env: Any,
        spec: EmbeddingSpec,
        controller: Controller,
        reward: LearningReward,
        demos: ConditionSource | None,
        sinks: Sequence[EpisodeSink],
        num_steps: int,
        obs_input: bool = False,
        bootstrap_truncated: bool = False,
        env_seed: int = 0,
        record_obs: bool | None = None,
        frame_stack: int = 0,
    ) -> None:
        self.env = env
        self.spec = spec
        self.controller = controller
        self.reward = reward
        self.demos = demos
        self.sinks = list(sinks)
        self.num_envs = n = int(env.num_envs)
        self.num_steps = int(num_steps)
        self.obs_input = bool(obs_input)
        self.record_obs = self.obs_input if record_obs is None else bool(record_obs)
        record_obs = self.record_obs
        self.bootstrap_truncated = bool(bootstrap_truncated) and controller.learns
        self.action_space = env.single_action_space
        self.action_shape, self.action_dtype = action_layout(self.action_space)
        obs_space = env.single_observation_space
        obs_shape = tuple(obs_space.shape)
        self.frames = record_obs and int(frame_stack) > 1
        """Episodes keep the newest frame of each observation (a frame-stack task)."""
        if self.frames:
            if len(obs_shape) != 3 or obs_shape[0] != int(frame_stack):
                raise ValueError(
                    f"Collector: frame_stack={frame_stack} but observations are {obs_shape}, "
                    f"expected ({frame_stack}, H, W)"
                )
            obs_shape = (1, *obs_shape[1:])
        self.recorder = EpisodeRecorder(
            n,
            spec.dim,
            self.action_shape,
            self.action_dtype,
            obs_shape=obs_shape if record_obs else None,
            obs_dtype=obs_space.dtype if record_obs else None,
            hidden_size=0,
            max_len=getattr(env, "max_episode_steps", None),
        )
        self.progress = 0.0

        obs, info = env.reset(seed=int(env_seed))
        self.obs = obs
        self.emb = np.asarray(info["embedding"], dtype=np.float32)
        self.reset = np.ones(n, dtype=bool)
        self.structure = np.full(n, -1, dtype=np.int64)
        if "maze_id" in info:
            self.structure[:] = info["maze_id"]
        controller.start(n)
        all_ids = np.arange(n)
        self.recorder.start(all_ids, self.emb, self._kept(obs) if record_obs else None)
        self._new_demos(all_ids, self.emb, obs)

    def _kept(self, obs: np.ndarray) -> np.ndarray:
        """What finished episodes keep of a batch of observations."""
        return newest_frames(obs) if self.frames else obs

    def record_hidden(self) -> None:
        """Also record the recurrent state fed into each step (for the SIL replay)."""
        r = self.recorder
        if r.hidden is None and self.controller.hidden_size:
            r.hidden = np.zeros(
                (r.num_envs, r.capacity, self.controller.hidden_size), dtype=np.float32
            )

    # ------------------------------------------------------------------ demonstrations

    def _new_demos(self, ids: np.ndarray, start_emb: np.ndarray, start_obs: np.ndarray) -> None:
        """Sample demonstrations (or goals) for the episodes starting in envs ``ids``."""
        if self.demos is None or ids.size == 0:
            return
        starts = EpisodeStarts(ids, start_emb, start_obs, self.structure[ids])
        demos = self.demos.start(starts, self.progress)
        self.controller.on_new_demos(starts, demos)

    def resample_demos(self, progress: float) -> None:
        """Replace every env's demonstration by a fresh sample at ``progress`` (the episodes
        in progress go on; used to start an evaluation in exploitation mode).

        Every env's demo part changes, so every recurrent state is reset before the next step
        (B.2: the hidden state resets exactly when the episode or the part changes); a method
        without demonstrations is left untouched.
        """
        self.progress = float(progress)
        if self.demos is None:
            return
        self._new_demos(np.arange(self.num_envs), self.emb, self.obs)
        self.reset[:] = True

    # ------------------------------------------------------------------ the loop

    def collect(self, progress: float = 0.0) -> CollectResult:
        """Run ``num_steps`` steps of every env; ``progress`` in [0, 1] drives the buffer's
        explore/exploit schedule for demonstrations sampled during this rollout. The policy
        keeps its demo encodings between steps (the controller's ``rollout()`` context)."""
        with self.controller.rollout():
            return self._collect(progress)

    def _condition(self) -> Any:
        return self.demos.condition() if self.demos is not None else NO_CONDITION

    def _collect(self, progress: float) -> CollectResult:
        self.progress = float(progress)
        T, n = self.num_steps, self.num_envs
        ctrl = self.controller
        learns = ctrl.learns
        sees = ctrl.sees_condition and self.demos is not None
        m1 = self.demos.part_len + 1 if sees else 0  # type: ignore[union-attr]
        d = self.spec.dim
        obs_in = self.obs_input
        obs_rec = self.record_obs

        emb_buf = np.empty((T, n, d), dtype=np.float32)
        obs_buf = (
            np.empty((T, n, *self.obs.shape[1:]), dtype=self.obs.dtype)
            if (learns and obs_in)
            else None
        )
        demo_buf = np.empty((T, n, m1, d), dtype=np.float32) if sees else None
        mask_buf = np.empty((T, n, m1), dtype=bool) if sees else None
        reset_buf = np.empty((T, n), dtype=bool)
        act_buf = np.empty((T, n, *self.action_shape), dtype=self.action_dtype)
        logp_buf = np.zeros((T, n), dtype=np.float32)
        val_buf = np.zeros((T, n), dtype=np.float32)
        rew_buf = np.empty((T, n), dtype=np.float32)
        env_rew_buf = np.empty((T, n), dtype=np.float32)
        term_buf = np.empty((T, n), dtype=bool)
        trunc_buf = np.empty((T, n), dtype=bool)
        final_val_buf = np.zeros((T, n), dtype=np.float32) if self.bootstrap_truncated else None
        acted_buf: np.ndarray | None = None
        subgoal_buf: np.ndarray | None = None
        subgoal_done_buf: np.ndarray | None = None
        h0 = ctrl.hidden.clone()
        finished: list[FinishedEpisode] = []
        record_hidden = self.recorder.hidden is not None

        for t in range(T):
            emb_buf[t] = self.emb
            reset_buf[t] = self.reset
            if obs_buf is not None:
                obs_buf[t] = self.obs
            cond = self._condition()
            if sees:
                demo_buf[t] = cond.demo  # type: ignore[index]
                mask_buf[t] = cond.mask  # type: ignore[index]
            hidden_in = None
            if record_hidden:
                hidden_in = np.where(self.reset[:, None], 0.0, ctrl.hidden.cpu().numpy())
            ctrl.on_step(self.recorder.t)
            step = ctrl.act(self.obs if obs_in else None, self.emb, cond, self.reset)
            actions = step.actions
            if learns:
                logp_buf[t] = step.log_prob
                val_buf[t] = step.value
                if step.acted is not None:
                    if acted_buf is None:
                        acted_buf = np.ones((T, n), dtype=bool)
                    acted_buf[t] = step.acted
                if step.subgoal is not None:
                    if subgoal_buf is None:
                        subgoal_buf = np.empty((T, *step.subgoal.shape), dtype=np.float32)
                    subgoal_buf[t] = step.subgoal
            act_buf[t] = actions

            obs, reward, terminated, truncated, info = self.env.step(self._env_actions(actions))
            reward = np.asarray(reward, dtype=np.float32)
            final_emb = np.asarray(info["final_embedding"], dtype=np.float32)
            done = np.logical_or(terminated, truncated)
            scored = self.demos.step(final_emb, reward, done) if self.demos is not None else None
            switched = scored.reset_hidden if scored is not None else None
            outcome = StepOutcome(reward, final_emb, done, scored)
            rew_buf[t] = self.reward(outcome)
            ended = ctrl.observe(outcome)
            if learns and ended is not None:
                if subgoal_done_buf is None:
                    subgoal_done_buf = np.zeros((T, n), dtype=bool)
                subgoal_done_buf[t] = ended
            env_rew_buf[t] = reward
            term_buf[t] = terminated
            trunc_buf[t] = truncated

            final_obs = (
                info.get("final_obs", obs)
                if (obs_in or obs_rec or final_val_buf is not None)
                else None
            )
            if final_val_buf is not None:
                cut = np.asarray(truncated) & ~np.asarray(terminated)
                if cut.any():
                    # V of the state the episode was cut at: the recurrent state after the
                    # step, shown the part of that step (reset first where it switched).
                    part_reset = np.zeros(n, dtype=bool) if switched is None else switched
                    v = ctrl.value(
                        final_obs if obs_in else None, final_emb, self._condition(), part_reset
                    )
                    final_val_buf[t] = np.where(cut, v, 0.0)
            self.recorder.append(
                actions, reward, final_emb, self._kept(final_obs) if obs_rec else None, hidden_in
            )

            emb = np.asarray(info["embedding"], dtype=np.float32)
            if done.any():
                ids = np.flatnonzero(done)
                finished.extend(self._finish(ids))
                if "maze_id" in info:
                    self.structure[ids] = np.asarray(info["maze_id"])[ids]
                self.recorder.start(ids, emb[ids], self._kept(obs[ids]) if obs_rec else None)
                self._new_demos(ids, emb[ids], obs[ids])
            self.reset = done if switched is None else (done | switched)
            self.obs = obs
            self.emb = emb

        rollout = decisions = None
        if learns:
            cond = self._condition()
            last_values = ctrl.value(self.obs if obs_in else None, self.emb, cond, self.reset)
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
                last_values=np.asarray(last_values, dtype=np.float32),
                final_values=final_val_buf,
                acted=acted_buf,
                subgoal=subgoal_buf,
                subgoal_done=subgoal_done_buf,
            )
            decisions = ctrl.decisions(self.obs if obs_in else None, self.emb, cond)
        return CollectResult(rollout, finished, T * n, decisions)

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
        """Close the episodes of envs ``ids``: to the sinks, and out as FinishedEpisode."""
        goals = concat = None
        if self.demos is not None:
            followed = self.demos.finished(ids)
            lengths, ratios, exploit = followed.length, followed.success, followed.exploit
            goals, concat = followed.goal, followed.concatenated
        else:
            lengths = np.zeros(ids.size, dtype=np.int64)
            ratios = np.zeros(ids.size)
            exploit = np.zeros(ids.size, dtype=bool)
        out = []
        for k, i in enumerate(ids.tolist()):
            ep, hidden = self.recorder.episode(i)
            length = int(lengths[k])
            out.append(
                FinishedEpisode(
                    episode=ep,
                    hidden=hidden,
                    env_return=float(self.recorder.returns[i]),
                    exploit=bool(exploit[k]),
                    demo_len=length,
                    success_ratio=float(ratios[k]) if length > 0 else float("nan"),
                    env_id=int(i),
                    structure=int(self.structure[i]),
                    goal=None if goals is None else goals[k].copy(),
                    concatenated=bool(concat[k]) if concat is not None else False,
                )
            )
        # One vectorised update per sink for all episodes that ended on this step.
        for sink in self.sinks:
            sink.add_episodes(fe.episode for fe in out)
        return out

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict[str, Any]:
        """Everything that lives across rollouts except the policy's weights and the buffer,
        as plain data (:mod:`hdtsil.state.plain`); the env gives its own ``state_dict()``."""
        return {
            "env": env_state(self.env),
            "demos": None if self.demos is None else self.demos.state_dict(),
            "controller": self.controller.state_dict(),
            "reward": self.reward.state_dict(),
            "recorder": self.recorder.state_dict(),
            "obs": _copy(self.obs),
            "emb": self.emb.copy(),
            "reset": self.reset.copy(),
            "structure": self.structure.copy(),
            "progress": float(self.progress),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` into this collector (built with the same arguments)."""
        load_env_state(self.env, state["env"])
        if self.demos is not None:
            self.demos.load_state_dict(state["demos"])
        self.controller.load_state_dict(state["controller"])
        self.reward.load_state_dict(state["reward"])
        self.recorder.load_state_dict(state["recorder"])
        self.obs = _copy(state["obs"])
        self.emb = np.asarray(state["emb"], dtype=np.float32).copy()
        self.reset = np.asarray(state["reset"], dtype=bool).copy()
        self.structure = np.asarray(state["structure"], dtype=np.int64).copy()
        self.progress = float(state["progress"])


def _copy(a: Any) -> Any:
    """A copy of an array (None stays None)."""
    return None if a is None else np.array(a, copy=True)


def env_state(env: Any) -> dict[str, Any]:
    """A vector env's checkpoint state: its ``state_dict()`` (every env a checkpointed run
    steps must have one, holding plain data: :mod:`hdtsil.state.plain`)."""
    if not callable(getattr(env, "state_dict", None)):
        raise StateError(
            f"{type(env).__name__} has no state_dict(): a run's vector env must give its "
            "state as plain data to be checkpointed (docs/interfaces.md)"
        )
    return env.state_dict()


def load_env_state(env: Any, state: dict[str, Any]) -> None:
    """Inverse of :func:`env_state`, into an env built with the run's arguments."""
    if not callable(getattr(env, "load_state_dict", None)):
        raise StateError(f"{type(env).__name__} has no load_state_dict()")
    env.load_state_dict(state)

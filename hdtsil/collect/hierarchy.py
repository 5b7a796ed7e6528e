"""Collection for the hierarchical agent: two policies at two time scales over one vector env.

:class:`TwoLevelCollector` steps a vector env of maze worlds with the high-level
:class:`~hdtsil.nets.hier.SubgoalNet` and the low-level :class:`~hdtsil.nets.hier.ReachNet`,
through the shared sub-goal mechanics (:mod:`hdtsil.collect.subgoals`), and returns per rollout:

- the low level's time-major rollout (T steps x N worlds, every step, whatever proposed the
  sub-goal): its reward is the sub-goal reward, and every sub-goal is an episode of its own
  (it ends when reached, after c steps, or with the world's episode);
- the high level's finished decisions: one sample per sub-goal the high-level policy proposed
  (while the long-term goal is active), with the sum of its steps' high-level rewards, its
  duration and whether it ended the high level's episode (goal reached, world episode over).
  A decision belongs to the rollout in which it ends; GAE over each world's decisions
  discounts by ``gamma ** duration`` (:func:`decision_gae`);
- the finished episodes (already handed to the sinks, the trajectory buffer), as
  :class:`~hdtsil.collect.collector.FinishedEpisode` records (``demo_len`` 1 and ``success_ratio``
  1 or
  0 when the episode had a long-term goal and reached it).

Long-term goals come from a :class:`GoalSource` at every episode start: from the trajectory
buffer, grouped by structure (explore by 1/sqrt(n), exploit the best, Alg. 2), or zero-shot
(the gold the observation shows, for evaluation on unseen structures, where the buffer is never
read nor written).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import torch

from hdtsil.buffer import Episode
from hdtsil.collect.collector import (
    EpisodeRecorder,
    EpisodeSink,
    FinishedEpisode,
    env_state,
    load_env_state,
)
from hdtsil.collect.subgoals import SubgoalGeometry, SubgoalMechanics, cells_from_embedding
from hdtsil.embedding import EmbeddingSpec
from hdtsil.nets.hier import COND_DIM
from hdtsil.state.plain import StateError, restore_generator

__all__ = [
    "GOLD_COLOR",
    "GoalSource",
    "HighBatch",
    "LowRollout",
    "TwoLevelCollector",
    "TwoLevelResult",
    "decision_gae",
    "visible_cells",
]


GOLD_COLOR = (255, 215, 0)
"""The gold's colour in Apple-Gold's RGB observation (``tasks.apple_gold.PALETTE``, checked by
the tests): what the zero-shot goal is read from."""


def visible_cells(obs: np.ndarray, color: Sequence[int], height: int, width: int) -> np.ndarray:
    """(N, 2) int64 (row, col) of the first cell showing ``color`` in RGB frames (N, H*s, W*s,
    3); (-1, -1) where none does."""
    obs = np.asarray(obs)
    s = obs.shape[1] // height
    cells = obs[:, ::s, ::s, :] if s > 1 else obs
    hit = (cells == np.asarray(color, dtype=obs.dtype)).all(axis=-1).reshape(len(obs), -1)
    k = hit.argmax(axis=1)
    found = hit[np.arange(len(obs)), k]
    out = np.stack(np.divmod(k, width), axis=1).astype(np.int64)
    out[~found] = -1
    return out


class GoalSource:
    """Long-term goals for starting episodes: from the buffer, or what the observation shows.

    ``zero_shot``: every goal is the gold's cell as the observation shows it (evaluation on
    unseen structures). Otherwise the buffer draws, within the episode's structure group, an
    entry by the exploit/explore rule of Alg. 2 at ``progress``; the goal is its end cell, but
    an exploitation draw of a trajectory that found the gold (total >= ``gold_reward``) aims at
    this episode's gold, which the observation shows (the gold's cell changes per episode). No
    entry yet for the structure: no goal (the hierarchy explores).
    """

    def __init__(
        self,
        buffer: Any,
        height: int,
        width: int,
        gold_color: Sequence[int],
        gold_reward: float,
        zero_shot: bool = False,
    ) -> None:
        self.buffer = buffer
        self.height, self.width = int(height), int(width)
        self.gold_color = tuple(int(c) for c in gold_color)
        self.gold_reward = float(gold_reward)
        self.zero_shot = bool(zero_shot)

    def draw(
        self, start_emb: np.ndarray, obs: np.ndarray, progress: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(goal cells (k, 2), has goal (k,), exploit (k,)) for k starting episodes."""
        k = len(start_emb)
        gold = visible_cells(obs, self.gold_color, self.height, self.width)
        if self.zero_shot:
            return gold, (gold >= 0).all(axis=1), np.ones(k, dtype=bool)
        demos = self.buffer.sample(k, progress, start_embeddings=start_emb)
        goals = np.zeros((k, 2), dtype=np.int64)
        has = np.zeros(k, dtype=bool)
        exploit = np.zeros(k, dtype=bool)
        for i, d in enumerate(demos):
            if d.is_zero:
                continue
            exploit[i] = d.exploit
            if d.exploit and d.total_reward >= self.gold_reward and (gold[i] >= 0).all():
                goals[i] = gold[i]
            else:
                goals[i] = cells_from_embedding(d.embeddings[-1], self.height, self.width)
            has[i] = True
        return goals, has, exploit


class LowRollout(NamedTuple):
    """The low level's rollout, time-major (T, N, ...) (the layout of hdtsil.learn.ppo)."""

    obs: np.ndarray
    cond: np.ndarray
    """(T, N, 5) agent cell, sub-goal cell, 1."""
    actions: np.ndarray
    log_probs: np.ndarray
    values: np.ndarray
    rewards: np.ndarray
    """(T, N) sub-goal reward."""
    terminated: np.ndarray
    """(T, N) the sub-goal ended on this step (every sub-goal is a low-level episode)."""
    last_values: np.ndarray
    """(N,) V of the state after the rollout under its current sub-goal."""


class HighBatch(NamedTuple):
    """Finished high-level decisions (K of them) with GAE advantages and returns."""

    obs: np.ndarray
    """(K, H*s, W*s, 3) map at the decision."""
    cond: np.ndarray
    """(K, 5) agent cell, long-term goal cell, 1."""
    mask: np.ndarray
    """(K, W2) valid sub-goals."""
    actions: np.ndarray
    log_probs: np.ndarray
    values: np.ndarray
    advantages: np.ndarray
    returns: np.ndarray


class TwoLevelResult(NamedTuple):
    """What :meth:`TwoLevelCollector.collect` returns."""

    low: LowRollout | None
    high: HighBatch | None
    episodes: list[FinishedEpisode]
    steps: int
    subgoals: int
    """Sub-goals that ended in this rollout."""
    subgoals_reached: int
    """Of them, reached."""


def decision_gae(
    env: np.ndarray,
    rewards: np.ndarray,
    values: np.ndarray,
    durations: np.ndarray,
    terminal: np.ndarray,
    next_values: np.ndarray,
    gamma: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """GAE over semi-MDP decisions, in time order within each world ``env`` (K,).

    For decision j (its world's next decision j+1, or for the last one ``next_values[j]``, the
    value of the decision that follows it and has not finished):
    ``delta_j = R_j + gamma^d_j (1 - term_j) V_next - V_j`` and
    ``A_j = delta_j + (gamma lam)^d_j (1 - term_j) A_{j+1}`` (A after the last one: 0).
    """
    adv = np.zeros(len(rewards), dtype=np.float64)
    for e in np.unique(env):
        idx = np.flatnonzero(env == e)  # time order
        next_adv = 0.0
        next_v = float(next_values[idx[-1]])
        for j in idx[::-1]:
            cont = 0.0 if terminal[j] else 1.0
            g = gamma ** float(durations[j])
            delta = rewards[j] + g * cont * next_v - values[j]
            next_adv = delta + (gamma * lam) ** float(durations[j]) * cont * next_adv
            adv[j] = next_adv
            next_v = float(values[j])
    ret = (adv + values).astype(np.float32)
    return adv.astype(np.float32), ret


class _Decisions:
    """High-level decisions in flight and finished, as growing lists of per-decision arrays."""

    def __init__(self, num_envs: int) -> None:
        self.pending = np.full(num_envs, -1, dtype=np.int64)
        self.rows: list[dict[str, Any]] = []

    def start(
        self,
        envs: np.ndarray,
        obs: np.ndarray,
        cond: np.ndarray,
        mask: np.ndarray,
        actions: np.ndarray,
        log_probs: np.ndarray,
        values: np.ndarray,
    ) -> None:
        for k, e in enumerate(envs.tolist()):
            self.pending[e] = len(self.rows)
            self.rows.append({
                "env": e, "obs": obs[k].copy(), "cond": cond[k].copy(), "mask": mask[k].copy(),
                "action": int(actions[k]), "log_prob": float(log_probs[k]),
                "value": float(values[k]), "reward": 0.0, "duration": 0, "ended": False,
                "terminal": False,
            })  # fmt: skip

    def step(self, rewards: np.ndarray, ended: np.ndarray, terminal: np.ndarray) -> None:
        live = np.flatnonzero(self.pending >= 0)
        for e in live.tolist():
            row = self.rows[self.pending[e]]
            row["reward"] += float(rewards[e])
            row["duration"] += 1
            if ended[e]:
                row["ended"] = True
                row["terminal"] = bool(terminal[e])
                self.pending[e] = -1

    def take_finished(self) -> list[dict[str, Any]]:
        """Finished decisions (removed), in start order; pending ones stay."""
        done = [r for r in self.rows if r["ended"]]
        keep = [r for r in self.rows if not r["ended"]]
        index = {id(r): i for i, r in enumerate(keep)}
        self.pending = np.array(
            [index[id(self.rows[p])] if p >= 0 else -1 for p in self.pending.tolist()],
            dtype=np.int64,
        )
        self.rows = keep
        return done

    def next_value(self, e: int) -> float | None:
        p = int(self.pending[e])
        return None if p < 0 else float(self.rows[p]["value"])

    def state_dict(self) -> dict[str, Any]:
        return {"pending": self.pending.copy(), "rows": [dict(r) for r in self.rows]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pending = np.asarray(state["pending"], dtype=np.int64)
        rows = [dict(r) for r in state["rows"]]
        if pending.shape != self.pending.shape or pending.max(initial=-1) >= len(rows):
            raise StateError("decisions: pending indices do not match the stored decisions")
        self.pending = pending.copy()
        self.rows = rows


GREEDY_CHOICES = ("both", "low", "high")
"""Which levels act greedily in an evaluation (``--greedy [both|low|high]``)."""


def greedy_mode(greedy: bool | str) -> str:
    """The name of a greedy setting: ``"none"`` (both levels sample; ``False``), ``"both"``
    (``True``), ``"low"`` (sub-goals sampled, atomic actions greedy) or ``"high"``."""
    if isinstance(greedy, bool):
        return "both" if greedy else "none"
    if greedy != "none" and greedy not in GREEDY_CHOICES:
        raise ValueError(f"greedy must be a bool or one of {GREEDY_CHOICES}, got {greedy!r}")
    return greedy


def greedy_levels(greedy: bool | str) -> tuple[bool, bool]:
    """(high greedy, low greedy) of a greedy setting (:func:`greedy_mode`)."""
    mode = greedy_mode(greedy)
    return mode in ("both", "high"), mode in ("both", "low")


class TwoLevelCollector:
    """Steps a maze vector env with the two-level policy (module docstring).

    Args:
        env: an Apple-Gold vector env with RGB observations (docs/interfaces.md).
        spec: the task's embedding spec (cells of the buffer).
        geometry: sub-goal windows of the env's structures (local structure indices).
        mechanics: the sub-goal rules for the env's N worlds.
        high, low: the level networks.
        goals: the long-term goal source.
        sinks: where finished episodes go (the trajectory buffer); none for evaluation.
        num_steps: T, steps per world per rollout.
        record_obs: keep observations in the finished episodes (the buffer's SL needs them).
        learn: record the rollouts (False for evaluation).
        seed: env i is reset with seed + i; the samplers use seed + 1 (torch) and seed + 2.
        deterministic: the levels that take their most probable action instead of sampling:
            ``True`` or ``"both"``, ``"low"`` or ``"high"`` (:func:`greedy_levels`).
        gamma, lam: discount and GAE lambda per environment step (the high level's decisions
            are discounted by their duration).
    """

    def __init__(
        self,
        env: Any,
        spec: EmbeddingSpec,
        geometry: SubgoalGeometry,
        mechanics: SubgoalMechanics,
        high: Any,
        low: Any,
        goals: GoalSource,
        sinks: Sequence[EpisodeSink],
        num_steps: int,
        record_obs: bool = True,
        learn: bool = True,
        seed: int = 0,
        deterministic: bool | str = False,
        gamma: float = 0.99,
        lam: float = 0.95,
    ) -> None:
        self.env = env
        self.gamma, self.lam = float(gamma), float(lam)
        self.spec = spec
        self.geometry = geometry
        self.mech = mechanics
        self.high = high
        self.low = low
        self.goals = goals
        self.sinks = list(sinks)
        self.num_envs = n = int(env.num_envs)
        self.num_steps = int(num_steps)
        self.learn = bool(learn)
        self.greedy_high, self.greedy_low = greedy_levels(deterministic)
        self.height, self.width = geometry.height, geometry.width
        self.gen = torch.Generator().manual_seed(int(seed) + 1)
        self.rng = np.random.default_rng(int(seed) + 2)
        self.decisions = _Decisions(n)
        obs_space = env.single_observation_space
        self.recorder = EpisodeRecorder(
            n,
            spec.dim,
            (),
            np.dtype(np.int64),
            obs_shape=tuple(obs_space.shape) if record_obs else None,
            obs_dtype=obs_space.dtype if record_obs else None,
        )
        self.record_obs = bool(record_obs)
        self.progress = 0.0
        self.exploit = np.zeros(n, dtype=bool)
        self.had_goal = np.zeros(n, dtype=bool)
        self.goal_hit = np.zeros(n, dtype=bool)
        self.episode_goal = np.zeros((n, 2), dtype=np.int64)
        """(N, 2) the long-term goal each running episode started with."""
        self.finished_goals: list[np.ndarray] = []
        """The start goal of each episode of the last collect's ``episodes``, in order."""
        obs, info = env.reset(seed=int(seed))
        self.obs = obs
        self.emb = np.asarray(info["embedding"], dtype=np.float32)
        self.structure = np.asarray(info["maze_id"], dtype=np.int64).copy()
        self.cells = cells_from_embedding(self.emb, self.height, self.width)
        ids = np.arange(n)
        self.recorder.start(ids, self.emb, obs if self.record_obs else None)
        self._new_goals(ids)

    # ------------------------------------------------------------------ goals

    def _new_goals(self, ids: np.ndarray) -> None:
        goals, has, exploit = self.goals.draw(self.emb[ids], self.obs[ids], self.progress)
        self.mech.set_goals(ids, goals, has)
        self.episode_goal[ids] = goals
        self.exploit[ids] = exploit
        self.had_goal[ids] = has
        self.goal_hit[ids] = False

    def restart_goals(self, progress: float) -> None:
        """New long-term goals for every world's running episode at ``progress``."""
        self.progress = float(progress)
        self._new_goals(np.arange(self.num_envs))

    def _cond(self, target: np.ndarray, on: np.ndarray) -> np.ndarray:
        c = np.empty((self.num_envs, COND_DIM), dtype=np.float32)
        c[:, 0:2] = self.cells
        c[:, 2:4] = target
        c[:, 4] = on
        return c

    # ------------------------------------------------------------------ the loop

    def _propose(self) -> None:
        """New sub-goals for the worlds where one is due (policy while a goal is active)."""
        due = self.mech.due
        if not due.any():
            return
        ids = np.flatnonzero(due)
        masks = self.geometry.window_mask(self.structure[ids], self.cells[ids])
        actions = np.empty(ids.size, dtype=np.int64)
        by_policy = self.mech.goal_active[ids]
        if by_policy.any():
            pol = ids[by_policy]
            cond = self._cond(self.mech.goal, np.ones(self.num_envs))[pol]
            out = self.high.act(self.obs[pol], cond, masks[by_policy], self.gen, self.greedy_high)
            a = out.action.numpy()
            actions[by_policy] = a
            if self.learn:
                self.decisions.start(
                    pol, self.obs[pol], cond, masks[by_policy], a,
                    out.log_prob.numpy(), out.value.numpy(),
                )  # fmt: skip
        if (~by_policy).any():
            actions[~by_policy] = self.geometry.random_actions(masks[~by_policy], self.rng)
        self.mech.propose(ids, self.cells[ids], actions)

    def collect(self, progress: float = 0.0) -> TwoLevelResult:
        """Run ``num_steps`` steps of every world; ``progress`` drives the goal schedule. The
        high level remembers its value maps during the rollout (its ``demo_cache()``)."""
        with self.high.demo_cache():
            return self._collect(progress)

    def _collect(self, progress: float) -> TwoLevelResult:
        self.progress = float(progress)
        T, n = self.num_steps, self.num_envs
        learn = self.learn
        if learn:
            obs_buf = np.empty((T, *self.obs.shape), dtype=self.obs.dtype)
            cond_buf = np.empty((T, n, COND_DIM), dtype=np.float32)
            act_buf = np.empty((T, n), dtype=np.int64)
            logp_buf = np.empty((T, n), dtype=np.float32)
            val_buf = np.empty((T, n), dtype=np.float32)
            rew_buf = np.empty((T, n), dtype=np.float32)
            term_buf = np.empty((T, n), dtype=bool)
        finished: list[FinishedEpisode] = []
        self.finished_goals = []
        subgoals = reached = 0
        for t in range(T):
            self._propose()
            cond = self._cond(self.mech.subgoal, np.ones(n))
            out = self.low.act(self.obs, cond, None, self.gen, self.greedy_low)
            actions = out.action.numpy()
            if learn:
                obs_buf[t] = self.obs
                cond_buf[t] = cond
                act_buf[t] = actions
                logp_buf[t] = out.log_prob.numpy()
                val_buf[t] = out.value.numpy()
            obs, reward, terminated, truncated, info = self.env.step(actions)
            reward = np.asarray(reward, dtype=np.float32)
            done = np.logical_or(terminated, truncated)
            final_emb = np.asarray(info["final_embedding"], dtype=np.float32)
            st = self.mech.step(
                cells_from_embedding(final_emb, self.height, self.width), reward, done
            )
            self.goal_hit |= st.goal_reached
            subgoals += int(st.subgoal_done.sum())
            reached += int(st.reached.sum())
            if learn:
                rew_buf[t] = st.low_reward
                term_buf[t] = st.subgoal_done
                # a decision ends the high level's episode when the goal is reached or the
                # world's episode is over (the time limit ends the task, as in the flat agent)
                self.decisions.step(st.high_reward, st.subgoal_done, st.goal_reached | done)
            final_obs = info.get("final_obs", obs) if self.record_obs else None
            self.recorder.append(actions, reward, final_emb, final_obs)
            self.obs = obs
            self.emb = np.asarray(info["embedding"], dtype=np.float32)
            self.cells = cells_from_embedding(self.emb, self.height, self.width)
            if done.any():
                ids = np.flatnonzero(done)
                finished.extend(self._finish(ids))
                self.structure[ids] = np.asarray(info["maze_id"])[ids]
                self.recorder.start(ids, self.emb[ids], obs[ids] if self.record_obs else None)
                self._new_goals(ids)
        low = high = None
        if learn:
            last = self.low.value(self.obs, self._cond(self.mech.subgoal, np.ones(n)), None)
            low = LowRollout(
                obs_buf, cond_buf, act_buf, logp_buf, val_buf, rew_buf, term_buf,
                last.numpy().astype(np.float32),
            )  # fmt: skip
            high = self._high_batch()
        return TwoLevelResult(low, high, finished, T * n, subgoals, reached)

    def _high_batch(self) -> HighBatch | None:
        rows = self.decisions.take_finished()
        if not rows:
            return None
        env = np.array([r["env"] for r in rows], dtype=np.int64)
        # the value after each world's last finished decision: its pending successor's, or
        # V of the state now (the successor starts at the next step, with these weights)
        next_v = np.zeros(len(rows), dtype=np.float32)
        need = []
        for e in np.unique(env).tolist():
            j = int(np.flatnonzero(env == e)[-1])
            if rows[j]["terminal"]:
                continue
            v = self.decisions.next_value(e)
            if v is None:
                need.append((j, e))
            else:
                next_v[j] = v
        if need:
            js, es = (np.array(x) for x in zip(*need, strict=True))
            masks = self.geometry.window_mask(self.structure[es], self.cells[es])
            cond = self._cond(self.mech.goal, np.ones(self.num_envs))[es]
            next_v[js] = self.high.value(self.obs[es], cond, masks).numpy()
        values = np.array([r["value"] for r in rows], dtype=np.float32)
        adv, ret = decision_gae(
            env,
            np.array([r["reward"] for r in rows], dtype=np.float64),
            values,
            np.array([r["duration"] for r in rows]),
            np.array([r["terminal"] for r in rows]),
            next_v,
            self.gamma,
            self.lam,
        )
        return HighBatch(
            obs=np.stack([r["obs"] for r in rows]),
            cond=np.stack([r["cond"] for r in rows]),
            mask=np.stack([r["mask"] for r in rows]),
            actions=np.array([r["action"] for r in rows], dtype=np.int64),
            log_probs=np.array([r["log_prob"] for r in rows], dtype=np.float32),
            values=values,
            advantages=adv,
            returns=ret,
        )

    def _finish(self, ids: np.ndarray) -> list[FinishedEpisode]:
        out = []
        for i in ids.tolist():
            ep, _ = self.recorder.episode(i)
            had = bool(self.had_goal[i])
            self.finished_goals.append(self.episode_goal[i].copy())
            out.append(
                FinishedEpisode(
                    episode=ep,
                    hidden=None,
                    env_return=float(self.recorder.returns[i]),
                    exploit=bool(self.exploit[i]),
                    demo_len=1 if had else 0,
                    success_ratio=float(self.goal_hit[i]) if had else float("nan"),
                    env_id=int(i),
                    structure=int(self.structure[i]),
                )
            )
        episodes: list[Episode] = [fe.episode for fe in out]
        for sink in self.sinks:
            sink.add_episodes(episodes)
        return out

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict[str, Any]:
        """Everything that lives across rollouts except the networks and the buffer."""
        return {
            "env": env_state(self.env),
            "mech": self.mech.state_dict(),
            "decisions": self.decisions.state_dict(),
            "recorder": self.recorder.state_dict(),
            "obs": self.obs.copy(),
            "emb": self.emb.copy(),
            "cells": self.cells.copy(),
            "structure": self.structure.copy(),
            "progress": float(self.progress),
            "exploit": self.exploit.copy(),
            "had_goal": self.had_goal.copy(),
            "goal_hit": self.goal_hit.copy(),
            "episode_goal": self.episode_goal.copy(),
            "gen": self.gen.get_state(),
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        load_env_state(self.env, state["env"])
        self.mech.load_state_dict(state["mech"])
        self.decisions.load_state_dict(state["decisions"])
        self.recorder.load_state_dict(state["recorder"])
        for k in (
            "obs",
            "emb",
            "cells",
            "structure",
            "exploit",
            "had_goal",
            "goal_hit",
            "episode_goal",
        ):
            setattr(self, k, np.asarray(state[k]).copy())
        self.progress = float(state["progress"])
        self.gen.set_state(state["gen"])
        restore_generator(self.rng, state["rng"], "collector.rng")

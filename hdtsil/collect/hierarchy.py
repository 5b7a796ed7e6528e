"""The hierarchical agent's pieces for the one collector (:mod:`hdtsil.collect.collector`): the
long-term goal source, the two-level controller, the sub-goal reward and the high level's
decisions. The design is in docs/hierarchy.md.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import torch
from gymnasium import spaces

from hdtsil.collect.control import Condition, ControlStep, EpisodeStarts, Followed, StepOutcome
from hdtsil.collect.subgoals import (
    SubgoalGeometry,
    SubgoalMechanics,
    SubgoalStep,
    cells_from_embedding,
)
from hdtsil.nets.hier import COND_DIM, Level
from hdtsil.state.plain import StateError, check_stamp, restore_generator, stamp

__all__ = [
    "GOAL_MODES",
    "Decisions",
    "GoalSource",
    "OwnGoal",
    "SubgoalReward",
    "TwoLevelController",
    "greedy_levels",
    "greedy_mode",
    "visible_cells",
]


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


def goal_condition(cells: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(N, 5) float32 condition of a level: agent cells, target cells (the long-term goal or
    the sub-goal), 1."""
    c = np.empty((len(cells), COND_DIM), dtype=np.float32)
    c[:, 0:2] = cells
    c[:, 2:4] = targets
    c[:, 4] = 1.0
    return c


# ----------------------------------------------------------------------------- goal source


GOAL_MODES = ("buffer", "buffer_gold", "own", "given", "memory")
"""Where a :class:`GoalSource` takes the long-term goals from."""


class OwnGoal:
    """The own long-term goal of an episode on any structure: the reachable cell of its first
    frame that the goal network scores best (a learned scorer, :class:`hdtsil.nets.hier.
    GoalNet`; reachability by the observation's wall rule, :meth:`SubgoalGeometry.reachable`).
    The agent's own cell is never its goal; ties go to the first cell in row-major order.

    Args:
        scores: frames (k, H*s, W*s, 3) -> (k, H, W) scores (the goal network's).
        geometry: the wall rule of the map.
    """

    def __init__(self, scores: Any, geometry: SubgoalGeometry) -> None:
        self.scores = scores
        self.geometry = geometry

    def __call__(self, obs: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(goal cells (k, 2), has goal (k,)) of agents at ``cells`` (k, 2) on frames ``obs``."""
        k = len(cells)
        if k == 0:
            return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=bool)
        reach = self.geometry.reachable(obs, cells)
        reach[np.arange(k), cells[:, 0], cells[:, 1]] = False
        sc = np.asarray(self.scores(obs), dtype=np.float64).reshape(k, -1)
        sc = np.where(reach.reshape(k, -1), sc, -np.inf)
        best = sc.argmax(axis=1)
        goals = np.stack(np.divmod(best, self.geometry.width), axis=1).astype(np.int64)
        return goals, reach.reshape(k, -1).any(axis=1)


class GoalSource:
    """Long-term goals of the episodes and the sub-goal mechanics of the N worlds (a
    :class:`~hdtsil.collect.control.ConditionSource`).

    ``mode`` (:data:`GOAL_MODES`):

    - ``buffer`` (training): the buffer draws, within the episode's structure group, an entry
      by the exploit/explore rule of Alg. 2 at ``progress``; the goal is its end cell. No
      entry yet for the structure: no goal (the hierarchy explores).
    - ``buffer_gold`` (training, the rule before the own-goal agent): as ``buffer``, but an
      exploitation draw of a trajectory that found the gold (total >= ``gold_reward``) aims at
      this episode's gold, found in the observation by ``gold_color``.
    - ``own`` (evaluation): the goal is ``picker(first frames, start cells)`` (:class:`OwnGoal`);
      the buffer is never read.
    - ``given`` (evaluation, navigation with a given goal): the gold's cell as the observation
      shows it (``gold_color``); the buffer is never read.
    - ``memory`` (evaluation with a test-time memory, :meth:`HierarchicalDTSIL.
      evaluate_memory`): as ``buffer`` (Alg. 2 at ``progress``, or with exploitation
      probability ``exploit_prob`` when given), and where the buffer holds no entry for the
      structure yet, the goal is ``picker``'s (the own goal).

    Each env step is accounted by the :class:`SubgoalMechanics` (its ``SubgoalStep`` is the
    step's ``StepOutcome.scored``); the two-level controller proposes the sub-goals into the
    same mechanics.
    """

    def __init__(
        self,
        buffer: Any,
        mechanics: SubgoalMechanics,
        mode: str = "buffer",
        *,
        gold_color: Sequence[int] | None = None,
        gold_reward: float = 10.0,
        picker: Any = None,
        exploit_prob: float | None = None,
    ) -> None:
        if mode not in GOAL_MODES:
            raise ValueError(f"GoalSource: mode must be one of {GOAL_MODES}, got {mode!r}")
        if mode in ("buffer", "buffer_gold", "memory") and buffer is None:
            raise ValueError(f"GoalSource: mode {mode!r} draws goals from a buffer; none given")
        if mode in ("buffer_gold", "given") and gold_color is None:
            raise ValueError(f"GoalSource: mode {mode!r} reads the gold's colour; none given")
        if mode in ("own", "memory") and picker is None:
            raise ValueError(f"GoalSource: mode {mode!r} needs the goal picker (OwnGoal)")
        if exploit_prob is not None and mode != "memory":
            raise ValueError(f"GoalSource: exploit_prob is for mode 'memory', not {mode!r}")
        self.buffer = buffer
        self.mech = mechanics
        self.mode = mode
        self.height, self.width = mechanics.geometry.height, mechanics.geometry.width
        self.gold_color = None if gold_color is None else tuple(int(c) for c in gold_color)
        self.gold_reward = float(gold_reward)
        self.picker = picker
        self.exploit_prob = exploit_prob
        n = mechanics.num_envs
        self.exploit = np.zeros(n, dtype=bool)
        self.had_goal = np.zeros(n, dtype=bool)
        self.goal_hit = np.zeros(n, dtype=bool)
        self.episode_goal = np.zeros((n, 2), dtype=np.int64)
        """(N, 2) the long-term goal each running episode started with."""

    @property
    def zero_shot(self) -> bool:
        """Goals without the buffer (an evaluation's)."""
        return self.mode in ("own", "given")

    def draw(
        self, start_emb: np.ndarray, obs: np.ndarray, progress: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(goal cells (k, 2), has goal (k,), exploit (k,)) for k starting episodes."""
        k = len(start_emb)
        if self.mode == "own":
            cells = cells_from_embedding(start_emb, self.height, self.width)
            goals, has = self.picker(obs, cells)
            return goals, has, np.ones(k, dtype=bool)
        if self.mode == "given":
            gold = visible_cells(obs, self.gold_color, self.height, self.width)
            return gold, (gold >= 0).all(axis=1), np.ones(k, dtype=bool)
        relabel = self.mode == "buffer_gold"
        gold = visible_cells(obs, self.gold_color, self.height, self.width) if relabel else None
        demos = self.buffer.sample(
            k, progress, start_embeddings=start_emb, exploit_prob=self.exploit_prob
        )
        goals = np.zeros((k, 2), dtype=np.int64)
        has = np.zeros(k, dtype=bool)
        exploit = np.zeros(k, dtype=bool)
        empty = np.array([d.is_zero for d in demos], dtype=bool)
        if self.mode == "memory" and empty.any():  # nothing stored yet: the own goal
            cells = cells_from_embedding(start_emb[empty], self.height, self.width)
            goals[empty], has[empty] = self.picker(obs[empty], cells)
            exploit[empty] = True
        for i, d in enumerate(demos):
            if d.is_zero:
                continue
            exploit[i] = d.exploit
            if (
                gold is not None and d.exploit and d.total_reward >= self.gold_reward
                and (gold[i] >= 0).all()
            ):  # fmt: skip
                goals[i] = gold[i]
            else:
                goals[i] = cells_from_embedding(d.embeddings[-1], self.height, self.width)
            has[i] = True
        return goals, has, exploit

    def start(self, starts: EpisodeStarts, progress: float) -> np.ndarray:
        """Goals for the episodes starting in ``starts.ids``; returns their cells (k, 2)."""
        ids = starts.ids
        goals, has, exploit = self.draw(starts.emb, starts.obs, progress)
        self.set_goals(ids, goals, has, exploit)
        return goals

    def set_goals(
        self, ids: np.ndarray, goals: np.ndarray, has: np.ndarray, exploit: np.ndarray
    ) -> None:
        """Give the episodes of worlds ``ids`` these goals (k, 2) (``has``: (k,) bool)."""
        self.mech.set_goals(ids, goals, has)
        self.episode_goal[ids] = goals
        self.exploit[ids] = exploit
        self.had_goal[ids] = has
        self.goal_hit[ids] = False

    def condition(self) -> Condition:
        return Condition(None, None, goal=self.mech.goal, goal_active=self.mech.goal_active)

    def step(self, final_emb: np.ndarray, env_reward: np.ndarray, ended: np.ndarray) -> SubgoalStep:
        """Account for one env step (``final_emb``: where it arrived, also where an episode
        ended)."""
        cells = cells_from_embedding(final_emb, self.height, self.width)
        st = self.mech.step(cells, env_reward, ended)
        self.goal_hit |= st.goal_reached
        return st

    def finished(self, ids: np.ndarray) -> Followed:
        """Goal (1) or none (0), reached (1.0) or not, exploit flags and goal cells of the
        episodes ending in ``ids``."""
        return Followed(
            self.had_goal[ids].astype(np.int64),
            self.goal_hit[ids].astype(np.float64),
            self.exploit[ids].copy(),
            self.episode_goal[ids].copy(),
        )

    _FIELDS = ("exploit", "had_goal", "goal_hit", "episode_goal")

    def state_dict(self) -> dict[str, Any]:
        return stamp(
            "GoalSource", 1, mech=self.mech.state_dict(),
            **{k: getattr(self, k).copy() for k in self._FIELDS},
        )  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        state = check_stamp(state, "GoalSource", 1, "goals")
        self.mech.load_state_dict(state["mech"])
        for k in self._FIELDS:
            mine, theirs = getattr(self, k), np.asarray(state[k])
            if theirs.shape != mine.shape:
                raise StateError(f"goals.{k}: shape {theirs.shape}, expected {mine.shape}")
            setattr(self, k, theirs.astype(mine.dtype).copy())


class SubgoalReward:
    """The low level's learning reward: ``reach_reward`` on the step that reaches its sub-goal
    (the goal source's ``SubgoalStep.low_reward``)."""

    def __call__(self, step: StepOutcome) -> np.ndarray:
        if not isinstance(step.scored, SubgoalStep):
            raise ValueError("SubgoalReward needs a goal source (no sub-goal step given)")
        return step.scored.low_reward

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


# ----------------------------------------------------------------------------- decisions


class Decisions(NamedTuple):
    """The high level's decisions that finished in a rollout, K of them in the order they
    started; a decision belongs to the rollout in which it ends."""

    env: np.ndarray
    """(K,) int64 world of each decision."""
    obs: np.ndarray
    """(K, H*s, W*s, 3) map at the decision."""
    goal: np.ndarray
    """(K, 5) float32 the high level's condition: agent cell, long-term goal cell, 1."""
    mask: np.ndarray
    """(K, W2) bool valid sub-goals."""
    actions: np.ndarray
    """(K,) int64 window actions (the sub-goals proposed)."""
    log_probs: np.ndarray
    """(K,) float32 log pi(a) under the policy that proposed."""
    values: np.ndarray
    """(K,) float32 V at the decision."""
    rewards: np.ndarray
    """(K,) float64 sum of the high-level rewards of the decision's steps."""
    durations: np.ndarray
    """(K,) int64 steps the sub-goal lasted."""
    terminal: np.ndarray
    """(K,) bool the decision ended the high level's episode (goal reached, episode over)."""
    next_values: np.ndarray
    """(K,) float32 V of the decision after each world's last finished one (its pending
    successor's, or V of the state after the rollout; 0 after a terminal one and elsewhere)."""
    subgoals: int = 0
    """Sub-goals that ended in the rollout, whoever proposed them."""
    subgoals_reached: int = 0
    """Of them, reached."""


class DecisionLog:
    """The high level's decisions in flight (at most one per world) and finished, as arrays."""

    _LIVE = ("live", "seq", "obs", "goal", "mask", "action", "log_prob", "value", "reward",
             "duration")  # fmt: skip

    def __init__(
        self, num_envs: int, obs_shape: tuple[int, ...], obs_dtype: Any, num_actions: int
    ) -> None:
        n = int(num_envs)
        self.live = np.zeros(n, dtype=bool)
        self.seq = np.zeros(n, dtype=np.int64)
        """Start order of each world's decision in flight."""
        self.obs = np.zeros((n, *obs_shape), dtype=obs_dtype)
        self.goal = np.zeros((n, COND_DIM), dtype=np.float32)
        self.mask = np.zeros((n, int(num_actions)), dtype=bool)
        self.action = np.zeros(n, dtype=np.int64)
        self.log_prob = np.zeros(n, dtype=np.float32)
        self.value = np.zeros(n, dtype=np.float32)
        self.reward = np.zeros(n, dtype=np.float64)
        self.duration = np.zeros(n, dtype=np.int64)
        self.next_seq = 0
        self.done: list[dict[str, np.ndarray]] = []
        """Decisions finished since the last :meth:`take`, in chunks (one per step)."""

    def start(
        self,
        envs: np.ndarray,
        obs: np.ndarray,
        goal: np.ndarray,
        mask: np.ndarray,
        actions: np.ndarray,
        log_probs: np.ndarray,
        values: np.ndarray,
    ) -> None:
        """Decisions taken in worlds ``envs`` (k,), in that order."""
        self.live[envs] = True
        self.seq[envs] = self.next_seq + np.arange(len(envs))
        self.next_seq += len(envs)
        self.obs[envs] = obs
        self.goal[envs] = goal
        self.mask[envs] = mask
        self.action[envs] = actions
        self.log_prob[envs] = log_probs
        self.value[envs] = values
        self.reward[envs] = 0.0
        self.duration[envs] = 0

    def step(self, rewards: np.ndarray, ended: np.ndarray, terminal: np.ndarray) -> None:
        """One env step of every world: the decisions in flight add their reward and a step;
        those whose sub-goal ``ended`` finish (``terminal``: they end the high level's
        episode)."""
        live = self.live
        self.reward[live] += rewards[live]
        self.duration[live] += 1
        fin = np.flatnonzero(live & ended)
        if fin.size:
            chunk = {k: getattr(self, k)[fin] for k in self._LIVE[1:]}
            chunk["env"] = fin
            chunk["terminal"] = np.asarray(terminal, dtype=bool)[fin]
            self.done.append(chunk)
            self.live[fin] = False

    def take(self) -> dict[str, np.ndarray]:
        """The finished decisions (removed), in start order, as arrays of K rows."""
        none = {k: getattr(self, k)[:0] for k in self._LIVE[1:]}
        none["env"] = np.zeros(0, dtype=np.int64)
        none["terminal"] = np.zeros(0, dtype=bool)
        rows = {k: np.concatenate([v, *(c[k] for c in self.done)]) for k, v in none.items()}
        self.done = []
        order = np.argsort(rows["seq"], kind="stable")
        return {k: v[order] for k, v in rows.items()}

    def state_dict(self) -> dict[str, Any]:
        return stamp(
            "DecisionLog", 1, next_seq=int(self.next_seq), done=[dict(c) for c in self.done],
            **{k: getattr(self, k).copy() for k in self._LIVE},
        )  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        state = check_stamp(state, "DecisionLog", 1, "decisions")
        for k in self._LIVE:
            mine, theirs = getattr(self, k), np.asarray(state[k])
            if theirs.shape != mine.shape or theirs.dtype != mine.dtype:
                raise StateError(
                    f"decisions.{k}: {theirs.dtype} {theirs.shape} in the state, expected "
                    f"{mine.dtype} {mine.shape}"
                )
            setattr(self, k, theirs.copy())
        self.next_seq = int(state["next_seq"])
        self.done = [{k: np.asarray(v).copy() for k, v in c.items()} for c in state["done"]]


# ----------------------------------------------------------------------------- controller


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


class TwoLevelController:
    """The hierarchy as the collector's controller (a
    :class:`~hdtsil.collect.control.Controller`).

    Before each step, every world whose sub-goal is due gets a new one: proposed by the high
    level while its long-term goal is active (the step's ``Condition.goal``), else drawn
    uniformly among the valid window cells; the proposals go into the goal source's
    :class:`SubgoalMechanics`. The low level then acts toward its sub-goal; the step's
    ``ControlStep.subgoal`` is the low level's condition, recorded in the rollout. After the
    step (:meth:`observe`) the high level's decisions in flight take the step's high-level
    reward and finish with their sub-goal; :meth:`decisions` hands the finished ones to the
    collector's result.

    Args:
        high, low: the level networks.
        geometry: sub-goal windows and their valid cells (read off the observed map).
        mechanics: the goal source's sub-goal mechanics of the env's N worlds.
        obs_space: the env's single observation space (the decisions keep the maps).
        torch_seed: the levels' sampler (one torch generator for both).
        random_seed: the uniform sub-goals' numpy generator.
        learns: record the decisions and the rollout (False for evaluation).
        deterministic: the levels that take their most probable action instead of sampling:
            ``True`` or ``"both"``, ``"low"`` or ``"high"`` (:func:`greedy_levels`).
    """

    hidden_size = 0
    sees_condition = False

    def __init__(
        self,
        high: Level,
        low: Level,
        geometry: SubgoalGeometry,
        mechanics: SubgoalMechanics,
        obs_space: spaces.Space,
        torch_seed: int,
        random_seed: int,
        learns: bool = True,
        deterministic: bool | str = False,
    ) -> None:
        self.high = high
        self.low = low
        self.geometry = geometry
        self.mech = mechanics
        self.obs_shape = tuple(obs_space.shape)
        self.obs_dtype = obs_space.dtype
        self.learns = bool(learns)
        self.greedy_high, self.greedy_low = greedy_levels(deterministic)
        self.height, self.width = geometry.height, geometry.width
        self.gen = torch.Generator(device=low.device).manual_seed(int(torch_seed))
        self.rng = np.random.default_rng(int(random_seed))
        self.num_envs = 0
        self.structure = np.zeros(0, dtype=np.int64)
        """Unused (-1), kept in the state for the checkpoints of earlier versions."""
        self.log = DecisionLog(0, self.obs_shape, self.obs_dtype, geometry.num_actions)
        self.subgoals = self.reached = 0

    @property
    def device(self) -> torch.device:
        return self.low.device

    @property
    def hidden(self) -> torch.Tensor:
        return torch.zeros(self.num_envs, 0)

    def start(self, num_envs: int) -> None:
        self.num_envs = n = int(num_envs)
        self.structure = np.full(n, -1, dtype=np.int64)
        self.log = DecisionLog(n, self.obs_shape, self.obs_dtype, self.geometry.num_actions)

    def rollout(self) -> contextlib.AbstractContextManager[None]:
        """Around a rollout: the high level remembers its value maps (weights do not change)."""
        return self.high.demo_cache()

    def on_new_demos(self, starts: EpisodeStarts, demos: Sequence[Any]) -> None:
        pass  # nothing of the env's structure is read: the masks come from the observation

    def on_step(self, t_in_episode: np.ndarray) -> None:
        pass

    def _propose(self, obs: np.ndarray, cells: np.ndarray, cond: Condition) -> None:
        """New sub-goals for the worlds where one is due (policy while a goal is active)."""
        due = self.mech.due
        if not due.any():
            return
        ids = np.flatnonzero(due)
        masks = self.geometry.window_mask(obs[ids], cells[ids])
        actions = np.empty(ids.size, dtype=np.int64)
        by_policy = cond.goal_active[ids]
        if by_policy.any():
            pol = ids[by_policy]
            goal = goal_condition(cells, cond.goal)[pol]
            out = self.high.act(obs[pol], goal, masks[by_policy], self.gen, self.greedy_high)
            a = out.action.cpu().numpy()
            actions[by_policy] = a
            if self.learns:
                self.log.start(
                    pol, obs[pol], goal, masks[by_policy], a,
                    out.log_prob.cpu().numpy(), out.value.cpu().numpy(),
                )  # fmt: skip
        if (~by_policy).any():
            actions[~by_policy] = self.geometry.random_actions(masks[~by_policy], self.rng)
        self.mech.propose(ids, cells[ids], actions)

    def act(
        self, obs: np.ndarray | None, emb: np.ndarray, cond: Condition, reset: np.ndarray
    ) -> ControlStep:
        assert obs is not None, "the levels observe the map"
        cells = cells_from_embedding(emb, self.height, self.width)
        self._propose(obs, cells, cond)
        sub = goal_condition(cells, self.mech.subgoal)
        out = self.low.act(obs, sub, None, self.gen, self.greedy_low)
        return ControlStep(
            out.action.cpu().numpy(), out.log_prob.cpu().numpy(), out.value.cpu().numpy(),
            subgoal=sub,
        )  # fmt: skip

    def value(
        self, obs: np.ndarray | None, emb: np.ndarray, cond: Condition, reset: np.ndarray
    ) -> np.ndarray:
        """V of the low level under each world's current sub-goal."""
        sub = goal_condition(cells_from_embedding(emb, self.height, self.width), self.mech.subgoal)
        return self.low.value(obs, sub, None).cpu().numpy().astype(np.float32)

    def observe(self, outcome: StepOutcome) -> np.ndarray:
        """The step's sub-goal account: decisions in flight take its high-level reward and
        finish with their sub-goal (a decision ends the high level's episode when the goal
        is reached or the world's episode is over). Returns where sub-goals ended."""
        st: SubgoalStep = outcome.scored
        self.subgoals += int(st.subgoal_done.sum())
        self.reached += int(st.reached.sum())
        if self.learns:
            self.log.step(st.high_reward, st.subgoal_done, st.goal_reached | outcome.ended)
        return st.subgoal_done

    def decisions(self, obs: np.ndarray | None, emb: np.ndarray, cond: Condition) -> Decisions:
        """The decisions finished since the last call, with the value that follows each
        world's last one (computed with the weights of this rollout)."""
        rows = self.log.take()
        env = rows["env"]
        k = len(env)
        next_v = np.zeros(k, dtype=np.float32)
        if k:
            # each world's last finished decision: its pending successor's value, or V now
            worlds, first_rev = np.unique(env[::-1], return_index=True)
            last = k - 1 - first_rev
            go_on = ~rows["terminal"][last]
            pending = go_on & self.log.live[worlds]
            next_v[last[pending]] = self.log.value[worlds[pending]]
            need = go_on & ~self.log.live[worlds]
            if need.any():
                assert obs is not None
                es, js = worlds[need], last[need]
                cells = cells_from_embedding(emb[es], self.height, self.width)
                masks = self.geometry.window_mask(obs[es], cells)
                goal = goal_condition(cells, cond.goal[es])
                next_v[js] = self.high.value(obs[es], goal, masks).cpu().numpy()
        out = Decisions(
            env=env.astype(np.int64), obs=rows["obs"], goal=rows["goal"], mask=rows["mask"],
            actions=rows["action"], log_probs=rows["log_prob"], values=rows["value"],
            rewards=rows["reward"], durations=rows["duration"], terminal=rows["terminal"],
            next_values=next_v, subgoals=self.subgoals, subgoals_reached=self.reached,
        )  # fmt: skip
        self.subgoals = self.reached = 0
        return out

    def state_dict(self) -> dict[str, Any]:
        return {
            "gen": self.gen.get_state(),
            "rng": self.rng.bit_generator.state,
            "structure": self.structure.copy(),
            "decisions": self.log.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.gen.set_state(state["gen"])
        restore_generator(self.rng, state["rng"], "controller.rng")
        structure = np.asarray(state["structure"], dtype=np.int64)
        if structure.shape != self.structure.shape:
            raise StateError(
                f"controller.structure: shape {structure.shape}, expected {self.structure.shape}"
            )
        self.structure = structure.copy()
        self.log.load_state_dict(state["decisions"])


def from_two_level_state(state: dict[str, Any], num_actions: int) -> dict[str, Any]:
    """The collector state of a hierarchical checkpoint written by the former two-level
    collector (keys ``mech``, ``decisions``, ``cells``, ...), as the one collector over
    :class:`TwoLevelController` and :class:`GoalSource` holds it (``num_actions``: the high
    level's window size)."""
    n = len(np.asarray(state["structure"]))
    old = state["decisions"]
    rows, pending = old["rows"], np.asarray(old["pending"], dtype=np.int64)
    obs = np.asarray(state["obs"])
    log = DecisionLog(n, obs.shape[1:], obs.dtype, num_actions)
    for e in np.flatnonzero(pending >= 0).tolist():
        r = rows[int(pending[e])]
        log.live[e], log.seq[e] = True, int(pending[e])
        log.obs[e], log.goal[e], log.mask[e] = r["obs"], r["cond"], r["mask"]
        log.action[e], log.log_prob[e], log.value[e] = r["action"], r["log_prob"], r["value"]
        log.reward[e], log.duration[e] = r["reward"], r["duration"]
    log.next_seq = len(rows)
    mech = {k: np.asarray(v).copy() for k, v in state["mech"].items()}
    goals = stamp(
        "GoalSource", 1, mech=mech,
        **{k: np.asarray(state[k]).copy() for k in GoalSource._FIELDS},
    )  # fmt: skip
    return {
        "env": state["env"],
        "demos": goals,
        "controller": {
            "gen": state["gen"],
            "rng": state["rng"],
            "structure": np.asarray(state["structure"], dtype=np.int64).copy(),
            "decisions": log.state_dict(),
        },
        "reward": {},
        "recorder": state["recorder"],
        "obs": obs.copy(),
        "emb": np.asarray(state["emb"], dtype=np.float32).copy(),
        "reset": ~np.asarray(mech["active"], dtype=bool),  # reset exactly where one is due
        "structure": np.asarray(state["structure"], dtype=np.int64).copy(),
        "progress": float(state["progress"]),
    }

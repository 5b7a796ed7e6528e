"""What acts in the collector and what it learns from: controllers, condition sources (the
demo source), learning rewards, and the records they exchange with the collector
(:class:`Condition`, :class:`ControlStep`, :class:`EpisodeStarts`, :class:`StepOutcome`,
:class:`Followed`). docs/interfaces.md lists them; the hierarchy's are in
:mod:`hdtsil.collect.hierarchy`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from typing import Any, Literal, NamedTuple, Protocol

import numpy as np
import torch
from gymnasium import spaces

from hdtsil.collect.imitation import DemoFollower, StepResult
from hdtsil.embedding import EmbeddingSpec
from hdtsil.state.plain import StateError, restore_generator


class Condition(NamedTuple):
    """What a step is conditioned on, for all N envs: a demonstration part (a demo source), a
    long-term goal (a goal source), or nothing."""

    demo: np.ndarray | None
    """(N, m+1, D) float32 demo part shown to the policy, or None."""
    mask: np.ndarray | None
    """(N, m+1) bool mask of ``demo``."""
    goal: np.ndarray | None = None
    """(N, 2) int64 long-term goal cells (row, col), or None."""
    goal_active: np.ndarray | None = None
    """(N,) bool the goal is set and not reached yet in the episode, or None."""


NO_CONDITION = Condition(None, None)


class EpisodeStarts(NamedTuple):
    """The episodes starting in k envs, as a demo source and a controller see them."""

    ids: np.ndarray
    """(k,) indices of the envs."""
    emb: np.ndarray
    """(k, D) float32 first embeddings e_0."""
    obs: np.ndarray
    """(k, ...) first observations o_0."""
    structure: np.ndarray
    """(k,) int64 ``info["maze_id"]`` (the structure's index in the env), -1 without one."""


class Followed(NamedTuple):
    """What a demo source says of the episodes ending in k envs."""

    length: np.ndarray
    """(k,) int64 L of the demonstration followed (a goal source: 1 with a goal, 0 without)."""
    success: np.ndarray
    """(k,) float64 fraction u / L followed (a goal source: 1.0 if the goal was reached)."""
    exploit: np.ndarray
    """(k,) bool the demonstration (or goal) was an exploitation draw."""
    goal: np.ndarray | None = None
    """(k, 2) int64 long-term goal cell each episode started with (a goal source), else None."""
    concatenated: np.ndarray | None = None
    """(k,) bool the demonstration was an Alg. 5 concatenation (a demo source), else None."""


class ControlStep(NamedTuple):
    """A controller's output for one step of N envs."""

    actions: np.ndarray
    """(N,) int64 or (N, A) float32 actions."""
    log_prob: np.ndarray | None
    """(N,) float32 log pi(a_t), None for a controller that does not learn."""
    value: np.ndarray | None
    """(N,) float32 V(s_t), None for a controller that does not learn."""
    acted: np.ndarray | None = None
    """(N,) bool: the policy chose the action (the PPO policy loss counts the step); None
    when it chose every one."""
    subgoal: np.ndarray | None = None
    """(N, 5) float32 the low level's condition at this step (two-level controller: agent
    cell, sub-goal cell, 1); None for a one-level controller."""


# ----------------------------------------------------------------------------- controllers


class Controller(Protocol):
    """Picks actions for N envs; recurrent state, if any, lives in the controller."""

    learns: bool
    """Whether the collector records a PPO rollout from this controller."""
    hidden_size: int
    """Width of the recurrent state (0 when there is none)."""
    sees_condition: bool
    """Whether the demo part is an input (the collector then records it in the rollout)."""
    device: torch.device
    """Where the controller's tensors live (the collector exchanges numpy with the envs)."""

    def start(self, num_envs: int) -> None: ...
    def rollout(self) -> contextlib.AbstractContextManager[None]: ...
    def act(
        self, obs: np.ndarray | None, emb: np.ndarray, cond: Condition, reset: np.ndarray
    ) -> ControlStep: ...
    def value(
        self, obs: np.ndarray | None, emb: np.ndarray, cond: Condition, reset: np.ndarray
    ) -> np.ndarray: ...
    def on_new_demos(self, starts: EpisodeStarts, demos: Sequence[Any]) -> None: ...
    def on_step(self, t_in_episode: np.ndarray) -> None: ...
    def observe(self, outcome: StepOutcome) -> np.ndarray | None:
        """After the env step: returns (N,) bool where the learning level's episode ended
        although the env's goes on (the low level's sub-goals), None when it ends with the
        env's."""
        ...

    def decisions(self, obs: np.ndarray | None, emb: np.ndarray, cond: Condition) -> Any:
        """At the end of a rollout: the upper level's finished decisions (two-level
        controller), None for a one-level controller."""
        ...

    @property
    def hidden(self) -> torch.Tensor: ...
    def state_dict(self) -> dict[str, Any]: ...
    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class PolicyController:
    """Acts with a recurrent policy (:class:`hdtsil.nets.TrajectoryPolicy` or alike).

    Keeps the recurrent state ``h`` (N, H) on the policy's device and samples actions with its
    own torch generator (or takes the most probable action when ``deterministic``);
    observations are passed only when ``use_obs``.
    """

    learns = True

    def __init__(
        self,
        policy: Any,
        seed: int,
        use_obs: bool,
        sees_condition: bool,
        deterministic: bool = False,
    ) -> None:
        self.policy = policy
        self.deterministic = bool(deterministic)
        self.use_obs = bool(use_obs)
        self.sees_condition = bool(sees_condition)
        self.hidden_size = int(policy.hidden_size)
        self.generator = torch.Generator(device=policy.device).manual_seed(int(seed))
        self.h = torch.zeros(0, self.hidden_size)

    @property
    def device(self) -> torch.device:
        return self.policy.device

    @property
    def hidden(self) -> torch.Tensor:
        """(N, H) recurrent state carried into the next step (before its reset)."""
        return self.h

    def start(self, num_envs: int) -> None:
        self.h = self.policy.initial_state(num_envs)

    def rollout(self) -> contextlib.AbstractContextManager[None]:
        """Around a rollout: the policy keeps its demo encodings between steps."""
        return self.policy.demo_cache()

    def _inputs(self, obs: np.ndarray | None, cond: Condition) -> tuple[Any, Any, Any]:
        if self.sees_condition:
            return (obs if self.use_obs else None), cond.demo, cond.mask
        return (obs if self.use_obs else None), None, None

    def act(
        self, obs: np.ndarray | None, emb: np.ndarray, cond: Condition, reset: np.ndarray
    ) -> ControlStep:
        o, demo, mask = self._inputs(obs, cond)
        out = self.policy.act(
            o,
            emb,
            demo,
            mask,
            reset,
            self.h,
            generator=self.generator,
            deterministic=self.deterministic,
        )
        self.h = out.h
        return ControlStep(
            out.action.cpu().numpy(), out.log_prob.cpu().numpy(), out.value.cpu().numpy()
        )

    def value(
        self, obs: np.ndarray | None, emb: np.ndarray, cond: Condition, reset: np.ndarray
    ) -> np.ndarray:
        o, demo, mask = self._inputs(obs, cond)
        return self.policy.value(o, emb, demo, mask, reset, self.h).cpu().numpy()

    def on_new_demos(self, starts: EpisodeStarts, demos: Sequence[Any]) -> None:
        pass

    def on_step(self, t_in_episode: np.ndarray) -> None:
        pass

    def observe(self, outcome: StepOutcome) -> np.ndarray | None:
        return None

    def decisions(self, obs: np.ndarray | None, emb: np.ndarray, cond: Condition) -> None:
        return None

    def state_dict(self) -> dict[str, Any]:
        return {"h": self.h.detach().cpu().clone(), "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.h = state["h"].clone().to(self.device)
        self.generator.set_state(state["generator"])


class RandomAfterDemoController(PolicyController):
    """The policy while there is a demonstration to follow, uniform random actions once
    nothing is left (the shown part fully masked: the demo completed, or empty): the
    "random exploration" after the demonstration of the paper's Sec. 3.2 / Fig. 2, taken
    literally. The policy still runs on every step (its values, recurrent state and the
    value of every state are those of the policy); the random steps are marked
    ``acted = False`` so PPO leaves them out of its policy loss. Random actions come from a
    numpy generator of their own; with ``hold`` > 1 each env's draw is repeated for ``hold``
    steps (a fresh draw when its random phase starts, on a reset, or when the hold runs out)."""

    def __init__(
        self,
        policy: Any,
        seed: int,
        use_obs: bool,
        sees_condition: bool,
        action_space: spaces.Space,
        random_seed: int,
        deterministic: bool = False,
        hold: int = 1,
    ) -> None:
        super().__init__(policy, seed, use_obs, sees_condition, deterministic)
        if hold < 1:
            raise ValueError(f"RandomAfterDemoController hold must be >= 1, got {hold}")
        self.action_space = action_space
        self.random = np.random.default_rng(random_seed)
        self.hold = int(hold)
        shape, dtype = action_layout(action_space)
        self._held = np.zeros((0, *shape), dtype=dtype)  # (N, ...) the current draw per env
        self._left = np.zeros(0, dtype=np.int64)  # steps it is still held for

    def start(self, num_envs: int) -> None:
        super().start(num_envs)
        self._held = np.zeros((num_envs, *self._held.shape[1:]), dtype=self._held.dtype)
        self._left = np.zeros(num_envs, dtype=np.int64)

    def act(
        self, obs: np.ndarray | None, emb: np.ndarray, cond: Condition, reset: np.ndarray
    ) -> ControlStep:
        step = super().act(obs, emb, cond, reset)
        if cond.mask is None:
            return step
        free = ~np.asarray(cond.mask).any(axis=-1)
        actions = step.actions
        if self.hold > 1:
            self._left[~free | np.asarray(reset, dtype=bool)] = 0  # a new random phase
        if free.any():
            random = random_actions(self.action_space, self.random, len(free))
            if self.hold > 1:
                draw = free & (self._left == 0)
                self._held[draw] = random[draw]
                self._left[draw] = self.hold
                self._left[free] -= 1
                random = self._held
            where = free[:, None] if actions.ndim > 1 else free
            actions = np.where(where, random, actions).astype(actions.dtype)
        return ControlStep(actions, step.log_prob, step.value, acted=~free)

    def state_dict(self) -> dict[str, Any]:
        state = {**super().state_dict(), "random": self.random.bit_generator.state}
        if self.hold > 1:
            state["held"], state["held_left"] = self._held.copy(), self._left.copy()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        restore_generator(self.random, state["random"], "controller.random")
        if "held" in state:
            self._held = np.array(state["held"])
            self._left = np.array(state["held_left"], dtype=np.int64)


def random_actions(space: spaces.Space, rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` uniform draws from a Discrete or Box action space."""
    if isinstance(space, spaces.Discrete):
        return space.start + rng.integers(0, space.n, size=n)
    return rng.uniform(space.low, space.high, size=(n, *space.shape)).astype(np.float32)


class ReplayRandomController:
    """DTRA (Sec. 5.1): the sampled demonstration's stored actions, then uniform random ones.

    At step t of an episode the action is the demo's a_t while t < L (its length), else a
    uniform draw from the action space (numpy generator of its own).
    """

    learns = False
    hidden_size = 0
    sees_condition = False
    device = torch.device("cpu")

    def __init__(self, action_space: spaces.Space, seed: int) -> None:
        self.action_space = action_space
        shape, dtype = action_layout(action_space)
        self.action_shape, self.action_dtype = shape, dtype
        self.random = np.random.default_rng(seed)
        self.num_envs = 0
        self._demo_actions = np.zeros((0, 64, *shape), dtype=dtype)
        self._demo_len = np.zeros(0, dtype=np.int64)
        self._t = np.zeros(0, dtype=np.int64)

    @property
    def hidden(self) -> torch.Tensor:
        return torch.zeros(self.num_envs, 0)

    def start(self, num_envs: int) -> None:
        self.num_envs = n = int(num_envs)
        self._demo_actions = np.zeros((n, 64, *self.action_shape), dtype=self.action_dtype)
        self._demo_len = np.zeros(n, dtype=np.int64)
        self._t = np.zeros(n, dtype=np.int64)

    def rollout(self) -> contextlib.AbstractContextManager[None]:
        return contextlib.nullcontext()

    def on_step(self, t_in_episode: np.ndarray) -> None:
        self._t = t_in_episode

    def observe(self, outcome: StepOutcome) -> np.ndarray | None:
        return None

    def decisions(self, obs: np.ndarray | None, emb: np.ndarray, cond: Condition) -> None:
        return None

    def on_new_demos(self, starts: EpisodeStarts, demos: Sequence[Any]) -> None:
        ids = starts.ids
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

    def _random_actions(self) -> np.ndarray:
        return random_actions(self.action_space, self.random, self.num_envs)

    def act(
        self, obs: np.ndarray | None, emb: np.ndarray, cond: Condition, reset: np.ndarray
    ) -> ControlStep:
        t = self._t
        random = self._random_actions()
        rows = np.arange(self.num_envs)
        stored = self._demo_actions[rows, np.minimum(t, self._demo_actions.shape[1] - 1)]
        replay = t < self._demo_len
        if self.action_shape:
            replay = replay[:, None]
        return ControlStep(np.where(replay, stored, random).astype(self.action_dtype), None, None)

    def value(
        self, obs: np.ndarray | None, emb: np.ndarray, cond: Condition, reset: np.ndarray
    ) -> np.ndarray:
        raise RuntimeError("ReplayRandomController has no value function")

    def state_dict(self) -> dict[str, Any]:
        return {
            "random": self.random.bit_generator.state,
            "demo_actions": self._demo_actions.copy(),
            "demo_len": self._demo_len.copy(),
            "t": np.asarray(self._t).copy(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        restore_generator(self.random, state["random"], "controller.random")
        self._demo_actions = state["demo_actions"].copy()
        self._demo_len = state["demo_len"].copy()
        self._t = state["t"].copy()
        self.num_envs = int(self._demo_len.size)


def action_layout(space: spaces.Space) -> tuple[tuple[int, ...], np.dtype]:
    """Per-env action shape and dtype of a Discrete or 1-D Box space."""
    if isinstance(space, spaces.Discrete):
        return (), np.dtype(np.int64)
    if isinstance(space, spaces.Box) and len(space.shape) == 1:
        return tuple(space.shape), np.dtype(np.float32)
    raise ValueError(f"unsupported action space {space}; need Discrete or a 1-D Box")


# ----------------------------------------------------------------------------- demo sources


class ConditionSource(Protocol):
    """What conditions each episode: a demonstration to follow (:class:`DemoSource`) or a
    long-term goal (:class:`hdtsil.collect.hierarchy.GoalSource`). It draws one for every
    episode that starts, shows the step's :class:`Condition`, accounts each step (the
    imitation reward and part switches; the sub-goal mechanics) and reports on the episodes
    that end."""

    def start(self, starts: EpisodeStarts, progress: float) -> Any: ...
    def condition(self) -> Condition: ...
    def step(self, final_emb: np.ndarray, env_reward: np.ndarray, ended: np.ndarray) -> Any:
        """The account of one env step (``StepOutcome.scored``); it has ``reset_hidden``,
        (N,) bool: the recurrent state resets before the next step."""
        ...

    def finished(self, ids: np.ndarray) -> Followed: ...
    def state_dict(self) -> dict[str, Any]: ...
    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class DemoSource:
    """Demonstrations for every starting episode, tracked by a :class:`DemoFollower`.

    ``start(starts, progress)`` samples from the buffer (Alg. 2 / Alg. 4: explore or exploit by
    the schedule at ``progress``) and hands the demos to the follower;
    :meth:`condition` is the part the policy sees; :meth:`step` scores the state a step
    arrived at (Eq. 1) and says which envs' parts changed.
    """

    def __init__(self, buffer: Any, follower: DemoFollower) -> None:
        self.buffer = buffer
        self.follower = follower
        self.exploit = np.zeros(follower.num_envs, dtype=bool)
        self.concatenated = np.zeros(follower.num_envs, dtype=bool)
        """Each env's demonstration is an Alg. 5 concatenation (``Demo.concatenated``)."""

    @property
    def part_len(self) -> int:
        return self.follower.part_len

    def start(self, starts: EpisodeStarts, progress: float) -> list[Any]:
        ids = starts.ids
        demos = self.buffer.sample(int(ids.size), progress, start_embeddings=starts.emb)
        self.follower.set_demo(ids, demos)
        self.exploit[ids] = [bool(d.exploit) for d in demos]
        self.concatenated[ids] = [bool(getattr(d, "concatenated", False)) for d in demos]
        return demos

    def condition(self) -> Condition:
        return Condition(self.follower.part(), self.follower.part_mask)

    def step(self, final_emb: np.ndarray, env_reward: np.ndarray, ended: np.ndarray) -> StepResult:
        """The follower's account of the step, with each env's exploit flag."""
        return self.follower.step(final_emb, env_reward)._replace(exploit=self.exploit.copy())

    def finished(self, ids: np.ndarray) -> Followed:
        """Demo lengths, success ratios, exploit and concatenation flags of the episodes
        ending in ``ids``."""
        return Followed(
            self.follower.length[ids].copy(),
            self.follower.success_ratio[ids].copy(),
            self.exploit[ids].copy(),
            concatenated=self.concatenated[ids].copy(),
        )

    def state_dict(self) -> dict[str, Any]:
        return {
            "follower": self.follower.state_dict(), "exploit": self.exploit.copy(),
            "concatenated": self.concatenated.copy(),
        }  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.follower.load_state_dict(state["follower"])
        flags = {}
        for name in ("exploit", "concatenated"):
            # checkpoints written before the concatenation flags: none was a concatenation
            value = state[name] if name == "exploit" else state.get(name, self.concatenated)
            arr = np.asarray(value, dtype=bool)
            if arr.shape != self.exploit.shape:
                raise StateError(f"demos.{name}: shape {arr.shape}, expected {self.exploit.shape}")
            flags[name] = arr.copy()
        self.exploit, self.concatenated = flags["exploit"], flags["concatenated"]


# ----------------------------------------------------------------------------- rewards


class StepOutcome(NamedTuple):
    """What a learning reward (and the controller) may look at for one step of N envs."""

    env_reward: np.ndarray
    """(N,) float32 environment rewards r_t."""
    final_emb: np.ndarray
    """(N, D) embedding of the state the step arrived at (also where an episode ended)."""
    ended: np.ndarray
    """(N,) bool the episode ended on this step (terminated or truncated)."""
    scored: Any
    """The demo source's account of the step: the DemoFollower's
    :class:`~hdtsil.collect.imitation.StepResult` (imitation reward, part switch) or a goal
    source's :class:`~hdtsil.collect.subgoals.SubgoalStep`; None without a demo source."""


class LearningReward(Protocol):
    """The reward PPO learns from."""

    def __call__(self, step: StepOutcome) -> np.ndarray: ...
    def state_dict(self) -> dict[str, Any]: ...
    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class EnvReward:
    """The environment's reward (PPO, PPO+SIL)."""

    def __call__(self, step: StepOutcome) -> np.ndarray:
        return step.env_reward

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


class ImitationReward:
    """Eq. 1's imitation reward, f(r) + r_im on reaching a demo state (DTSIL)."""

    def __call__(self, step: StepOutcome) -> np.ndarray:
        if not isinstance(step.scored, StepResult):
            raise ValueError("ImitationReward needs a demo source (no imitation scoring given)")
        return step.scored.reward

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


BonusRegion = Literal["every_step", "after_demo", "episode"]
"""Where :class:`CountBonusReward` pays its bonus (``ExplorationConfig.region``)."""


class CountBonusReward:
    """A base reward plus the count bonus ``coef / sqrt(N(cell))`` of the state a step
    arrived at, N counted per cell after the visit, over every step of every episode.

    PPO+EXP: the env reward plus the bonus on every step (``region = "every_step"``, the
    default). DTSIL+EXP: Eq. 1's imitation reward (``base = ImitationReward()``) plus the
    bonus in exploration episodes only: on the steps taken once nothing is left of the
    demonstration to follow (``"after_demo"``: ``StepResult.after_demo``) or on all of their
    steps (``"episode"``). Every step's visit is counted wherever the bonus is paid. The base
    reward holds no state (the checkpoint holds the counts only).
    """

    def __init__(
        self,
        spec: EmbeddingSpec,
        coef: float,
        base: LearningReward | None = None,
        region: BonusRegion = "every_step",
    ) -> None:
        if region not in ("every_step", "after_demo", "episode"):
            raise ValueError(
                f"CountBonusReward.region must be every_step, after_demo or episode, got {region!r}"
            )
        self.spec = spec
        self.coef = float(coef)
        self.base: LearningReward = EnvReward() if base is None else base
        self.region = region
        self.counter = CellCounter(spec.dim)
        self.fresh: CellCounter | None = None
        """Visits since the last :meth:`take_fresh` (only once :meth:`track_fresh` was called:
        a remote collector reports them to the learner, which sums every collector's)."""

    def where(self, step: StepOutcome) -> np.ndarray | None:
        """(N,) bool: the envs whose step is paid the bonus; None: every one."""
        if self.region == "every_step":
            return None
        scored = step.scored
        if not isinstance(scored, StepResult) or scored.exploit is None:
            raise ValueError(
                f"CountBonusReward(region={self.region!r}) needs a demo source's account of the "
                "step (StepResult with exploit flags)"
            )
        exploring = ~np.asarray(scored.exploit, dtype=bool)
        if self.region == "after_demo":
            return exploring & np.asarray(scored.after_demo, dtype=bool)
        return exploring

    def __call__(self, step: StepOutcome) -> np.ndarray:
        keys = self.spec.cell_keys(step.final_emb)
        visits = self.counter.visit(keys)
        if self.fresh is not None:
            self.fresh.visit(keys)
        bonus = self.coef / np.sqrt(visits)
        paid = self.where(step)
        if paid is not None:
            bonus = np.where(paid, bonus, 0.0)
        return self.base(step) + bonus

    def track_fresh(self) -> None:
        """Also count the visits made since the last :meth:`take_fresh` on their own."""
        if self.fresh is None:
            self.fresh = CellCounter(self.spec.dim)

    def take_fresh(self) -> dict[str, Any]:
        """The visits since the last call (a :meth:`CellCounter.state_dict`), then forget them."""
        if self.fresh is None:
            raise RuntimeError("CountBonusReward.take_fresh: call track_fresh() first")
        out = self.fresh.state_dict()
        self.fresh = CellCounter(self.spec.dim)
        return out

    def state_dict(self) -> dict[str, Any]:
        return self.counter.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.counter.load_state_dict(state)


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

    def state_dict(self) -> dict[str, Any]:
        """The sorted keys and their counts (copies)."""
        return {"keys": self._keys.copy(), "counts": self._counts.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        self._keys = state["keys"].copy()
        self._counts = state["counts"].copy()

    def add(self, state: dict[str, Any]) -> None:
        """Add the counts of another counter's :meth:`state_dict` to these."""
        keys = np.asarray(state["keys"])
        counts = np.asarray(state["counts"], dtype=np.int64)
        if keys.size == 0:
            return
        if keys.dtype != self._dtype:
            raise ValueError(f"CellCounter.add: keys of {keys.dtype}, expected {self._dtype}")
        merged = np.concatenate([self._keys, keys])
        uniq, inverse = np.unique(merged, return_inverse=True)
        total = np.zeros(uniq.size, dtype=np.int64)
        np.add.at(total, inverse, np.concatenate([self._counts, counts]))
        self._keys, self._counts = uniq, total

    def count(self, keys: np.ndarray) -> np.ndarray:
        """Current counts of the rows of ``keys`` (0 for unseen), without visiting."""
        rows = self._rows(keys)
        pos = np.minimum(np.searchsorted(self._keys, rows), max(self._keys.size - 1, 0))
        if self._keys.size == 0:
            return np.zeros(rows.size, dtype=np.int64)
        return np.where(self._keys[pos] == rows, self._counts[pos], 0)

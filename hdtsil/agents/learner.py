"""The update half of the collect-then-update loop, one for both agents: :class:`Learner` runs
PPO on every learning level (:class:`PPOLevel`), the method's supervised imitation with the
adaptive J of Table 1 (:class:`SegmentImitation`, Eq. 3; :class:`SubgoalImitation`, C.9) and
SIL; :class:`EpisodeWindow` keeps the episode statistics the metrics report. docs/training.md
("One iteration") and docs/hierarchy.md ("Learning") describe the steps.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from types import MappingProxyType
from typing import Any, Literal, NamedTuple, Protocol

import numpy as np
import torch

from hdtsil.collect.collector import CollectResult, FinishedEpisode, Rollout
from hdtsil.collect.hierarchy import Decisions
from hdtsil.collect.subgoals import SubgoalGeometry, cells_from_embedding
from hdtsil.config import AgentConfig
from hdtsil.config.algos import AlgoSpec
from hdtsil.learn.guards import guarded_step
from hdtsil.learn.ppo import RolloutBatch, UpdateStats, decision_gae, gae, ppo_update
from hdtsil.learn.sil import SILBuffer, sil_update
from hdtsil.learn.sl import SLStats, num_sl_updates, sl_update
from hdtsil.nets.framestack import stack_frames
from hdtsil.nets.hier import COND_DIM
from hdtsil.state.plain import check_stamp, restore_generator, stamp

NAN = float("nan")


class LevelStats(NamedTuple):
    """What one update did to one level (NaN where a part did not run)."""

    policy_loss: float
    value_loss: float
    entropy: float
    approx_kl: float
    clip_frac: float
    sl_loss: float
    sl_accuracy: float
    sl_updates: int


class LearnStats(NamedTuple):
    """What one update did: the first level's stats (the flat agent's policy, the hierarchy's
    low level), SIL's, and every level's by name (NaN where a part did not run)."""

    policy_loss: float
    value_loss: float
    entropy: float
    approx_kl: float
    clip_frac: float
    sl_loss: float
    sl_accuracy: float
    sl_updates: int
    sil_loss: float
    levels: Mapping[str, LevelStats] = MappingProxyType({})


NO_LEARNING = LearnStats(NAN, NAN, NAN, NAN, NAN, NAN, NAN, 0, NAN)
NO_SL = SLStats(NAN, NAN, 0)


def _tensor(a: np.ndarray | None, dev: torch.device) -> torch.Tensor | None:
    return None if a is None else torch.from_numpy(np.ascontiguousarray(a)).to(dev)


def rollout_batch(
    rollout: Rollout, gamma: float, lam: float, device: torch.device | str = "cpu"
) -> RolloutBatch:
    """GAE advantages and returns, and the rollout as the tensors PPO takes (on ``device``).

    Truncated steps are bootstrapped from ``rollout.final_values`` when the collector
    recorded them (``ppo.bootstrap_truncated``), else treated as terminal. A two-level
    controller's rollout is the low level's: every sub-goal is one of its episodes, ending
    (terminal) with ``rollout.subgoal_done``, and its condition (``rollout.subgoal``) goes in
    the batch's condition slot."""
    terminated, truncated = rollout.terminated, rollout.truncated
    if rollout.subgoal_done is not None:
        terminated, truncated = rollout.subgoal_done, np.zeros_like(rollout.subgoal_done)
    advantages, returns = gae(
        rollout.rewards,
        rollout.values,
        terminated,
        truncated,
        rollout.last_values,
        gamma,
        lam,
        final_values=rollout.final_values,
    )
    dev = torch.device(device)
    cond = rollout.demo if rollout.subgoal is None else rollout.subgoal
    return RolloutBatch(
        obs=_tensor(rollout.obs, dev),
        emb=_tensor(rollout.emb, dev),
        demo=_tensor(cond, dev),
        demo_mask=_tensor(rollout.demo_mask, dev),
        reset=_tensor(rollout.reset, dev),
        h0=rollout.h0.to(dev),
        actions=_tensor(rollout.actions, dev),
        log_probs=_tensor(rollout.log_probs, dev),
        values=_tensor(rollout.values, dev),
        advantages=_tensor(np.asarray(advantages, dtype=np.float32), dev),
        returns=_tensor(np.asarray(returns, dtype=np.float32), dev),
        acted=_tensor(rollout.acted, dev),
    )


def decision_batch(
    decisions: Decisions, gamma: float, lam: float, device: torch.device | str = "cpu"
) -> RolloutBatch:
    """The high level's finished decisions as one PPO batch of K one-step sequences (T = 1):
    semi-MDP GAE (:func:`hdtsil.learn.ppo.decision_gae`, each decision discounted by its
    duration), its condition (``decisions.goal``) and mask in the batch's condition slots."""
    d = decisions
    k = len(d.actions)
    dev = torch.device(device)
    adv, ret = decision_gae(
        d.env, d.rewards, d.values, d.durations, d.terminal, d.next_values, gamma, lam
    )

    def one(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x[None])).to(dev)

    return RolloutBatch(
        obs=one(d.obs),
        emb=torch.zeros(1, k, 1, device=dev),
        demo=one(d.goal),
        demo_mask=one(d.mask),
        reset=torch.zeros(1, k, dtype=torch.bool, device=dev),
        h0=torch.zeros(k, 0, device=dev),
        actions=one(d.actions),
        log_probs=one(d.log_probs),
        values=one(d.values),
        advantages=one(adv),
        returns=one(ret),
    )


class PPOLevel(NamedTuple):
    """A network the learner updates, with its optimiser and what it learns from."""

    name: str
    """Its name in the stats (``LearnStats.levels``) and the SL objective."""
    net: Any
    """The network (a :class:`hdtsil.learn.ppo.SequencePolicy`)."""
    optimizer: torch.optim.Optimizer
    source: Literal["rollout", "decisions"] = "rollout"
    """The part of a :class:`CollectResult` PPO learns from: the rollout, or the high level's
    finished decisions (``CollectResult.decisions``)."""
    loss_name: str = "PPO loss"
    """How a non-finite PPO loss of this level is named."""
    update: Callable[..., UpdateStats] = ppo_update
    """Its update rule, called as ``ppo_update(net, optimizer, batch, config, rng, loss_name)``
    (SVPG's members: :func:`hdtsil.learn.svgd.svpg_update`)."""


class Imitation(Protocol):
    """A method's supervised objective on the buffer's trajectories: given each level's last
    accuracy, J updates per level (Table 1's rule, :func:`hdtsil.learn.sl.num_sl_updates`);
    returns the stats of the levels it trained."""

    def update(
        self,
        levels: Sequence[PPOLevel],
        buffer: Any,
        config: AgentConfig,
        rng: np.random.Generator,
        accuracy: Mapping[str, float | None],
    ) -> dict[str, SLStats]: ...


class Learner:
    """PPO on every level, the method's supervised imitation and SIL (module docstring).

    Args:
        levels: what PPO updates, in order (the flat agent's one policy; the hierarchy's low
            level on the rollout, then its high level on the decisions); none for DTRA.
        config: the agent config (PPO, SL, SIL settings).
        algo: the method (``sl``, ``sil``, ``learns``).
        buffer: the trajectory buffer SL samples from.
        ppo_seed, sl_seed: seeds of the minibatch order and of the SL draws, one generator
            each for all levels.
        imitation: the SL objective (``algo.sl``): :class:`SegmentImitation` (default) or
            :class:`SubgoalImitation`.
        sil_buffer: the SIL replay (``algo.sil``).
        frame_stack: K > 1: episodes hold newest frames (hdtsil.nets.framestack); the SIL
            replay gets the stacks rebuilt.
    """

    def __init__(
        self,
        levels: Sequence[PPOLevel],
        config: AgentConfig,
        algo: AlgoSpec,
        buffer: Any,
        ppo_seed: int,
        sl_seed: int,
        imitation: Imitation | None = None,
        sil_buffer: SILBuffer | None = None,
        frame_stack: int = 0,
    ) -> None:
        self.levels = tuple(levels)
        self.frame_stack = int(frame_stack)
        self.config = config
        self.algo = algo
        self.buffer = buffer
        self.imitation = SegmentImitation(self.frame_stack) if imitation is None else imitation
        self.ppo_rng = np.random.default_rng(ppo_seed)
        self.sl_rng = np.random.default_rng(sl_seed)
        self.sil_buffer = sil_buffer
        self.sl_accuracies: dict[str, float | None] = {lv.name: None for lv in self.levels}
        """Accuracy of each level's last SL updates (None before any): picks its J."""
        self.sil_credit = 0.0
        """Fractional SIL updates owed (a fractional M accumulates here)."""

    @property
    def sl_accuracy(self) -> float | None:
        """The first level's last SL accuracy."""
        return self.sl_accuracies[self.levels[0].name] if self.levels else None

    def _batch(self, level: PPOLevel, result: CollectResult) -> RolloutBatch | None:
        ppo = self.config.ppo
        device = getattr(level.net, "device", "cpu")
        if level.source == "rollout":
            if result.rollout is None:
                return None
            return rollout_batch(result.rollout, ppo.gamma, ppo.lam, device)
        d = result.decisions
        if d is None or len(d.actions) < ppo.minibatches:  # too few to split
            return None
        return decision_batch(d, ppo.gamma, ppo.lam, device)

    def update(self, result: CollectResult) -> LearnStats:
        """Learn from one rollout and the episodes that finished in it."""
        if not self.algo.learns or result.rollout is None or not self.levels:
            return NO_LEARNING
        cfg = self.config
        ppo_stats: dict[str, tuple[float, ...]] = {}
        for level in self.levels:
            batch = self._batch(level, result)
            if batch is None:
                ppo_stats[level.name] = (NAN,) * 5
                continue
            n = batch.emb.shape[1]
            pcfg = replace(cfg.ppo, num_envs=n, minibatches=min(cfg.ppo.minibatches, n))
            s = level.update(level.net, level.optimizer, batch, pcfg, self.ppo_rng, level.loss_name)
            ppo_stats[level.name] = (
                float(s.policy_loss), float(s.value_loss), float(s.entropy),
                float(s.approx_kl), float(s.clip_fraction),
            )  # fmt: skip

        sl: dict[str, SLStats] = {}
        if self.algo.sl:
            sl = self.imitation.update(
                self.levels, self.buffer, cfg, self.sl_rng, dict(self.sl_accuracies)
            )
            for name, st in sl.items():
                if st.num_updates > 0 and not math.isnan(st.accuracy):
                    self.sl_accuracies[name] = float(st.accuracy)

        sil_loss = NAN
        if self.algo.sil:
            assert self.sil_buffer is not None
            self.add_to_replay(result.episodes)
            # M may be fractional: whole updates now, the remainder carried to the next call
            self.sil_credit += float(cfg.sil.num_updates)
            m = int(math.floor(self.sil_credit + 1e-9))
            self.sil_credit -= m
            level = self.levels[0]
            s = sil_update(level.net, level.optimizer, self.sil_buffer, cfg.sil, m)
            if s.num_updates > 0:
                sil_loss = float(s.policy_loss + cfg.sil.value_coef * s.value_loss)

        levels = {}
        for level in self.levels:
            st = sl.get(level.name, NO_SL)
            levels[level.name] = LevelStats(
                *ppo_stats[level.name], float(st.loss), float(st.accuracy), int(st.num_updates)
            )
        first = levels[self.levels[0].name]
        return LearnStats(*first, sil_loss=sil_loss, levels=MappingProxyType(levels))

    def add_to_replay(self, episodes: Sequence[FinishedEpisode]) -> None:
        """Finished episodes into the SIL replay (states s_0 .. s_{T-1} with their hidden)."""
        assert self.sil_buffer is not None
        for fe in episodes:
            ep = fe.episode
            if len(ep.actions) == 0:
                continue
            obs = ep.obs
            if obs is not None and self.frame_stack > 1:
                obs = stack_frames(obs, self.frame_stack)
            self.sil_buffer.add_episode(
                ep.embeddings[:-1],
                ep.actions,
                ep.rewards,
                obs=None if obs is None else obs[:-1],
                hidden=fe.hidden,
            )

    def state_dict(self) -> dict[str, Any]:
        """Random streams, every level's adaptive SL accuracy and the SIL replay."""
        return {
            "ppo_rng": self.ppo_rng.bit_generator.state,
            "sl_rng": self.sl_rng.bit_generator.state,
            "sl_accuracy": dict(self.sl_accuracies),
            "sil_buffer": None if self.sil_buffer is None else self.sil_buffer.state_dict(),
            "sil_credit": self.sil_credit,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (a single accuracy, as one-level learners wrote it, is
        the first level's)."""
        restore_generator(self.ppo_rng, state["ppo_rng"], "learner.ppo_rng")
        restore_generator(self.sl_rng, state["sl_rng"], "learner.sl_rng")
        acc = state["sl_accuracy"]
        if not isinstance(acc, dict):
            acc = {self.levels[0].name: acc} if self.levels else {}
        for name in self.sl_accuracies:
            self.sl_accuracies[name] = acc.get(name)
        self.sil_credit = float(state.get("sil_credit", 0.0))
        if self.sil_buffer is not None and state["sil_buffer"] is not None:
            self.sil_buffer.load_state_dict(state["sil_buffer"])


# ----------------------------------------------------------------------------- SL objectives


class SegmentImitation:
    """DTSIL's supervised objective (Eq. 3, :func:`hdtsil.learn.sl.sl_update`): J updates of
    the one policy on segments of buffer trajectories, each conditioned on itself."""

    def __init__(self, frame_stack: int = 0) -> None:
        self.frame_stack = int(frame_stack)

    def update(
        self,
        levels: Sequence[PPOLevel],
        buffer: Any,
        config: AgentConfig,
        rng: np.random.Generator,
        accuracy: Mapping[str, float | None],
    ) -> dict[str, SLStats]:
        (level,) = levels
        with_obs = getattr(level.net, "obs_shape", None) is not None
        demos = self.demos(buffer, config, with_obs)
        st = sl_update(
            level.net,
            level.optimizer,
            demos,
            config.imitation.part_len,
            config.sl,
            rng,
            accuracy[level.name],
            self.frame_stack,
        )
        return {level.name: st}

    @staticmethod
    def demos(buffer: Any, config: AgentConfig, with_obs: bool) -> list[Any]:
        """Buffer trajectories for SL: a uniform draw (with replacement) of as many as the
        updates can use, so the cost does not grow with the buffer; none while the buffer
        holds fewer than min_demos trajectories. At least min_demos are drawn, so that
        sl_update's own min_demos check (on the demos it is given) passes whenever the
        buffer's does."""
        cfg = config.sl
        if len(buffer) < cfg.min_demos:
            return []
        n = max(max(cfg.updates_below, cfg.updates_above) * cfg.num_segments, cfg.min_demos)
        return buffer.sample_uniform(n, with_obs=with_obs)


HIGH, LOW = "high-level", "low-level"
"""The names of the hierarchy's levels (``PPOLevel.name``)."""


class SubgoalImitation:
    """The hierarchy's supervised objective (C.9): buffer trajectories relabelled into targets
    of both levels (:meth:`samples`); J updates of each level, J by its own last accuracy.

    Args:
        geometry: the sub-goal windows (valid cells read off each step's observation).
        samples: steps drawn per update (``hier.sl_samples``).
    """

    def __init__(self, geometry: SubgoalGeometry, samples: int) -> None:
        self.geometry = geometry
        self.num_samples = int(samples)

    def samples(self, demos: Sequence[Any]) -> dict[str, np.ndarray]:
        """The supervised targets of C.9 from stored trajectories, one row per usable step.

        For a trajectory with cells x_0 .. x_L and goal g = x_L, step t (0 <= t < L) gives:
        the high level's target, the window action of x_min(t+c, L) seen from x_t, with
        condition (x_t, g); the low level's target a_t with condition (x_t, that sub-goal).
        Steps whose target cell is x_t itself (the agent stayed or came back) are left out.
        Keys: obs, high_cond, mask, high_action, low_cond, low_action.
        """
        geo = self.geometry
        c, height, width = geo.radius, geo.height, geo.width
        cols: dict[str, list[np.ndarray]] = {
            k: [] for k in ("obs", "high_cond", "mask", "high_action", "low_cond", "low_action")
        }
        for d in demos:
            L = len(d.actions)
            if L == 0 or d.obs is None:
                continue
            x = cells_from_embedding(d.embeddings, height, width)  # (L+1, 2)
            t = np.arange(L)
            target = x[np.minimum(t + c, L)]
            keep = (target != x[t]).any(axis=1)
            if not keep.any():
                continue
            t, target = t[keep], target[keep]
            act = geo.action_of(x[t], target)
            mask = geo.window_mask(d.obs[t], x[t])
            ok = (act >= 0) & mask[np.arange(t.size), np.maximum(act, 0)]
            t, target, act, mask = t[ok], target[ok], act[ok], mask[ok]
            hc = np.empty((t.size, COND_DIM), dtype=np.float32)
            hc[:, 0:2] = x[t]
            hc[:, 2:4] = x[L]
            hc[:, 4] = 1.0
            lc = hc.copy()
            lc[:, 2:4] = target
            cols["obs"].append(d.obs[t])
            cols["high_cond"].append(hc)
            cols["mask"].append(mask)
            cols["high_action"].append(act)
            cols["low_cond"].append(lc)
            cols["low_action"].append(np.asarray(d.actions)[t].astype(np.int64))
        if not cols["obs"]:
            return {}
        return {k: np.concatenate(v) for k, v in cols.items()}

    def update(
        self,
        levels: Sequence[PPOLevel],
        buffer: Any,
        config: AgentConfig,
        rng: np.random.Generator,
        accuracy: Mapping[str, float | None],
    ) -> dict[str, SLStats]:
        """Round u draws ``sl.num_segments`` trajectories, relabels them and picks
        ``samples`` of their steps; each level whose J exceeds u takes one step on them."""
        sl = config.sl
        by_name = {lv.name: lv for lv in levels}
        out = {HIGH: NO_SL, LOW: NO_SL}
        if len(buffer) < sl.min_demos:
            return out
        j = {k: num_sl_updates(accuracy[k], sl) for k in (HIGH, LOW)}
        if max(j.values()) == 0:
            return out
        res: dict[str, list[tuple[float, float]]] = {HIGH: [], LOW: []}
        for u in range(max(j.values())):
            demos = buffer.sample_uniform(sl.num_segments, with_obs=True)
            data = self.samples(demos)
            if not data:
                break
            n = len(data["obs"])
            pick = rng.integers(0, n, size=min(self.num_samples, n))
            for name, cond_key, mask_key, act_key in (
                (HIGH, "high_cond", "mask", "high_action"),
                (LOW, "low_cond", None, "low_action"),
            ):
                if u >= j[name]:
                    continue
                res[name].append(
                    _sl_step(
                        by_name[name],
                        config,
                        data["obs"][pick],
                        data[cond_key][pick],
                        None if mask_key is None else data[mask_key][pick],
                        data[act_key][pick],
                    )
                )
        for name, r in res.items():
            if r:
                loss, acc = (float(np.mean(v)) for v in zip(*r, strict=True))
                out[name] = SLStats(loss, acc, len(r))
        return out


def _sl_step(
    level: PPOLevel,
    config: AgentConfig,
    obs: np.ndarray,
    cond: np.ndarray,
    mask: np.ndarray | None,
    actions: np.ndarray,
) -> tuple[float, float]:
    """One gradient step of a level on -log pi(target); returns (loss, accuracy before it)."""
    sl = config.sl
    net, opt = level.net, level.optimizer
    dev = net.device
    dist, _ = net.dist_value(
        _tensor(obs, dev), _tensor(cond, dev), None if mask is None else _tensor(mask, dev)
    )
    target = _tensor(actions, dev)
    loss = -dist.log_prob(target).mean()
    acc = float((dist.mode() == target).float().mean())
    saved = [g["lr"] for g in opt.param_groups]
    if sl.lr is not None:
        for g in opt.param_groups:
            g["lr"] = sl.lr
    try:
        guarded_step(opt, loss, net.parameters(), sl.max_grad_norm, f"{level.name} SL loss")
    finally:
        for g, lr in zip(opt.param_groups, saved, strict=True):
            g["lr"] = lr
    return float(loss.detach()), acc


CONCAT_COLUMNS = ("concat_share", "concat_success")
"""Metric columns of an agent whose buffer concatenates trajectories (Alg. 5)."""


def concat_metrics(window: EpisodeWindow) -> dict[str, float]:
    """``concat_share`` (demonstrations that were Alg. 5 concatenations, last ``window`` demo
    episodes) and ``concat_success`` (the mean success ratio of the last ``window`` episodes
    that followed one)."""
    return {"concat_share": window.concat_share, "concat_success": window.avg_concat_success}


class EpisodeWindow:
    """Returns and success ratios of the last ``size`` episodes (Sec. 5's learning curves)."""

    def __init__(self, size: int = 40) -> None:
        self.size = int(size)
        self.returns: deque[float] = deque(maxlen=self.size)
        self.exploit_returns: deque[float] = deque(maxlen=self.size)
        self.success: deque[float] = deque(maxlen=self.size)
        self.concatenated: deque[float] = deque(maxlen=self.size)
        """1.0 / 0.0 per demo-following episode: its demonstration was a concatenation."""
        self.concat_success: deque[float] = deque(maxlen=self.size)
        """Success ratios of the last episodes that followed a concatenation."""
        self.best = -math.inf
        self.episodes = 0

    def add(self, episodes: Sequence[FinishedEpisode]) -> None:
        """Count finished episodes in (success ratio only where a demo was followed)."""
        for fe in episodes:
            self.returns.append(fe.env_return)
            if fe.exploit:
                self.exploit_returns.append(fe.env_return)
            if fe.demo_len > 0:
                self.success.append(fe.success_ratio)
                self.concatenated.append(1.0 if fe.concatenated else 0.0)
                if fe.concatenated:
                    self.concat_success.append(fe.success_ratio)
            self.best = max(self.best, fe.env_return)
            self.episodes += 1

    _WINDOWS = ("returns", "exploit_returns", "success", "concatenated", "concat_success")

    def state_dict(self) -> dict[str, Any]:
        """The windows, best return and episode count, as plain data."""
        return stamp(
            "EpisodeWindow", 1, size=self.size,
            **{k: list(getattr(self, k)) for k in self._WINDOWS},
            best=float(self.best), episodes=int(self.episodes),
        )  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (the window keeps this object's size; a state written
        before the concatenation windows leaves them empty)."""
        state = check_stamp(state, "EpisodeWindow", 1, "window")
        for k in self._WINDOWS:
            values = state.get(k, []) if k in ("concatenated", "concat_success") else state[k]
            setattr(self, k, deque((float(v) for v in values), maxlen=self.size))
        self.best = float(state["best"])
        self.episodes = int(state["episodes"])

    @staticmethod
    def _mean(values: deque[float]) -> float:
        return float(np.mean(values)) if values else NAN

    @property
    def avg_return(self) -> float:
        """Mean return of the last ``size`` episodes."""
        return self._mean(self.returns)

    @property
    def avg_exploit_return(self) -> float:
        """Mean return of the last ``size`` exploitation episodes."""
        return self._mean(self.exploit_returns)

    @property
    def avg_success(self) -> float:
        """Mean success ratio of the last ``size`` demo-following episodes."""
        return self._mean(self.success)

    @property
    def concat_share(self) -> float:
        """Share of the last ``size`` demo-following episodes whose demonstration was an
        Alg. 5 concatenation."""
        return self._mean(self.concatenated)

    @property
    def avg_concat_success(self) -> float:
        """Mean success ratio of the last ``size`` episodes that followed a concatenation."""
        return self._mean(self.concat_success)

    @property
    def best_return(self) -> float:
        """Best return of any episode so far (NaN before the first)."""
        return self.best if self.episodes else NAN

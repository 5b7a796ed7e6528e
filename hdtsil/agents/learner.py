"""The update half of Alg. 1 and the bookkeeping around the collect-then-update loop.

:class:`Learner` turns one :class:`hdtsil.collect.collector.CollectResult` into parameter updates,
according to the method's :class:`AlgoSpec`:

1. PPO on the rollout (GAE, recurrent clipped surrogate; :mod:`hdtsil.learn.ppo`), for every method
   that learns;
2. supervised imitation of the buffer's trajectories (Eq. 3; :mod:`hdtsil.learn.sl`), J updates, J
   adaptive on the last accuracy (Table 1), for DTSIL;
3. self-imitation from a replay of past transitions (:mod:`hdtsil.learn.sil`), M updates, for
   PPO+SIL; the finished episodes of the rollout are added to the replay first.

:class:`EpisodeWindow` keeps the episode statistics the metrics report (last 40 returns, last
40 exploitation returns, last 40 success ratios, best return).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import torch

from hdtsil.collect.collector import CollectResult, FinishedEpisode, Rollout
from hdtsil.config import AgentConfig
from hdtsil.config.algos import AlgoSpec
from hdtsil.learn.ppo import RolloutBatch, gae, ppo_update
from hdtsil.learn.sil import SILBuffer, sil_update
from hdtsil.learn.sl import sl_update
from hdtsil.nets.framestack import stack_frames
from hdtsil.state.plain import check_stamp, restore_generator, stamp

NAN = float("nan")


class LearnStats(NamedTuple):
    """What one update did (NaN where a part did not run)."""

    policy_loss: float
    value_loss: float
    entropy: float
    approx_kl: float
    clip_frac: float
    sl_loss: float
    sl_accuracy: float
    sl_updates: int
    sil_loss: float


NO_LEARNING = LearnStats(NAN, NAN, NAN, NAN, NAN, NAN, NAN, 0, NAN)


def rollout_batch(
    rollout: Rollout, gamma: float, lam: float, device: torch.device | str = "cpu"
) -> RolloutBatch:
    """GAE advantages and returns, and the rollout as the tensors PPO takes (on ``device``).

    Truncated steps are bootstrapped from ``rollout.final_values`` when the collector
    recorded them (``ppo.bootstrap_truncated``), else treated as terminal."""
    advantages, returns = gae(
        rollout.rewards,
        rollout.values,
        rollout.terminated,
        rollout.truncated,
        rollout.last_values,
        gamma,
        lam,
        final_values=rollout.final_values,
    )
    dev = torch.device(device)

    def _tensor(a: np.ndarray | None) -> torch.Tensor | None:
        return None if a is None else torch.from_numpy(np.ascontiguousarray(a)).to(dev)

    return RolloutBatch(
        obs=_tensor(rollout.obs),
        emb=_tensor(rollout.emb),
        demo=_tensor(rollout.demo),
        demo_mask=_tensor(rollout.demo_mask),
        reset=_tensor(rollout.reset),
        h0=rollout.h0.to(dev),
        actions=_tensor(rollout.actions),
        log_probs=_tensor(rollout.log_probs),
        values=_tensor(rollout.values),
        advantages=_tensor(np.asarray(advantages, dtype=np.float32)),
        returns=_tensor(np.asarray(returns, dtype=np.float32)),
        acted=_tensor(rollout.acted),
    )


class Learner:
    """PPO, SL and SIL updates of one policy with one optimiser, as the method asks."""

    def __init__(
        self,
        policy: torch.nn.Module | None,
        optimizer: torch.optim.Optimizer | None,
        config: AgentConfig,
        algo: AlgoSpec,
        buffer: Any,
        ppo_seed: int,
        sl_seed: int,
        sil_buffer: SILBuffer | None = None,
        frame_stack: int = 0,
    ) -> None:
        self.policy = policy
        self.frame_stack = int(frame_stack)
        """K > 1: episodes and buffer trajectories hold newest frames (hdtsil.nets.framestack);
        SL segments and the SIL replay get the stacks rebuilt."""
        self.optimizer = optimizer
        self.config = config
        self.algo = algo
        self.buffer = buffer
        self.ppo_rng = np.random.default_rng(ppo_seed)
        self.sl_rng = np.random.default_rng(sl_seed)
        self.sil_buffer = sil_buffer
        self.sl_accuracy: float | None = None
        """Accuracy of the last SL updates (None before any): picks J (Table 1)."""
        self.sil_credit = 0.0
        """Fractional SIL updates owed (a fractional M accumulates here)."""

    def update(self, result: CollectResult) -> LearnStats:
        """Learn from one rollout and the episodes that finished in it."""
        if not self.algo.learns or result.rollout is None:
            return NO_LEARNING
        assert self.policy is not None and self.optimizer is not None
        cfg = self.config
        device = getattr(self.policy, "device", "cpu")
        batch = rollout_batch(result.rollout, cfg.ppo.gamma, cfg.ppo.lam, device)
        ppo = ppo_update(self.policy, self.optimizer, batch, cfg.ppo, self.ppo_rng)

        sl_loss = sl_acc = NAN
        sl_updates = 0
        if self.algo.sl:
            demos = self._sl_demos()
            sl = sl_update(
                self.policy,
                self.optimizer,
                demos,
                cfg.imitation.part_len,
                cfg.sl,
                self.sl_rng,
                self.sl_accuracy,
                frame_stack=self.frame_stack,
            )
            sl_loss, sl_acc, sl_updates = float(sl.loss), float(sl.accuracy), int(sl.num_updates)
            if sl_updates > 0 and not math.isnan(sl_acc):
                self.sl_accuracy = sl_acc

        sil_loss = NAN
        if self.algo.sil:
            assert self.sil_buffer is not None
            self.add_to_replay(result.episodes)
            # M may be fractional: whole updates now, the remainder carried to the next call
            self.sil_credit += float(cfg.sil.num_updates)
            m = int(math.floor(self.sil_credit + 1e-9))
            self.sil_credit -= m
            sil = sil_update(self.policy, self.optimizer, self.sil_buffer, cfg.sil, m)
            if sil.num_updates > 0:
                sil_loss = float(sil.policy_loss + cfg.sil.value_coef * sil.value_loss)

        return LearnStats(
            policy_loss=float(ppo.policy_loss),
            value_loss=float(ppo.value_loss),
            entropy=float(ppo.entropy),
            approx_kl=float(ppo.approx_kl),
            clip_frac=float(ppo.clip_fraction),
            sl_loss=sl_loss,
            sl_accuracy=sl_acc,
            sl_updates=sl_updates,
            sil_loss=sil_loss,
        )

    def _sl_demos(self) -> list[Any]:
        """Buffer trajectories for SL: a uniform draw (with replacement) of as many as the
        updates can use, so the cost does not grow with the buffer; none while the buffer holds
        fewer than min_demos trajectories. At least min_demos are drawn, so that sl_update's
        own min_demos check (on the demos it is given) passes whenever the buffer's does."""
        cfg = self.config.sl
        if len(self.buffer) < cfg.min_demos:
            return []
        with_obs = getattr(self.policy, "obs_shape", None) is not None
        n = max(max(cfg.updates_below, cfg.updates_above) * cfg.num_segments, cfg.min_demos)
        return self.buffer.sample_uniform(n, with_obs=with_obs)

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
        """Random streams, adaptive SL accuracy and the SIL replay."""
        return {
            "ppo_rng": self.ppo_rng.bit_generator.state,
            "sl_rng": self.sl_rng.bit_generator.state,
            "sl_accuracy": self.sl_accuracy,
            "sil_buffer": None if self.sil_buffer is None else self.sil_buffer.state_dict(),
            "sil_credit": self.sil_credit,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        restore_generator(self.ppo_rng, state["ppo_rng"], "learner.ppo_rng")
        restore_generator(self.sl_rng, state["sl_rng"], "learner.sl_rng")
        self.sl_accuracy = state["sl_accuracy"]
        self.sil_credit = float(state.get("sil_credit", 0.0))
        if self.sil_buffer is not None and state["sil_buffer"] is not None:
            self.sil_buffer.load_state_dict(state["sil_buffer"])


class EpisodeWindow:
    """Returns and success ratios of the last ``size`` episodes (Sec. 5's learning curves)."""

    def __init__(self, size: int = 40) -> None:
        self.size = int(size)
        self.returns: deque[float] = deque(maxlen=self.size)
        self.exploit_returns: deque[float] = deque(maxlen=self.size)
        self.success: deque[float] = deque(maxlen=self.size)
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
            self.best = max(self.best, fe.env_return)
            self.episodes += 1

    def state_dict(self) -> dict[str, Any]:
        """The windows, best return and episode count, as plain data."""
        return stamp(
            "EpisodeWindow", 1, size=self.size, returns=list(self.returns),
            exploit_returns=list(self.exploit_returns), success=list(self.success),
            best=float(self.best), episodes=int(self.episodes),
        )  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (the window keeps this object's size)."""
        state = check_stamp(state, "EpisodeWindow", 1, "window")
        for k in ("returns", "exploit_returns", "success"):
            setattr(self, k, deque((float(v) for v in state[k]), maxlen=self.size))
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
    def best_return(self) -> float:
        """Best return of any episode so far (NaN before the first)."""
        return self.best if self.episodes else NAN

"""Self-imitation learning (Oh et al., 2018), the PPO+SIL baseline of the DTSIL paper.

After every PPO update, ``M`` SIL updates replay transitions of finished episodes with their
discounted Monte-Carlo returns ``R_t = sum_k gamma^k r_{t+k}`` and minimise

    L_sil = E[ -log pi(a|s) * max(R - V(s), 0) ] + value_coef * E[ 0.5 * max(R - V(s), 0)^2 ]

so the agent imitates only its past actions that did better than it now expects
(``value_coef`` = beta^sil = 0.01 by default). :class:`SILBuffer` is the prioritised replay,
:func:`sil_loss` and :func:`sil_update` the updates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from hdtsil.learn.guards import guarded_step
from hdtsil.nets.policy import TrajectoryPolicy
from hdtsil.state.plain import restore_generator

_PRIORITY_EPS = 1e-6


@dataclass(frozen=True)
class SILConfig:
    """Self-imitation replay and loss (Oh et al. 2018)."""

    capacity: int = 100_000
    """Transitions kept; the oldest are overwritten."""
    batch_size: int = 512
    """Transitions per SIL update."""
    num_updates: float = 4
    """M: SIL updates per PPO update; fractional M runs them on average (M = 0.5: one every
    second PPO update; the learner carries the remainder from update to update)."""
    value_coef: float = 0.01
    """beta^sil: weight of the SIL value loss."""
    gamma: float = 0.99
    """Discount of the replayed Monte-Carlo returns."""
    alpha: float = 0.6
    """Priority exponent on the clipped advantage (0: uniform sampling)."""
    beta: float = 0.1
    """Importance-weight exponent of prioritised sampling."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip per SIL step."""
    min_size: int = 512
    """SIL updates start once the buffer holds this many transitions."""

    def __post_init__(self) -> None:
        checks = {
            "capacity": self.capacity >= 1,
            "batch_size": self.batch_size >= 1,
            "num_updates": self.num_updates >= 0,
            "value_coef": self.value_coef >= 0.0,
            "gamma": 0.0 <= self.gamma <= 1.0,
            "alpha": self.alpha >= 0.0,
            "beta": self.beta >= 0.0,
            "max_grad_norm": self.max_grad_norm > 0.0,
            "min_size": self.min_size >= 1,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"SILConfig.{name} is out of range: {getattr(self, name)!r}")


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """R_t = r_t + gamma R_{t+1} over one finished episode, R_T = 0; (T,) float64."""
    rewards = np.asarray(rewards, dtype=np.float64)
    if rewards.ndim != 1:
        raise ValueError(f"discounted_returns: rewards has shape {rewards.shape}, expected (T,)")
    out = np.empty_like(rewards)
    acc = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        acc = rewards[t] + gamma * acc
        out[t] = acc
    return out


class SILBatch(NamedTuple):
    """Replayed transitions, batch-major (B, ...)."""

    indices: np.ndarray
    """(B,) slots in the buffer, for :meth:`SILBuffer.update_priorities`."""
    obs: Tensor | None
    """(B, *obs_shape) or None."""
    emb: Tensor
    """(B, D)."""
    actions: Tensor
    """(B,) int64 or (B, A) float32."""
    returns: Tensor
    """(B,) discounted returns R."""
    hidden: Tensor
    """(B, H) GRU state fed into the step at collection."""
    weights: Tensor
    """(B,) importance weights (1 for uniform sampling)."""


class SILBuffer:
    """Ring buffer of finished episodes' transitions with clipped-advantage priorities.

    A ring of numpy arrays of ``capacity`` transitions (oldest overwritten first), each with
    its return to the episode's end (a truncation counts as the end). Sampling is prioritised
    by the clipped advantage: priority ``(max(R - V, 0) + eps)^alpha``, importance weights
    with exponent ``beta`` normalised by their maximum in the batch (``alpha = 0`` is
    uniform); priorities are refreshed after each use, and new transitions enter with the
    largest priority seen. No demonstrations are stored: SIL is for the demonstration-free
    baselines (``use_demo=False``).
    """

    def __init__(
        self,
        config: SILConfig,
        embed_dim: int,
        action_shape: tuple[int, ...] = (),
        obs_shape: tuple[int, ...] | None = None,
        hidden_size: int = 0,
        seed: int = 0,
        obs_dtype: np.dtype | type = np.float32,
    ) -> None:
        self.config = config
        self.embed_dim = int(embed_dim)
        self.action_shape = tuple(action_shape)
        self.obs_shape = None if obs_shape is None else tuple(obs_shape)
        self.hidden_size = int(hidden_size)
        self.rng = np.random.default_rng(seed)
        c = config.capacity
        self.emb = np.zeros((c, self.embed_dim), dtype=np.float32)
        act_dtype = np.float32 if self.action_shape else np.int64
        self.actions = np.zeros((c, *self.action_shape), dtype=act_dtype)
        self.returns = np.zeros(c, dtype=np.float32)
        self.hidden = np.zeros((c, self.hidden_size), dtype=np.float32)
        self.obs = None if self.obs_shape is None else np.zeros((c, *self.obs_shape), obs_dtype)
        self.priorities = np.zeros(c, dtype=np.float64)
        self.max_priority = 1.0
        self.pos = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        arrays = [self.emb, self.actions, self.returns, self.hidden, self.priorities]
        return sum(a.nbytes for a in arrays) + (0 if self.obs is None else self.obs.nbytes)

    def add_episode(
        self,
        emb: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        obs: np.ndarray | None = None,
        hidden: np.ndarray | Tensor | None = None,
    ) -> None:
        """Store a finished episode of T steps: embeddings e_0 .. e_{T-1} (T, D) (the states
        the actions were taken in), actions (T, ...), rewards (T,), observations (T, ...) when
        the buffer has an obs shape, GRU states fed into each step (T, H)."""
        emb = np.asarray(emb, dtype=np.float32)
        t = len(emb)
        if emb.shape != (t, self.embed_dim):
            raise ValueError(
                f"SILBuffer: emb has shape {emb.shape}, expected (T, {self.embed_dim})"
            )
        actions = np.asarray(actions)
        rewards = np.asarray(rewards)
        if actions.shape != (t, *self.action_shape):
            raise ValueError(
                f"SILBuffer: actions has shape {actions.shape}, "
                f"expected ({t}, *{self.action_shape})"
            )
        if rewards.shape != (t,):
            raise ValueError(f"SILBuffer: rewards has shape {rewards.shape}, expected ({t},)")
        if (obs is None) != (self.obs_shape is None):
            raise ValueError(
                f"SILBuffer: obs given={obs is not None} but the buffer's obs_shape is "
                f"{self.obs_shape}"
            )
        if obs is not None and np.shape(obs) != (t, *self.obs_shape):
            raise ValueError(f"SILBuffer: obs has shape {np.shape(obs)}, expected ({t}, ...)")
        if hidden is not None:
            hidden = np.asarray(torch.as_tensor(hidden).detach().cpu(), dtype=np.float32)
            if hidden.shape != (t, self.hidden_size):
                raise ValueError(
                    f"SILBuffer: hidden has shape {hidden.shape}, "
                    f"expected ({t}, {self.hidden_size})"
                )
        if t == 0:
            return
        returns = discounted_returns(rewards, self.config.gamma)
        cap = self.config.capacity
        keep = slice(max(0, t - cap), t)  # an episode longer than the buffer keeps its end
        n = keep.stop - keep.start
        slots = (self.pos + np.arange(n)) % cap
        self.emb[slots] = emb[keep]
        self.actions[slots] = actions[keep]
        self.returns[slots] = returns[keep]
        self.hidden[slots] = 0.0 if hidden is None else hidden[keep]
        if self.obs is not None:
            self.obs[slots] = np.asarray(obs)[keep]
        self.priorities[slots] = self.max_priority
        self.pos = int((self.pos + n) % cap)
        self.size = min(self.size + n, cap)

    def sample(self, n: int) -> SILBatch:
        """``n`` transitions, prioritised by clipped advantage (uniform when alpha = 0)."""
        if self.size == 0:
            raise ValueError("SILBuffer.sample: the buffer is empty")
        alpha, beta = self.config.alpha, self.config.beta
        if alpha == 0.0:
            idx = self.rng.integers(0, self.size, size=n)
            weights = np.ones(n, dtype=np.float32)
        else:
            p = self.priorities[: self.size] ** alpha
            p /= p.sum()
            idx = self.rng.choice(self.size, size=n, p=p)
            w = (self.size * p[idx]) ** (-beta)
            weights = (w / w.max()).astype(np.float32)
        obs = None if self.obs is None else torch.from_numpy(self.obs[idx])
        return SILBatch(
            idx,
            obs,
            torch.from_numpy(self.emb[idx]),
            torch.from_numpy(self.actions[idx]),
            torch.from_numpy(self.returns[idx]),
            torch.from_numpy(self.hidden[idx]),
            torch.from_numpy(weights),
        )

    def update_priorities(self, indices: np.ndarray, clipped_advantages: np.ndarray) -> None:
        """Set the priorities of ``indices`` from their clipped advantages max(R - V, 0)."""
        prio = np.asarray(clipped_advantages, dtype=np.float64) + _PRIORITY_EPS
        self.priorities[indices] = prio
        self.max_priority = max(self.max_priority, float(prio.max(initial=0.0)))

    def state_dict(self) -> dict[str, Any]:
        """Arrays, counters and the sampling generator's state (for checkpoints)."""
        state: dict[str, Any] = {
            "emb": self.emb[: self.size].copy(),
            "actions": self.actions[: self.size].copy(),
            "returns": self.returns[: self.size].copy(),
            "hidden": self.hidden[: self.size].copy(),
            "priorities": self.priorities[: self.size].copy(),
            "max_priority": self.max_priority,
            "pos": self.pos,
            "size": self.size,
            "rng": self.rng.bit_generator.state,
        }
        if self.obs is not None:
            state["obs"] = self.obs[: self.size].copy()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned (same config and shapes)."""
        size = int(state["size"])
        if size > self.config.capacity:
            raise ValueError(
                f"SILBuffer.load_state_dict: {size} transitions exceed capacity "
                f"{self.config.capacity}"
            )
        for name in ("emb", "actions", "returns", "hidden", "priorities", "obs"):
            if name == "obs" and self.obs is None:
                continue
            target = getattr(self, name)
            value = np.asarray(state[name])
            if value.shape != (size, *target.shape[1:]):
                raise ValueError(
                    f"SILBuffer.load_state_dict: {name} has shape {value.shape}, expected "
                    f"({size}, *{target.shape[1:]})"
                )
            target[:size] = value
            target[size:] = 0
        self.max_priority = float(state["max_priority"])
        self.pos = int(state["pos"])
        self.size = size
        restore_generator(self.rng, state["rng"], "sil_buffer.rng")


class SILTerms(NamedTuple):
    """SIL loss terms (0-d tensors) and the clipped advantages used (for priorities)."""

    total: Tensor
    policy: Tensor
    value: Tensor
    valid_fraction: Tensor
    """Fraction of the batch with R > V."""
    clipped_advantage: Tensor
    """(B,) max(R - V, 0), detached."""


class SILStats(NamedTuple):
    """Means over the SIL updates of one call of :func:`sil_update` (NaN when none ran)."""

    policy_loss: float
    value_loss: float
    valid_fraction: float
    num_updates: int


def sil_loss(policy: TrajectoryPolicy, batch: SILBatch, config: SILConfig) -> SILTerms:
    """L_sil on replayed transitions, each one step from its stored hidden state.

    The clipped advantage ``max(R - V, 0)`` is detached in the policy term. Both terms are
    averaged over the transitions whose clipped advantage is positive (the others contribute
    zero), so the step size does not fade as fewer replayed returns beat V.

    A transition is replayed as pi(a_t | e_t, h_{t-1}) with the GRU state fed into it at
    collection (``hidden``, after resets; zeros if not given). That state comes from an older
    policy (stale, as R2D2's stored-state strategy without burn-in); the alternatives were a
    zero state (which would train the policy at a state it only has at episode starts) or
    replaying whole sequences (which breaks per-transition prioritisation).
    """
    if policy.use_demo:
        raise ValueError(
            "sil_loss: SIL replays no demonstrations; use a policy with use_demo=False"
        )
    b = batch.emb.shape[0]
    step = None if batch.obs is None else batch.obs.unsqueeze(0)
    hidden = batch.hidden
    if hidden.shape[-1] != policy.hidden_size:  # buffer built with hidden_size=0
        hidden = policy.initial_state(b)
    reset = torch.zeros(1, b, dtype=torch.bool)
    ev = policy.evaluate_actions(
        step, batch.emb.unsqueeze(0), None, None, reset, hidden, batch.actions.unsqueeze(0)
    )
    log_prob, value = ev.log_prob[0], ev.value[0]
    diff = batch.returns - value
    clipped = diff.clamp(min=0.0)
    valid = (diff > 0).to(value.dtype)
    count = valid.sum().clamp(min=1.0)
    w = batch.weights
    policy_term = -(w * log_prob * clipped.detach()).sum() / count
    value_term = (w * 0.5 * clipped.square()).sum() / count
    total = policy_term + config.value_coef * value_term
    return SILTerms(total, policy_term, value_term, valid.mean(), clipped.detach())


def sil_update(
    policy: TrajectoryPolicy,
    optimizer: torch.optim.Optimizer,
    buffer: SILBuffer,
    config: SILConfig,
    num_updates: int | None = None,
) -> SILStats:
    """``num_updates`` SIL gradient steps (default ``config.num_updates``, which must then be
    whole; none until ``min_size`` transitions), refreshing the sampled transitions'
    priorities after each."""
    if num_updates is None:
        if config.num_updates != int(config.num_updates):
            raise ValueError(
                f"sil_update: a fractional M ({config.num_updates}) needs num_updates per call"
            )
        num_updates = int(config.num_updates)
    if num_updates == 0 or len(buffer) < config.min_size:
        return SILStats(float("nan"), float("nan"), float("nan"), 0)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    sums = np.zeros(3)
    for _ in range(num_updates):
        batch = buffer.sample(config.batch_size)
        batch = type(batch)(
            *(x.to(policy.device) if isinstance(x, torch.Tensor) else x for x in batch)
        )
        terms = sil_loss(policy, batch, config)
        guarded_step(optimizer, terms.total, params, config.max_grad_norm, "SIL loss")
        buffer.update_priorities(batch.indices, terms.clipped_advantage.cpu().numpy())
        sums += [
            float(terms.policy.detach()),
            float(terms.value.detach()),
            float(terms.valid_fraction),
        ]
    means = sums / num_updates
    return SILStats(*means.tolist(), num_updates)

"""Recurrent PPO: GAE, the clipped-surrogate loss, minibatching by environment, the update.

The math is pure and shape-checked: :func:`gae` works on numpy arrays (same-step autoreset:
no bootstrap across a done step), :func:`ppo_loss` on tensors, and :func:`ppo_update` only
glues them to a policy and an optimiser. Defaults (:class:`PPOConfig`) are those of the DTSIL
paper's Table 1 and its official release (OpenAI baselines' PPO2).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
import torch
from torch import Tensor, nn

from hdtsil.learn.guards import guarded_step
from hdtsil.nets.policy import EvalOutput


@dataclass(frozen=True)
class PPOConfig:
    """PPO, GAE and rollout sizes; defaults from Table 1 / the official release."""

    gamma: float = 0.99
    """Discount factor."""
    lam: float = 0.95
    """GAE lambda."""
    clip: float = 0.1
    """Clip range of the probability ratio (and of the value change when clip_value)."""
    epochs: int = 4
    """Passes over each rollout."""
    minibatches: int = 4
    """Minibatches per epoch, each a disjoint set of whole environment sequences."""
    ent_coef: float = 0.01
    """Entropy bonus coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip per optimiser step."""
    adam_eps: float = 1e-5
    """Adam epsilon."""
    lr: float = 2.5e-4
    """Adam learning rate."""
    num_envs: int = 32
    """Environments stepped together."""
    num_steps: int = 128
    """Steps per environment per rollout."""
    clip_value: bool = True
    """Clip the value prediction around the rollout's values (PPO2's value loss)."""
    norm_adv: bool = True
    """Normalise advantages to zero mean, unit std within each minibatch."""
    bootstrap_truncated: bool = True
    """GAE bootstraps a time-limit truncation from V of the state it arrived at; False treats
    it as termination (the default of tasks whose time limit ends the task, Apple-Gold)."""

    def __post_init__(self) -> None:
        checks = {
            "gamma": 0.0 <= self.gamma <= 1.0,
            "lam": 0.0 <= self.lam <= 1.0,
            "clip": self.clip > 0.0,
            "epochs": self.epochs >= 1,
            "minibatches": 1 <= self.minibatches <= self.num_envs,
            "ent_coef": self.ent_coef >= 0.0,
            "vf_coef": self.vf_coef >= 0.0,
            "max_grad_norm": self.max_grad_norm > 0.0,
            "adam_eps": self.adam_eps > 0.0,
            "lr": self.lr > 0.0,
            "num_envs": self.num_envs >= 1,
            "num_steps": self.num_steps >= 1,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"PPOConfig.{name} is out of range: {getattr(self, name)!r}")

    @property
    def batch_size(self) -> int:
        """Environment steps per rollout, num_envs * num_steps."""
        return self.num_envs * self.num_steps


# ---------------------------------------------------------------------------------------- GAE


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    last_values: np.ndarray,
    gamma: float,
    lam: float,
    final_values: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimates and returns, (T, N) float32 each.

    ``delta_t = r_t + gamma * V_next_t - V(s_t)``, ``A_t = delta_t + gamma * lam * c_t * A_{t+1}``
    with ``c_t = 0`` where the episode ended at step t (terminated or truncated) and 1 else;
    ``returns = A + values``.

    ``V_next_t`` is ``values[t+1]`` (``last_values`` for the last step, the value of the
    observation after the rollout) where the episode goes on, 0 where it terminated, and
    where it was truncated (and not terminated) ``final_values[t]`` — the value of the
    state the step arrived at (``info["final_obs"]``) — if given, else 0: without
    ``final_values`` a truncation is treated as a termination (Apple-Gold's time limit is
    part of the task, as in the paper).

    Args:
        rewards, values: (T, N) float.
        terminated, truncated: (T, N) bool, from the step at t.
        last_values: (N,) V of the observation returned by the rollout's last step.
        final_values: optional (T, N); read only where ``truncated & ~terminated``.
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if rewards.ndim != 2:
        raise ValueError(f"gae: rewards has shape {rewards.shape}, expected (T, N)")
    shape = rewards.shape
    terminated = np.asarray(terminated, dtype=bool)
    truncated = np.asarray(truncated, dtype=bool)
    last_values = np.asarray(last_values, dtype=np.float64)
    for name, arr in (("values", values), ("terminated", terminated), ("truncated", truncated)):
        if arr.shape != shape:
            raise ValueError(f"gae: {name} has shape {arr.shape}, expected {shape}")
    if last_values.shape != shape[1:]:
        raise ValueError(f"gae: last_values has shape {last_values.shape}, expected {shape[1:]}")
    done = terminated | truncated
    next_values = np.concatenate([values[1:], last_values[None]], axis=0)
    next_values = np.where(done, 0.0, next_values)
    if final_values is not None:
        final_values = np.asarray(final_values, dtype=np.float64)
        if final_values.shape != shape:
            raise ValueError(f"gae: final_values has shape {final_values.shape}, expected {shape}")
        next_values = np.where(truncated & ~terminated, final_values, next_values)
    deltas = rewards + gamma * next_values - values
    carry = gamma * lam * (~done)
    adv = np.empty(shape, dtype=np.float64)
    last = np.zeros(shape[1], dtype=np.float64)
    for t in range(shape[0] - 1, -1, -1):
        last = deltas[t] + carry[t] * last
        adv[t] = last
    return adv.astype(np.float32), (adv + values).astype(np.float32)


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


# --------------------------------------------------------------------------------- batches


class RolloutBatch(NamedTuple):
    """One rollout, time-major (T, N, ...), as torch tensors (see docs/interfaces.md)."""

    obs: Tensor | None
    """(T, N, *obs_shape) or None for a policy without an observation encoder."""
    emb: Tensor
    """(T, N, D) embeddings e_t."""
    demo: Tensor | None
    """(T, N, m+1, D) demo part shown at step t, or None without demonstrations."""
    demo_mask: Tensor | None
    """(T, N, m+1) bool."""
    reset: Tensor
    """(T, N) bool: hidden state zeroed before step t."""
    h0: Tensor
    """(N, H) hidden state entering step 0 (before its reset)."""
    actions: Tensor
    """(T, N) int64 or (T, N, A) float32."""
    log_probs: Tensor
    """(T, N) log pi_old(a_t)."""
    values: Tensor
    """(T, N) V_old(s_t)."""
    advantages: Tensor
    """(T, N) GAE advantages."""
    returns: Tensor
    """(T, N) advantages + values."""
    acted: Tensor | None = None
    """(T, N) bool: steps whose action the policy chose (the policy loss, entropy and
    advantage normalisation count only these; the value loss counts every step), or None
    for all."""

    def select_envs(self, idx: np.ndarray | Tensor) -> RolloutBatch:
        """The sub-batch of environments ``idx`` (whole sequences)."""
        idx = torch.as_tensor(idx, dtype=torch.long, device=self.emb.device)
        return RolloutBatch(
            *(None if x is None else x.index_select(0 if k == "h0" else 1, idx)
              for k, x in zip(self._fields, self, strict=True))
        )  # fmt: skip

    def check(self) -> None:
        """Raise ValueError naming the first field whose shape disagrees with ``emb``."""
        if self.emb.dim() != 3:
            raise ValueError(f"RolloutBatch.emb has shape {tuple(self.emb.shape)}, need (T, N, D)")
        t, n = self.emb.shape[:2]
        for name in ("reset", "log_probs", "values", "advantages", "returns", "acted"):
            if getattr(self, name) is not None and tuple(getattr(self, name).shape) != (t, n):
                shape = tuple(getattr(self, name).shape)
                raise ValueError(f"RolloutBatch.{name} has shape {shape}, expected ({t}, {n})")
        for name in ("obs", "demo", "demo_mask", "actions"):
            x = getattr(self, name)
            if x is not None and tuple(x.shape[:2]) != (t, n):
                shape = tuple(x.shape)
                raise ValueError(f"RolloutBatch.{name} has shape {shape}, expected ({t}, {n}, ...)")
        if self.h0.dim() != 2 or self.h0.shape[0] != n:
            raise ValueError(f"RolloutBatch.h0 has shape {tuple(self.h0.shape)}, need ({n}, H)")


def env_minibatches(
    num_envs: int, num_minibatches: int, rng: np.random.Generator
) -> list[np.ndarray]:
    """A random partition of env indices into ``num_minibatches`` near-equal index arrays."""
    if not 1 <= num_minibatches <= num_envs:
        raise ValueError(f"cannot split {num_envs} envs into {num_minibatches} minibatches")
    return np.array_split(rng.permutation(num_envs), num_minibatches)


# ------------------------------------------------------------------------------------ loss


class LossTerms(NamedTuple):
    """PPO loss and diagnostics, 0-d tensors (only ``total`` carries gradients needed)."""

    total: Tensor
    """policy + vf_coef * value - ent_coef * entropy."""
    policy: Tensor
    """Clipped surrogate loss (to minimise)."""
    value: Tensor
    """0.5 * mean squared error of V (clipped as PPO2 when clip_value)."""
    entropy: Tensor
    """Mean policy entropy."""
    approx_kl: Tensor
    """mean((ratio - 1) - log ratio), an unbiased, non-negative estimate of KL(old || new)."""
    clip_fraction: Tensor
    """Fraction of samples with |ratio - 1| > clip."""


def ppo_loss(
    log_probs: Tensor,
    old_log_probs: Tensor,
    advantages: Tensor,
    values: Tensor,
    old_values: Tensor,
    returns: Tensor,
    entropy: Tensor,
    config: PPOConfig,
    acted: Tensor | None = None,
) -> LossTerms:
    """The PPO loss over samples of any common shape (advantages used as given).

    ``ratio = exp(log_probs - old_log_probs)``;
    ``policy = mean(max(-A ratio, -A clip(ratio, 1 - c, 1 + c)))``;
    ``value = 0.5 mean(max((V - R)^2, (V_old + clip(V - V_old, -c, c) - R)^2))`` when
    ``config.clip_value`` (PPO2, the official release), else ``0.5 mean((V - R)^2)``.
    ``acted`` (bool, the same shape): the policy and entropy terms, the KL estimate and the
    clip fraction are means over those samples only (0 when there is none); the value term
    is over every sample.
    """
    shape = log_probs.shape
    for name, x in (
        ("old_log_probs", old_log_probs),
        ("advantages", advantages),
        ("values", values),
        ("old_values", old_values),
        ("returns", returns),
        ("entropy", entropy),
    ):
        if x.shape != shape:
            raise ValueError(
                f"ppo_loss: {name} has shape {tuple(x.shape)}, expected {tuple(shape)}"
            )
    if acted is not None and tuple(acted.shape) != tuple(shape):
        raise ValueError(f"ppo_loss: acted has shape {tuple(acted.shape)}, expected {tuple(shape)}")
    c = config.clip
    log_ratio = log_probs - old_log_probs
    ratio = log_ratio.exp()

    def mean(x: Tensor) -> Tensor:
        return x.mean() if acted is None else _masked_mean(x, acted)

    surrogate = torch.maximum(-advantages * ratio, -advantages * ratio.clamp(1.0 - c, 1.0 + c))
    policy = mean(surrogate)
    err = (values - returns).square()
    if config.clip_value:
        clipped = old_values + (values - old_values).clamp(-c, c)
        err = torch.maximum(err, (clipped - returns).square())
    value = 0.5 * err.mean()
    ent = mean(entropy)
    total = policy + config.vf_coef * value - config.ent_coef * ent
    with torch.no_grad():
        approx_kl = mean((ratio - 1.0) - log_ratio)
        clip_fraction = mean(((ratio - 1.0).abs() > c).float())
    return LossTerms(total, policy, value, ent, approx_kl, clip_fraction)


# ---------------------------------------------------------------------------------- update


class SequencePolicy(Protocol):
    """What :func:`ppo_update` needs of a policy (``TrajectoryPolicy`` is one)."""

    def evaluate_actions(
        self,
        obs: Tensor | None,
        emb: Tensor,
        demo: Tensor | None,
        demo_mask: Tensor | None,
        reset: Tensor,
        h0: Tensor,
        actions: Tensor,
    ) -> EvalOutput: ...

    def parameters(self): ...


class UpdateStats(NamedTuple):
    """Means over all epochs x minibatches of one PPO update."""

    policy_loss: float
    value_loss: float
    entropy: float
    approx_kl: float
    clip_fraction: float
    grad_norm: float
    """Global gradient norm before clipping."""
    explained_variance: float
    """1 - Var(R - V_old) / Var(R) over the whole rollout (NaN when Var(R) = 0)."""


def make_optimizer(policy: nn.Module, config: PPOConfig) -> torch.optim.Adam:
    """Adam over the policy's parameters with the configured lr and eps.

    The fused implementation: one kernel over all parameters instead of a loop of small
    operations per parameter (0.25 ms against 0.53 ms per step for the DTSIL policy on the
    2-core machine); the same update rule, to float rounding."""
    return torch.optim.Adam(policy.parameters(), lr=config.lr, eps=config.adam_eps, fused=True)


def explained_variance(values: Tensor, returns: Tensor) -> float:
    """1 - Var(returns - values) / Var(returns); NaN where Var(returns) is 0."""
    var = returns.var(unbiased=False)
    if float(var) == 0.0:
        return float("nan")
    return float(1.0 - (returns - values).var(unbiased=False) / var)


def _masked_mean(x: Tensor, acted: Tensor) -> Tensor:
    """Mean of ``x`` over the samples where ``acted`` (0 when there is none)."""
    w = acted.to(x.dtype)
    return (x * w).sum() / w.sum().clamp(min=1.0)


def _normalised(adv: Tensor, acted: Tensor | None) -> Tensor:
    """Advantages shifted and scaled to zero mean and unit std over the ``acted`` samples (all
    when None)."""
    if acted is None:
        return (adv - adv.mean()) / (adv.std(unbiased=False) + 1e-8)
    mean = _masked_mean(adv, acted)
    std = _masked_mean((adv - mean).square(), acted).sqrt()
    return (adv - mean) / (std + 1e-8)


def minibatch_loss(policy: SequencePolicy, mb: RolloutBatch, config: PPOConfig) -> LossTerms:
    """The PPO loss of one minibatch of whole environment sequences under the current
    parameters (advantages normalised over the minibatch when ``config.norm_adv``)."""
    ev = policy.evaluate_actions(mb.obs, mb.emb, mb.demo, mb.demo_mask, mb.reset, mb.h0, mb.actions)
    adv = mb.advantages
    if config.norm_adv:
        adv = _normalised(adv, mb.acted)
    return ppo_loss(
        ev.log_prob, mb.log_probs, adv, ev.value, mb.values, mb.returns, ev.entropy,
        config, mb.acted,
    )  # fmt: skip


def ppo_update(
    policy: SequencePolicy,
    optimizer: torch.optim.Optimizer,
    batch: RolloutBatch,
    config: PPOConfig,
    rng: np.random.Generator,
    loss_name: str = "PPO loss",
) -> UpdateStats:
    """``config.epochs`` passes over ``batch``, each in ``config.minibatches`` minibatches of
    whole environment sequences (drawn with ``rng``), one clipped-gradient step each. A
    non-finite loss or gradient norm raises :class:`~hdtsil.learn.guards.NonFiniteLossError` naming
    ``loss_name`` before any parameter changes in that step.

    Recurrent minibatching: the rollout's hidden state at its first step ``h0`` (carried across
    rollout boundaries by the collector) plus the ``reset`` flags reproduce every hidden state
    of the rollout, so a minibatch is T steps of a subset of envs re-run from ``h0`` with the
    current parameters (the CleanRL / baselines recurrent scheme)."""
    batch.check()
    n = batch.emb.shape[1]
    params = [p for group in optimizer.param_groups for p in group["params"]]
    sums = np.zeros(6)
    steps = 0
    for _ in range(config.epochs):
        for idx in env_minibatches(n, config.minibatches, rng):
            terms = minibatch_loss(policy, batch.select_envs(idx), config)
            grad_norm = guarded_step(
                optimizer, terms.total, params, config.max_grad_norm,
                f"{loss_name} (policy + value - entropy)",
            )  # fmt: skip
            sums += [
                float(terms.policy.detach()),
                float(terms.value.detach()),
                float(terms.entropy.detach()),
                float(terms.approx_kl),
                float(terms.clip_fraction),
                float(grad_norm),
            ]
            steps += 1
    means = sums / steps
    return UpdateStats(*means.tolist(), explained_variance(batch.values, batch.returns))

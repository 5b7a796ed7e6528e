"""Supervised imitation of buffer trajectories (Eq. 3) with the adaptive J of Table 1.

Besides PPO on the imitation reward, DTSIL trains the policy to reproduce the actions of its
buffer's trajectories, each conditioned on itself as the demonstration (Section 3.3, Eq. 3):
``L_SL = -E log pi(a_t | e_{<=t}, g)``. :func:`sample_segments` draws the segments,
:func:`num_sl_updates` gives J, :func:`sl_update` runs the J updates.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
import torch
from torch import Tensor

from hdtsil.learn.guards import guarded_step
from hdtsil.nets.framestack import gather_stacks
from hdtsil.nets.heads import CategoricalDist
from hdtsil.nets.policy import TrajectoryPolicy


class DemoLike(Protocol):
    """A stored trajectory: states e_0 .. e_L and the actions between them (``buffer.Demo``)."""

    embeddings: np.ndarray
    """(L+1, D)."""
    actions: np.ndarray
    """(L,) integer or (L, A) float."""


@dataclass(frozen=True)
class SLConfig:
    """Supervised imitation of buffer trajectories (Eq. 3); J schedule of Table 1."""

    num_segments: int = 32
    """Segments of m steps drawn per SL update."""
    num_minibatches: int = 4
    """Gradient steps per SL update, each on num_segments / num_minibatches segments."""
    updates_below: int = 10
    """J while the last SL accuracy is below accuracy_threshold (0 switches SL off)."""
    updates_above: int = 1
    """J once the last SL accuracy reached accuracy_threshold."""
    accuracy_threshold: float = 0.75
    """Accuracy at which J drops from updates_below to updates_above."""
    lr: float | None = 1e-4
    """Learning rate of SL steps (set on the optimiser for them); None keeps the optimiser's."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip per SL step."""
    min_demos: int = 1
    """SL runs only when this many of the demos given have a step (duplicates count)."""
    continuous_tolerance: float = 0.1
    """Gaussian actions: a step counts as accurate when |mean - a| <= this in every dim."""

    def __post_init__(self) -> None:
        checks = {
            "num_segments": self.num_segments >= 1,
            "num_minibatches": 1 <= self.num_minibatches <= self.num_segments,
            "updates_below": self.updates_below >= 0,
            "updates_above": self.updates_above >= 0,
            "accuracy_threshold": 0.0 <= self.accuracy_threshold <= 1.0,
            "lr": self.lr is None or self.lr > 0.0,
            "max_grad_norm": self.max_grad_norm > 0.0,
            "min_demos": self.min_demos >= 1,
            "continuous_tolerance": self.continuous_tolerance > 0.0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"SLConfig.{name} is out of range: {getattr(self, name)!r}")


class SLBatch(NamedTuple):
    """Segments of m steps, time-major (m, B, ...), as policy inputs plus targets."""

    obs: Tensor | None
    """(m, B, *obs_shape) or None."""
    emb: Tensor
    """(m, B, D): e_{start+t}."""
    demo: Tensor
    """(m, B, m+1, D): the segment's own part g[start .. start+m], the same at every t."""
    demo_mask: Tensor
    """(m, B, m+1) bool."""
    reset: Tensor
    """(m, B) bool: True at t = 0 only."""
    actions: Tensor
    """(m, B) int64 or (m, B, A) float32; 0 where not valid."""
    valid: Tensor
    """(m, B) bool: the step exists (start + t < L)."""


class SLTerms(NamedTuple):
    """SL loss (with gradients) and action accuracy (no gradients), 0-d tensors."""

    loss: Tensor
    accuracy: Tensor


class SLStats(NamedTuple):
    """Result of :func:`sl_update`: means over its gradient steps."""

    loss: float
    """Mean SL loss (NaN when no update ran)."""
    accuracy: float
    """Mean action accuracy, measured before each step (NaN when no update ran)."""
    num_updates: int
    """J actually run."""


def num_sl_updates(last_accuracy: float | None, config: SLConfig) -> int:
    """J of Table 1: ``updates_below`` until an accuracy >= the threshold, then
    ``updates_above``; 0 when ``updates_below`` is 0 (SL off). None or NaN counts as below."""
    if config.updates_below == 0:
        return 0
    if last_accuracy is None or math.isnan(last_accuracy):
        return config.updates_below
    return (
        config.updates_above if last_accuracy >= config.accuracy_threshold else config.updates_below
    )


def sample_segments(
    demos: Sequence[DemoLike],
    batch_size: int,
    part_len: int,
    rng: np.random.Generator,
    with_obs: bool = False,
    frame_stack: int = 0,
) -> SLBatch:
    """``batch_size`` segments of ``part_len`` steps from demos picked uniformly (with
    replacement) among those with at least one step.

    A segment is ``m`` consecutive steps ``start .. start+m-1`` of a stored trajectory ``g``;
    the policy is shown the part the DemoFollower would show an agent that has just reached
    ``g[start]`` and switched parts there: ``g[start .. start+m]`` (zero-padded, masked past
    ``g[L]``), with its recurrent state reset at the segment's first step. ``start`` is uniform
    over ``0 .. max(L - m, 0)``, so every segment is full unless the trajectory is shorter than
    m (the official release samples the same way); padded steps (past ``L``) carry no loss.
    The chosen demos are concatenated once and every segment's states, actions and demo part
    gathered with one fancy index into the time-major ``(m, B, ...)`` batch.
    ``frame_stack`` K > 1: demos holding (L + 1, 1, H, W) newest frames give segments of the
    (K, H, W) stacks rebuilt from them (:mod:`hdtsil.nets.framestack`); demos holding whole stacks
    (a buffer written before frames were kept) are used as they are."""
    if part_len < 1:
        raise ValueError(f"sample_segments: part_len must be >= 1, got {part_len}")
    pool = [d for d in demos if len(d.actions) > 0]
    if not pool:
        raise ValueError("sample_segments: no demo has a single step")
    m = part_len
    chosen = [pool[i] for i in rng.integers(0, len(pool), size=batch_size)]
    lengths = np.array([len(d.actions) for d in chosen], dtype=np.int64)
    for k, d in enumerate(chosen):
        if len(d.embeddings) != lengths[k] + 1:
            raise ValueError(
                f"sample_segments: demo with {lengths[k]} actions has {len(d.embeddings)} "
                f"embeddings, expected {lengths[k] + 1}"
            )
    starts = rng.integers(0, np.maximum(lengths - m, 0) + 1)
    state_off = np.concatenate([[0], np.cumsum(lengths + 1)[:-1]])
    action_off = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    j = np.arange(m + 1)
    state_pos = starts[:, None] + j[None, :]  # (B, m+1) demo indices
    part_mask = state_pos <= lengths[:, None]
    state_idx = state_off[:, None] + np.minimum(state_pos, lengths[:, None])
    valid = part_mask[:, 1:]  # step t exists iff start + t < L, i.e. state start+t+1 exists
    action_idx = action_off[:, None] + np.minimum(state_pos[:, :m], lengths[:, None] - 1)

    flat_emb = np.concatenate([np.asarray(d.embeddings, dtype=np.float32) for d in chosen])
    part = flat_emb[state_idx]  # (B, m+1, D)
    part[~part_mask] = 0.0  # padding as the DemoFollower shows it
    flat_act = np.concatenate([np.asarray(d.actions) for d in chosen])
    actions = flat_act[action_idx]
    actions[~valid] = 0
    obs = None
    if with_obs:
        if any(getattr(d, "obs", None) is None for d in chosen):
            raise ValueError("sample_segments: the policy needs observations but a demo has none")
        flat_obs = np.concatenate([np.asarray(d.obs) for d in chosen])
        if frame_stack > 1 and flat_obs.shape[1:2] == (1,):  # newest frames: rebuild stacks
            first = np.broadcast_to(state_off[:, None], state_idx.shape)[:, :m]
            seg_obs = gather_stacks(flat_obs, state_idx[:, :m], first, frame_stack)
        else:
            seg_obs = flat_obs[state_idx[:, :m]]
        obs = torch.from_numpy(seg_obs.swapaxes(0, 1).copy())

    emb_t = torch.from_numpy(part[:, :m].swapaxes(0, 1).copy())  # agent's own states
    demo_t = torch.from_numpy(part).unsqueeze(0).expand(m, *part.shape)
    mask_t = torch.from_numpy(part_mask).unsqueeze(0).expand(m, *part_mask.shape)
    reset = torch.zeros(m, batch_size, dtype=torch.bool)
    reset[0] = True
    act_t = torch.from_numpy(actions.swapaxes(0, 1).copy())
    act_t = act_t.float() if act_t.is_floating_point() else act_t.long()
    valid_t = torch.from_numpy(valid.T.copy())
    return SLBatch(obs, emb_t, demo_t, mask_t, reset, act_t, valid_t)


def _to(batch: SLBatch, device: torch.device) -> SLBatch:
    """The batch's tensors on ``device`` (the policy's)."""
    return SLBatch(*(None if x is None else x.to(device) for x in batch))


def _select(batch: SLBatch, idx: np.ndarray) -> SLBatch:
    ix = torch.as_tensor(idx, dtype=torch.long, device=batch.emb.device)
    return SLBatch(*(None if x is None else x.index_select(1, ix) for x in batch))


def sl_loss(policy: TrajectoryPolicy, batch: SLBatch, tolerance: float = 0.1) -> SLTerms:
    """Eq. 3 on a batch: mean over valid steps of -log pi(a_t) (cross-entropy or Gaussian
    NLL) and the accuracy of the policy's mode (argmax; for Gaussian actions, within
    ``tolerance`` in every dimension)."""
    h0 = policy.initial_state(batch.emb.shape[1])
    out = policy(batch.obs, batch.emb, batch.demo, batch.demo_mask, batch.reset, h0)
    valid = batch.valid.to(out.value.dtype)
    count = valid.sum().clamp(min=1.0)
    loss = -(out.dist.log_prob(batch.actions) * valid).sum() / count
    with torch.no_grad():
        mode = out.dist.mode()
        if isinstance(out.dist, CategoricalDist):
            hit = mode == batch.actions
        else:
            hit = ((mode - batch.actions).abs() <= tolerance).all(-1)
        accuracy = (hit.to(valid.dtype) * valid).sum() / count
    return SLTerms(loss, accuracy)


def sl_update(
    policy: TrajectoryPolicy,
    optimizer: torch.optim.Optimizer,
    demos: Sequence[DemoLike],
    part_len: int,
    config: SLConfig,
    rng: np.random.Generator,
    last_accuracy: float | None,
    frame_stack: int = 0,
) -> SLStats:
    """J = :func:`num_sl_updates` (last_accuracy) SL updates on segments of ``demos``
    (``frame_stack``: see :func:`sample_segments`). One update draws ``num_segments`` segments
    and takes one gradient step per minibatch of ``num_segments / num_minibatches`` of them,
    as the release does (32 segments, 4 minibatches of 8).

    Nothing runs (NaN loss and accuracy, 0 updates) when J is 0 or fewer than
    ``config.min_demos`` of ``demos`` have at least one step. That count is over the list as
    given, duplicates included: the learner passes demos drawn uniformly *with replacement*
    from the buffer (``TrajectoryBuffer.sample_uniform``), so 320 draws from 2 trajectories
    count 320. A threshold on distinct trajectories is the caller's (``Learner`` skips SL while
    the buffer holds fewer than ``min_demos`` entries).

    ``part_len`` is the DemoFollower's m. The optimiser may be the one PPO uses: its learning
    rate is set to ``config.lr`` for these steps and restored afterwards (the release shares
    one Adam between PPO and SL).
    """
    updates = num_sl_updates(last_accuracy, config)
    usable = sum(1 for d in demos if len(d.actions) > 0)
    if updates == 0 or usable < config.min_demos:
        return SLStats(float("nan"), float("nan"), 0)
    with_obs = policy.obs_shape is not None
    params = [p for group in optimizer.param_groups for p in group["params"]]
    saved_lr = [group["lr"] for group in optimizer.param_groups]
    if config.lr is not None:
        for group in optimizer.param_groups:
            group["lr"] = config.lr
    losses, accs = [], []
    try:
        for _ in range(updates):
            batch = sample_segments(
                demos, config.num_segments, part_len, rng, with_obs, frame_stack
            )
            batch = _to(batch, policy.device)
            order = rng.permutation(config.num_segments)
            for idx in np.array_split(order, config.num_minibatches):
                terms = sl_loss(policy, _select(batch, idx), config.continuous_tolerance)
                guarded_step(
                    optimizer, terms.loss, params, config.max_grad_norm,
                    "SL loss (imitation cross-entropy)",
                )  # fmt: skip
                losses.append(float(terms.loss.detach()))
                accs.append(float(terms.accuracy))
    finally:
        for group, lr in zip(optimizer.param_groups, saved_lr, strict=True):
            group["lr"] = lr
    return SLStats(float(np.mean(losses)), float(np.mean(accs)), updates)

"""Stein variational gradient descent over K parameter vectors (SVPG's update, Liu et al. 2017).

For particles theta_1..theta_K with objective gradients g_j (ascent directions), each particle
moves along ``phi_i = 1/K sum_j [k(theta_j, theta_i) g_j / alpha + grad_{theta_j}
k(theta_j, theta_i)]``: a kernel-weighted average of the gradients (the temperature alpha
scales the objective against the repulsion) plus a term that pushes particles apart. The kernel
is RBF, ``k(x, y) = exp(-|x - y|^2 / h)``, with the median heuristic ``h = med / log K``
(``med``: the median squared distance over the K (K - 1) / 2 pairs).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn.utils import parameters_to_vector

from hdtsil.learn.guards import check_finite
from hdtsil.learn.ppo import (
    PPOConfig,
    RolloutBatch,
    UpdateStats,
    env_minibatches,
    explained_variance,
    minibatch_loss,
)

__all__ = ["flat_grads", "flat_params", "median_bandwidth", "member_gradients", "rbf_kernel",
           "set_flat_grads", "svgd_direction", "svpg_update"]  # fmt: skip


def median_bandwidth(sq_dists: Tensor) -> float:
    """``h`` of the median heuristic from the (K, K) squared distances; 1 where it is not
    defined (one particle, or all particles equal)."""
    k = sq_dists.shape[0]
    if k < 2:
        return 1.0
    i, j = torch.triu_indices(k, k, offset=1)
    med = float(sq_dists[i, j].median())
    h = med / math.log(k)
    return h if h > 0 else 1.0


def rbf_kernel(params: Tensor, bandwidth: float | None = None) -> tuple[Tensor, float]:
    """(K, K) kernel ``k[j, i] = exp(-|theta_j - theta_i|^2 / h)`` of (K, P) particles and the
    ``h`` used (the median heuristic when ``bandwidth`` is None)."""
    if params.dim() != 2:
        raise ValueError(f"params must be (K, P), got {tuple(params.shape)}")
    sq = torch.cdist(params, params).pow(2)
    h = median_bandwidth(sq) if bandwidth is None else float(bandwidth)
    if not h > 0:
        raise ValueError(f"bandwidth must be positive, got {h}")
    return torch.exp(-sq / h), h


def svgd_direction(
    params: Tensor, grads: Tensor, temperature: float, bandwidth: float | None = None
) -> tuple[Tensor, float]:
    """(K, P) ascent directions ``phi`` of (K, P) particles with (K, P) objective gradients, and
    the bandwidth used (module docstring)."""
    if grads.shape != params.shape:
        raise ValueError(f"grads {tuple(grads.shape)} and params {tuple(params.shape)} differ")
    if not temperature > 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    kern, h = rbf_kernel(params, bandwidth)
    k = params.shape[0]
    driving = kern.T @ grads / temperature  # row i: sum_j k[j, i] g_j / alpha
    # sum_j grad_{theta_j} k(theta_j, theta_i) = 2 / h sum_j k[j, i] (theta_i - theta_j)
    repulsive = (2.0 / h) * (kern.sum(dim=0)[:, None] * params - kern.T @ params)
    return (driving + repulsive) / k, h


def flat_params(modules: Sequence[nn.Module]) -> Tensor:
    """(K, P) the parameters of K modules of one architecture, each flattened."""
    return torch.stack([parameters_to_vector(m.parameters()).detach() for m in modules])


def flat_grads(modules: Sequence[nn.Module]) -> Tensor:
    """(K, P) the ``.grad`` of each module's parameters, flattened (zeros where None)."""
    rows = []
    for m in modules:
        rows.append(torch.cat([
            (p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1)
            for p in m.parameters()
        ]))  # fmt: skip
    return torch.stack(rows)


def set_flat_grads(modules: Sequence[nn.Module], grads: Tensor) -> None:
    """Write row k of (K, P) ``grads`` into module k's ``.grad`` (the inverse of
    :func:`flat_grads`)."""
    for m, row in zip(modules, grads, strict=True):
        at = 0
        for p in m.parameters():
            n = p.numel()
            p.grad = row[at : at + n].reshape(p.shape).clone()
            at += n
        if at != row.numel():
            raise ValueError(f"gradient row of {row.numel()} values for {at} parameters")


def _member_batches(batch: RolloutBatch, k: int) -> list[RolloutBatch]:
    n = batch.emb.shape[1]
    if n % k:
        raise ValueError(f"{n} envs cannot be split evenly among {k} policies")
    size = n // k
    return [batch.select_envs(np.arange(i * size, (i + 1) * size)) for i in range(k)]


def member_gradients(
    members: Sequence[nn.Module],
    batches: Sequence[RolloutBatch],
    config: PPOConfig,
    loss_name: str = "PPO loss",
) -> list[Any]:
    """Each member's PPO loss on its own minibatch, backpropagated into its ``.grad`` (the
    members share no parameter, so one backward pass of the sum gives each its own gradient);
    returns the loss terms."""
    terms = []
    for i, (member, mb) in enumerate(zip(members, batches, strict=True)):
        t = minibatch_loss(member, mb, config)
        check_finite(t.total, f"{loss_name} of policy {i} (policy + value - entropy)")
        terms.append(t)
    torch.stack([t.total for t in terms]).sum().backward()
    return terms


def svpg_update(
    policy: Any,
    optimizer: torch.optim.Optimizer,
    batch: RolloutBatch,
    config: PPOConfig,
    rng: np.random.Generator,
    loss_name: str = "PPO loss",
    temperature: float = 1.0,
) -> UpdateStats:
    """PPO for the K members of a :class:`~hdtsil.nets.ensemble.PolicyEnsemble`, each on the
    envs it acted for, their gradients combined by SVGD before every step (Stein variational
    policy gradient with the PPO objective as J): ``config.epochs`` passes, each in
    ``config.minibatches`` minibatches per member (at most its N/K envs), drawn per member
    with ``rng``; each member's direction ``phi_k`` clipped to ``config.max_grad_norm``.
    Statistics are means over members and minibatches."""
    batch.check()
    members = list(policy.members)
    k = len(members)
    batches = _member_batches(batch, k)
    size = batches[0].emb.shape[1]
    per = min(config.minibatches, size)
    sums = np.zeros(6)
    steps = 0
    for _ in range(config.epochs):
        splits = [env_minibatches(size, per, rng) for _ in range(k)]
        for b in range(per):
            optimizer.zero_grad(set_to_none=True)
            mbs = [batches[i].select_envs(splits[i][b]) for i in range(k)]
            terms = member_gradients(members, mbs, config, loss_name)
            # SVGD on ascent directions: the gradient of -loss
            phi, _ = svgd_direction(flat_params(members), -flat_grads(members), temperature)
            set_flat_grads(members, -phi)
            norms = torch.stack([nn.utils.clip_grad_norm_(m.parameters(), config.max_grad_norm)
                                 for m in members])  # fmt: skip
            check_finite(norms.sum(), f"{loss_name}'s SVGD direction norm")
            optimizer.step()
            for t in terms:
                sums[:5] += [float(t.policy.detach()), float(t.value.detach()),
                             float(t.entropy.detach()), float(t.approx_kl),
                             float(t.clip_fraction)]  # fmt: skip
            sums[5] += float(norms.mean()) * k
            steps += k
    means = sums / steps
    return UpdateStats(*means.tolist(), explained_variance(batch.values, batch.returns))

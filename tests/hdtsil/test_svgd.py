"""SVGD over policy parameters: a hand-computed two-particle case, the bandwidth, a slow
reference, flattening round trips; the policy ensemble and the SVPG update."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

from hdtsil.learn.ppo import PPOConfig, make_optimizer, minibatch_loss
from hdtsil.learn.svgd import (
    flat_grads,
    flat_params,
    median_bandwidth,
    member_gradients,
    rbf_kernel,
    set_flat_grads,
    svgd_direction,
    svpg_update,
)
from hdtsil.nets import NetConfig, TrajectoryPolicy
from hdtsil.nets.ensemble import PolicyEnsemble
from tests.hdtsil.test_ppo import collect, make_batch

TINY = NetConfig(embed_units=8, hidden_size=16, attention_units=8, use_demo=False)


def test_two_particles_by_hand():
    # theta = 0 and 1, gradients 1 and 0, alpha = 1: one pair at squared distance 1, so
    # h = 1 / log 2 and k(theta_1, theta_2) = exp(-log 2) = 1/2
    params = torch.tensor([[0.0], [1.0]], dtype=torch.float64)
    grads = torch.tensor([[1.0], [0.0]], dtype=torch.float64)
    phi, h = svgd_direction(params, grads, temperature=1.0)
    assert h == pytest.approx(1 / math.log(2))
    log2 = math.log(2)
    # phi_1 = 1/2 [1 * 1 + 0.5 * 0 + 2 log2 (0.5 * (0 - 1))] = (1 - log 2) / 2
    # phi_2 = 1/2 [0.5 * 1 + 1 * 0 + 2 log2 (0.5 * (1 - 0))] = (0.5 + log 2) / 2
    assert phi[0, 0].item() == pytest.approx((1 - log2) / 2)
    assert phi[1, 0].item() == pytest.approx((0.5 + log2) / 2)
    # a higher temperature weighs the gradients less and leaves the repulsion as it is
    phi10, _ = svgd_direction(params, grads, temperature=10.0)
    assert phi10[0, 0].item() == pytest.approx((0.1 - log2) / 2)


def test_median_bandwidth():
    # four particles on a line at 0, 1, 2, 4: squared distances of the 6 pairs
    # 1, 4, 16, 1, 9, 4 -> median (torch: the lower middle) 4, h = 4 / log 4
    x = torch.tensor([[0.0], [1.0], [2.0], [4.0]])
    sq = torch.cdist(x, x).pow(2)
    assert median_bandwidth(sq) == pytest.approx(4 / math.log(4))
    assert median_bandwidth(torch.zeros(1, 1)) == 1.0  # one particle
    assert median_bandwidth(torch.zeros(3, 3)) == 1.0  # all equal
    kern, h = rbf_kernel(x, bandwidth=2.0)
    assert h == 2.0 and kern[0, 3].item() == pytest.approx(math.exp(-16 / 2))
    assert torch.allclose(kern, kern.T) and torch.allclose(kern.diagonal(), torch.ones(4))


def test_against_a_loop_over_pairs():
    gen = torch.Generator().manual_seed(0)
    params = torch.randn(5, 7, generator=gen, dtype=torch.float64)
    grads = torch.randn(5, 7, generator=gen, dtype=torch.float64)
    phi, h = svgd_direction(params, grads, temperature=3.0)
    want = torch.zeros_like(params)
    for i in range(5):
        for j in range(5):
            d = params[j] - params[i]
            kji = math.exp(-float(d @ d) / h)
            # grad wrt theta_j of exp(-|theta_j - theta_i|^2 / h) = -2 / h (theta_j - theta_i) k
            want[i] += kji * grads[j] / 3.0 - 2.0 / h * d * kji
    assert torch.allclose(phi, want / 5)


def test_one_particle_is_the_scaled_gradient():
    params, grads = torch.randn(1, 4), torch.randn(1, 4)
    phi, _ = svgd_direction(params, grads, temperature=2.0)
    assert torch.allclose(phi, grads / 2.0)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="differ"):
        svgd_direction(torch.zeros(2, 3), torch.zeros(2, 4), 1.0)
    with pytest.raises(ValueError, match="temperature"):
        svgd_direction(torch.zeros(2, 3), torch.zeros(2, 3), 0.0)
    with pytest.raises(ValueError, match=r"\(K, P\)"):
        rbf_kernel(torch.zeros(3))


def test_flatten_round_trip():
    torch.manual_seed(0)
    nets = [nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 2)) for _ in range(3)]
    p = flat_params(nets)
    assert p.shape == (3, 3 * 4 + 4 + 4 * 2 + 2)
    assert torch.equal(p[1, :12], nets[1][0].weight.detach().reshape(-1))
    g = torch.arange(p.numel(), dtype=torch.float32).reshape(p.shape)
    set_flat_grads(nets, g)
    assert torch.equal(flat_grads(nets), g)
    assert torch.equal(nets[2][2].bias.grad, g[2, -2:])
    with pytest.raises(ValueError, match="parameters"):
        set_flat_grads(nets, torch.zeros(3, p.shape[1] + 1))


def _ensemble(k: int = 2) -> PolicyEnsemble:
    return PolicyEnsemble([TrajectoryPolicy(3, gym.spaces.Discrete(4), config=TINY, seed=i)
                           for i in range(k)])  # fmt: skip


def test_each_member_acts_for_its_own_block_of_envs():
    ens = _ensemble(2)
    g = torch.Generator().manual_seed(0)
    emb, reset = torch.rand(6, 3, generator=g), torch.ones(6, dtype=torch.bool)
    h = ens.initial_state(6)
    out = ens.act(None, emb, None, None, reset, h, deterministic=True)
    for k, s in enumerate(ens.blocks(6)):
        alone = ens.members[k].act(None, emb[s], None, None, reset[s], h[s], deterministic=True)
        assert torch.equal(out.action[s], alone.action) and torch.equal(out.value[s], alone.value)
        assert torch.equal(ens.value(None, emb, None, None, reset, h)[s], alone.value)
    assert ens.member_of(np.array([0, 2, 3, 5]), 6).tolist() == [0, 0, 1, 1]
    with pytest.raises(ValueError, match="evenly"):
        ens.blocks(5)


def _rollout(ens: PolicyEnsemble, n: int = 4, t_len: int = 6):
    fields, _ = collect(ens, t_len, n, ens.initial_state(n), seed=1)
    fields.update(demo=None, demo_mask=None)
    return make_batch(fields, seed=2)


def test_each_members_gradient_comes_from_its_own_rollouts_only():
    ens = _ensemble(2)
    batch = _rollout(ens)
    cfg = PPOConfig(num_envs=4, num_steps=6, minibatches=1)
    halves = [batch.select_envs(np.arange(0, 2)), batch.select_envs(np.arange(2, 4))]
    member_gradients(list(ens.members), halves, cfg)
    together = flat_grads(list(ens.members))
    for k, m in enumerate(ens.members):
        m.zero_grad(set_to_none=True)
        minibatch_loss(m, halves[k], cfg).total.backward()
        assert torch.allclose(together[k], flat_grads([m])[0])
    # another member's rewards change nothing of this member's gradient
    ens.zero_grad(set_to_none=True)
    other = halves[1]._replace(advantages=halves[1].advantages + 5.0 * torch.randn(6, 2))
    member_gradients(list(ens.members), [halves[0], other], cfg)
    assert torch.allclose(flat_grads(list(ens.members))[0], together[0])


def test_svpg_update_moves_each_member_along_its_svgd_direction():
    # one epoch, one minibatch, plain SGD with lr 1: the step is exactly -(-phi) = phi
    ens = _ensemble(2)
    batch = _rollout(ens)
    cfg = PPOConfig(num_envs=4, num_steps=6, minibatches=1, epochs=1, max_grad_norm=1e9,
                    norm_adv=False)  # fmt: skip
    before = flat_params(list(ens.members))
    halves = [batch.select_envs(np.arange(0, 2)), batch.select_envs(np.arange(2, 4))]
    member_gradients(list(ens.members), halves, cfg)
    phi, _ = svgd_direction(before, -flat_grads(list(ens.members)), temperature=3.0)
    ens.zero_grad(set_to_none=True)
    opt = torch.optim.SGD(ens.parameters(), lr=1.0)
    stats = svpg_update(ens, opt, batch, cfg, np.random.default_rng(0), temperature=3.0)
    assert torch.allclose(flat_params(list(ens.members)) - before, phi, atol=1e-6)
    assert np.isfinite(stats.policy_loss) and stats.grad_norm > 0


def test_svpg_update_is_deterministic():
    out = []
    for _ in range(2):
        ens = _ensemble(2)
        batch = _rollout(ens)
        cfg = PPOConfig(num_envs=4, num_steps=6, minibatches=2, epochs=2)
        svpg_update(ens, make_optimizer(ens, cfg), batch, cfg, np.random.default_rng(3))
        out.append(flat_params(list(ens.members)))
    assert torch.equal(out[0], out[1])

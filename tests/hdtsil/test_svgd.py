"""SVGD over policy parameters: a hand-computed two-particle case, the bandwidth, a slow
reference, flattening round trips."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from hdtsil.learn.svgd import (
    flat_grads,
    flat_params,
    median_bandwidth,
    rbf_kernel,
    set_flat_grads,
    svgd_direction,
)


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

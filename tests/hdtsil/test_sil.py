"""Tests of hdtsil.learn.sil: returns, the replay buffer, the SIL loss and update (Oh et al.
2018)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from hdtsil.learn.ppo import PPOConfig, make_optimizer
from hdtsil.learn.sil import SILBuffer, SILConfig, discounted_returns, sil_loss, sil_update
from hdtsil.nets import NetConfig, TrajectoryPolicy

torch.set_num_threads(1)

H = 16
TINY = NetConfig(embed_units=8, hidden_size=H, use_demo=False)


def policy(seed: int = 0) -> TrajectoryPolicy:
    return TrajectoryPolicy(3, gym.spaces.Discrete(4), config=TINY, seed=seed)


def episode(rng: np.random.Generator, t: int, start: float = 0.0):
    emb = np.stack([np.full(t, start), np.arange(t), np.zeros(t)], 1).astype(np.float32)
    return emb, rng.integers(0, 4, t), rng.random(t), rng.normal(size=(t, H)).astype(np.float32)


def test_discounted_returns_by_hand():
    np.testing.assert_allclose(discounted_returns(np.array([1.0, 0.0, 2.0]), 0.5), [1.5, 1.0, 2.0])
    assert discounted_returns(np.zeros(0), 0.9).shape == (0,)


def test_buffer_stores_returns_and_overwrites_oldest():
    rng = np.random.default_rng(0)
    buf = SILBuffer(SILConfig(capacity=5, gamma=0.5), 3, hidden_size=H)
    e1, e2 = episode(rng, 3, 1.0), episode(rng, 4, 2.0)
    buf.add_episode(*e1[:3], hidden=e1[3])
    assert len(buf) == 3
    np.testing.assert_allclose(buf.returns[:3], discounted_returns(e1[2], 0.5), rtol=1e-6)
    buf.add_episode(*e2[:3], hidden=e2[3])
    assert len(buf) == 5 and buf.pos == 2
    # e1 filled slots 0..2, e2 fills 3, 4, 0, 1: only e1's last step (slot 2) is left.
    np.testing.assert_array_equal(buf.emb[[3, 4, 0, 1], 0], [2.0] * 4)
    np.testing.assert_array_equal(buf.emb[2], e1[0][2])
    np.testing.assert_array_equal(buf.hidden[[3, 4, 0, 1]], e2[3])
    np.testing.assert_allclose(buf.returns[[3, 4, 0, 1]], discounted_returns(e2[2], 0.5), rtol=1e-6)
    long = episode(rng, 7, 3.0)
    buf.add_episode(*long[:3])  # longer than the buffer: its last 5 steps, zero hidden
    np.testing.assert_array_equal(np.sort(buf.emb[:, 1]), np.arange(2, 7))
    assert not buf.hidden.any()


def test_buffer_input_errors():
    rng = np.random.default_rng(1)
    buf = SILBuffer(SILConfig(capacity=10), 3, hidden_size=H)
    emb, act, rew, hid = episode(rng, 4)
    with pytest.raises(ValueError, match="emb has shape"):
        buf.add_episode(emb[:, :2], act, rew)
    with pytest.raises(ValueError, match="actions has shape"):
        buf.add_episode(emb, act[:3], rew)
    with pytest.raises(ValueError, match="rewards has shape"):
        buf.add_episode(emb, act, rew[:3])
    with pytest.raises(ValueError, match="hidden has shape"):
        buf.add_episode(emb, act, rew, hidden=hid[:, :3])
    with pytest.raises(ValueError, match="obs given=True"):
        buf.add_episode(emb, act, rew, obs=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="empty"):
        buf.sample(3)


def test_prioritised_sampling_and_weights():
    rng = np.random.default_rng(2)
    buf = SILBuffer(SILConfig(capacity=50, alpha=1.0, beta=0.5), 3, seed=3)
    buf.add_episode(*episode(rng, 10)[:3])
    assert np.all(buf.priorities[:10] == 1.0)  # new transitions: max priority
    buf.update_priorities(np.arange(10), np.r_[np.zeros(9), 5.0])
    assert np.mean(buf.sample(1000).indices == 9) > 0.99
    # p = priority / sum: 9 / 18 for slot 9, 1 / 18 for the others; w = (N p)^-beta / max.
    buf.update_priorities(np.arange(10), np.r_[np.ones(9), 9.0])
    batch = buf.sample(20_000)
    assert abs(np.mean(batch.indices == 9) - 0.5) < 4 * math.sqrt(0.25 / 20_000)
    w = batch.weights.numpy()
    np.testing.assert_allclose(w[batch.indices != 9], 1.0, rtol=1e-5)
    np.testing.assert_allclose(w[batch.indices == 9], (5.0 / (10 / 18)) ** -0.5, rtol=1e-5)
    buf.update_priorities(np.arange(10), np.r_[np.zeros(9), 5.0])
    buf.add_episode(*episode(rng, 2)[:3])
    np.testing.assert_allclose(buf.priorities[10:12], 9.0 + 1e-6)  # the max seen
    uniform = SILBuffer(SILConfig(capacity=50, alpha=0.0), 3, seed=3)
    uniform.add_episode(*episode(rng, 10)[:3])
    uniform.update_priorities(np.arange(10), np.r_[np.zeros(9), 5.0])
    n = 200_000  # each slot at 1/10 within 4 sigma (+-0.27 percentage points)
    b = uniform.sample(n)
    assert np.all(b.weights.numpy() == 1.0)
    freq = np.bincount(b.indices, minlength=10) / n
    assert np.abs(freq - 0.1).max() < 4 * math.sqrt(0.1 * 0.9 / n)


def test_state_dict_round_trip_continues_identically():
    rng = np.random.default_rng(4)
    cfg = SILConfig(capacity=20)
    buf = SILBuffer(cfg, 3, hidden_size=H, seed=5)
    for t in (6, 9, 8):
        e = episode(rng, t)
        buf.add_episode(*e[:3], hidden=e[3])
    buf.update_priorities(np.arange(5), np.arange(5.0))
    copy = SILBuffer(cfg, 3, hidden_size=H, seed=99)
    copy.load_state_dict(buf.state_dict())
    a, b = buf.sample(16), copy.sample(16)
    np.testing.assert_array_equal(a.indices, b.indices)
    assert torch.equal(a.hidden, b.hidden) and torch.equal(a.returns, b.returns)
    assert (copy.pos, len(copy)) == (buf.pos, len(buf))
    with pytest.raises(ValueError, match="exceed capacity"):
        SILBuffer(SILConfig(capacity=4), 3, hidden_size=H).load_state_dict(buf.state_dict())


def test_sil_loss_by_hand_and_only_positive_advantages_count():
    pol = policy()
    rng = np.random.default_rng(6)
    cfg = SILConfig(capacity=64, alpha=0.0, value_coef=0.01)
    buf = SILBuffer(cfg, 3, hidden_size=H, seed=1)
    e = episode(rng, 12)
    buf.add_episode(e[0], e[1], 3.0 * e[2] - 1.0, hidden=e[3])
    batch = buf.sample(32)
    terms = sil_loss(pol, batch, cfg)
    ev = pol.evaluate_actions(None, batch.emb[None], None, None, torch.zeros(1, 32, dtype=bool),
                              batch.hidden, batch.actions[None])  # fmt: skip
    adv = (batch.returns - ev.value[0]).clamp(min=0)
    n = (adv > 0).sum()
    assert 0 < n < 32  # some replayed returns beat V, some do not
    want_pi = -(ev.log_prob[0] * adv).sum() / n
    want_v = 0.5 * (adv**2).sum() / n
    torch.testing.assert_close(terms.policy, want_pi.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(terms.value, want_v.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(
        terms.total, (want_pi + 0.01 * want_v).detach(), rtol=1e-5, atol=1e-6
    )
    assert float(terms.valid_fraction) == pytest.approx(float(n) / 32)
    # Actions of transitions with R <= V do not matter.
    bad = adv == 0
    other = batch._replace(actions=torch.where(bad, (batch.actions + 1) % 4, batch.actions))
    torch.testing.assert_close(sil_loss(pol, other, cfg).total, terms.total)
    # The stored hidden state is what the step starts from.
    moved = batch._replace(hidden=batch.hidden + 1.0)
    assert not torch.allclose(sil_loss(pol, moved, cfg).total, terms.total)


def test_sil_loss_weights_each_transition_by_its_importance_weight():
    """Prioritised replay (alpha > 0): the batch's weights are not all 1, and each transition's
    policy and value terms are scaled by its weight (the count of R > V is not)."""
    pol = policy(seed=3)
    rng = np.random.default_rng(7)
    cfg = SILConfig(capacity=64, alpha=0.6, beta=0.4, value_coef=0.01)
    buf = SILBuffer(cfg, 3, hidden_size=H, seed=2)
    e = episode(rng, 16)
    buf.add_episode(e[0], e[1], 3.0 * e[2] - 1.0, hidden=e[3])
    buf.update_priorities(np.arange(16), np.linspace(0.0, 3.0, 16))
    batch = buf.sample(48)
    w = batch.weights
    assert float(w.max()) == 1.0 and float(w.min()) < 0.9  # non-uniform weights
    # Weights are (N p_i)^-beta / max over the batch, p_i = prio_i^alpha / sum.
    p = buf.priorities[:16] ** 0.6
    p /= p.sum()
    want_w = (16 * p[batch.indices]) ** -0.4
    np.testing.assert_allclose(w.numpy(), want_w / want_w.max(), rtol=1e-5)
    terms = sil_loss(pol, batch, cfg)
    ev = pol.evaluate_actions(None, batch.emb[None], None, None, torch.zeros(1, 48, dtype=bool),
                              batch.hidden, batch.actions[None])  # fmt: skip
    adv = (batch.returns - ev.value[0]).clamp(min=0)
    n = (adv > 0).sum()
    assert 0 < n < 48
    want_pi = -(w * ev.log_prob[0] * adv).sum() / n
    want_v = 0.5 * (w * adv**2).sum() / n
    torch.testing.assert_close(terms.policy, want_pi.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(terms.value, want_v.detach(), rtol=1e-5, atol=1e-6)
    # Unit weights give a different loss: the weights are really applied.
    flat = sil_loss(pol, batch._replace(weights=torch.ones_like(w)), cfg)
    assert not torch.allclose(flat.policy, terms.policy)
    # Doubling one transition's weight adds exactly its term once more.
    i = int(torch.argmax(adv))
    w2 = w.clone()
    w2[i] *= 2
    extra = -(w[i] * ev.log_prob[0, i] * adv[i]) / n
    torch.testing.assert_close(
        sil_loss(pol, batch._replace(weights=w2), cfg).policy,
        (want_pi + extra).detach(),
        rtol=1e-5,
        atol=1e-6,
    )


def test_sil_loss_refuses_demo_policy():
    pol = TrajectoryPolicy(3, gym.spaces.Discrete(4), config=NetConfig(hidden_size=H))
    buf = SILBuffer(SILConfig(capacity=8), 3, hidden_size=H)
    buf.add_episode(*episode(np.random.default_rng(0), 3)[:3])
    with pytest.raises(ValueError, match="use_demo=False"):
        sil_loss(pol, buf.sample(2), SILConfig())


def test_sil_update_imitates_good_actions_and_refreshes_priorities():
    pol = policy(seed=2)
    cfg = SILConfig(capacity=200, batch_size=32, num_updates=4, min_size=20)
    opt = make_optimizer(pol, PPOConfig(lr=1e-2))
    buf = SILBuffer(cfg, 3, hidden_size=0, seed=3)
    skipped = sil_update(pol, opt, buf, cfg)
    assert skipped.num_updates == 0 and math.isnan(skipped.policy_loss)
    emb = np.stack([np.zeros(20), np.arange(20) / 20, np.zeros(20)], 1).astype(np.float32)
    buf.add_episode(emb, np.zeros(20, np.int64), np.r_[np.zeros(19), 5.0])  # action 0 pays off
    buf.add_episode(emb, np.full(20, 2, np.int64), np.zeros(20))  # action 2 does not

    def prob0():
        h = pol.initial_state(20)
        with torch.no_grad():
            out = pol(
                None, torch.from_numpy(emb)[None], None, None, torch.zeros(1, 20, dtype=bool), h
            )
        return float(out.dist.log_probs[0, :, 0].exp().mean())

    before = prob0()
    for _ in range(5):
        stats = sil_update(pol, opt, buf, cfg)
    assert stats.num_updates == 4 and math.isfinite(stats.policy_loss)
    assert prob0() > before + 0.1
    assert np.any(buf.priorities[: len(buf)] != 1.0)

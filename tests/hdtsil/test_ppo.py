"""Tests of hdtsil.learn.ppo: GAE, the PPO loss terms, recurrent minibatching and the update."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from hdtsil.learn.ppo import (
    PPOConfig,
    RolloutBatch,
    env_minibatches,
    gae,
    make_optimizer,
    ppo_loss,
    ppo_update,
)
from hdtsil.nets import NetConfig, TrajectoryPolicy
from tests.hypothesis_profiles import examples

torch.set_num_threads(1)

TINY = NetConfig(embed_units=8, hidden_size=16, attention_units=8)


# ----------------------------------------------------------------------------------- GAE


def test_gae_hand_computed():
    gamma, lam = 0.9, 0.8
    rewards = np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [2.0, 2.0, 2.0]])
    values = np.array([[0.5, 0.5, 0.5], [0.4, 0.4, 0.4], [0.3, 0.3, 0.3]])
    term = np.zeros((3, 3), bool)
    trunc = np.zeros((3, 3), bool)
    term[1, 1] = True  # env 1 terminates at step 1
    trunc[1, 2] = True  # env 2 is truncated at step 1
    final = np.zeros((3, 3))
    final[1, 2] = 1.0  # V of the state env 2 arrived at when truncated
    last = np.array([0.2, 0.2, 0.2])
    # Env 0: d2 = 2 + .9*.2 - .3 = 1.88, d1 = .9*.3 - .4 = -.13, d0 = 1 + .9*.4 - .5 = .86.
    # Env 1: d1 = -.4 and no carry across step 1.  Env 2: d1 = .9*1 - .4 = .5.
    expected = np.array(
        [
            [0.86 + 0.72 * (-0.13 + 0.72 * 1.88), 0.86 + 0.72 * -0.4, 0.86 + 0.72 * 0.5],
            [-0.13 + 0.72 * 1.88, -0.4, 0.5],
            [1.88, 1.88, 1.88],
        ]
    )
    adv, ret = gae(rewards, values, term, trunc, last, gamma, lam, final_values=final)
    np.testing.assert_allclose(adv, expected, rtol=1e-6)
    np.testing.assert_allclose(ret, expected + values, rtol=1e-6)
    assert adv.dtype == np.float32 and ret.dtype == np.float32
    # Without final values a truncation is treated as a termination.
    adv2, _ = gae(rewards, values, term, trunc, last, gamma, lam)
    np.testing.assert_allclose(adv2[:, 2], adv2[:, 1], rtol=1e-6)


def slow_gae(rewards, values, term, trunc, last, gamma, lam, final):
    """Direct sum A_t = sum_l (gamma lam)^l delta_{t+l} within the episode, per env."""
    t_len, n = rewards.shape
    adv = np.zeros((t_len, n))
    for e in range(n):
        delta = np.zeros(t_len)
        for t in range(t_len):
            if term[t, e]:
                nxt = 0.0
            elif trunc[t, e]:
                nxt = 0.0 if final is None else final[t, e]
            else:
                nxt = values[t + 1, e] if t + 1 < t_len else last[e]
            delta[t] = rewards[t, e] + gamma * nxt - values[t, e]
        for t in range(t_len):
            total, k = 0.0, 0
            while t + k < t_len:
                total += (gamma * lam) ** k * delta[t + k]
                if term[t + k, e] or trunc[t + k, e]:
                    break
                k += 1
            adv[t, e] = total
    return adv


@settings(max_examples=examples(60), deadline=None)
@given(
    data=st.data(),
    t_len=st.integers(1, 9),
    n=st.integers(1, 4),
    gamma=st.floats(0.0, 1.0),
    lam=st.floats(0.0, 1.0),
    use_final=st.booleans(),
)
def test_gae_matches_slow_loop(data, t_len, n, gamma, lam, use_final):
    f = hnp.arrays(np.float64, (t_len, n), elements=st.floats(-5, 5))
    b = hnp.arrays(np.bool_, (t_len, n))
    rewards, values, final = data.draw(f), data.draw(f), data.draw(f)
    term, trunc = data.draw(b), data.draw(b)
    last = data.draw(hnp.arrays(np.float64, (n,), elements=st.floats(-5, 5)))
    final = final if use_final else None
    adv, ret = gae(rewards, values, term, trunc, last, gamma, lam, final_values=final)
    ref = slow_gae(rewards, values, term, trunc, last, gamma, lam, final)
    np.testing.assert_allclose(adv, ref, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(ret, ref + values, rtol=1e-4, atol=1e-4)


def test_gae_shape_errors_name_the_argument():
    z = np.zeros((3, 2))
    b = np.zeros((3, 2), bool)
    with pytest.raises(ValueError, match="last_values"):
        gae(z, z, b, b, np.zeros(3), 0.99, 0.95)
    with pytest.raises(ValueError, match="terminated"):
        gae(z, z, b[:2], b, np.zeros(2), 0.99, 0.95)
    with pytest.raises(ValueError, match="final_values"):
        gae(z, z, b, b, np.zeros(2), 0.99, 0.95, final_values=z[:1])


# ---------------------------------------------------------------------------------- loss


def test_ppo_loss_terms_by_hand():
    cfg = PPOConfig()  # clip 0.1, vf 0.5, ent 0.01, clipped value loss
    old = torch.zeros(3)
    new = torch.log(torch.tensor([1.2, 0.8, 1.05])).requires_grad_()
    adv = torch.tensor([1.0, 1.0, -2.0])
    values = torch.tensor([1.0, 0.0, 2.0])
    old_values = torch.tensor([0.8, 0.0, 2.5])
    returns = torch.tensor([2.0, -1.0, 2.0])
    entropy = torch.tensor([1.0, 2.0, 3.0])
    terms = ppo_loss(new, old, adv, values, old_values, returns, entropy, cfg)
    # Surrogate: max(-A r, -A clip(r)) = [-1.1, -0.8, 2.1].
    assert math.isclose(float(terms.policy.detach()), 0.2 / 3, rel_tol=1e-5)
    # Clipped values [0.9, 0.0, 2.4]: squared errors max([1, 1, 0], [1.21, 1, 0.16]).
    assert math.isclose(float(terms.value.detach()), 0.5 * 2.37 / 3, rel_tol=1e-5)
    assert math.isclose(float(terms.entropy.detach()), 2.0, rel_tol=1e-6)
    total = 0.2 / 3 + 0.5 * 0.5 * 2.37 / 3 - 0.01 * 2.0
    assert math.isclose(float(terms.total.detach()), total, rel_tol=1e-5)
    assert math.isclose(float(terms.clip_fraction.detach()), 2 / 3, rel_tol=1e-6)
    r = np.array([1.2, 0.8, 1.05])
    assert math.isclose(float(terms.approx_kl.detach()), np.mean(r - 1 - np.log(r)), rel_tol=1e-5)
    terms.total.backward()
    # Sample 0 is clipped (A > 0, r > 1 + c): no gradient. Sample 1 (r < 1 - c, A > 0) keeps
    # the unclipped term: d/dlogp of -A r / 3 = -0.8 / 3. Sample 2: -A r / 3 = 2.1 / 3.
    np.testing.assert_allclose(new.grad.numpy(), [0.0, -0.8 / 3, 2.1 / 3], rtol=1e-5, atol=1e-7)

    unclipped = PPOConfig(clip_value=False)
    terms = ppo_loss(new, old, adv, values, old_values, returns, entropy, unclipped)
    assert math.isclose(float(terms.value.detach()), 0.5 * 2.0 / 3, rel_tol=1e-5)


def test_ppo_loss_value_gradient_vanishes_when_clip_binds():
    cfg = PPOConfig()
    v = torch.tensor([1.0], requires_grad=True)  # moved 1.0 above old value 0.0, target 3
    z = torch.zeros(1)
    terms = ppo_loss(z, z, z, v, z, torch.tensor([3.0]), z, cfg)
    # max((1-3)^2=4, (0.1-3)^2=8.41): the clipped branch wins and does not depend on v.
    terms.value.backward()
    assert float(v.grad) == 0.0


def test_ppo_loss_shape_error():
    z = torch.zeros(3)
    with pytest.raises(ValueError, match="returns has shape"):
        ppo_loss(z, z, z, z, z, torch.zeros(2), z, PPOConfig())


def test_ppo_config_defaults_and_checks():
    c = PPOConfig()
    assert (c.gamma, c.lam, c.clip, c.epochs, c.minibatches) == (0.99, 0.95, 0.1, 4, 4)
    assert (c.ent_coef, c.vf_coef, c.max_grad_norm, c.adam_eps, c.lr) == (
        0.01,
        0.5,
        0.5,
        1e-5,
        2.5e-4,
    )
    assert (c.num_envs, c.num_steps, c.batch_size) == (32, 128, 4096)
    with pytest.raises(ValueError, match="PPOConfig.clip"):
        PPOConfig(clip=0.0)
    with pytest.raises(ValueError, match="PPOConfig.minibatches"):
        PPOConfig(num_envs=2, minibatches=4)


# ---------------------------------------------------------------------- minibatches, batch


def test_env_minibatches_partition_and_determinism():
    parts = env_minibatches(10, 4, np.random.default_rng(3))
    assert [len(p) for p in parts] == [3, 3, 2, 2]
    assert sorted(np.concatenate(parts).tolist()) == list(range(10))
    again = env_minibatches(10, 4, np.random.default_rng(3))
    assert all(np.array_equal(a, b) for a, b in zip(parts, again, strict=True))
    with pytest.raises(ValueError, match="cannot split 3 envs into 4"):
        env_minibatches(3, 4, np.random.default_rng(0))


def collect(policy, t_len, n, h, seed, reset_every=3):
    """A rollout stepped with ``act`` (resets every few steps, staggered per env, the demo
    part changing with them), as a collector would; returns (batch fields, h after)."""
    g = torch.Generator().manual_seed(seed)
    emb = torch.rand(t_len, n, 3, generator=g)
    demo = torch.rand(t_len, n, 4, 3, generator=g)
    mask = torch.ones(t_len, n, 4, dtype=torch.bool)
    steps = torch.arange(t_len)[:, None] + torch.arange(n)[None, :]
    reset = steps % reset_every == 0
    for t in range(1, t_len):  # the part only changes where the state is reset
        keep = ~reset[t]
        demo[t, keep] = demo[t - 1, keep]
    h0 = h
    actions, log_probs, values = [], [], []
    for t in range(t_len):
        out = policy.act(None, emb[t], demo[t], mask[t], reset[t], h, generator=g)
        actions.append(out.action)
        log_probs.append(out.log_prob)
        values.append(out.value)
        h = out.h
    fields = dict(
        obs=None,
        emb=emb,
        demo=demo,
        demo_mask=mask,
        reset=reset,
        h0=h0,
        actions=torch.stack(actions),
        log_probs=torch.stack(log_probs),
        values=torch.stack(values),
    )
    return fields, h


def make_batch(fields, seed=0):
    rng = np.random.default_rng(seed)
    t_len, n = fields["emb"].shape[:2]
    adv = torch.from_numpy(rng.normal(size=(t_len, n)).astype(np.float32))
    return RolloutBatch(**fields, advantages=adv, returns=adv + fields["values"])


def test_select_envs_takes_whole_sequences():
    pol = TrajectoryPolicy(3, gym.spaces.Discrete(4), config=TINY)
    fields, _ = collect(pol, 5, 4, pol.initial_state(4), seed=0)
    batch = make_batch(fields)
    sub = batch.select_envs(np.array([2, 0]))
    assert sub.obs is None and sub.emb.shape == (5, 2, 3) and sub.h0.shape == (2, 16)
    assert torch.equal(sub.emb[:, 0], batch.emb[:, 2]) and torch.equal(sub.h0[1], batch.h0[0])
    assert torch.equal(sub.demo[:, 1], batch.demo[:, 0])
    with pytest.raises(ValueError, match="RolloutBatch.values"):
        batch._replace(values=batch.values[:2]).check()


@pytest.mark.parametrize("use_demo", [True, False])
def test_minibatch_reevaluation_reproduces_collection_across_rollouts(use_demo):
    """Re-running whole env sequences from h0 gives the collected log-probs and values, also
    for a second rollout whose h0 is the state carried over from the first."""
    pol = TrajectoryPolicy(3, gym.spaces.Discrete(4), config=NetConfig(**{
        **TINY.__dict__, "use_demo": use_demo}))  # fmt: skip
    h = pol.initial_state(4) + 0.3
    for rollout in range(2):
        fields, h = collect(pol, 7, 4, h, seed=rollout)
        batch = make_batch(fields)
        for idx in env_minibatches(4, 2, np.random.default_rng(rollout)):
            mb = batch.select_envs(idx)
            ev = pol.evaluate_actions(
                mb.obs, mb.emb, mb.demo, mb.demo_mask, mb.reset, mb.h0, mb.actions
            )
            torch.testing.assert_close(ev.log_prob, mb.log_probs, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(ev.value, mb.values, atol=1e-5, rtol=1e-5)


# -------------------------------------------------------------------------------- update


class Spy(torch.nn.Module):
    """Wraps a policy, recording the batch shapes it is asked to evaluate."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy
        self.calls: list[tuple[int, int]] = []

    def evaluate_actions(self, *args):
        self.calls.append(tuple(args[1].shape[:2]))
        return self.policy.evaluate_actions(*args)


def test_ppo_update_runs_epochs_times_minibatches_of_whole_sequences():
    pol = TrajectoryPolicy(3, gym.spaces.Discrete(4), config=TINY)
    cfg = PPOConfig(num_envs=4, num_steps=6, epochs=3, minibatches=2)
    fields, _ = collect(pol, 6, 4, pol.initial_state(4), seed=1)
    spy = Spy(pol)
    before = [p.detach().clone() for p in pol.parameters()]
    stats = ppo_update(
        spy, make_optimizer(pol, cfg), make_batch(fields), cfg, np.random.default_rng(0)
    )
    assert spy.calls == [(6, 2)] * 6
    assert all(math.isfinite(v) for v in stats)
    assert stats.entropy > 0 and stats.grad_norm > 0
    assert any(not torch.equal(a, b) for a, b in zip(before, pol.parameters(), strict=True))


def test_ppo_update_is_deterministic():
    results = []
    for _ in range(2):
        pol = TrajectoryPolicy(3, gym.spaces.Discrete(4), config=TINY, seed=4)
        cfg = PPOConfig(num_envs=4, num_steps=5, minibatches=2)
        fields, _ = collect(pol, 5, 4, pol.initial_state(4), seed=2)
        stats = ppo_update(pol, make_optimizer(pol, cfg), make_batch(fields), cfg,
                           np.random.default_rng(9))  # fmt: skip
        results.append((stats, [p.detach().clone() for p in pol.parameters()]))
    assert results[0][0] == results[1][0]
    assert all(torch.equal(a, b) for a, b in zip(results[0][1], results[1][1], strict=True))


def test_ppo_update_raises_probability_of_advantaged_action_and_fits_value():
    pol = TrajectoryPolicy(3, gym.spaces.Discrete(4), config=TINY)
    cfg = PPOConfig(num_envs=4, num_steps=6, minibatches=2, lr=1e-2, epochs=4)
    fields, _ = collect(pol, 6, 4, pol.initial_state(4), seed=3)
    adv = torch.where(fields["actions"] == 0, 1.0, -1.0)
    returns = torch.full((6, 4), 2.0)
    batch = RolloutBatch(**fields, advantages=adv, returns=returns)
    args = (None, batch.emb, batch.demo, batch.demo_mask, batch.reset, batch.h0)
    with torch.no_grad():
        p0 = pol(*args).dist.log_probs[..., 0].exp().mean()
        v0 = (pol(*args).value - 2.0).abs().mean()
    opt = make_optimizer(pol, cfg)
    for _ in range(3):
        ppo_update(pol, opt, batch, cfg, np.random.default_rng(0))
    with torch.no_grad():
        p1 = pol(*args).dist.log_probs[..., 0].exp().mean()
        v1 = (pol(*args).value - 2.0).abs().mean()
    assert p1 > p0 + 0.05
    assert v1 < v0


def _recording_loss(monkeypatch):
    """Replace ppo_update's loss by one that records the advantages it is given."""
    import hdtsil.learn.ppo as ppo_mod

    seen = []

    def loss(log_probs, old_log_probs, advantages, *rest):
        seen.append(advantages.detach().clone())
        return ppo_loss(log_probs, old_log_probs, advantages, *rest)

    monkeypatch.setattr(ppo_mod, "ppo_loss", loss)
    return seen


@pytest.mark.parametrize("norm_adv", [True, False])
def test_ppo_update_normalises_advantages_per_minibatch(monkeypatch, norm_adv):
    """Each minibatch's advantages are standardised over that minibatch alone (mean 0, std 1,
    population std + 1e-8), or passed as they are when norm_adv is off."""
    pol = TrajectoryPolicy(3, gym.spaces.Discrete(4), config=TINY, seed=1)
    cfg = PPOConfig(num_envs=4, num_steps=5, epochs=2, minibatches=2, norm_adv=norm_adv)
    fields, _ = collect(pol, 5, 4, pol.initial_state(4), seed=4)
    raw = torch.arange(20, dtype=torch.float32).reshape(5, 4) ** 1.5  # per env a scale of its own
    batch = RolloutBatch(**fields, advantages=raw, returns=raw + fields["values"])
    seen = _recording_loss(monkeypatch)
    ppo_update(pol, make_optimizer(pol, cfg), batch, cfg, np.random.default_rng(5))
    rng = np.random.default_rng(5)
    parts = [idx for _ in range(2) for idx in env_minibatches(4, 2, rng)]
    assert len(seen) == len(parts) == 4
    for got, idx in zip(seen, parts, strict=True):
        mb = raw[:, torch.as_tensor(idx)]
        want = (mb - mb.mean()) / (mb.std(unbiased=False) + 1e-8) if norm_adv else mb
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)
        if norm_adv:
            assert abs(float(got.mean())) < 1e-5
            assert float(got.std(unbiased=False)) == pytest.approx(1.0, abs=1e-5)


def test_ppo_update_with_normalised_advantages_ignores_their_shift_and_scale():
    def params_after(scale, shift, norm_adv):
        pol = TrajectoryPolicy(3, gym.spaces.Discrete(4), config=TINY, seed=2)
        cfg = PPOConfig(num_envs=4, num_steps=5, minibatches=2, norm_adv=norm_adv)
        fields, _ = collect(pol, 5, 4, pol.initial_state(4), seed=5)
        batch = make_batch(fields, seed=3)
        batch = batch._replace(advantages=scale * batch.advantages + shift)
        ppo_update(pol, make_optimizer(pol, cfg), batch, cfg, np.random.default_rng(1))
        return torch.cat([p.detach().flatten() for p in pol.parameters()])

    base = params_after(1.0, 0.0, True)
    torch.testing.assert_close(params_after(7.0, 3.0, True), base, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(params_after(7.0, 3.0, False), params_after(1.0, 0.0, False))


@pytest.mark.parametrize("max_grad_norm", [1e-3, 1e6])
def test_ppo_update_clips_the_global_gradient_norm(max_grad_norm):
    """One step of plain SGD (lr 1) moves the parameters by exactly -g scaled to at most
    max_grad_norm, g the gradient of the whole-batch loss; grad_norm reports |g| before it."""
    pol = TrajectoryPolicy(3, gym.spaces.Discrete(4), config=TINY, seed=3)
    cfg = PPOConfig(
        num_envs=4, num_steps=6, epochs=1, minibatches=1, norm_adv=False,
        max_grad_norm=max_grad_norm,
    )  # fmt: skip
    fields, _ = collect(pol, 6, 4, pol.initial_state(4), seed=6)
    batch = make_batch(fields, seed=4)
    params = list(pol.parameters())
    ev = pol.evaluate_actions(None, batch.emb, batch.demo, batch.demo_mask, batch.reset,
                              batch.h0, batch.actions)  # fmt: skip
    terms = ppo_loss(ev.log_prob, batch.log_probs, batch.advantages, ev.value, batch.values,
                     batch.returns, ev.entropy, cfg)  # fmt: skip
    grads = torch.autograd.grad(terms.total, params, allow_unused=True)
    pairs = zip(params, grads, strict=True)
    g = torch.cat([(torch.zeros_like(p) if d is None else d).flatten() for p, d in pairs])
    norm = float(g.norm())
    assert norm > 10 * 1e-3  # the small limit binds
    before = torch.cat([p.detach().flatten() for p in params])
    opt = torch.optim.SGD(params, lr=1.0)
    stats = ppo_update(pol, opt, batch, cfg, np.random.default_rng(0))
    after = torch.cat([p.detach().flatten() for p in params])
    assert stats.grad_norm == pytest.approx(norm, rel=1e-4)
    coef = min(1.0, max_grad_norm / (norm + 1e-6))
    torch.testing.assert_close(after - before, -coef * g, rtol=1e-3, atol=1e-7)
    if max_grad_norm < norm:
        assert float((after - before).norm()) == pytest.approx(max_grad_norm, rel=1e-3)


# ------------------------------------------------- steps the policy did not choose (acted)


@settings(max_examples=examples(30), deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(2, 12))
def test_ppo_loss_with_acted_is_the_loss_of_the_acted_samples(seed, n):
    """Policy, entropy, KL and clip fraction are those of the acted samples alone (their
    gradients too); the value term is over every sample; all acted equals no mask."""
    g = torch.Generator().manual_seed(seed)
    cfg = PPOConfig()
    old, adv, values, old_values, returns, entropy = (torch.randn(n, generator=g) for _ in range(6))
    new = (old + 0.2 * torch.randn(n, generator=g)).requires_grad_()
    acted = torch.rand(n, generator=g) < 0.6
    acted[0] = True
    terms = ppo_loss(new, old, adv, values, old_values, returns, entropy, cfg, acted)
    sub = new.detach()[acted].clone().requires_grad_()
    ref = ppo_loss(
        sub, old[acted], adv[acted], values[acted], old_values[acted], returns[acted],
        entropy[acted], cfg,
    )  # fmt: skip
    full = ppo_loss(new.detach(), old, adv, values, old_values, returns, entropy, cfg)
    for name in ("policy", "entropy", "approx_kl", "clip_fraction"):
        assert torch.allclose(getattr(terms, name), getattr(ref, name), atol=1e-6), name
    assert torch.allclose(terms.value, full.value)
    terms.policy.backward()
    ref.policy.backward()
    np.testing.assert_allclose(new.grad[acted].numpy(), sub.grad.numpy(), atol=1e-6)
    assert bool((new.grad[~acted] == 0).all())
    every = ppo_loss(new.detach(), old, adv, values, old_values, returns, entropy, cfg,
                     torch.ones(n, dtype=torch.bool))  # fmt: skip
    for a, b in zip(every, full, strict=True):
        assert torch.allclose(a, b, atol=1e-6)


def test_ppo_loss_with_no_acted_sample_keeps_only_the_value_term():
    z = torch.zeros(3)
    terms = ppo_loss(z, z, torch.ones(3), z, z, torch.ones(3), torch.ones(3), PPOConfig(),
                     torch.zeros(3, dtype=torch.bool))  # fmt: skip
    assert float(terms.policy) == 0.0 and float(terms.entropy) == 0.0
    assert math.isclose(float(terms.total), 0.5 * 0.5 * 1.0)


def test_advantages_are_normalised_over_the_acted_samples():
    from hdtsil.learn.ppo import _normalised

    adv = torch.tensor([1.0, 3.0, 100.0, 5.0])
    acted = torch.tensor([True, True, False, True])
    out = _normalised(adv, acted)
    sub = adv[acted]
    want = (sub - sub.mean()) / (sub.std(unbiased=False) + 1e-8)
    assert torch.allclose(out[acted], want)
    assert torch.allclose(
        _normalised(adv, None), (adv - adv.mean()) / (adv.std(unbiased=False) + 1e-8)
    )

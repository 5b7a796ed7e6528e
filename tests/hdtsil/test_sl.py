"""Tests of hdtsil.learn.sl: segment sampling, the Eq. 3 loss, adaptive J and the SL update."""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pytest
import torch

from hdtsil.learn.ppo import PPOConfig, make_optimizer
from hdtsil.learn.sl import SLConfig, num_sl_updates, sample_segments, sl_loss, sl_update
from hdtsil.nets import NetConfig, TrajectoryPolicy

torch.set_num_threads(1)

TINY = NetConfig(embed_units=8, hidden_size=16, attention_units=8)


@dataclass
class Demo:
    embeddings: np.ndarray
    actions: np.ndarray
    obs: np.ndarray | None = None


def tagged_demo(demo_id: int, length: int, rng: np.random.Generator, n_actions: int = 5):
    """Embedding i of demo k is (k, i, 1): a segment tells where it came from."""
    emb = np.stack([np.full(length + 1, demo_id), np.arange(length + 1), np.ones(length + 1)], 1)
    return Demo(emb.astype(np.float32), rng.integers(0, n_actions, length))


def test_num_sl_updates_follows_table_1():
    cfg = SLConfig()
    assert num_sl_updates(None, cfg) == 10
    assert num_sl_updates(float("nan"), cfg) == 10
    assert num_sl_updates(0.74, cfg) == 10
    assert num_sl_updates(0.75, cfg) == 1
    assert num_sl_updates(0.99, cfg) == 1
    assert num_sl_updates(0.1, SLConfig(updates_below=0)) == 0
    with pytest.raises(ValueError, match="SLConfig.num_minibatches"):
        SLConfig(num_segments=2, num_minibatches=4)


def test_sample_segments_hand_case():
    rng = np.random.default_rng(0)
    long, short = tagged_demo(0, 5, rng), tagged_demo(1, 2, rng)
    m = 3
    batch = sample_segments([short], 2, m, np.random.default_rng(0))
    # A demo shorter than m: start 0, two real steps, part g0 g1 g2 + zero padding.
    assert batch.emb.shape == (3, 2, 3) and batch.demo.shape == (3, 2, 4, 3)
    np.testing.assert_array_equal(batch.valid[:, 0], [True, True, False])
    np.testing.assert_array_equal(batch.demo_mask[0, 0], [True, True, True, False])
    np.testing.assert_array_equal(batch.demo[1, 0, :, 1], [0, 1, 2, 0])
    np.testing.assert_array_equal(batch.demo[1, 0, 3], [0, 0, 0])
    np.testing.assert_array_equal(batch.actions[:, 0], [*short.actions, 0])
    np.testing.assert_array_equal(batch.emb[:2, 0, 1], [0, 1])
    np.testing.assert_array_equal(batch.reset[:, 0], [True, False, False])
    batch = sample_segments([long], 64, m, np.random.default_rng(1))
    starts = batch.emb[0, :, 1].long()
    assert set(starts.tolist()) == {0, 1, 2}  # uniform over 0 .. L - m
    assert bool(batch.valid.all()) and bool(batch.demo_mask.all())


def test_sample_segments_matches_slow_reference():
    rng = np.random.default_rng(2)
    lengths = [0, 1, 3, 4, 7, 12]
    demos = [tagged_demo(k, n, rng) for k, n in enumerate(lengths)]
    m = 4
    batch = sample_segments(demos, 200, m, np.random.default_rng(3))
    seen = set()
    for b in range(200):
        k, start = int(batch.demo[0, b, 0, 0]), int(batch.demo[0, b, 0, 1])
        d = demos[k]
        n = len(d.actions)
        seen.add(k)
        assert n > 0 and 0 <= start <= max(n - m, 0)
        for j in range(m + 1):
            real = start + j <= n
            assert bool(batch.demo_mask[0, b, j]) == real
            want = d.embeddings[start + j] if real else np.zeros(3)
            np.testing.assert_array_equal(batch.demo[:, b, j], np.broadcast_to(want, (m, 3)))
        for t in range(m):
            ok = start + t < n
            assert bool(batch.valid[t, b]) == ok
            if ok:
                np.testing.assert_array_equal(batch.emb[t, b], d.embeddings[start + t])
                assert int(batch.actions[t, b]) == d.actions[start + t]
            else:
                assert int(batch.actions[t, b]) == 0
    assert seen == {1, 2, 3, 4, 5}  # the empty demo is never used


def test_sample_segments_is_deterministic_and_checks_input():
    rng = np.random.default_rng(4)
    demos = [tagged_demo(k, 6, rng) for k in range(3)]
    a = sample_segments(demos, 8, 3, np.random.default_rng(5))
    b = sample_segments(demos, 8, 3, np.random.default_rng(5))
    assert all(torch.equal(x, y) for x, y in zip(a[1:], b[1:], strict=True))
    with pytest.raises(ValueError, match="no demo has a single step"):
        sample_segments([tagged_demo(0, 0, rng)], 4, 3, rng)
    bad = Demo(np.zeros((3, 3), np.float32), np.zeros(4, np.int64))
    with pytest.raises(ValueError, match="4 actions has 3 embeddings"):
        sample_segments([bad], 4, 3, rng)
    with pytest.raises(ValueError, match="needs observations"):
        sample_segments(demos, 4, 3, rng, with_obs=True)


def test_sl_loss_is_masked_cross_entropy_and_accuracy():
    pol = TrajectoryPolicy(3, gym.spaces.Discrete(5), config=TINY)
    rng = np.random.default_rng(6)
    demos = [tagged_demo(k, n, rng) for k, n in enumerate([2, 5, 9])]
    batch = sample_segments(demos, 12, 4, np.random.default_rng(7))
    assert not bool(batch.valid.all())  # the 2-step demo pads
    terms = sl_loss(pol, batch)
    out = pol(None, batch.emb, batch.demo, batch.demo_mask, batch.reset, pol.initial_state(12))
    logp = torch.log_softmax(out.dist.logits, -1).gather(-1, batch.actions[..., None])[..., 0]
    v = batch.valid
    torch.testing.assert_close(terms.loss, -logp[v].mean())
    acc = (out.dist.logits.argmax(-1) == batch.actions)[v].float().mean()
    torch.testing.assert_close(terms.accuracy, acc)
    # Targets at padded steps do not matter.
    other = batch._replace(actions=torch.where(v, batch.actions, 3))
    torch.testing.assert_close(sl_loss(pol, other).loss, terms.loss)


def test_sl_loss_gaussian_actions():
    pol = TrajectoryPolicy(3, gym.spaces.Box(-1, 1, (2,)), config=TINY)
    rng = np.random.default_rng(8)
    demos = [Demo(rng.random((6, 3), dtype=np.float32), rng.normal(size=(5, 2)).astype(np.float32))]
    batch = sample_segments(demos, 4, 3, rng)
    assert batch.actions.shape == (3, 4, 2) and batch.actions.dtype == torch.float32
    terms = sl_loss(pol, batch, tolerance=10.0)
    assert math.isfinite(float(terms.loss.detach())) and float(terms.accuracy) == 1.0
    assert float(sl_loss(pol, batch, tolerance=1e-6).accuracy) == 0.0


def test_sl_update_learns_adapts_j_and_restores_lr():
    pol = TrajectoryPolicy(3, gym.spaces.Discrete(5), config=TINY)
    opt = make_optimizer(pol, PPOConfig())
    rng = np.random.default_rng(9)
    demos = [tagged_demo(k, 8, rng) for k in range(4)]
    cfg = SLConfig(num_segments=8, num_minibatches=2, lr=1e-2)
    first = sl_update(pol, opt, demos, 4, cfg, np.random.default_rng(0), last_accuracy=None)
    assert first.num_updates == 10 and math.isfinite(first.loss)
    assert opt.param_groups[0]["lr"] == 2.5e-4
    acc = first.accuracy
    for _ in range(15):
        acc = sl_update(
            pol, opt, demos, 4, cfg, np.random.default_rng(1), last_accuracy=0.0
        ).accuracy
    assert acc > max(first.accuracy, 0.75)
    assert sl_update(pol, opt, demos, 4, cfg, np.random.default_rng(2), acc).num_updates == 1
    off = sl_update(pol, opt, demos, 4, SLConfig(updates_below=0), np.random.default_rng(0), None)
    assert off.num_updates == 0 and math.isnan(off.loss) and math.isnan(off.accuracy)
    few = sl_update(pol, opt, demos, 4, SLConfig(min_demos=5), np.random.default_rng(0), None)
    assert few.num_updates == 0


def test_min_demos_counts_the_demos_given_duplicates_included():
    """The documented count: over the list as given (draws with replacement), so one
    trajectory repeated min_demos times passes; empty demos do not count."""
    pol = TrajectoryPolicy(3, gym.spaces.Discrete(5), config=TINY)
    opt = make_optimizer(pol, PPOConfig())
    one = tagged_demo(0, 6, np.random.default_rng(3))
    empty = Demo(np.zeros((1, 3), dtype=np.float32), np.zeros(0, dtype=np.int64))
    cfg = SLConfig(num_segments=4, num_minibatches=1, updates_below=1, min_demos=3)
    rng = np.random.default_rng(0)
    assert sl_update(pol, opt, [one] * 3, 4, cfg, rng, None).num_updates == 1
    assert sl_update(pol, opt, [one] * 2 + [empty] * 5, 4, cfg, rng, None).num_updates == 0


def test_sl_update_with_observations():
    pol = TrajectoryPolicy(3, gym.spaces.Discrete(5), obs_shape=(2,), config=NetConfig(
        **{**TINY.__dict__, "encoder": "mlp", "mlp_units": (4,)}))  # fmt: skip
    rng = np.random.default_rng(10)
    demos = []
    for k in range(2):
        d = tagged_demo(k, 6, rng)
        d.obs = rng.random((7, 2), dtype=np.float32)
        demos.append(d)
    batch = sample_segments(demos, 4, 3, rng, with_obs=True)
    assert batch.obs.shape == (3, 4, 2)
    k, start = int(batch.demo[0, 0, 0, 0]), int(batch.demo[0, 0, 0, 1])
    np.testing.assert_array_equal(batch.obs[:, 0], demos[k].obs[start : start + 3])
    stats = sl_update(pol, make_optimizer(pol, PPOConfig()), demos, 3, SLConfig(num_segments=4),
                      rng, None)  # fmt: skip
    assert stats.num_updates == 10 and math.isfinite(stats.loss)

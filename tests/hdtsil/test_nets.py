"""Tests of hdtsil.nets: encoders, heads, the hand-written GRU and TrajectoryPolicy (B.2)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hdtsil.nets import (
    CategoricalDist,
    DiagGaussianDist,
    NatureCNN,
    NetConfig,
    TrajectoryPolicy,
    make_encoder,
)
from hdtsil.nets.attention import additive_attention, additive_attention_reference
from hdtsil.nets.gru import GRU_BACKENDS, _GRUUnroll, gru_unroll, gru_unroll_many, pack_segments
from tests.hypothesis_profiles import examples

torch.set_num_threads(1)

D = 3
M1 = 4  # m + 1 demo states per part
TINY = dict(embed_units=8, hidden_size=16, attention_units=8, mlp_units=(8,), cnn_units=16)
DISCRETE = gym.spaces.Discrete(5)
BOX = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)


def tiny_policy(
    action_space: gym.Space = DISCRETE,
    obs_shape: tuple[int, ...] | None = None,
    seed: int = 0,
    **overrides,
) -> TrajectoryPolicy:
    cfg = NetConfig(**{**TINY, **overrides})
    return TrajectoryPolicy(D, action_space, obs_shape=obs_shape, config=cfg, seed=seed)


def inputs(t: int, b: int, seed: int = 0, obs_shape=None, switch_at: int | None = None):
    """Random sequence inputs; prefix demo masks; the demo part changes at ``switch_at``."""
    g = torch.Generator().manual_seed(seed)
    emb = torch.rand(t, b, D, generator=g)
    part = torch.rand(b, M1, D, generator=g)
    demo = part.unsqueeze(0).repeat(t, 1, 1, 1)
    if switch_at is not None:
        demo[switch_at:] = torch.rand(b, M1, D, generator=g)
    lengths = torch.randint(1, M1 + 1, (b,), generator=g)
    mask = (torch.arange(M1)[None, :] < lengths[:, None]).unsqueeze(0).repeat(t, 1, 1)
    reset = torch.zeros(t, b, dtype=torch.bool)
    obs = None if obs_shape is None else torch.rand(t, b, *obs_shape, generator=g)
    h0 = torch.randn(b, TINY["hidden_size"], generator=g)
    return obs, emb, demo, mask, reset, h0


def dist_params(dist) -> torch.Tensor:
    return dist.logits if isinstance(dist, CategoricalDist) else dist.mean


# ----------------------------------------------------------------------------- GRU


def grucell_reference(cell, x, h0, reset):
    """The slow reference: nn.GRUCell stepped over time, h zeroed where reset."""
    h, ref = h0, []
    for t in range(x.shape[0]):
        h = cell(x[t], h * (~reset[t]).unsqueeze(1).to(h.dtype))
        ref.append(h)
    return torch.stack(ref)


@pytest.mark.parametrize("backend", GRU_BACKENDS)
@settings(max_examples=examples(40), deadline=None)
@given(
    seed=st.integers(0, 2**16),
    t=st.integers(1, 12),
    b=st.integers(1, 5),
    p_reset=st.sampled_from([0.0, 0.1, 0.4, 1.0]),
)
def test_gru_unroll_matches_grucell_loop_with_resets(backend, seed, t, b, p_reset):
    g = torch.Generator().manual_seed(seed)
    cell = torch.nn.GRUCell(6, 7)
    x = torch.randn(t, b, 6, generator=g, requires_grad=True)
    h0 = torch.randn(b, 7, generator=g, requires_grad=True)
    reset = torch.rand(t, b, generator=g) < p_reset
    w = (cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)
    out = gru_unroll(x, h0, *w, reset=reset, backend=backend)
    ref = grucell_reference(cell, x, h0, reset)
    torch.testing.assert_close(out, ref, atol=1e-6, rtol=1e-5)
    with torch.no_grad():  # the inference path (torch's fused kernels)
        got = gru_unroll(x, h0, *w, reset=reset, backend=backend)
        torch.testing.assert_close(got, ref, atol=1e-6, rtol=1e-5)
    # Gradients of every input and parameter agree too (packing routes them back).
    d = torch.randn(out.shape, generator=g)
    got = torch.autograd.grad(out, (x, h0, *w), d)
    want = torch.autograd.grad(ref, (x, h0, *w), d)
    for a, e in zip(got, want, strict=True):
        torch.testing.assert_close(a, e, atol=1e-5, rtol=1e-4)


def test_segment_packing_on_a_hand_made_case():
    # env 0: resets at t=2 and t=3 -> segments [0,1], [2], [3,4];
    # env 1: reset at t=0 -> one segment [0..4] that starts from zero, not h0.
    reset = torch.zeros(5, 2, dtype=torch.bool)
    reset[2, 0] = reset[3, 0] = reset[0, 1] = True
    pk = pack_segments(reset)
    # Segments longest first (ties in order): [1: 0..4], [0: 0,1], [0: 3,4], [0: 2]; the
    # packed rows hold position 0 of all four, then position 1 of the first three, ...
    assert pk.sizes == [4, 3, 1, 1, 1]
    assert pk.env.tolist() == [0, 0, 0, 0]  # the h0 row; only [0: 0,1] starts from h0
    assert pk.from_h0.squeeze(1).tolist() == [0.0, 1.0, 0.0, 0.0]
    assert pk.index.tolist() == [1, 5, 3, 2, 6] + [0, 4, 7, 8, 9]
    assert pk.index[pk.order].tolist() == list(range(10))


@pytest.mark.parametrize("backend", GRU_BACKENDS)
@settings(max_examples=examples(60), deadline=None)
@given(seed=st.integers(0, 2**16), p_reset=st.sampled_from([0.0, 0.2, 1.0]))
def test_gru_unroll_many_equals_separate_unrolls(backend, seed, p_reset):
    """Groups of different T and B through one packed unroll: the same states and gradients
    as one unroll per group (the policy's agent steps and demo-part encodings)."""
    g = torch.Generator().manual_seed(seed)
    cell = torch.nn.GRUCell(6, 7)
    w = (cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)
    groups = []
    for t, b in ((9, 3), (4, 5), (1, 2)):
        x = torch.randn(t, b, 6, generator=g, requires_grad=True)
        h0 = torch.randn(b, 7, generator=g, requires_grad=True)
        groups.append((x, h0, torch.rand(t, b, generator=g) < p_reset))
    groups[1] = (groups[1][0], groups[1][1], None)  # a group without resets
    joint = gru_unroll_many(groups, *w, backend=backend)
    # The reference: each group alone through the plain autograd nn.GRUCell loop.
    no_reset = [torch.zeros(x.shape[:2], dtype=torch.bool) for x, _, _ in groups]
    alone = [grucell_reference(cell, x, h0, n if r is None else r)
             for (x, h0, r), n in zip(groups, no_reset, strict=True)]  # fmt: skip
    leaves = [*w, *(x for x, _, _ in groups), *(h for _, h, _ in groups)]
    d = [torch.randn(o.shape, generator=g) for o in joint]
    got = torch.autograd.grad(joint, leaves, d)
    want = torch.autograd.grad(alone, leaves, d)
    for a, e in zip(joint, alone, strict=True):
        torch.testing.assert_close(a, e, atol=1e-6, rtol=1e-5)
    for a, e in zip(got, want, strict=True):
        torch.testing.assert_close(a, e, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("backend", GRU_BACKENDS)
def test_gru_unroll_gradients_are_exact(backend):
    g = torch.Generator().manual_seed(2)
    t, b, h = 5, 3, 4
    w_hh = torch.randn(3 * h, h, generator=g, dtype=torch.double, requires_grad=True)
    b_hh = torch.randn(3 * h, generator=g, dtype=torch.double, requires_grad=True)
    for sizes in ([b] * t, [3, 3, 2, 1, 1]) if backend == "packed" else ():
        args = (
            torch.randn(sum(sizes), 3 * h, generator=g, dtype=torch.double).requires_grad_(),
            w_hh,
            b_hh,
            torch.randn(sizes[0], h, generator=g, dtype=torch.double).requires_grad_(),
        )
        assert torch.autograd.gradcheck(lambda *a: _GRUUnroll.apply(*a, sizes), args)  # noqa: B023
    # The packed path (resets in mid-sequence) end to end, double precision.
    x = torch.randn(6, 3, 2, generator=g, dtype=torch.double, requires_grad=True)
    h0 = torch.randn(3, h, generator=g, dtype=torch.double, requires_grad=True)
    w_ih = torch.randn(3 * h, 2, generator=g, dtype=torch.double, requires_grad=True)
    reset = torch.tensor([[0, 1, 0], [1, 0, 0], [0, 0, 0], [0, 1, 1], [0, 0, 0], [1, 0, 0]])
    assert torch.autograd.gradcheck(
        lambda x, h0, w_ih, w_hh, b_ih, b_hh: gru_unroll(
            x, h0, w_ih, w_hh, b_ih, b_hh, reset=reset.bool(), backend=backend
        ),
        (x, h0, w_ih, w_hh, b_hh, b_hh.detach().clone().requires_grad_()),
    )
    # Without resets after the first step (one sequence, no packing), double precision.
    reset[1:] = 0
    assert torch.autograd.gradcheck(
        lambda x, h0, w_ih, w_hh, b_ih, b_hh: gru_unroll(
            x, h0, w_ih, w_hh, b_ih, b_hh, reset=reset.bool(), backend=backend
        ),
        (x, h0, w_ih, w_hh, b_hh, b_hh.detach().clone().requires_grad_()),
    )


def test_gru_backend_names_are_checked():
    cell = torch.nn.GRUCell(2, 3)
    w = (cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)
    with pytest.raises(ValueError, match="GRU backend 'cudnn'"):
        gru_unroll(torch.zeros(2, 1, 2), torch.zeros(1, 3), *w, backend="cudnn")
    with pytest.raises(ValueError, match="NetConfig.gru_backend"):
        NetConfig(gru_backend="cudnn")
    assert NetConfig().gru_backend in GRU_BACKENDS


# ----------------------------------------------------------------------------- attention


def attention_inputs(seed, n, k, m, a, e, dtype=torch.float32, p_valid=0.7):
    g = torch.Generator().manual_seed(seed)
    query = torch.randn(n, a, generator=g, dtype=dtype, requires_grad=True)
    keys = torch.randn(k, m, a, generator=g, dtype=dtype, requires_grad=True)
    values = torch.randn(k, m, e, generator=g, dtype=dtype, requires_grad=True)
    v = torch.randn(a, generator=g, dtype=dtype, requires_grad=True)
    ids = torch.randint(0, k, (n,), generator=g)
    valid = torch.randint(0, m + 1, (n,), generator=g)  # prefix lengths, 0 included
    mask = torch.arange(m).unsqueeze(0) < valid.unsqueeze(1)
    mask &= torch.rand(n, m, generator=g) < p_valid / 0.7  # and some holes
    return query, keys, values, v, ids, mask


@settings(max_examples=examples(30), deadline=None)
@given(
    seed=st.integers(0, 2**16),
    n=st.integers(1, 9),
    k=st.integers(1, 4),
    m=st.integers(1, 5),
)
def test_additive_attention_matches_autograd_reference(seed, n, k, m):
    query, keys, values, v, ids, mask = attention_inputs(seed, n, k, m, a=6, e=5)
    got = additive_attention(query, keys, values, v, ids, mask)
    want = additive_attention_reference(query, keys, values, v, ids, mask)
    torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5)
    d = torch.randn(got.shape, generator=torch.Generator().manual_seed(seed))
    inputs = (query, keys, values, v)
    for a, b in zip(torch.autograd.grad(got, inputs, d), torch.autograd.grad(want, inputs, d),
                    strict=True):  # fmt: skip
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_additive_attention_gradients_are_exact():
    query, keys, values, v, ids, mask = attention_inputs(7, 6, 3, 4, 5, 3, torch.double)
    mask[0] = False  # a query without any valid state: readout 0, gradient 0
    out = additive_attention(query, keys, values, v, ids, mask)
    assert torch.equal(out[0], torch.zeros_like(out[0]))
    assert torch.autograd.gradcheck(
        lambda q, kk, vv, w: additive_attention(q, kk, vv, w, ids, mask),
        (query, keys, values, v),
    )


@pytest.mark.parametrize("chunk", [1, 3, 64])
def test_additive_attention_in_query_chunks(monkeypatch, chunk):
    """Chunks of queries (the last one partial) give the readouts and gradients of one pass,
    and the gradients stay exact (gradcheck) when several chunks are involved."""
    from hdtsil.nets import attention

    query, keys, values, v, ids, mask = attention_inputs(11, 150, 5, 7, 6, 4)
    d = torch.randn(150, 4, generator=torch.Generator().manual_seed(2))
    inputs = (query, keys, values, v)
    monkeypatch.setattr(attention, "QUERY_CHUNK", 1024)
    one = additive_attention(query, keys, values, v, ids, mask)
    one_grads = torch.autograd.grad(one, inputs, d)
    monkeypatch.setattr(attention, "QUERY_CHUNK", chunk)
    got = additive_attention(query, keys, values, v, ids, mask)
    torch.testing.assert_close(got, one, atol=1e-6, rtol=1e-5)
    for a, b in zip(torch.autograd.grad(got, inputs, d), one_grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
    dq, dk, dv, dw, ids2, mask2 = attention_inputs(5, 8, 3, 4, 5, 3, torch.double)
    assert torch.autograd.gradcheck(
        lambda q, kk, vv, w: additive_attention(q, kk, vv, w, ids2, mask2), (dq, dk, dv, dw)
    )


# ----------------------------------------------------------------------------- heads


def test_categorical_dist_matches_torch():
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(4, 3, 5, generator=g)
    a = torch.randint(0, 5, (4, 3), generator=g)
    ref = torch.distributions.Categorical(logits=logits)
    d = CategoricalDist(logits)
    torch.testing.assert_close(d.log_prob(a), ref.log_prob(a))
    torch.testing.assert_close(d.entropy(), ref.entropy())
    assert torch.equal(d.mode(), logits.argmax(-1))
    s1 = d.sample(torch.Generator().manual_seed(7))
    s2 = d.sample(torch.Generator().manual_seed(7))
    assert s1.shape == (4, 3) and s1.dtype == torch.int64 and torch.equal(s1, s2)
    with pytest.raises(ValueError, match="categorical actions"):
        d.log_prob(a[0])


def test_categorical_sampling_follows_probabilities():
    n = 400_000
    p = np.array([0.7, 0.2, 0.1])
    d = CategoricalDist(torch.log(torch.tensor([p.tolist()])).expand(n, 3))
    counts = torch.bincount(d.sample(torch.Generator().manual_seed(0)), minlength=3)
    # Each frequency within 4 sigma of its probability (0.29 / 0.25 / 0.19 points).
    assert np.all(np.abs(counts.numpy() / n - p) < 4 * np.sqrt(p * (1 - p) / n))


def test_gaussian_dist_matches_torch():
    g = torch.Generator().manual_seed(4)
    mean = torch.randn(4, 3, 2, generator=g)
    log_std = torch.tensor([-0.5, 0.3])
    a = torch.randn(4, 3, 2, generator=g)
    ref = torch.distributions.Normal(mean, log_std.exp())
    d = DiagGaussianDist(mean, log_std)
    torch.testing.assert_close(d.log_prob(a), ref.log_prob(a).sum(-1))
    torch.testing.assert_close(d.entropy(), ref.entropy().sum(-1))
    s = d.sample(torch.Generator().manual_seed(0))
    assert s.shape == (4, 3, 2) and torch.equal(d.mode(), mean)


# ----------------------------------------------------------------------------- encoders


def test_encoders_by_name_and_shapes():
    cfg = NetConfig(**TINY)
    assert make_encoder("none", None, cfg).out_dim == 0
    mlp = make_encoder("mlp", (2, 3), cfg)
    assert mlp(torch.rand(5, 2, 3)).shape == (5, 8)
    with pytest.raises(ValueError, match="unknown encoder 'rnn'"):
        make_encoder("rnn", (3,), cfg)
    with pytest.raises(ValueError, match="needs an observation shape"):
        make_encoder("mlp", None, cfg)
    with pytest.raises(ValueError, match="NetConfig.encoder"):
        NetConfig(encoder="resnet")


def test_nature_cnn_atari_shape_both_layouts_and_uint8_scaling():
    torch.manual_seed(0)  # only the default init of this stand-alone module
    first = NatureCNN((4, 84, 84), units=16)
    assert first.fc[0].in_features == 64 * 7 * 7 and first.out_dim == 16
    last = NatureCNN((84, 84, 4), units=16)
    last.load_state_dict(first.state_dict())
    frames = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)
    out = first(frames)
    assert out.shape == (2, 16)
    torch.testing.assert_close(out, first(frames.float() / 255.0))
    torch.testing.assert_close(last(frames.permute(0, 2, 3, 1)), out)


# ----------------------------------------------------------------------------- policy


@pytest.mark.parametrize("space", [DISCRETE, BOX], ids=["categorical", "gaussian"])
@pytest.mark.parametrize(
    ("encoder", "obs_shape"), [("none", None), ("mlp", (6,)), ("cnn", (4, 36, 36))]
)
@pytest.mark.parametrize("use_demo", [True, False])
def test_policy_shapes(space, encoder, obs_shape, use_demo):
    pol = tiny_policy(space, obs_shape, encoder=encoder, use_demo=use_demo)
    t, b = 3, 2
    obs, emb, demo, mask, reset, h0 = inputs(t, b, obs_shape=obs_shape)
    if not use_demo:
        demo = mask = None
    out = pol(obs, emb, demo, mask, reset, h0)
    assert out.value.shape == (t, b) and out.h.shape == (b, 16)
    act_shape = (t, b) if space is DISCRETE else (t, b, 2)
    assert dist_params(out.dist).shape[:2] == (t, b)
    actions = out.dist.sample(torch.Generator().manual_seed(0))
    assert actions.shape == act_shape
    ev = pol.evaluate_actions(obs, emb, demo, mask, reset, h0, actions)
    assert ev.log_prob.shape == ev.entropy.shape == ev.value.shape == (t, b)
    o1 = None if obs is None else obs[0]
    d1 = None if demo is None else demo[0]
    m1 = None if mask is None else mask[0]
    step = pol.act(o1, emb[0], d1, m1, reset[0], h0, torch.Generator().manual_seed(0))
    assert step.action.shape == act_shape[1:] and step.log_prob.shape == (b,)
    assert step.value.shape == (b,) and step.h.shape == (b, 16)
    assert pol.value(o1, emb[0], d1, m1, reset[0], h0).shape == (b,)
    assert pol.continuous == (space is BOX)


def test_policy_accepts_numpy_inputs():
    pol = tiny_policy()
    obs, emb, demo, mask, reset, h0 = inputs(1, 3)
    a = pol.act(None, emb[0].numpy(), demo[0].numpy(), mask[0].numpy(), reset[0].numpy(), h0)
    b = pol.act(None, emb[0], demo[0], mask[0], reset[0], h0)
    torch.testing.assert_close(a.value, b.value)


def test_policy_initialisation_is_seeded():
    a, b, c = tiny_policy(seed=1), tiny_policy(seed=1), tiny_policy(seed=2)
    for (name, pa), pb in zip(a.named_parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb), name
    assert not torch.equal(a.embed.weight, c.embed.weight)


@pytest.mark.parametrize("offsets", [0.0, 10.0])
@pytest.mark.parametrize("gru_backend", GRU_BACKENDS)
@pytest.mark.parametrize("demo_encoder", ["gru", "fc"])
def test_reset_mid_sequence_equals_fresh_start(demo_encoder, gru_backend, offsets):
    pol = tiny_policy(demo_encoder=demo_encoder, gru_backend=gru_backend, demo_offset_scale=offsets)
    obs, emb, demo, mask, reset, h0 = inputs(7, 3, seed=5)
    reset[3] = True
    full = pol(obs, emb, demo, mask, reset, h0)
    fresh = pol(obs, emb[3:], demo[3:], mask[3:], reset[3:], pol.initial_state(3))
    torch.testing.assert_close(full.dist.logits[3:], fresh.dist.logits, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(full.value[3:], fresh.value, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(full.h, fresh.h, atol=1e-6, rtol=1e-5)
    # Without the reset the earlier steps (and the random h0) do matter.
    reset[3] = False
    carried = pol(obs, emb, demo, mask, reset, h0)
    assert not torch.allclose(carried.value[3:], fresh.value, atol=1e-4)


@pytest.mark.parametrize("use_demo", [True, False])
def test_gru_backends_give_the_same_policy_outputs_and_gradients(use_demo):
    """NetConfig.gru_backend changes how the GRU is computed, not what: same parameters,
    values, logits and gradients (resets in mid-sequence and a demo-part switch)."""
    pols = [tiny_policy(use_demo=use_demo, gru_backend=b) for b in GRU_BACKENDS]
    obs, emb, demo, mask, reset, h0 = inputs(9, 3, seed=13, switch_at=4)
    reset[4, 0] = reset[2, 2] = reset[0, 1] = True
    if not use_demo:
        demo = mask = None
    outs, grads = [], []
    for pol in pols:
        out = pol(obs, emb, demo, mask, reset, h0)
        (out.value.sum() + out.dist.logits.square().sum()).backward()
        outs.append(out)
        grads.append({n: p.grad for n, p in pol.named_parameters()})
    for out in outs[1:]:
        torch.testing.assert_close(out.value, outs[0].value, atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(out.dist.logits, outs[0].dist.logits, atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(out.h, outs[0].h, atol=1e-6, rtol=1e-5)
    for g in grads[1:]:
        for name, grad in g.items():
            torch.testing.assert_close(grad, grads[0][name], atol=1e-5, rtol=1e-4, msg=name)


def test_reset_only_affects_its_own_environment():
    pol = tiny_policy()
    obs, emb, demo, mask, reset, h0 = inputs(5, 2, seed=6)
    base = pol(obs, emb, demo, mask, reset, h0)
    reset[2, 1] = True
    out = pol(obs, emb, demo, mask, reset, h0)
    torch.testing.assert_close(out.value[:, 0], base.value[:, 0])
    torch.testing.assert_close(out.value[:2, 1], base.value[:2, 1])
    assert not torch.allclose(out.value[2:, 1], base.value[2:, 1], atol=1e-5)


@settings(max_examples=examples(50), deadline=None)
@given(
    seed=st.integers(0, 2**16),
    resets=st.lists(st.booleans(), min_size=12, max_size=12),
    switch_at=st.integers(1, 5),
    continuous=st.booleans(),
)
def test_sequence_forward_equals_stepping(seed, resets, switch_at, continuous):
    space = BOX if continuous else DISCRETE
    pol = tiny_policy(space, (5,), encoder="mlp", seed=seed % 7)
    obs, emb, demo, mask, reset, h0 = inputs(6, 2, seed=seed, obs_shape=(5,), switch_at=switch_at)
    reset[:] = torch.tensor(resets).reshape(6, 2)
    seq = pol(obs, emb, demo, mask, reset, h0)
    h = h0
    for t in range(6):
        step = pol(obs[t : t + 1], emb[t : t + 1], demo[t : t + 1], mask[t : t + 1],
                   reset[t : t + 1], h)  # fmt: skip
        torch.testing.assert_close(
            dist_params(step.dist)[0], dist_params(seq.dist)[t], atol=1e-5, rtol=1e-4
        )
        torch.testing.assert_close(step.value[0], seq.value[t], atol=1e-5, rtol=1e-4)
        h = step.h
    torch.testing.assert_close(h, seq.h, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("offsets", [0.0, 10.0])
@pytest.mark.parametrize("demo_encoder", ["gru", "fc"])
def test_padded_demo_states_do_not_change_output(demo_encoder, offsets):
    pol = tiny_policy(demo_encoder=demo_encoder, demo_offset_scale=offsets)
    obs, emb, demo, mask, reset, h0 = inputs(4, 3, seed=8)
    mask[:] = torch.tensor([True, True, False, False])
    base = pol(obs, emb, demo, mask, reset, h0)
    padded = demo.clone()
    padded[:, :, 2:] = 100.0 * torch.rand(4, 3, 2, D)
    out = pol(obs, emb, padded, mask, reset, h0)
    torch.testing.assert_close(out.dist.logits, base.dist.logits)
    torch.testing.assert_close(out.value, base.value)
    changed = demo.clone()
    changed[:, :, 1] += 1.0  # a valid state: must matter
    assert not torch.allclose(pol(obs, emb, changed, mask, reset, h0).value, base.value)


def test_fully_masked_part_gives_zero_readout_and_finite_output():
    pol = tiny_policy()
    obs, emb, demo, mask, reset, h0 = inputs(2, 2, seed=9)
    mask[:] = False
    out = pol(obs, emb, demo, mask, reset, h0)
    assert torch.isfinite(out.value).all() and torch.isfinite(out.dist.logits).all()
    readout = pol._attend(torch.rand(2, 2, 16), demo, mask)
    assert torch.equal(readout, torch.zeros_like(readout))


def test_use_demo_false_ignores_demo_and_gradients_flow():
    pol = tiny_policy(use_demo=False)
    obs, emb, demo, mask, reset, h0 = inputs(4, 2, seed=10)
    a = pol(None, emb, demo, mask, reset, h0)
    b = pol(None, emb, None, None, reset, h0)
    torch.testing.assert_close(a.value, b.value)
    full = tiny_policy()
    out = full(obs, emb, demo, mask, reset, h0)
    (out.value.sum() + out.dist.logits.sum()).backward()
    for name, p in full.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_policy_input_errors_name_the_field():
    pol = tiny_policy()
    obs, emb, demo, mask, reset, h0 = inputs(3, 2)
    with pytest.raises(ValueError, match="emb has shape"):
        pol(obs, emb[..., :2], demo, mask, reset, h0)
    with pytest.raises(ValueError, match="reset has shape"):
        pol(obs, emb, demo, mask, reset[:2], h0)
    with pytest.raises(ValueError, match="h0 has shape"):
        pol(obs, emb, demo, mask, reset, h0[:1])
    with pytest.raises(ValueError, match="demo and demo_mask are required"):
        pol(obs, emb, None, None, reset, h0)
    with pytest.raises(ValueError, match="demo_mask has shape"):
        pol(obs, emb, demo, mask[..., :2], reset, h0)
    bad = mask.clone()
    bad[..., 0], bad[..., 1] = False, True
    with pytest.raises(ValueError, match="prefix"):
        pol(obs, emb, demo, bad, reset, h0)
    with pytest.raises(ValueError, match="obs is required"):
        tiny_policy(obs_shape=(5,), encoder="mlp")(None, emb, demo, mask, reset, h0)
    with pytest.raises(ValueError, match="Discrete or 1-D Box"):
        TrajectoryPolicy(D, gym.spaces.MultiBinary(3))


def test_collection_cache_of_demo_encodings_matches_uncached_forward():
    """Inside demo_cache(), act/value re-encode only changed parts between calls; results
    equal a full forward, also after parts change for some envs and after an optimiser step
    that bumps the parameters' versions."""
    pol = tiny_policy()
    opt = torch.optim.Adam(pol.parameters(), lr=1e-2)
    g = torch.Generator().manual_seed(11)
    obs, emb, demo, mask, reset, h = inputs(1, 4, seed=11)
    emb, demo, mask, reset = emb[0], demo[0].clone(), mask[0].clone(), reset[0]
    ctx = pol.demo_cache()
    ctx.__enter__()
    for step in range(6):
        if step in (2, 4):
            changed = torch.tensor([True, False, step == 4, False])
            demo[changed] = torch.rand(int(changed.sum()), M1, D, generator=g)
            mask[changed, -1] = False
        if step == 3:
            opt.zero_grad()
            pol(None, emb[None], demo[None], mask[None], reset[None], h).value.sum().backward()
            opt.step()
        cached = pol.value(None, emb, demo, mask, reset, h)
        full = pol(None, emb[None], demo[None], mask[None], reset[None], h).value[0]
        torch.testing.assert_close(cached, full.detach(), atol=1e-6, rtol=1e-5)
    assert pol._demo_cache is not None
    ctx.__exit__(None, None, None)
    assert pol._demo_cache is None
    # Outside the context nothing is kept: a step of any optimiser (fused kernels do not
    # bump version counters) cannot leave stale encodings behind.
    pol.value(None, emb, demo, mask, reset, h)
    assert pol._demo_cache is None


def test_parts_shared_across_envs_and_steps_give_per_env_results():
    """Parts deduplicated across envs (same demo, empty parts) change nothing."""
    pol = tiny_policy()
    obs, emb, demo, mask, reset, h0 = inputs(6, 3, seed=12, switch_at=3)
    demo[:3, 1] = demo[3:, 0]  # env 1 shows env 0's later part, earlier on
    mask[:3, 1] = mask[3:, 0]
    demo[4:, 2], mask[4:, 2] = 0.0, False  # env 2 completed its demo: the empty part
    reset[4, 2] = True
    full = pol(obs, emb, demo, mask, reset, h0)
    for e in range(3):
        one = pol(None, emb[:, e : e + 1], demo[:, e : e + 1], mask[:, e : e + 1],
                  reset[:, e : e + 1], h0[e : e + 1])  # fmt: skip
        torch.testing.assert_close(one.value[:, 0], full.value[:, e], atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(one.dist.logits[:, 0], full.dist.logits[:, e], atol=1e-6,
                                   rtol=1e-5)  # fmt: skip


# ----------------------------------------------------------------------------- demo offsets


def offsets_reference(pol, emb, demo, mask, reset, h0):
    """The slow reference of ``demo_offset_scale``: logits and values (T, B) written out step
    by step, environment by environment, with the modules of ``pol`` (no obs encoder)."""
    s = pol.config.demo_offset_scale
    hs = grucell_reference(pol.gru, torch.relu(pol.embed(emb)), h0, reset)
    t_len, b_len = emb.shape[:2]
    logits = torch.zeros(t_len, b_len, pol.pi_head.linear.out_features)
    values = torch.zeros(t_len, b_len)
    for t in range(t_len):
        for b in range(b_len):
            valid = mask[t, b]
            rel = (demo[t, b][valid] - emb[t, b]) * s  # (V, D) the valid states only
            enc = torch.relu(pol.demo_embed(rel))
            if pol.config.demo_encoder == "gru":
                h, out = torch.zeros(1, pol.hidden_size), []
                for j in range(enc.shape[0]):
                    h = pol.gru(enc[j : j + 1], h)
                    out.append(h[0])
                enc = torch.stack(out)
            score = pol.att_v(torch.tanh(pol.att_query(hs[t, b]) + pol.att_key(enc)))[:, 0]
            readout = (torch.softmax(score, 0)[:, None] * enc).sum(0)
            feat = torch.cat([readout, hs[t, b]])
            logits[t, b] = pol.pi_head.linear(feat)
            values[t, b] = pol.v_head(feat)[0]
    return logits, values


@pytest.mark.parametrize("demo_encoder", ["gru", "fc"])
def test_demo_offsets_match_a_written_out_reference(demo_encoder):
    """demo_offset_scale > 0: every demo state enters as (state - the agent's embedding at
    that step) * scale through demo_embed; padding is ignored; resets as usual."""
    pol = tiny_policy(demo_encoder=demo_encoder, demo_offset_scale=7.5)
    obs, emb, demo, mask, reset, h0 = inputs(5, 3, seed=21, switch_at=2)
    reset[3, 1] = True
    out = pol(obs, emb, demo, mask, reset, h0)
    logits, values = offsets_reference(pol, emb, demo, mask, reset, h0)
    torch.testing.assert_close(out.dist.logits, logits, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(out.value, values, atol=1e-5, rtol=1e-4)


def test_demo_offsets_see_only_relative_positions():
    """The demo path's input is unchanged when the agent and the demonstration move
    together; a demonstration moved alone changes the output."""
    pol = tiny_policy(demo_encoder="fc", demo_offset_scale=3.0)
    obs, emb, demo, mask, reset, h0 = inputs(3, 2, seed=22)
    seen = []
    pol.demo_embed.register_forward_hook(lambda mod, args, out: seen.append(args[0].clone()))
    pol(obs, emb, demo, mask, reset, h0)
    pol(obs, emb + 0.25, demo + 0.25, mask, reset, h0)
    torch.testing.assert_close(seen[0], seen[1])
    moved = pol(obs, emb, demo + 0.25, mask, reset, h0).value
    assert not torch.allclose(moved, pol(obs, emb, demo, mask, reset, h0).value, atol=1e-5)


def test_demo_offsets_collection_steps_equal_the_sequence_forward():
    """Inside demo_cache() a policy with offsets encodes each step's part afresh (the agent
    moves while the part stays): stepping with act()/value() equals the sequence forward."""
    pol = tiny_policy(BOX, demo_offset_scale=10.0)
    obs, emb, demo, mask, reset, h0 = inputs(5, 3, seed=23)  # one part throughout
    seq = pol(obs, emb, demo, mask, reset, h0)
    h = h0
    with pol.demo_cache():
        for t in range(5):
            v = pol.value(None, emb[t], demo[t], mask[t], reset[t], h)
            torch.testing.assert_close(v, seq.value[t].detach(), atol=1e-5, rtol=1e-4)
            step = pol(None, emb[t : t + 1], demo[t : t + 1], mask[t : t + 1],
                       reset[t : t + 1], h)  # fmt: skip
            h = step.h
    assert pol._demo_cache is None


def test_demo_offset_scale_is_checked():
    with pytest.raises(ValueError, match="demo_offset_scale"):
        NetConfig(demo_offset_scale=-1.0)
    assert not hasattr(tiny_policy(), "demo_embed")

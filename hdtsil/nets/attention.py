"""Additive (Bahdanau) attention over shared demo parts, with a hand-written backward pass.

N queries (one per step of a batch) attend over demo parts; parts repeat over many steps, so
each distinct part is encoded once (K parts of M states) and ``ids`` (N,) says which part a
step shows. For query n and state j of its part k = ids[n]::

    score[n, j] = v . tanh(keys[k, j] + query[n])
    w[n] = softmax over the valid j (mask[n, j]) of score[n], all zero where none is valid
    readout[n] = sum_j w[n, j] * values[k, j]

Why by hand: the (N, M, A) tensor ``tanh(keys[ids] + query)`` is by far the largest of the
policy (1024 x 11 x 128 floats in a PPO minibatch), and autograd's version of these few lines
makes about twenty passes over tensors of that size, some through slow broadcasting loops (a
multiply by an (N, M, 1) tensor in place took several times as long as one by an (N, M, A)
tensor on the 2-core machine). This one makes twelve, each with the fastest operation measured
for it: a matrix-vector product for the scores and for the gradient of ``v``, batched products
for the readout, the tanh derivative from the saved output with the score gradient broadcast
as a view, and ``v`` multiplied in after the reductions over M (queries) and over N (keys)
instead of before them. The parts are made contiguous first: gathering rows of the transposed
encodings the GRU returns took ten times as long.

:func:`additive_attention_reference` is the plain autograd version; ``tests/hdtsil/test_nets.py``
checks one against the other and with ``torch.autograd.gradcheck``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

# Score given to masked states; exp(-1e9 - max) is exactly 0 in float32.
MASKED_SCORE = -1e9


class _AdditiveAttention(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any, query: Tensor, keys: Tensor, values: Tensor, v: Tensor, ids: Tensor,
        mask: Tensor,
    ) -> Tensor:  # fmt: skip
        n, a = query.shape
        m = keys.shape[1]
        # Parts are few: make them contiguous so that the gathers below (and the scatters of
        # the backward pass) take the fast path; encodings arrive transposed from the GRU.
        keys, values = keys.contiguous(), values.contiguous()
        th = keys.index_select(0, ids)  # (N, M, A)
        th.add_(query.unsqueeze(1)).tanh_()
        score = torch.mv(th.view(n * m, a), v).view(n, m)
        score.masked_fill_(~mask, MASKED_SCORE)
        w = torch.softmax(score, dim=-1)
        w.mul_(mask.any(-1, keepdim=True))  # rows without a valid state: all weights 0
        vals = values.index_select(0, ids)  # (N, M, E)
        readout = torch.bmm(w.unsqueeze(1), vals).squeeze(1)
        ctx.save_for_backward(keys, values, v, ids, th, w, vals)
        return readout

    @staticmethod
    def backward(ctx: Any, d_readout: Tensor) -> tuple[Tensor | None, ...]:
        keys, values, v, ids, th, w, vals = ctx.saved_tensors
        d_readout = d_readout.contiguous()
        n, m, a = th.shape
        # Readout: d w[n, j] = values[ids[n], j] . d_readout[n]; d values = sum_n w[n] x d_r[n].
        d_w = torch.bmm(vals, d_readout.unsqueeze(2)).squeeze(2)  # (N, M)
        d_vals = w.unsqueeze(2) * d_readout.unsqueeze(1)
        d_values = torch.zeros_like(values).index_add_(0, ids, d_vals)
        # Softmax (masked weights are 0, so their score gradient is 0).
        d_score = w * (d_w - (w * d_w).sum(-1, keepdim=True))
        # score = v . th: d v = sum th * d_score; d pre = (1 - th^2) * d_score * v, with the
        # factor v applied after the reductions over M (queries) and over N (keys).
        d_v = torch.mv(th.view(n * m, a).t(), d_score.reshape(-1))
        u = torch.ops.aten.tanh_backward(d_score.unsqueeze(2).expand(n, m, a), th)
        d_query = u.sum(1).mul_(v)
        d_keys = torch.zeros_like(keys).index_add_(0, ids, u).mul_(v)
        return d_query, d_keys, d_values, d_v, None, None


def additive_attention(
    query: Tensor, keys: Tensor, values: Tensor, v: Tensor, ids: Tensor, mask: Tensor
) -> Tensor:
    """Readouts (N, E) of the module docstring.

    Args:
        query: (N, A), the projected hidden states.
        keys: (K, M, A), the projected encodings of the K distinct parts.
        values: (K, M, E), the encodings themselves.
        v: (A,), the score vector.
        ids: (N,) int64, the part of each query.
        mask: (N, M) bool, valid states of each query's part.
    """
    return _AdditiveAttention.apply(query, keys, values, v, ids, mask)


def additive_attention_reference(
    query: Tensor, keys: Tensor, values: Tensor, v: Tensor, ids: Tensor, mask: Tensor
) -> Tensor:
    """The same readouts in plain autograd operations (the slow reference for tests)."""
    score = (torch.tanh(keys[ids] + query.unsqueeze(1)) * v).sum(-1)
    score = score.masked_fill(~mask, MASKED_SCORE)
    w = torch.softmax(score, dim=-1) * mask.any(-1, keepdim=True)
    return (w.unsqueeze(-1) * values[ids]).sum(1)

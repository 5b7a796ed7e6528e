"""Additive (Bahdanau) attention over shared demo parts, with a hand-written backward pass.

N queries (one per step of a batch) attend over K distinct parts of M states; ``ids`` (N,)
says which part a step shows. For query n and state j of its part k = ids[n]::

    score[n, j] = v . tanh(keys[k, j] + query[n])
    w[n] = softmax over the valid j (mask[n, j]) of score[n], all zero where none is valid
    readout[n] = sum_j w[n, j] * values[k, j]

:func:`additive_attention_reference` is the plain autograd version (the tests compare the
two); why by hand: docs/training.md, "The GRU and the attention by hand".
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

# Score given to masked states; exp(-1e9 - max) is exactly 0 in float32.
MASKED_SCORE = -1e9


QUERY_CHUNK = 128
"""Queries per chunk: the (chunk, M, A) slice of ``tanh(keys[ids] + query)`` (720 KB at
M = 11, A = 128) and its gradient stay in the 2-core machine's 4 MB per-core L2 cache. The
chunks are computed in turn and nothing of size (N, M, A) or (N, M, E) is kept for the
backward pass, which recomputes each chunk's slice: keeping the whole tensor (5.8 MB in a PPO
minibatch) meant reading it back from memory, which cost more than the recomputation (a PPO
update of the DTSIL policy took 2-8 % less time, ``bench/bench_learning.py --mode
attention``). Chunks of a multiple of 64 rows gave the same bits as the earlier single pass."""


class _AdditiveAttention(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any, query: Tensor, keys: Tensor, values: Tensor, v: Tensor, ids: Tensor,
        mask: Tensor,
    ) -> Tensor:  # fmt: skip
        n, a = query.shape
        # Parts are few: make them contiguous so that the gathers below (and the scatters of
        # the backward pass) take the fast path; encodings arrive transposed from the GRU.
        keys, values = keys.contiguous(), values.contiguous()
        score = query.new_empty(n, keys.shape[1])
        for s, e in _chunks(n):
            th = _tanh_pre(query, keys, ids, s, e)  # (chunk, M, A)
            torch.mv(th.view(-1, a), v, out=score[s:e].view(-1))
        score.masked_fill_(~mask, MASKED_SCORE)
        w = torch.softmax(score, dim=-1)
        w.mul_(mask.any(-1, keepdim=True))  # rows without a valid state: all weights 0
        readout = query.new_empty(n, values.shape[2])
        for s, e in _chunks(n):
            vals = values.index_select(0, ids[s:e])  # (chunk, M, E)
            torch.bmm(w[s:e].unsqueeze(1), vals, out=readout[s:e].unsqueeze(1))
        ctx.save_for_backward(query, keys, values, v, ids, w)
        return readout

    @staticmethod
    def backward(ctx: Any, d_readout: Tensor) -> tuple[Tensor | None, ...]:
        query, keys, values, v, ids, w = ctx.saved_tensors
        d_readout = d_readout.contiguous()
        n, a = query.shape
        m = keys.shape[1]
        d_query = torch.empty_like(query)
        d_keys = torch.zeros_like(keys)
        d_values = torch.zeros_like(values)
        d_v = torch.zeros_like(v)
        for s, e in _chunks(n):
            ids_c, w_c, d_r = ids[s:e], w[s:e], d_readout[s:e]
            # Readout: d w[n, j] = values[ids[n], j] . d_r[n]; d values = sum_n w[n] x d_r[n].
            vals = values.index_select(0, ids_c)
            d_w = torch.bmm(vals, d_r.unsqueeze(2)).squeeze(2)  # (chunk, M)
            d_values.index_add_(0, ids_c, w_c.unsqueeze(2) * d_r.unsqueeze(1))
            # Softmax (masked weights are 0, so their score gradient is 0).
            d_score = w_c * (d_w - (w_c * d_w).sum(-1, keepdim=True))
            # score = v . th: d v = sum th * d_score; d pre = (1 - th^2) * d_score * v, with
            # the factor v applied after the reductions over M (queries) and N (keys).
            th = _tanh_pre(query, keys, ids, s, e)
            d_v.addmv_(th.view(-1, a).t(), d_score.reshape(-1))
            u = torch.ops.aten.tanh_backward(d_score.unsqueeze(2).expand(e - s, m, a), th)
            torch.sum(u, 1, out=d_query[s:e])
            d_keys.index_add_(0, ids_c, u)
        return d_query.mul_(v), d_keys.mul_(v), d_values, d_v, None, None


def _chunks(n: int) -> list[tuple[int, int]]:
    """Row ranges [s, e) of the query chunks."""
    return [(s, min(n, s + QUERY_CHUNK)) for s in range(0, n, QUERY_CHUNK)]


def _tanh_pre(query: Tensor, keys: Tensor, ids: Tensor, s: int, e: int) -> Tensor:
    """``tanh(keys[ids[s:e]] + query[s:e])``, (e - s, M, A)."""
    th = keys.index_select(0, ids[s:e])
    return th.add_(query[s:e].unsqueeze(1)).tanh_()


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

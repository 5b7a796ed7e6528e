"""A GRU unrolled over time with per-step resets, with a hand-written backward pass.

Same equations and parameter layout as ``torch.nn.GRUCell`` (gates reset r, update z, new n)::

    r = sigmoid(W_ir x + b_ir + W_hr h + b_hr)
    z = sigmoid(W_iz x + b_iz + W_hz h + b_hz)
    n = tanh(W_in x + b_in + r * (W_hn h + b_hn))
    h' = (1 - z) * n + z * h

with ``h`` zeroed before every step t where ``reset[t]``. Why by hand and the segment packing:
docs/training.md, "The GRU and the attention by hand"; the backends: docs/interfaces.md.
"""

from __future__ import annotations

from typing import Any, Literal, NamedTuple

import torch
from torch import Tensor


class _GRUUnroll(torch.autograd.Function):
    """Hidden states of a GRU without resets over sequences in packed layout.

    ``gi`` (N, 3H) holds the input projections step by step: step t is the next ``sizes[t]``
    rows (a non-increasing list: sequences sorted longest first, row j of a step continues
    row j of the step before), N = sum(sizes). ``h0`` (sizes[0], H). Returns (N, H) in the
    same layout. Equal sizes [B] * T are just a time-major (T*B, .) sequence.
    """

    @staticmethod
    def forward(
        ctx: Any, gi: Tensor, w_hh: Tensor, b_hh: Tensor, h0: Tensor, sizes: list[int]
    ) -> Tensor:
        hsz = h0.shape[-1]
        out = gi.new_empty(gi.shape[0], hsz)
        ns = gi.new_empty(gi.shape[0], hsz)
        rzs = gi.new_empty(gi.shape[0], 2 * hsz)
        ghs = gi.new_empty(gi.shape[0], 3 * hsz)
        w_t = w_hh.t()
        h2 = 2 * hsz
        h = h0
        # Every per-step view made up front (one split each): slicing inside the loop costs
        # as much as some of the arithmetic.
        for k, gi_rz, gi_n, gh, gh_rz, gh_n, rz, r, z, n, out_t in zip(
            sizes, gi[:, :h2].split(sizes), gi[:, h2:].split(sizes), ghs.split(sizes),
            ghs[:, :h2].split(sizes), ghs[:, h2:].split(sizes), rzs.split(sizes),
            rzs[:, :hsz].split(sizes), rzs[:, hsz:].split(sizes), ns.split(sizes),
            out.split(sizes), strict=True,
        ):  # fmt: skip
            if k < h.shape[0]:
                h = h[:k]
            torch.addmm(b_hh, h, w_t, out=gh)
            torch.add(gi_rz, gh_rz, out=rz).sigmoid_()
            torch.addcmul(gi_n, r, gh_n, out=n).tanh_()
            torch.lerp(n, h, z, out=out_t)  # (1 - z) * n + z * h
            h = out_t
        ctx.save_for_backward(w_hh, h0, out, rzs, ns, ghs)
        ctx.sizes = sizes
        return out

    @staticmethod
    def backward(ctx: Any, d_out: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor | None, None]:
        w_hh, h0, out, rzs, ns, ghs = ctx.saved_tensors
        sizes = ctx.sizes
        n_rows, hsz = out.shape
        # The state each step started from: h0, then the previous step's first rows.
        if len(set(sizes)) == 1:
            hps = torch.cat([h0, out[: n_rows - sizes[0]]])
        else:
            steps = out.split(sizes)[:-1]
            hps = torch.cat([h0, *(o[:k] for o, k in zip(steps, sizes[1:], strict=True))])
        r, z = rzs[:, :hsz], rzs[:, hsz:]
        # Everything that does not depend on the incoming gradient, for all steps at once:
        # d_gh = dh * gain_h (per gate: reset, update, new), d_gi = the same but for the new
        # gate, dh * dn_dh (no factor r). Written straight into the slots of one (N, 3, H)
        # tensor, each product in the order it always had (the results do not change by a
        # bit), so no temporaries are stacked or cloned.
        one_minus_z = 1.0 - z
        dn_dh = (1.0 - ns * ns).mul_(one_minus_z)  # through n's tanh
        gain_h = out.new_empty(n_rows, 3, hsz)
        g_r, g_z, g_n = gain_h.unbind(1)
        torch.mul(dn_dh, ghs[:, 2 * hsz :], out=g_r).mul_(r).mul_(1.0 - r)
        torch.sub(hps, ns, out=g_z).mul_(z).mul_(one_minus_z)
        torch.mul(dn_dh, r, out=g_n)
        dhs = torch.empty_like(out)
        flat_gh = torch.empty_like(gain_h)  # d_gh of every step, filled by the loop
        dz = torch.empty_like(out)
        # d h_{t-1} for every sequence: the rows of sequences that end at step t-1 have never
        # been written (later steps have fewer rows), so they hold the zero they need.
        d_next = d_out.new_zeros(sizes[0], hsz)
        d_nexts = {k: d_next[:k] for k in set(sizes)}
        # The first step's d h_{t-1} is the gradient of h0: not computed when h0 needs none
        # (the policy's h0 comes from the rollout).
        last = len(sizes) - 1 if ctx.needs_input_grad[3] else len(sizes) - 2
        for i, (k, d_out_t, dh, dh3, gh_t, z_t, d_gh, dz_t) in enumerate(zip(
            sizes[::-1], d_out.split(sizes)[::-1], dhs.split(sizes)[::-1],
            dhs.unsqueeze(1).split(sizes)[::-1], gain_h.split(sizes)[::-1],
            z.split(sizes)[::-1], flat_gh.split(sizes)[::-1], dz.split(sizes)[::-1],
            strict=True,
        )):  # fmt: skip
            d_k = d_nexts[k]
            torch.add(d_out_t, d_k, out=dh)
            torch.mul(dh3, gh_t, out=d_gh)
            if i <= last:  # d h_{t-1} = dh * z + d_gh @ W_hh
                torch.mul(dh, z_t, out=dz_t)
                torch.addmm(dz_t, d_gh.view(k, 3 * hsz), w_hh, out=d_k)
        flat = flat_gh.view(n_rows, 3 * hsz)
        d_w = flat.t() @ hps
        d_b = flat.sum(0)
        # d_gi: d_gh with the new gate's slot overwritten (its d_gh is no longer needed).
        torch.mul(dhs, dn_dh, out=flat_gh[:, 2])
        d_gi = flat
        d_h0 = d_next if ctx.needs_input_grad[3] else None
        return d_gi, d_w, d_b, d_h0, None


class SegmentPacking(NamedTuple):
    """How the steps of sequences with resets are laid out as packed segments."""

    index: Tensor
    """(R,) int64: packed row of each step, in sequence-major order (each environment's
    steps together, environments in order, groups in order)."""
    order: Tensor
    """(R,) int64: sequence-major step of each packed row (the inverse of ``index``)."""
    sizes: list[int]
    """Live segments at each position p = 0 .. P-1 (non-increasing; P the longest)."""
    env: Tensor
    """(S,) int64: the row of ``h0`` each segment starts from (longest segment first; 0 for
    segments that start from zero)."""
    from_h0: Tensor
    """(S, 1) float: 1 for segments that start from ``h0`` (an env's first, not reset)."""


def _pack(starts: Tensor, h0_row: Tensor) -> SegmentPacking:
    """Packing of R sequence-major steps; ``starts`` (R,) marks each segment's first step,
    ``h0_row`` (R,) the row of ``h0`` a segment starting there continues (-1: from zero)."""
    n = starts.numel()
    seg = torch.cumsum(starts, 0) - 1  # segment of each step
    first = torch.nonzero(starts).squeeze(1)  # first step of each segment
    pos = torch.arange(n, device=starts.device) - first[seg]
    lengths = torch.diff(first, append=first.new_tensor([n]))
    by_length = torch.sort(lengths, descending=True, stable=True).indices  # column -> segment
    column = torch.empty_like(by_length)
    column[by_length] = torch.arange(by_length.numel(), device=starts.device)
    h0_of = h0_row[first[by_length]]
    counts = (lengths.unsqueeze(0) > torch.arange(int(lengths.max())).unsqueeze(1)).sum(1)
    offsets = torch.cumsum(counts, 0) - counts  # first packed row of each position
    index = offsets[pos] + column[seg]
    order = torch.empty_like(index)
    order[index] = torch.arange(n, device=starts.device)
    from_h0 = (h0_of >= 0).unsqueeze(1).float()
    return SegmentPacking(index, order, counts.tolist(), h0_of.clamp(min=0), from_h0)


def _starts(reset: Tensor | None, t_len: int, b: int, offset: int) -> tuple[Tensor, Tensor]:
    """Segment starts and h0 rows (see :func:`_pack`) of one (T, B) group, env-major, whose
    environments are rows ``offset .. offset+B-1`` of the joint ``h0``."""
    starts = torch.zeros(b, t_len, dtype=torch.bool)
    if reset is not None:
        starts.copy_(reset.t())
    h0_row = torch.full((b, t_len), -1, dtype=torch.long)
    first_from_h0 = ~starts[:, 0]
    h0_row[:, 0] = torch.where(first_from_h0, torch.arange(offset, offset + b), -1)
    starts[:, 0] = True
    return starts.reshape(-1), h0_row.reshape(-1)


def pack_segments(reset: Tensor) -> SegmentPacking:
    """The packed segment layout of :mod:`this module <hdtsil.nets.gru>` for resets (T, B)."""
    t_len, b = reset.shape
    return _pack(*_starts(reset.cpu(), t_len, b, 0))


def _reset_first(h0: Tensor, reset: Tensor | None) -> Tensor:
    """h0 with the rows of environments reset at the first step zeroed."""
    return h0 if reset is None else h0 * (~reset[0]).unsqueeze(1).to(h0.dtype)


def _gru_inference(
    x: Tensor, h0: Tensor, params: tuple[Tensor, ...], reset: Tensor | None
) -> Tensor:
    """:func:`gru_unroll` without gradients or resets after the first step: torch's own GRU
    kernels (collection, demo encodings), which do the whole step, or sequence, in one call."""
    h0 = _reset_first(h0, reset)
    if x.shape[0] == 1:
        return torch.gru_cell(x[0], h0, *params).unsqueeze(0)
    return _torch_gru_sequence(x, h0, params, train=False)


# torch's own GRU kernels, called positionally as nn.GRU does (undocumented signatures:
# tests/hdtsil/test_gru_torch_ops.py calls each exactly so and compares with a reference).


def _torch_gru_sequence(x: Tensor, h0: Tensor, params: tuple[Tensor, ...], train: bool) -> Tensor:
    """torch.gru, input overload: one layer over x (T, B, E) from h0 (B, H) -> (T, B, H).
    Arguments: input, hx (1, B, H), params, has_biases, num_layers, dropout, train,
    bidirectional, batch_first."""
    return torch.gru(x, h0.unsqueeze(0), params, True, 1, 0.0, train, False, False)[0]


def _torch_gru_packed(
    data: Tensor, batch_sizes: Tensor, h0: Tensor, params: tuple[Tensor, ...]
) -> Tensor:
    """torch.gru, packed overload (``nn.GRU`` on a ``PackedSequence``): ``data`` (N, E) and
    ``batch_sizes`` (P,) int64 on the CPU, in the packed layout, h0 (batch_sizes[0], H) ->
    (N, H). Arguments: data, batch_sizes, hx (1, S, H), params, has_biases, num_layers,
    dropout, train, bidirectional. ``train=True``: cuDNN keeps what its backward needs."""
    return torch.gru(data, batch_sizes, h0.unsqueeze(0), params, True, 1, 0.0, True, False)[0]


GRUBackend = Literal["packed", "torch"]
GRU_BACKENDS: tuple[str, ...] = ("packed", "torch")
"""Names of the GRU backends (``NetConfig.gru_backend``; :func:`gru_unroll_many`)."""


GRUGroup = tuple[Tensor, Tensor, "Tensor | None"]
"""One set of sequences for :func:`gru_unroll_many`: x (T, B, E), h0 (B, H), reset (T, B)."""


def gru_unroll_many(
    groups: list[GRUGroup],
    weight_ih: Tensor,
    weight_hh: Tensor,
    bias_ih: Tensor,
    bias_hh: Tensor,
    backend: GRUBackend = "packed",
) -> list[Tensor]:
    """:func:`gru_unroll` of several groups of sequences (each its own T and B) through the
    same GRU, as one packed unroll: one loop over the longest segment of any group, not one
    per group (the policy's agent sequences and its demo-part encodings). ``backend``:
    ``"packed"`` (hand-written recurrence, :class:`_GRUUnroll`) or ``"torch"`` (torch's GRU
    over the same packed sequence, ``torch.gru(data, batch_sizes, hx, params, ...)``, what
    ``nn.GRU`` runs on a ``PackedSequence``, with autograd). Both are used only where
    gradients are needed or resets fall in mid-sequence; otherwise both run torch's fused
    kernels on the unpacked sequence."""
    if backend not in GRU_BACKENDS:
        raise ValueError(f"GRU backend {backend!r} is not one of {GRU_BACKENDS}")
    params = (weight_ih, weight_hh, bias_ih, bias_hh)
    needs_grad = torch.is_grad_enabled() and any(
        t.requires_grad for t in (*params, *(x for x, _, _ in groups), *(h for _, h, _ in groups))
    )
    mid = [r is not None and r.shape[0] > 1 and bool(r[1:].any()) for _, _, r in groups]
    if not needs_grad and not any(mid):
        return [_gru_inference(x, h0, params, r) for x, h0, r in groups]
    if len(groups) == 1 and not mid[0]:
        x, h0, reset = groups[0]
        t_len, b = x.shape[:2]
        h0 = _reset_first(h0, reset)
        if backend == "torch":
            return [_torch_gru_sequence(x, h0, params, train=True)]
        gi = torch.nn.functional.linear(x.reshape(t_len * b, -1), weight_ih, bias_ih)
        return [_GRUUnroll.apply(gi, weight_hh, bias_hh, h0, [b] * t_len).view(t_len, b, -1)]
    starts, h0_rows, offset = [], [], 0
    for x, _, reset in groups:
        t_len, b = x.shape[:2]
        st, hr = _starts(None if reset is None else reset.cpu(), t_len, b, offset)
        starts.append(st)
        h0_rows.append(hr)
        offset += b
    pk = _pack(torch.cat(starts), torch.cat(h0_rows))
    device = groups[0][0].device
    index, order, env = pk.index.to(device), pk.order.to(device), pk.env.to(device)
    rows = torch.cat([x.transpose(0, 1).reshape(-1, x.shape[-1]) for x, _, _ in groups])
    h0_all = torch.cat([h0 for _, h0, _ in groups])
    h0_seg = h0_all.index_select(0, env) * pk.from_h0.to(device)
    packed_rows = rows.index_select(0, order)
    if backend == "torch":
        batch_sizes = torch.tensor(pk.sizes, dtype=torch.int64)
        packed_out = _torch_gru_packed(packed_rows, batch_sizes, h0_seg, params)
    else:
        gi = torch.nn.functional.linear(packed_rows, weight_ih, bias_ih)
        packed_out = _GRUUnroll.apply(gi, weight_hh, bias_hh, h0_seg, pk.sizes)
    out = packed_out.index_select(0, index)
    results, start = [], 0
    for x, _, _ in groups:
        t_len, b = x.shape[:2]
        block = out[start : start + t_len * b]
        results.append(block.view(b, t_len, -1).transpose(0, 1))
        start += t_len * b
    return results


def gru_unroll(
    x: Tensor,
    h0: Tensor,
    weight_ih: Tensor,
    weight_hh: Tensor,
    bias_ih: Tensor,
    bias_hh: Tensor,
    reset: Tensor | None = None,
    backend: GRUBackend = "packed",
) -> Tensor:
    """Hidden states (T, B, H) of a GRU over inputs x (T, B, E) from h0 (B, H).

    ``reset`` (T, B) bool, optional, zeroes the state before the steps where it is set.
    Without gradients (``torch.no_grad()`` or no input that requires them) and without resets
    after the first step, torch's fused GRU kernels compute the same values (to float
    rounding). Parameters use the ``nn.GRUCell`` layout: ``weight_ih`` (3H, E), ``weight_hh``
    (3H, H), biases (3H,). ``backend``: see :func:`gru_unroll_many`.
    """
    return gru_unroll_many([(x, h0, reset)], weight_ih, weight_hh, bias_ih, bias_hh, backend)[0]

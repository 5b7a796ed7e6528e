"""The restructured backward pass of the hand-written GRU gives the same bits as before.

``hdtsil.nets.gru._GRUUnroll.backward`` was rewritten for speed (gains written into one
tensor instead of stacked and cloned, the per-step products written into the buffers the
gradients are made of, the h0 step skipped when h0 needs no gradient). Every product is the
same operation on the same operands as in the previous version, kept here verbatim as
``_backward_before``; these tests compare bit patterns, not values to a tolerance.
"""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from hdtsil.nets.gru import _GRUUnroll

torch.set_num_threads(1)


def _backward_before(
    w_hh: Tensor, h0: Tensor, out: Tensor, rzs: Tensor, ns: Tensor, ghs: Tensor,
    sizes: list[int], d_out: Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
    """``_GRUUnroll.backward`` as of commit 0623bfa (d_gi, d_w, d_b, d_h0)."""
    n_rows, hsz = out.shape
    if len(set(sizes)) == 1:
        hps = torch.cat([h0, out[: n_rows - sizes[0]]])
    else:
        steps = out.split(sizes)[:-1]
        hps = torch.cat([h0, *(o[:k] for o, k in zip(steps, sizes[1:], strict=True))])
    r, z = rzs[:, :hsz], rzs[:, hsz:]
    dn_dh = (1.0 - z) * (1.0 - ns * ns)
    gain = torch.stack(
        [dn_dh * ghs[:, 2 * hsz :] * r * (1.0 - r), (hps - ns) * z * (1.0 - z), dn_dh],
        dim=1,
    )
    gain_h = gain.clone()
    gain_h[:, 2] *= r
    dhs = torch.empty_like(out)
    d_next = d_out.new_zeros(sizes[0], hsz)
    d_nexts = {k: d_next[:k] for k in set(sizes)}
    for k, d_out_t, dh, dh3, gh_t, z_t in zip(
        sizes[::-1], d_out.split(sizes)[::-1], dhs.split(sizes)[::-1],
        dhs.unsqueeze(1).split(sizes)[::-1], gain_h.split(sizes)[::-1],
        z.split(sizes)[::-1], strict=True,
    ):  # fmt: skip
        d_k = d_nexts[k]
        torch.add(d_out_t, d_k, out=dh)
        d_gh = (dh3 * gh_t).view(k, 3 * hsz)
        torch.addmm(dh * z_t, d_gh, w_hh, out=d_k)
    d_gi = (dhs.unsqueeze(1) * gain).view(n_rows, 3 * hsz)
    flat_gh = (dhs.unsqueeze(1) * gain_h).view(n_rows, 3 * hsz)
    return d_gi, flat_gh.t() @ hps, flat_gh.sum(0), d_next


def _bits(x: Tensor) -> Tensor:
    return x.view(torch.int32) if x.dtype == torch.float32 else x.view(torch.int64)


SIZES = {
    "unpacked": [8] * 128,  # one minibatch of plain sequences
    "dtsil_synthetic": [213] * 11,  # bench_learning's rollout: parts switch every 10 steps
    "dtsil_like": [80 - (80 - 3) * i // 44 for i in range(45)],  # long tail of few rows
    "ragged": [5, 5, 4, 2, 2, 1],
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", sorted(SIZES))
@pytest.mark.parametrize("h0_grad", [True, False])
def test_gru_backward_is_bit_identical_to_the_previous_version(case, dtype, h0_grad):
    sizes = SIZES[case]
    g = torch.Generator().manual_seed(len(sizes))
    hsz = 128 if dtype == torch.float32 else 16
    n = sum(sizes)
    gi = (torch.randn(n, 3 * hsz, generator=g, dtype=dtype) * 0.5).requires_grad_()
    w_hh = (torch.randn(3 * hsz, hsz, generator=g, dtype=dtype) / hsz**0.5).requires_grad_()
    b_hh = (torch.randn(3 * hsz, generator=g, dtype=dtype) * 0.1).requires_grad_()
    h0 = (torch.randn(sizes[0], hsz, generator=g, dtype=dtype) * 0.3).requires_grad_(h0_grad)
    d_out = torch.randn(n, hsz, generator=g, dtype=dtype) * 1e-3
    out = _GRUUnroll.apply(gi, w_hh, b_hh, h0, sizes)
    out.backward(d_out)
    # The tensors the forward pass saved, recomputed the way it computes them.
    with torch.no_grad():
        ref_out = _GRUUnroll.apply(gi, w_hh, b_hh, h0, sizes)
        torch.testing.assert_close(ref_out, out, rtol=0, atol=0)
        ghs, rzs, ns = _saved(gi, w_hh, b_hh, h0, sizes)
        d_gi, d_w, d_b, d_h0 = _backward_before(
            w_hh, h0.detach(), out.detach(), rzs, ns, ghs, sizes, d_out
        )
    grads = (("gi", gi.grad, d_gi), ("w_hh", w_hh.grad, d_w), ("b_hh", b_hh.grad, d_b))
    for name, new, old in grads:
        assert torch.equal(_bits(new), _bits(old)), name
    if h0_grad:
        assert torch.equal(_bits(h0.grad), _bits(d_h0))
    else:
        assert h0.grad is None


def _saved(
    gi: Tensor, w_hh: Tensor, b_hh: Tensor, h0: Tensor, sizes: list[int]
) -> tuple[Tensor, Tensor, Tensor]:
    """``ghs``, ``rzs``, ``ns`` of ``_GRUUnroll.forward``, by its own operations."""
    hsz = h0.shape[-1]
    ghs = gi.new_empty(gi.shape[0], 3 * hsz)
    rzs = gi.new_empty(gi.shape[0], 2 * hsz)
    ns = gi.new_empty(gi.shape[0], hsz)
    out = gi.new_empty(gi.shape[0], hsz)
    h, row = h0, 0
    for k in sizes:
        sl = slice(row, row + k)
        h = h[:k]
        torch.addmm(b_hh, h, w_hh.t(), out=ghs[sl])
        torch.add(gi[sl, : 2 * hsz], ghs[sl, : 2 * hsz], out=rzs[sl]).sigmoid_()
        torch.addcmul(gi[sl, 2 * hsz :], rzs[sl, :hsz], ghs[sl, 2 * hsz :], out=ns[sl]).tanh_()
        torch.lerp(ns[sl], h, rzs[sl, hsz:], out=out[sl])
        h = out[sl]
        row += k
    return ghs, rzs, ns

"""Guards for torch's undocumented operators that hdtsil calls with positional arguments.

``torch.gru`` (= ``torch._VF.gru``, two overloads), ``torch.gru_cell`` and
``torch.ops.aten.tanh_backward`` have no documented Python signature: a torch release that
reorders or adds arguments could change results silently or fail deep inside training. Each
test here calls the operator exactly as hdtsil does (through the same helper where there is
one) and compares with a plain autograd reference; a failure names the call and its place.
``test_every_positional_operator_call_is_guarded`` fails when a new such call appears in
``hdtsil/`` without a guard here.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
import torch

from hdtsil.nets.gru import _gru_inference, _torch_gru_packed, _torch_gru_sequence

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[2]

GUARDED = {
    # (file, the call as written, normalised by ast.unparse) -> the test that guards it
    ("hdtsil/nets/gru.py", "torch.gru_cell(x[0], h0, *params)"): "test_torch_gru_cell_positional",
    (
        "hdtsil/nets/gru.py",
        "torch.gru(x, h0.unsqueeze(0), params, True, 1, 0.0, train, False, False)",
    ): "test_torch_gru_input_overload_positional",
    (
        "hdtsil/nets/gru.py",
        "torch.gru(data, batch_sizes, h0.unsqueeze(0), params, True, 1, 0.0, True, False)",
    ): "test_torch_gru_packed_overload_positional",
    (
        "hdtsil/nets/attention.py",
        "torch.ops.aten.tanh_backward(d_score.unsqueeze(2).expand(e - s, m, a), th)",
    ): "test_aten_tanh_backward_positional",
}

# Undocumented operator namespaces and torch's raw RNN entry points (what nn.GRU and friends
# call): torch._VF.x, torch.ops.ns.x, torch._C.x, torch.gru, ... (also via ``from torch import
# _VF``).
RAW_RNN = ("gru", "gru_cell", "lstm", "lstm_cell", "rnn_tanh", "rnn_relu")
OPERATOR = re.compile(
    rf"(?:torch\.)?(?:_VF|ops|_C)\.[\w.]+|torch\.(?:{'|'.join(RAW_RNN)})(?:_cell)?"
)


def _operator_calls(path: Path) -> list[tuple[str, int]]:
    """Calls in ``path`` to undocumented torch operators: (ast.unparse of the call, line)."""
    calls = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call):
            try:
                name = ast.unparse(node.func)
            except Exception:  # pragma: no cover - unparse handles every expression
                continue
            if OPERATOR.fullmatch(name):
                calls.append((ast.unparse(node), node.lineno))
    return calls


def _fail(call: str, where: str, err: BaseException) -> None:
    pytest.fail(
        f"{call} as called positionally in {where} no longer works with torch "
        f"{torch.__version__}: {type(err).__name__}: {err}. Its (undocumented) signature "
        "changed: update the call.",
        pytrace=False,
    )


def _params(e: int, h: int, seed: int, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    cell = torch.nn.GRUCell(e, h).to(dtype)
    with torch.no_grad():
        for p in cell.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=dtype) * 0.5)
    return cell, (cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh), g


def _cell_loop(cell: torch.nn.GRUCell, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    out = []
    for t in range(x.shape[0]):
        h = cell(x[t], h)
        out.append(h)
    return torch.stack(out)


def _check_grads(call, got, want, inputs, g) -> None:
    d = torch.randn(got.shape, generator=g, dtype=got.dtype)
    got_grads = torch.autograd.grad(got, inputs, d, retain_graph=True)
    want_grads = torch.autograd.grad(want, inputs, d, retain_graph=True)
    for a, b in zip(got_grads, want_grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4, msg=lambda m: f"{call}: {m}")


def test_torch_gru_cell_positional():
    call = "torch.gru_cell(x, hx, w_ih, w_hh, b_ih, b_hh)"
    cell, w, g = _params(5, 6, 0)
    x = torch.randn(1, 4, 5, generator=g)
    h0 = torch.randn(4, 6, generator=g)
    reset = torch.tensor([[True, False, False, True]])
    try:
        with torch.no_grad():
            got = _gru_inference(x, h0, w, reset)  # T == 1: the gru_cell branch
    except (TypeError, RuntimeError) as err:
        _fail(call, "hdtsil/nets/gru.py:_gru_inference", err)
    with torch.no_grad():
        want = cell(x[0], h0 * (~reset[0]).unsqueeze(1).float()).unsqueeze(0)
    torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5, msg=lambda m: f"{call}: {m}")


@pytest.mark.parametrize("train", [False, True])
def test_torch_gru_input_overload_positional(train):
    call = (
        "torch.gru(input, hx, params, has_biases, num_layers, dropout, train, bidirectional, "
        "batch_first)"
    )
    cell, w, g = _params(5, 6, 1)
    x = torch.randn(7, 3, 5, generator=g, requires_grad=True)
    h0 = torch.randn(3, 6, generator=g, requires_grad=True)
    try:
        got = _torch_gru_sequence(x, h0, w, train=train)
    except (TypeError, RuntimeError) as err:
        _fail(call, "hdtsil/nets/gru.py:_torch_gru_sequence", err)
    want = _cell_loop(cell, x, h0)
    assert got.shape == want.shape, f"{call}: output shape {tuple(got.shape)}"
    torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5, msg=lambda m: f"{call}: {m}")
    _check_grads(call, got, want, (x, h0, *w), g)


def test_torch_gru_packed_overload_positional():
    call = (
        "torch.gru(data, batch_sizes, hx, params, has_biases, num_layers, dropout, train, "
        "bidirectional)"
    )
    cell, w, g = _params(5, 6, 2)
    lengths = [4, 4, 2, 1]  # sequences longest first, as the packing lays them out
    seqs = [torch.randn(n, 5, generator=g) for n in lengths]
    h0 = torch.randn(len(lengths), 6, generator=g, requires_grad=True)
    packed = torch.nn.utils.rnn.pack_sequence(seqs, enforce_sorted=True)
    data = packed.data.clone().requires_grad_()
    try:
        got = _torch_gru_packed(data, packed.batch_sizes, h0, w)
    except (TypeError, RuntimeError) as err:
        _fail(call, "hdtsil/nets/gru.py:_torch_gru_packed", err)
    # Reference: each sequence alone through the nn.GRUCell loop, laid out packed again.
    rows = torch.nn.utils.rnn.pad_packed_sequence(
        torch.nn.utils.rnn.PackedSequence(data, packed.batch_sizes)
    )[0]  # (P, S, E), a differentiable view of ``data``
    outs = [
        _cell_loop(cell, rows[:n, j : j + 1], h0[j : j + 1])[:, 0] for j, n in enumerate(lengths)
    ]
    want = torch.nn.utils.rnn.pack_sequence(outs, enforce_sorted=True).data
    assert got.shape == want.shape, f"{call}: output shape {tuple(got.shape)}"
    torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5, msg=lambda m: f"{call}: {m}")
    _check_grads(call, got, want, (data, h0, *w), g)


def test_aten_tanh_backward_positional():
    call = "torch.ops.aten.tanh_backward(grad_output, output)"
    g = torch.Generator().manual_seed(3)
    pre = torch.randn(4, 3, 5, generator=g, requires_grad=True)
    th = torch.tanh(pre)
    grad = torch.randn(4, 3, 5, generator=g)
    try:  # as hdtsil/nets/attention.py's backward calls it (expanded gradient, tanh output)
        got = torch.ops.aten.tanh_backward(grad[:, :1].expand(4, 3, 5), th.detach())
    except (TypeError, RuntimeError) as err:
        _fail(call, "hdtsil/nets/attention.py:_AdditiveAttention.backward", err)
    (want,) = torch.autograd.grad(th, pre, grad[:, :1].expand(4, 3, 5))
    torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5, msg=lambda m: f"{call}: {m}")


def test_every_positional_operator_call_is_guarded():
    found = set()
    for path in sorted((ROOT / "hdtsil").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        for call, line in _operator_calls(path):
            assert (rel, call) in GUARDED, (
                f"{rel}:{line}: unguarded call to an undocumented torch operator: {call}; add a "
                "test to tests/hdtsil/test_gru_torch_ops.py that calls it exactly so and "
                "compares with a reference, and list it in GUARDED"
            )
            found.add((rel, call))
    missing = set(GUARDED) - found
    assert not missing, f"GUARDED lists calls no longer in the code (update it): {missing}"

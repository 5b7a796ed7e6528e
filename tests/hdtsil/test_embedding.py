"""EmbeddingSpec: cell keys against the written formula, hashable cell ids, errors."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hdtsil.embedding import EmbeddingSpec, key_rows_to_bytes
from tests.hypothesis_profiles import examples


def naive_key(spec: EmbeddingSpec, e) -> tuple[int, ...]:  # type: ignore[no-untyped-def]
    """The documented formula, one float at a time."""
    out = []
    for d, v in enumerate(np.asarray(e, dtype=np.float64)):
        if d in spec.location_dims:
            i = spec.location_dims.index(d)
            lo, hi, delta = spec.low[i], spec.high[i], spec.delta[i]  # type: ignore[index]
            out.append(math.floor(((float(v) - lo) / (hi - lo)) / delta + 1e-6))
        else:
            out.append(round(float(v) * 1e6))
    return tuple(out)


def test_apple_gold_cells_are_grid_squares():
    """x = col / W, y = row / H in float32 fall in cell (col, row) for every square."""
    for w, h in ((7, 9), (10, 10), (13, 11), (33, 17)):
        spec = EmbeddingSpec(dim=3, location_dims=(0, 1), delta=(1 / w, 1 / h))
        cols, rows = np.meshgrid(np.arange(w), np.arange(h), indexing="ij")
        e = np.stack([cols / w, rows / h, np.zeros_like(cols, dtype=float)], -1)
        keys = spec.cell_keys(e.astype(np.float32).reshape(-1, 3))
        np.testing.assert_array_equal(keys[:, 0], cols.ravel())
        np.testing.assert_array_equal(keys[:, 1], rows.ravel())


specs = st.builds(
    lambda lo, span, delta, dim_perm: EmbeddingSpec(
        dim=3, location_dims=dim_perm, low=(lo, lo - 1.0), high=(lo + span, lo - 1.0 + span),
        delta=delta,
    ),
    lo=st.floats(-5, 5),
    span=st.floats(0.5, 20),
    delta=st.sampled_from([0.1, 0.05, (0.1, 0.25), (1 / 7, 1 / 9)]),
    dim_perm=st.sampled_from([(0, 1), (2, 0), (1, 2)]),
)  # fmt: skip
embeddings = st.lists(
    st.tuples(*[st.floats(-30, 30, allow_nan=False, width=32)] * 3), min_size=1, max_size=20
)


@settings(max_examples=examples(150), deadline=None)
@given(spec=specs, rows=embeddings)
def test_cell_keys_follow_the_formula(spec, rows):
    e = np.asarray(rows, dtype=np.float32)
    keys = spec.cell_keys(e)
    assert keys.dtype == np.int64 and keys.shape == e.shape
    assert [tuple(int(v) for v in k) for k in keys] == [naive_key(spec, r) for r in e]
    # batch shape does not matter
    np.testing.assert_array_equal(spec.cell_keys(e[None])[0], keys)


@settings(max_examples=examples(150), deadline=None)
@given(spec=specs, rows=embeddings, other=embeddings)
def test_cell_ids_are_equal_exactly_for_same_cell(spec, rows, other):
    a = np.asarray(rows, dtype=np.float32)
    b = np.asarray(other, dtype=np.float32)[: len(a)]
    a = a[: len(b)]
    same = spec.same_cell(a, b)
    ids_a, ids_b = spec.cell_ids(a), spec.cell_ids(b)
    assert all(isinstance(x, bytes) for x in ids_a)
    assert [x == y for x, y in zip(ids_a, ids_b, strict=True)] == same.tolist()
    assert spec.same_cell(a, a).all()


def test_exact_dims_ignore_float_noise():
    spec = EmbeddingSpec(dim=2, location_dims=(0,))
    assert spec.same_cell(np.array([0.5, 0.1 + 0.2]), np.array([0.55, 0.3]))
    assert not spec.same_cell(np.array([0.5, 0.3]), np.array([0.5, 0.300002]))
    assert not spec.same_cell(np.array([0.05, 1.0]), np.array([0.15, 1.0]))  # delta 0.1


def test_key_rows_to_bytes():
    keys = np.array([[1, 2], [2, 1], [1, 2], [-1, 0]], dtype=np.int64)
    b = key_rows_to_bytes(keys)
    assert b[0] == b[2] and len({b[0], b[1], b[3]}) == 3 and len(b[0]) == 16
    assert key_rows_to_bytes(keys[:, :0]) == [b""] * 4
    assert key_rows_to_bytes(keys[::-1])[1] == b[2]  # non-contiguous input
    with pytest.raises(ValueError, match="N, W"):
        key_rows_to_bytes(keys[0])


def test_normalise():
    spec = EmbeddingSpec(dim=3, location_dims=(0, 2), low=(0.0, -1.0), high=(10.0, 1.0))
    np.testing.assert_allclose(spec.normalise([5.0, 7.0, 0.0]), [0.5, 7.0, 0.5])


def test_spec_equality_hash_and_pickle():
    a = EmbeddingSpec(dim=3, location_dims=(0, 1), delta=0.1)
    b = EmbeddingSpec(dim=3, location_dims=(0, 1), delta=(0.1, 0.1))
    assert a == b and hash(a) == hash(b)
    assert a != EmbeddingSpec(dim=3, location_dims=(0, 1), delta=0.2)
    c = pickle.loads(pickle.dumps(a))
    assert c == a
    e = np.random.default_rng(0).random((5, 3))
    np.testing.assert_array_equal(c.cell_keys(e), a.cell_keys(e))
    assert "_loc_idx" not in repr(a)


def test_bad_specs_and_embeddings_are_refused():
    with pytest.raises(ValueError, match="dim"):
        EmbeddingSpec(dim=0)
    with pytest.raises(ValueError, match="location_dims"):
        EmbeddingSpec(dim=2, location_dims=(0, 2))
    with pytest.raises(ValueError, match="location_dims"):
        EmbeddingSpec(dim=2, location_dims=(1, 1))
    with pytest.raises(ValueError, match="low"):
        EmbeddingSpec(dim=2, location_dims=(0,), low=(0.0, 1.0))
    with pytest.raises(ValueError, match="exceed"):
        EmbeddingSpec(dim=2, location_dims=(0,), low=(1.0,), high=(1.0,))
    with pytest.raises(ValueError, match="delta"):
        EmbeddingSpec(dim=2, location_dims=(0,), delta=0.0)
    spec = EmbeddingSpec(dim=2, location_dims=(0,))
    with pytest.raises(ValueError, match="shape"):
        spec.cell_keys(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="cell_ids"):
        spec.cell_ids(np.zeros(2))

"""Plain-data state files: exact round trips, and refusal of everything else."""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from hdtsil.state.plain import (
    StateError,
    check_stamp,
    decode,
    encode,
    from_bytes,
    load_file,
    new_generator,
    restore_generator,
    save_file,
    stamp,
    to_bytes,
)
from tests.hypothesis_profiles import examples

DTYPES = st.sampled_from(
    ["bool", "uint8", "int8", "int16", "int32", "int64", "uint64", "float16", "float32",
     "float64", "<f8", ">i4", "V24"]
)  # fmt: skip


def _same(a, b) -> None:
    """Equal trees: same types, same array dtypes, shapes and bytes."""
    assert type(a) is type(b), (type(a), type(b))
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
        assert b.flags.writeable and b.flags.c_contiguous
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b)
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _same(x, y)
    elif isinstance(a, float) and np.isnan(a):
        assert np.isnan(b)
    else:
        assert a == b


arrays = DTYPES.flatmap(
    lambda dt: hnp.arrays(np.dtype(dt), hnp.array_shapes(min_dims=0, max_dims=3, min_side=0,
                                                          max_side=4))
)  # fmt: skip
leaves = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**130), 2**130), st.floats(allow_nan=True),
    st.text(max_size=5), st.binary(max_size=8), arrays,
)  # fmt: skip
trees = st.recursive(
    leaves,
    lambda kids: st.one_of(
        st.lists(kids, max_size=3),
        st.lists(kids, max_size=3).map(tuple),
        st.dictionaries(
            st.one_of(
                st.text(max_size=4).filter(lambda k: not k.startswith("__")), st.integers(-5, 5)
            ),
            kids,
            max_size=3,
        ),
    ),
    max_leaves=12,
)


@settings(max_examples=examples(60), deadline=None)
@given(tree=trees)
def test_round_trip_is_exact(tree):
    _same(tree, from_bytes(to_bytes(tree), "t"))
    _same(tree, decode(encode(tree)))


def test_non_contiguous_views_and_tensors_round_trip():
    a = np.arange(24, dtype=np.int32).reshape(4, 6)[:, ::2]
    t = torch.arange(5, dtype=torch.float64)
    back = from_bytes(to_bytes({"a": a, "t": t, "s": np.float32(2.5)}), "t")
    np.testing.assert_array_equal(back["a"], a)
    assert torch.equal(back["t"], t) and back["s"] == 2.5 and type(back["s"]) is float


@pytest.mark.parametrize(
    ("value", "where"),
    [
        ({"a": {"b": object()}}, r"state\.a\.b: cannot store a builtins\.object"),
        ({"x": [1, np.array([None], dtype=object)]}, r"state\.x\[1\]: arrays of dtype object"),
        ({"x": np.zeros(2, dtype=[("a", "i4")])}, "arrays of dtype"),
        ({(1, 2): 3}, "key"),
        ({"f": lambda: 0}, "cannot store a builtins.function"),
        ({"s": {1, 2}}, "cannot store a builtins.set"),
        ({"__ndarray__": b""}, "reserved"),
    ],
)
def test_anything_else_is_refused_naming_where(value, where):
    with pytest.raises(StateError, match=where):
        encode(value)


class _Payload:
    """Unpickling this would create a file."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (os.mkdir, (str(self.path),))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_a_crafted_file_is_refused_and_nothing_in_it_runs(tmp_path):
    target = tmp_path / "created_on_unpickling"
    for writer in ("torch", "pickle"):
        path = tmp_path / f"crafted_{writer}.pt"
        if writer == "torch":
            torch.save({"format": "hdtsil-checkpoint", "x": _Payload(target)}, path)
        else:
            path.write_bytes(pickle.dumps({"x": _Payload(target)}))
        message = (
            "refused: .*unsupported GLOBAL posix.mkdir"
            if writer == "torch"
            else r"not a readable state file \(not a zip"
        )
        with pytest.raises(StateError, match=f"crafted_{writer}.pt: {message}"):
            load_file(path)
        assert not target.exists()
    # the payload is real: plain unpickling would have run it
    pickle.loads(pickle.dumps(_Payload(target)))
    assert target.exists()


def test_malformed_array_records_are_refused():
    good = encode({"a": np.arange(6, dtype=np.int64).reshape(2, 3)})
    for bad, message in (
        ({**good["a"], "shape": (4, 3)}, "do not hold"),
        ({**good["a"], "shape": (-1, 3)}, "malformed array shape"),
        ({**good["a"], "dtype": "O"}, "dtype object"),
        ({**good["a"], "dtype": "not-a-dtype"}, "unknown dtype"),
        ({**good["a"], "extra": 1}, "malformed array record"),
        ({**good["a"], "__ndarray__": "text"}, "raw bytes must be a 1-D uint8 tensor"),
        ({"__bytes__": torch.zeros(2)}, "raw bytes must be a 1-D uint8 tensor"),
    ):
        raw = io.BytesIO()
        torch.save({"a": bad}, raw)  # written as is, past encode()'s checks
        with pytest.raises(StateError, match=message):
            from_bytes(raw.getvalue(), "f")


def test_damaged_files_are_refused_naming_the_file(tmp_path):
    path = tmp_path / "s.pt"
    save_file(path, {"a": np.arange(100)})
    data = path.read_bytes()
    for name, content in (("empty", b""), ("text", b"hello"), ("half", data[: len(data) // 2])):
        bad = tmp_path / f"{name}.pt"
        bad.write_bytes(content)
        with pytest.raises(StateError, match=f"{name}.pt: not a readable state file"):
            load_file(bad)
    with pytest.raises(StateError, match="missing.pt: cannot read"):
        load_file(tmp_path / "missing.pt")


def test_save_file_is_atomic_when_the_state_is_refused(tmp_path):
    path = tmp_path / "s.pt"
    save_file(path, {"a": 1})
    with pytest.raises(StateError):
        save_file(path, {"a": object()})
    assert load_file(path) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.pt"]


def test_stamps_name_kind_and_version():
    s = stamp("Thing", 2, x=1)
    assert check_stamp(s, "Thing", 2) is s
    with pytest.raises(StateError, match="a Thing state, expected Other"):
        check_stamp(s, "Other", 2, "here")
    with pytest.raises(StateError, match="Thing state version 2, this code reads 3"):
        check_stamp(s, "Thing", 3)
    with pytest.raises(StateError, match="here: not a Thing state"):
        check_stamp([1], "Thing", 2, "here")


def test_generators_restore_exactly_and_refuse_other_states():
    rng = np.random.default_rng(5)
    rng.random(3)
    state = from_bytes(to_bytes(rng.bit_generator.state), "g")
    expected = rng.random(4)
    other = np.random.default_rng(0)
    restore_generator(other, state)
    np.testing.assert_array_equal(other.random(4), expected)
    np.testing.assert_array_equal(new_generator(state).random(4), expected)
    with pytest.raises(StateError, match="a MT19937 generator state, expected PCG64"):
        restore_generator(other, np.random.Generator(np.random.MT19937(1)).bit_generator.state)
    with pytest.raises(StateError, match="invalid generator state"):
        restore_generator(other, {"bit_generator": "PCG64", "state": "x"})


def test_checked_arrays_copy_or_refuse_naming_the_field():
    from hdtsil.state.check import checked_arrays

    good = {"a": np.arange(3, dtype=np.int64), "b": np.zeros((2, 2), np.float32)}
    spec = {"a": ((3,), np.int64), "b": ((2, 2), np.float32)}
    out = checked_arrays(good, spec, "comp")
    assert out["a"] is not good["a"] and np.array_equal(out["a"], good["a"])
    with pytest.raises(StateError, match=r"comp\.b: float64 \(2, 2\) in the state, expected"):
        checked_arrays({**good, "b": np.zeros((2, 2))}, spec, "comp")
    with pytest.raises(StateError, match=r"comp\.a: int64 \(4,\) in the state"):
        checked_arrays({**good, "a": np.arange(4)}, spec, "comp")
    with pytest.raises(StateError, match=r"comp\.b: missing"):
        checked_arrays({"a": good["a"]}, spec, "comp")

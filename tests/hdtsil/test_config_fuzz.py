"""Fuzzing configs: any JSON document or ``--set`` value either gives a valid config or a
ConfigError naming the field, never another exception."""

from __future__ import annotations

import json
import math

from hypothesis import given, settings
from hypothesis import strategies as st

from hdtsil.config import (
    ConfigError,
    RunConfig,
    apply_overrides,
    leaf_fields,
    load_json,
    parse_override,
    to_dict,
)
from tasks import default_config
from tests.hypothesis_profiles import examples

BASE = default_config("apple_gold", "dtsil")
LEAVES = [path for path, _, _ in leaf_fields()]
junk = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=True),
    st.text(max_size=8), st.lists(st.integers(-3, 3), max_size=3),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)  # fmt: skip


def _paths(tree: dict, prefix: tuple = ()) -> list[tuple]:
    out = []
    for k, v in tree.items():
        out.append((*prefix, k))
        if isinstance(v, dict):
            out += _paths(v, (*prefix, k))
    return out


@st.composite
def mutated_documents(draw) -> str:
    doc = to_dict(BASE)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(_paths(doc)))
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        if not isinstance(parent, dict) or path[-1] not in parent:
            continue
        op = draw(st.sampled_from(["replace", "delete", "add"]))
        if op == "replace":
            parent[path[-1]] = draw(junk)
        elif op == "delete":
            del parent[path[-1]]
        else:
            parent[draw(st.text(min_size=1, max_size=6))] = draw(junk)
    return json.dumps(doc, allow_nan=True)


@settings(max_examples=examples(300), deadline=None)
@given(text=st.one_of(mutated_documents(), st.text(max_size=40)))
def test_config_documents_fuzzed(text):
    try:
        cfg = load_json(text, "fuzz.json")
    except ConfigError as err:
        assert "fuzz.json" in str(err)
        return
    assert isinstance(cfg, RunConfig)


@settings(max_examples=examples(400), deadline=None)
@given(
    path=st.one_of(st.sampled_from(LEAVES), st.text(max_size=12)),
    value=st.one_of(
        st.text(max_size=10),
        st.sampled_from(["nan", "inf", "-inf", "1e400", "-1", "0", "1.5", "true", "none",
                         "[1, 2]", "{}", "0x10", "1_000", " 3 ", ""]),
        st.integers(-(2**70), 2**70).map(str),
        st.floats(allow_nan=True).map(repr),
    ),
)  # fmt: skip
def test_set_values_fuzzed(path, value):
    """``--set PATH=VALUE``: either applied, giving a valid config, or refused naming PATH."""
    try:
        cfg = apply_overrides(BASE, [parse_override(f"{path}={value}")])
    except ConfigError as err:
        name = path.split("=")[0].strip().split(".")[-1].strip()
        shown = (name, repr(name)[1:-1])
        assert any(n in str(err) for n in shown) or not name, str(err)  # names the field
        return
    assert isinstance(cfg, RunConfig)
    for leaf in to_dict(cfg).values():
        assert not (isinstance(leaf, float) and math.isnan(leaf))

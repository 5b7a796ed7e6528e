"""Fuzzing the structure loaders: any text or bytes either load or give the loader's error
naming the file and a line of it, never another exception."""

from __future__ import annotations

from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from maze_generator.io import StructureFormatError, dumps, load, load_csv, loads
from maze_generator.structure import Structure, builtin
from tests.hypothesis_profiles import examples

VALID = dumps(builtin("original"))
CSV_ROWS = [
    "1,1,1,1,1,1",
    "1,2,0,3,0,1",
    "1,0,1,5,0,1",
    "1,0,0,0,4,1",
    "1,1,1,1,1,1",
]
ALPHABET = "#.~aSsGg \t:;,-_012345name time_limit\n\r\x0b\u2028é"


def _lines(text: str) -> int:
    return max(len(text.splitlines()), 1)


def _check(text: str, load_it) -> None:
    """``load_it`` returns a Structure or raises StructureFormatError naming a real line."""
    try:
        out = load_it()
    except StructureFormatError as err:
        assert err.line is not None, str(err)
        assert 1 <= err.line <= _lines(text), (err.line, str(err))
        assert f"line {err.line}" in str(err) or f"lines {err.line}-" in str(err)
        return
    assert isinstance(out, Structure)


@st.composite
def mutated(draw, base: str, sep: str = "") -> str:
    """``base`` with a few random edits: characters replaced, inserted or deleted, lines
    dropped, duplicated or swapped."""
    lines = base.splitlines()
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["char", "insert", "delete", "drop", "dup", "swap"]))
        i = draw(st.integers(0, len(lines) - 1)) if lines else 0
        if op in ("char", "insert", "delete") and lines:
            line = lines[i]
            j = draw(st.integers(0, len(line)))
            c = draw(st.sampled_from(ALPHABET))
            if op == "char" and line:
                j = min(j, len(line) - 1)
                lines[i] = line[:j] + c + line[j + 1 :]
            elif op == "insert":
                lines[i] = line[:j] + c + line[j:]
            elif line:
                j = min(j, len(line) - 1)
                lines[i] = line[:j] + line[j + 1 :]
        elif op == "drop" and lines:
            del lines[i]
        elif op == "dup" and lines:
            lines.insert(i, lines[i])
        elif op == "swap" and len(lines) > 1:
            k = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[k] = lines[k], lines[i]
    return "\n".join(lines) + draw(st.sampled_from(["", "\n", "\r\n"]))


@settings(max_examples=examples(300), deadline=None)
@given(text=st.one_of(st.text(alphabet=ALPHABET, max_size=200), mutated(VALID)))
def test_text_format_fuzzed(text):
    _check(text, lambda: loads(text, "fuzz.txt"))


@settings(
    max_examples=examples(100),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    data=st.one_of(st.binary(max_size=120), mutated(VALID).map(str.encode)), cut=st.integers(0, 400)
)
def test_text_files_fuzzed_as_bytes(tmp_path: Path, data: bytes, cut: int):
    """Bytes that are not UTF-8 and files cut short, through :func:`load`."""
    data = data[: cut or None] if cut % 3 == 0 else data
    path = tmp_path / "fuzz.txt"
    path.write_bytes(data)
    text = data.decode("utf-8", errors="replace")
    _check(text, lambda: load(path))


@settings(
    max_examples=examples(200),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    text=st.one_of(
        st.text(alphabet="012345,, \t\n-9x", max_size=120),
        mutated("\n".join(CSV_ROWS)),
        st.binary(max_size=60).map(lambda b: b.decode("latin-1")),
    )
)
def test_csv_fuzzed(tmp_path: Path, text: str):
    path = tmp_path / "fuzz.csv"
    path.write_bytes(text.encode("utf-8", errors="surrogatepass"))
    _check(text, lambda: load_csv(path))


def test_the_fuzzers_start_from_files_that_load(tmp_path: Path):
    """The mutation bases are valid (so mutants explore near-valid files, not only noise)."""
    assert loads(VALID) == builtin("original")
    path = tmp_path / "small.csv"
    path.write_text("\n".join(CSV_ROWS) + "\n")
    assert load_csv(path).shape == (5, 6)


def test_a_non_utf8_file_names_the_line(tmp_path: Path):
    path = tmp_path / "latin1.txt"
    path.write_bytes(VALID.encode().replace(b"#~", b"#\xe9", 1))
    line = next(i for i, r in enumerate(VALID.splitlines(), 1) if "#~" in r)
    try:
        load(path)
    except StructureFormatError as err:
        assert err.line == line and "not UTF-8" in str(err) and str(path) in str(err)
    else:
        raise AssertionError("a latin-1 byte was accepted")

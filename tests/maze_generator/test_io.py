"""The text format and the CSV reader: round trips and one test per malformed-file error."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from maze_generator import builtin, generate_structure
from maze_generator.io import StructureFormatError, dumps, load, load_csv, loads, save
from maze_generator.structure import APPLE, FLOOR, ROCK, WALL, Structure
from tests.hypothesis_profiles import examples

SMALL = """\
; a small valid maze
name: small
time_limit: 12

#######
#S.a~G#
#s.#~g#
#######
"""


def lines_of(text: str) -> list[str]:
    return text.splitlines()


def replace_line(text: str, number: int, new: str) -> str:
    """``text`` with its 1-based line ``number`` replaced."""
    lines = lines_of(text)
    lines[number - 1] = new
    return "\n".join(lines) + "\n"


def expect_error(text: str, line: int | None, *fragments: str) -> StructureFormatError:
    with pytest.raises(StructureFormatError) as info:
        loads(text, "maze.txt")
    err = info.value
    message = str(err)
    assert message.startswith("maze.txt")
    assert err.line == line
    if line is not None:
        assert f"line {line}" in message or f"lines {line}-" in message
    for fragment in fragments:
        assert fragment in message, message
    return err


def test_small_file_parses_exactly() -> None:
    s = loads(SMALL, "small.txt")
    assert s.name == "small" and s.time_limit == 12
    assert s.shape == (4, 7)
    assert s.start_cells == ((1, 1), (2, 1))
    assert s.gold_cells == ((1, 5), (2, 5))
    assert s.apple_cells == ((1, 3),)
    assert s.grid[1].tolist() == [WALL, FLOOR, FLOOR, APPLE, ROCK, FLOOR, WALL]
    assert s.grid[2, 3] == WALL and s.grid[2, 4] == ROCK


def test_time_limit_defaults_to_45_and_crlf_is_accepted() -> None:
    text = SMALL.replace("time_limit: 12\n", "").replace("\n", "\r\n")
    s = loads(text)
    assert s.time_limit == 45 and s.start_cells == ((1, 1), (2, 1))


@pytest.mark.parametrize("name", ["original", "original_random"])
def test_builtin_round_trip(name: str) -> None:
    s = builtin(name)
    assert loads(dumps(s)) == s


def test_generated_round_trip_through_file(tmp_path: Path) -> None:
    s = generate_structure(11)
    path = tmp_path / "m.txt"
    save(s, path)
    assert load(path) == s
    assert path.read_text() == dumps(s)
    assert sorted(os.listdir(tmp_path)) == ["m.txt"]  # no temporary file left behind


def test_save_replaces_atomically(tmp_path: Path) -> None:
    path = tmp_path / "m.txt"
    save(builtin("original"), path)
    save(builtin("original_random"), path)
    assert load(path) == builtin("original_random")
    assert sorted(os.listdir(tmp_path)) == ["m.txt"]


@settings(max_examples=examples(40), deadline=None)
@given(
    interior=st.lists(
        st.lists(st.sampled_from([FLOOR, ROCK, APPLE]), min_size=4, max_size=4),
        min_size=3,
        max_size=3,
    ),
    starts=st.sets(st.tuples(st.integers(1, 3), st.integers(1, 4)), min_size=1, max_size=4),
    golds=st.sets(st.tuples(st.integers(1, 3), st.integers(1, 4)), min_size=1, max_size=4),
    time_limit=st.integers(1, 99),
)
def test_round_trip_property(interior, starts, golds, time_limit) -> None:
    golds = golds - starts
    if not golds:
        return
    grid = np.zeros((5, 6), dtype=np.uint8)
    grid[1:4, 1:5] = interior
    for cell in starts | golds:
        grid[cell] = FLOOR
    s = Structure("prop", grid, tuple(sorted(starts)), tuple(sorted(golds)), time_limit)
    assert loads(dumps(s)) == s


def test_dumps_refuses_structures_that_would_not_load_back() -> None:
    o = builtin("original")
    on_wall = Structure("bad", o.grid, ((0, 0),), o.gold_cells)
    with pytest.raises(StructureFormatError, match="open border"):
        dumps(on_wall)
    unordered = Structure("bad", o.grid, ((7, 1), (8, 1), (7, 2)), o.gold_cells)
    with pytest.raises(StructureFormatError, match="canonical"):
        dumps(unordered)
    overlap = Structure("bad", o.grid, o.start_cells, o.start_cells)
    with pytest.raises(StructureFormatError):
        dumps(overlap)
    with pytest.raises(StructureFormatError, match="invalid structure name"):
        dumps(Structure("has space", o.grid, o.start_cells, o.gold_cells))


# --- one test per malformed-file error ------------------------------------------------------


def test_error_ragged_rows() -> None:
    expect_error(replace_line(SMALL, 7, "#s.#~g##"), 7, "ragged rows", "8 cells", "7")


def test_error_unknown_character() -> None:
    expect_error(replace_line(SMALL, 6, "#S.x~G#"), 6, "unknown character 'x'", "column 3")


def test_error_no_start() -> None:
    text = SMALL.replace("S", ".").replace("s", ".")
    expect_error(text, 5, "no start cell")


def test_error_no_gold() -> None:
    text = SMALL.replace("G", ".").replace("g", ".")
    expect_error(text, 5, "no gold cell")


def test_error_open_border() -> None:
    expect_error(replace_line(SMALL, 7, ".s.#~g#"), 7, "open border", "column 0")
    expect_error(replace_line(SMALL, 8, "###.###"), 8, "open border", "column 3")


def test_error_gold_unreachable() -> None:
    text = replace_line(replace_line(SMALL, 6, "#S.a#G#"), 7, "#s.##g#")
    expect_error(text, 6, "unreachable", "gold cell at column 5")


def test_error_gold_unreachable_from_one_start_only() -> None:
    text = "name: split\n#######\n#S.~G##\n#######\n##s.###\n#######\n"
    expect_error(text, 5, "unreachable from start cell at column 2")


def test_error_second_canonical_start() -> None:
    expect_error(replace_line(SMALL, 7, "#S.#~g#"), 7, "second 'S'")


def test_error_missing_name() -> None:
    expect_error(SMALL.replace("name: small\n", ""), 4, "missing header 'name")  # grid's line


def test_error_invalid_name() -> None:
    expect_error(SMALL.replace("name: small", "name: two words"), 2, "invalid name")


def test_error_unknown_header_key() -> None:
    expect_error(SMALL.replace("time_limit: 12", "horizon: 12"), 3, "unknown header key 'horizon'")


def test_error_repeated_header_key() -> None:
    expect_error(SMALL.replace("time_limit: 12", "name: again"), 3, "repeated", "line 2")


@pytest.mark.parametrize("value", ["0", "-3", "ten", "4.5", ""])
def test_error_bad_time_limit(value: str) -> None:
    expect_error(SMALL.replace("time_limit: 12", f"time_limit: {value}"), 3, "time_limit")


def test_error_malformed_header_line() -> None:
    expect_error(SMALL.replace("time_limit: 12", "time limit = 12"), 3, "malformed line")


def test_error_text_after_grid() -> None:
    expect_error(SMALL + "\n#######\n", 10, "text after the grid")


def test_error_no_grid() -> None:
    expect_error("name: empty\n", 1, "no grid rows")
    expect_error("", 1, "missing header")
    expect_error("name: x\n; a comment\n\n", 3, "no grid rows")


def test_error_grid_too_small() -> None:
    expect_error("name: tiny\n##\n##\n", 2, "too small")


def test_load_names_the_path(tmp_path: Path) -> None:
    path = tmp_path / "broken.txt"
    path.write_text(replace_line(SMALL, 6, "#S.?~G#"))
    with pytest.raises(StructureFormatError, match=r"broken\.txt, line 6: unknown character"):
        load(path)


def test_error_is_a_value_error() -> None:
    assert issubclass(StructureFormatError, ValueError)


# --- CSV layout of the original release ------------------------------------------------------

CSV_CODE = {".": 0, "#": 1, "S": 2, "s": 2, "a": 3, "G": 4, "g": 4, "~": 5}


def write_csv(path: Path, rows: list[str]) -> None:
    path.write_text("\n".join(",".join(str(CSV_CODE[ch]) for ch in row) for row in rows) + "\n")


def test_csv_of_the_original_layout(tmp_path: Path) -> None:
    original = builtin("original")
    path = tmp_path / "original.csv"
    write_csv(path, original.to_lines())
    assert load_csv(path) == original  # name from the file stem, time limit 45


def test_csv_small_layout_with_regions(tmp_path: Path) -> None:
    path = tmp_path / "map.csv"
    path.write_text("1,1,1,1,1\n1,2,0,4,1\n1,2,5,4,1\n1, 3,0 ,0,1\n1,1,1,1,1\n\n")
    s = load_csv(path, name="mini", time_limit=9)
    assert (s.name, s.time_limit) == ("mini", 9)
    assert s.start_cells == ((1, 1), (2, 1)) and s.gold_cells == ((1, 3), (2, 3))
    assert s.apple_cells == ((3, 1),) and s.grid[2, 2] == ROCK


def test_csv_error_unknown_code(tmp_path: Path) -> None:
    path = tmp_path / "map.csv"
    path.write_text("1,1,1,1\n1,2,7,1\n1,4,0,1\n1,1,1,1\n")
    with pytest.raises(StructureFormatError, match=r"map\.csv, line 2: unknown cell code '7'"):
        load_csv(path)


def test_csv_error_ragged(tmp_path: Path) -> None:
    path = tmp_path / "map.csv"
    path.write_text("1,1,1,1\n1,2,0,1\n1,4,0,0,1\n1,1,1,1\n")
    with pytest.raises(StructureFormatError, match=r"line 3: ragged rows"):
        load_csv(path)


def test_csv_error_open_border_and_no_gold(tmp_path: Path) -> None:
    path = tmp_path / "map.csv"
    path.write_text("1,1,1,1\n1,2,0,0\n1,4,0,1\n1,1,1,1\n")
    with pytest.raises(StructureFormatError, match=r"line 2: open border"):
        load_csv(path)
    path.write_text("1,1,1,1\n1,2,0,1\n1,0,0,1\n1,1,1,1\n")
    with pytest.raises(StructureFormatError, match=r"lines 1-4: no gold cell"):
        load_csv(path)


def test_csv_error_unreachable_gold(tmp_path: Path) -> None:
    path = tmp_path / "map.csv"
    path.write_text("1,1,1,1,1\n1,2,1,4,1\n1,0,1,0,1\n1,1,1,1,1\n")
    with pytest.raises(StructureFormatError, match=r"line 2: gold cell .* unreachable"):
        load_csv(path)

"""Text format of Apple-Gold structures: loader, writer, and the numeric CSV of the original.

:func:`load` / :func:`loads`, :func:`save` / :func:`dumps` (atomic writes, through
:mod:`hdtsil.state.files`'s rule: temporary file, fsync, ``os.replace``) and :func:`load_csv`;
a refused file raises :class:`StructureFormatError` naming the file, the line and the problem.
The format and every refusal: docs/maze_generator.md, "Structure and text format".
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from hdtsil.state.files import atomic_write_bytes
from maze_generator.structure import (
    DEFAULT_TIME_LIMIT,
    MARKER_CHARS,
    TERRAIN_CHARS,
    WALL,
    Structure,
)

CSV_CODES = {"0": ".", "1": "#", "2": "S", "3": "a", "4": "G", "5": "~"}
"""Numeric cell codes of the original release's map.csv, as text-format characters."""

_HEADER_RE = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\s*:\s*(.*?)\s*$")
_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")
_HEADER_KEYS = ("name", "time_limit")
_GRID_CHARS = set(TERRAIN_CHARS) | MARKER_CHARS


class StructureFormatError(ValueError):
    """A structure file is malformed; the message names the file, the line and the problem."""

    def __init__(self, source: str, line: int | None, problem: str, last_line: int | None = None):
        self.source = source
        self.line = line
        self.problem = problem
        if line is None:
            where = source
        elif last_line is not None and last_line != line:
            where = f"{source}, lines {line}-{last_line}"
        else:
            where = f"{source}, line {line}"
        super().__init__(f"{where}: {problem}")


def loads(text: str, source: str = "<string>") -> Structure:
    """Parse the text format; ``source`` names the text in error messages (e.g. a path).

    Every problem of the text is reported with a line number (a missing header or grid at
    line 1 or at the last line, where it was looked for)."""
    header: dict[str, tuple[int, str]] = {}
    last_number = max(len(text.splitlines()), 1)
    grid_rows: list[tuple[int, str]] = []
    grid_done = False
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.rstrip()
        if not line.strip() or line.lstrip().startswith(";"):
            if grid_rows:
                grid_done = True
            continue
        if grid_done:
            raise StructureFormatError(
                source, number, "text after the grid (the grid must be one block of rows)"
            )
        match = _HEADER_RE.match(line)
        if grid_rows or line.startswith("#") or set(line) <= _GRID_CHARS:
            grid_rows.append((number, line))
            continue
        if match is None:
            raise StructureFormatError(
                source,
                number,
                f"malformed line {line!r} (neither a 'key: value' header nor a grid row)",
            )
        key, value = match.group(1), match.group(2)
        if key not in _HEADER_KEYS:
            raise StructureFormatError(
                source, number, f"unknown header key {key!r} (known: {', '.join(_HEADER_KEYS)})"
            )
        if key in header:
            raise StructureFormatError(
                source, number, f"header key {key!r} repeated (first on line {header[key][0]})"
            )
        header[key] = (number, value)
    name = _header_name(source, header, grid_rows[0][0] if grid_rows else last_number)
    time_limit = _header_time_limit(source, header)
    if not grid_rows:
        raise StructureFormatError(
            source, last_number, "no grid rows up to the end of the file (a grid starts with '#')"
        )
    for number, row in grid_rows:
        for col, ch in enumerate(row):
            if ch not in _GRID_CHARS:
                raise StructureFormatError(
                    source,
                    number,
                    f"unknown character {ch!r} at column {col} "
                    f"(known: {''.join(sorted(_GRID_CHARS))})",
                )
    return _build(source, [n for n, _ in grid_rows], [r for _, r in grid_rows], name, time_limit)


def load(path: str | os.PathLike[str]) -> Structure:
    """Load a structure file in the text format."""
    path = Path(path)
    return loads(_read_text(path), str(path))


def _read_text(path: Path) -> str:
    """The file as UTF-8 text; bytes that are not UTF-8 are a format error naming the line."""
    data = path.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise StructureFormatError(
            str(path), line, f"not UTF-8 text (byte {data[exc.start]:#04x})"
        ) from None


def load_csv(
    path: str | os.PathLike[str], name: str | None = None, time_limit: int = DEFAULT_TIME_LIMIT
) -> Structure:
    """Load the numeric CSV layout of the original release (name defaults to the file stem)."""
    path = Path(path)
    source = str(path)
    name = path.stem if name is None else name
    if not _NAME_RE.match(name):
        raise StructureFormatError(source, None, f"invalid structure name {name!r}")
    numbers: list[int] = []
    rows: list[str] = []
    starts = golds = 0
    text = _read_text(path)
    for number, raw in enumerate(text.splitlines(), start=1):
        if not raw.strip():
            continue
        chars = []
        for col, field in enumerate(raw.split(",")):
            code = field.strip()
            if code not in CSV_CODES:
                raise StructureFormatError(
                    source,
                    number,
                    f"unknown cell code {code!r} in field {col} "
                    f"(known: {', '.join(sorted(CSV_CODES))})",
                )
            ch = CSV_CODES[code]
            if ch == "S":
                ch, starts = ("S" if starts == 0 else "s"), starts + 1
            elif ch == "G":
                ch, golds = ("G" if golds == 0 else "g"), golds + 1
            chars.append(ch)
        numbers.append(number)
        rows.append("".join(chars))
    if not rows:
        raise StructureFormatError(
            source, max(len(text.splitlines()), 1), "no grid rows up to the end of the file"
        )
    return _build(source, numbers, rows, name, time_limit)


def dumps(structure: Structure) -> str:
    """The text format of ``structure``; refuses a structure that would not load back equal."""
    text = f"name: {structure.name}\ntime_limit: {structure.time_limit}\n"
    text += "\n".join(structure.to_lines()) + "\n"
    source = f"<structure {structure.name!r}>"
    if not _NAME_RE.match(structure.name):
        raise StructureFormatError(source, None, f"invalid structure name {structure.name!r}")
    if len(set(structure.start_cells)) != len(structure.start_cells) or len(
        set(structure.gold_cells)
    ) != len(structure.gold_cells):
        raise StructureFormatError(source, None, "repeated start or gold cell")
    back = loads(text, source)
    if back != structure:
        raise StructureFormatError(
            source,
            None,
            "start or gold cells overlap, lie on non-floor terrain, or are not in canonical "
            "order (canonical cell first, the rest row-major)",
        )
    return text


def save(structure: Structure, path: str | os.PathLike[str]) -> None:
    """Write ``structure`` in the text format, atomically."""
    atomic_write_bytes(path, dumps(structure).encode("utf-8"))


def _header_name(source: str, header: dict[str, tuple[int, str]], grid_line: int) -> str:
    if "name" not in header:
        raise StructureFormatError(
            source, grid_line, "missing header 'name: <structure name>' before the grid"
        )
    number, value = header["name"]
    if not _NAME_RE.match(value):
        raise StructureFormatError(
            source, number, f"invalid name {value!r} (letters, digits, '_', '.', '-' only)"
        )
    return value


def _header_time_limit(source: str, header: dict[str, tuple[int, str]]) -> int:
    if "time_limit" not in header:
        return DEFAULT_TIME_LIMIT
    number, value = header["time_limit"]
    if not re.fullmatch(r"[0-9]+", value) or int(value) <= 0:
        raise StructureFormatError(
            source, number, f"time_limit must be a positive integer, got {value!r}"
        )
    return int(value)


def _build(
    source: str, numbers: list[int], rows: list[str], name: str, time_limit: int
) -> Structure:
    """Validate grid rows (already free of unknown characters) and build the structure."""
    first, last = numbers[0], numbers[-1]
    width = len(rows[0])
    for number, row in zip(numbers, rows, strict=True):
        if len(row) != width:
            raise StructureFormatError(
                source,
                number,
                f"ragged rows: this row has {len(row)} cells, the first grid row has {width}",
            )
    if len(rows) < 3 or width < 3:
        raise StructureFormatError(
            source, first, f"grid of {len(rows)}x{width} cells is too small (at least 3x3)", last
        )
    chars = np.array([list(row) for row in rows])
    height = len(rows)
    for r in range(height):
        for c in range(width):
            on_ring = r in (0, height - 1) or c in (0, width - 1)
            if on_ring and chars[r, c] != "#":
                raise StructureFormatError(
                    source,
                    numbers[r],
                    f"open border: cell {str(chars[r, c])!r} at column {c} of the outer ring "
                    "(must be '#')",
                )
    for upper, lower in (("S", "s"), ("G", "g")):
        cells = np.argwhere(chars == upper)
        if len(cells) > 1:
            r, c = cells[1]
            raise StructureFormatError(
                source,
                numbers[r],
                f"second {upper!r} at column {c} (only one canonical cell; mark others {lower!r})",
            )
    if not np.isin(chars, ["S", "s"]).any():
        raise StructureFormatError(source, first, "no start cell ('S' or 's') in the grid", last)
    if not np.isin(chars, ["G", "g"]).any():
        raise StructureFormatError(source, first, "no gold cell ('G' or 'g') in the grid", last)

    def region(upper: str, lower: str) -> list[tuple[int, int]]:
        head = [tuple(map(int, rc)) for rc in np.argwhere(chars == upper)]
        rest = [tuple(map(int, rc)) for rc in np.argwhere(chars == lower)]
        return head + rest

    starts, golds = region("S", "s"), region("G", "g")
    grid = np.zeros((height, width), dtype=np.uint8)
    for ch, code in TERRAIN_CHARS.items():
        grid[chars == ch] = code
    grid[np.isin(chars, list(MARKER_CHARS))] = TERRAIN_CHARS["."]
    _check_reachable(source, numbers, grid, starts, golds)
    return Structure(name, grid, tuple(starts), tuple(golds), time_limit)


def _check_reachable(
    source: str,
    numbers: list[int],
    grid: np.ndarray,
    starts: list[tuple[int, int]],
    golds: list[tuple[int, int]],
) -> None:
    """Every gold cell must be connected to every start cell through non-wall cells."""
    passable = grid != WALL
    seen = np.zeros_like(passable)
    seen[starts[0]] = True
    frontier = seen.copy()
    while frontier.any():
        grown = np.zeros_like(frontier)
        grown[1:, :] |= frontier[:-1, :]
        grown[:-1, :] |= frontier[1:, :]
        grown[:, 1:] |= frontier[:, :-1]
        grown[:, :-1] |= frontier[:, 1:]
        frontier = grown & passable & ~seen
        seen |= frontier
    # One component holds starts[0]; a gold outside it, or a start outside it, breaks a pair.
    for gold in golds:
        if not seen[gold]:
            raise StructureFormatError(
                source,
                numbers[gold[0]],
                f"gold cell at column {gold[1]} (row {gold[0]}) is unreachable from start cell "
                f"(row {starts[0][0]}, column {starts[0][1]})",
            )
    for start in starts:
        if not seen[start]:
            raise StructureFormatError(
                source,
                numbers[start[0]],
                f"gold is unreachable from start cell at column {start[1]} (row {start[0]}): "
                "no path to any gold cell",
            )

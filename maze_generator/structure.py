"""Apple-Gold structures: the grid plus a start region and a gold region.

A structure holds terrain only (``Structure.grid``, ``uint8``): WALL 0 ``#`` (moving into it
leaves the agent in place), FLOOR 1 ``.``, ROCK 2 ``~`` (-0.05 for every step that lands on
it), APPLE 3 ``a`` (+1 the first time the agent enters it). Start cells ``S``/``s`` and gold
cells ``G``/``g`` (the capital one canonical) are floor underneath; which of them an episode
uses is drawn by the environment from its own seeded generator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

WALL, FLOOR, ROCK, APPLE = 0, 1, 2, 3

TERRAIN_CHARS = {"#": WALL, ".": FLOOR, "~": ROCK, "a": APPLE}
MARKER_CHARS = {"S", "s", "G", "g"}
CHAR_OF_TERRAIN = {v: k for k, v in TERRAIN_CHARS.items()}

DEFAULT_TIME_LIMIT = 45


@dataclass(frozen=True, eq=False)
class Structure:
    """One Apple-Gold maze: terrain, start region, gold region and the episode time limit."""

    name: str
    grid: np.ndarray
    """(H, W) uint8 terrain codes; start and gold cells are FLOOR."""
    start_cells: tuple[tuple[int, int], ...]
    """(row, col) cells an episode may start from, drawn uniformly."""
    gold_cells: tuple[tuple[int, int], ...]
    """(row, col) cells the gold may be placed on, drawn uniformly."""
    time_limit: int = DEFAULT_TIME_LIMIT
    """Episode length after which the episode is truncated."""
    apple_cells: tuple[tuple[int, int], ...] = field(init=False)
    """(row, col) of every apple, row-major order (derived from the grid)."""

    def __post_init__(self) -> None:
        grid = np.ascontiguousarray(self.grid, dtype=np.uint8)
        grid.setflags(write=False)
        object.__setattr__(self, "grid", grid)
        rows, cols = np.nonzero(grid == APPLE)
        object.__setattr__(
            self, "apple_cells", tuple(zip(rows.tolist(), cols.tolist(), strict=True))
        )
        object.__setattr__(self, "start_cells", tuple(tuple(map(int, c)) for c in self.start_cells))
        object.__setattr__(self, "gold_cells", tuple(tuple(map(int, c)) for c in self.gold_cells))

    @property
    def height(self) -> int:
        return int(self.grid.shape[0])

    @property
    def width(self) -> int:
        return int(self.grid.shape[1])

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, self.width

    def to_lines(self) -> list[str]:
        """The grid as text rows (terrain characters plus S/s/G/g markers)."""
        chars = np.vectorize(CHAR_OF_TERRAIN.get)(self.grid).astype("<U1")
        for i, (r, c) in enumerate(self.start_cells):
            chars[r, c] = "S" if i == 0 else "s"
        for i, (r, c) in enumerate(self.gold_cells):
            chars[r, c] = "G" if i == 0 else "g"
        return ["".join(row) for row in chars]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Structure):
            return NotImplemented
        return (
            self.name == other.name
            and self.time_limit == other.time_limit
            and self.start_cells == other.start_cells
            and self.gold_cells == other.gold_cells
            and np.array_equal(self.grid, other.grid)
        )

    def __hash__(self) -> int:
        return hash((self.name, self.time_limit, self.grid.tobytes()))


def from_lines(lines: list[str], name: str, time_limit: int = DEFAULT_TIME_LIMIT) -> Structure:
    """Build a structure from trusted text rows (no validation; see ``maze_generator.io``)."""
    height, width = len(lines), len(lines[0])
    grid = np.full((height, width), FLOOR, dtype=np.uint8)
    starts: list[tuple[int, int]] = []
    extra_starts: list[tuple[int, int]] = []
    golds: list[tuple[int, int]] = []
    extra_golds: list[tuple[int, int]] = []
    for r, row in enumerate(lines):
        for c, ch in enumerate(row):
            if ch in TERRAIN_CHARS:
                grid[r, c] = TERRAIN_CHARS[ch]
            elif ch == "S":
                starts.append((r, c))
            elif ch == "s":
                extra_starts.append((r, c))
            elif ch == "G":
                golds.append((r, c))
            elif ch == "g":
                extra_golds.append((r, c))
            else:
                raise ValueError(f"unknown character {ch!r} at row {r}, column {c}")
    return Structure(
        name, grid, tuple(starts + extra_starts), tuple(golds + extra_golds), time_limit
    )


ORIGINAL_LINES = [
    "#################",
    "#.....#~~~~~~~~~#",
    "#..a..#~~~#~~~~~#",
    "#.....#~~~#~~~~~#",
    "#.a...#~~~#~~~~~#",
    "#.....#G~~#~~~~~#",
    "#.#############~#",
    "#S....#~~~#~~~~~#",
    "#.....#~~~#~~~~~#",
    "#.....#~~~#~~~~~#",
    "#.....#~~~#~~~~~#",
    "#......~~~~~~~~~#",
    "#################",
]

# Random-initial variant: starts in the bottom-left room's top-left 3x3 block (rows 7-9, cols 1-3).
ORIGINAL_RANDOM_LINES = [
    row if not 7 <= r <= 9 else row[0] + ("Sss" if r == 7 else "sss") + row[4:]
    for r, row in enumerate(ORIGINAL_LINES)
]

BUILTIN = {
    "original": ORIGINAL_LINES,
    "original_random": ORIGINAL_RANDOM_LINES,
}


def builtin(name: str) -> Structure:
    """A structure built into the package: ``original`` or ``original_random``."""
    if name not in BUILTIN:
        raise KeyError(f"unknown built-in structure {name!r}; known: {sorted(BUILTIN)}")
    return from_lines(BUILTIN[name], name)

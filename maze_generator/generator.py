"""Procedural Apple-Gold structures: a seeded pure generator plus the planner-backed validity check.

:func:`generate_structure` (a pure function of the seed: rejection sampling of candidates drawn
from separate random streams), :func:`check_structure` (the exact planner on every start x gold
pair: the gold reachable in time, the apples a deceptive local optimum, the rocks on the way),
:func:`generate` (valid sets without near-duplicates, :func:`difference`). The constraints and
why: docs/maze_generator.md, "Generator".
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from maze_generator import io
from maze_generator.planner import (
    MYOPIC,
    OPTIMAL,
    UNITS_PER_REWARD,
    Query,
    solve,
    step_distances,
)
from maze_generator.structure import (
    APPLE,
    DEFAULT_TIME_LIMIT,
    FLOOR,
    ROCK,
    WALL,
    Structure,
)

HEIGHT, WIDTH = 13, 17
"""Shape of generated structures (rows, columns), that of the paper's maze."""
NEAR_DUPLICATE_THRESHOLD = 0.15
"""Two structures differing in fewer than this fraction of interior cells are near-duplicates."""
MAX_ATTEMPTS = 1000
"""Candidates :func:`generate_structure` draws before giving up (never reached in practice)."""

Cell = tuple[int, int]


@dataclass(frozen=True)
class Constraints:
    """What :func:`check_structure` demands of a structure."""

    margin: float = 5.0
    """Optimal return minus myopic return, at least, for every start x gold pair."""
    min_rock_steps: int = 15
    """Rock steps of every in-time way to the gold, at least (the gold is costly)."""
    min_start_cells: int = 2
    """Cells of the start region, at least."""
    min_gold_cells: int = 2
    """Cells of the gold region, at least."""
    min_apples: int = 2
    """Apples in the structure, at least."""
    shape: tuple[int, int] | None = (HEIGHT, WIDTH)
    """Required (height, width); None accepts any shape."""


GENERATED = Constraints()
"""The constraints generated structures satisfy."""
ORIGINAL = Constraints(min_start_cells=1, min_gold_cells=1, shape=None)
"""Relaxed region sizes, for checking single-start structures such as the built-in original."""


def check_structure(structure: Structure, constraints: Constraints = GENERATED) -> list[str]:
    """Problems of ``structure`` as Apple-Gold task (empty list: valid); the checks are listed in
    docs/maze_generator.md, "Generator".

    Each failing planner check gives one message naming how many start x gold pairs fail and the
    first of them.
    """
    problems: list[str] = []
    s = structure
    if constraints.shape is not None and s.shape != tuple(constraints.shape):
        problems.append(f"shape {s.shape} is not {tuple(constraints.shape)}")
    try:
        io.dumps(s)
    except io.StructureFormatError as err:
        problems.append(f"not a well-formed structure: {err.problem}")
        return problems
    if len(s.start_cells) < constraints.min_start_cells:
        problems.append(
            f"start region has {len(s.start_cells)} cells, fewer than {constraints.min_start_cells}"
        )
    if len(s.gold_cells) < constraints.min_gold_cells:
        problems.append(
            f"gold region has {len(s.gold_cells)} cells, fewer than {constraints.min_gold_cells}"
        )
    if len(s.apple_cells) < constraints.min_apples:
        problems.append(f"{len(s.apple_cells)} apples, fewer than {constraints.min_apples}")
    reach = step_distances(s, s.start_cells[:1])[0]
    pockets = np.argwhere((s.grid != WALL) & (reach < 0))
    if len(pockets):
        problems.append(
            f"{len(pockets)} free cells are sealed off from the start region, e.g. "
            f"{tuple(map(int, pockets[0]))}"
        )
    starts = np.array(s.start_cells)
    golds = s.gold_cells

    def pair_values(query: Query) -> np.ndarray:
        """(S, G) best returns for ``query``."""
        returns = solve(s, golds, query).returns  # (G, H, W)
        return returns[:, starts[:, 0], starts[:, 1]].T

    def report(bad: np.ndarray, what: str, detail: np.ndarray | None = None) -> None:
        if bad.any():
            i, j = map(int, np.argwhere(bad)[0])
            extra = "" if detail is None else f" ({detail[i, j]})"
            problems.append(
                f"{what}: {int(bad.sum())} of {bad.size} start x gold pairs, e.g. start "
                f"{s.start_cells[i]}, gold {golds[j]}{extra}"
            )

    min_rock = constraints.min_rock_steps
    optimal = pair_values(OPTIMAL)
    myopic = pair_values(MYOPIC)
    reachable = pair_values(Query(gold="must"))
    apple_gold = pair_values(Query(gold="must", min_apples=1))
    rock_free = pair_values(Query(gold="must", avoid_rock=True))
    report(~np.isfinite(reachable), "gold not reachable within the time limit")
    gap = optimal - myopic
    report(
        gap < constraints.margin - 1e-9,
        f"optimum does not beat the myopic return by {constraints.margin}",
        np.char.mod("optimum %.2f", optimal),
    )
    report(
        myopic < len(s.apple_cells) - 1e-9,
        f"not all {len(s.apple_cells)} apples collectable within the time limit",
        np.char.mod("myopic %.2f", myopic),
    )
    report(
        np.isfinite(apple_gold),
        "apples and gold both fit in the time limit (no deceptive local optimum)",
        np.char.mod("apples + gold return %.2f", apple_gold),
    )
    report(np.isfinite(rock_free), "a rock-free way reaches the gold in time")
    # Where no gold trajectory eats an apple (check 4 holds), the best gold trajectory has
    # return 10 - 0.05 * (fewest rock steps of any in-time way to the gold), exactly.
    gold_units = np.where(np.isfinite(reachable), reachable, 0.0) * UNITS_PER_REWARD
    rock_steps = np.round(10.0 * UNITS_PER_REWARD - gold_units).astype(np.int64)
    report(
        np.isfinite(reachable) & ~np.isfinite(apple_gold) & (rock_steps < min_rock),
        f"a way to the gold has fewer than {min_rock} rock steps",
        np.char.mod("%d rock steps", rock_steps),
    )
    if set(s.start_cells) & set(golds):
        problems.append("start and gold regions overlap")
    return problems


def generate_structure(seed: int, name: str | None = None) -> Structure:
    """The Apple-Gold structure of ``seed`` (17 wide, 13 high), passing :func:`check_structure`.

    Pure: the same seed gives the same structure on every machine. Attempt ``k`` draws its
    streams from ``SeedSequence(seed, spawn_key=(k,))``; the first valid candidate wins.
    """
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    for attempt in range(MAX_ATTEMPTS):
        candidate = _candidate(seed, attempt, f"maze-{seed}" if name is None else name)
        if candidate is not None and not check_structure(candidate):
            return candidate
    raise RuntimeError(f"no valid structure for seed {seed} in {MAX_ATTEMPTS} attempts")


def generate(
    seed: int, count: int, exclude: Iterable[Structure] = (), max_candidates: int | None = None
) -> list[Structure]:
    """``count`` valid structures, no two near-duplicates, none a near-duplicate of ``exclude``.

    Candidates are ``generate_structure(seed + k)`` for k = 0, 1, 2, ...; a candidate that is a
    near-duplicate of one already taken (or of ``exclude``) is skipped.
    """
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    max_candidates = 50 * count + 50 if max_candidates is None else max_candidates
    taken: list[Structure] = []
    excluded = list(exclude)
    for k in range(max_candidates):
        if len(taken) == count:
            break
        candidate = generate_structure(seed + k)
        if not any(near_duplicate(candidate, other) for other in itertools.chain(taken, excluded)):
            taken.append(candidate)
    if len(taken) < count:
        raise RuntimeError(
            f"only {len(taken)} of {count} distinct structures in {max_candidates} candidates"
        )
    return taken


def class_grid(structure: Structure) -> np.ndarray:
    """Terrain codes with start cells as 4 and gold cells as 5 ((H, W) uint8)."""
    classes = structure.grid.copy()
    for r, c in structure.start_cells:
        classes[r, c] = 4
    for r, c in structure.gold_cells:
        classes[r, c] = 5
    return classes


def difference(a: Structure, b: Structure) -> float:
    """Fraction of interior cells of different class, minimised over flips (1.0: other shape)."""
    if a.shape != b.shape:
        return 1.0
    ca, cb = class_grid(a)[1:-1, 1:-1], class_grid(b)[1:-1, 1:-1]
    variants = (cb, cb[::-1], cb[:, ::-1], cb[::-1, ::-1])
    return float(min(np.mean(ca != v) for v in variants))


def near_duplicate(a: Structure, b: Structure) -> bool:
    """Whether ``a`` and ``b`` differ in fewer than :data:`NEAR_DUPLICATE_THRESHOLD` of cells."""
    return difference(a, b) < NEAR_DUPLICATE_THRESHOLD


# ---------------------------------------------------------------------------------------------
# Candidate construction. Canonical orientation: home zone on the left (apple room above, start
# room below), rocky zone on the right; a random flip at the end gives the other orientations.


def _candidate(seed: int, attempt: int, name: str) -> Structure | None:
    """One candidate structure, or None when a drawing step finds no room for its part."""
    streams = np.random.SeedSequence(seed, spawn_key=(attempt,)).spawn(6)
    layout, rocky, start_rng, gold_rng, apple_rng, flip_rng = (
        np.random.default_rng(s) for s in streams
    )
    grid = np.full((HEIGHT, WIDTH), WALL, dtype=np.uint8)
    bottom, right = HEIGHT - 2, WIDTH - 2  # last interior row and column

    # Home zone: columns 1..home_w; a wall row splits it into apple room (top) and start room.
    home_w = int(layout.integers(4, 7))
    wall_col = home_w + 1
    split_row = int(layout.integers(4, 8))
    grid[1 : bottom + 1, 1 : home_w + 1] = FLOOR
    grid[split_row, 1 : home_w + 1] = WALL
    door_col = int(layout.integers(1, home_w + 1))
    grid[split_row, door_col] = FLOOR
    exit_row = int(layout.integers(split_row + 1, bottom + 1))
    grid[exit_row, wall_col] = FLOOR
    home = np.zeros_like(grid, dtype=bool)
    home[1 : bottom + 1, 1 : home_w + 1] = True
    home[split_row, door_col] = False  # no apple in the doorway

    # Rocky zone: columns wall_col+1..right, with inner walls making a winding way.
    left = wall_col + 1
    grid[1 : bottom + 1, left : right + 1] = ROCK
    _rocky_walls(grid, rocky, left, right, bottom)

    # Start region: a small block inside the start room.
    shapes = ((2, 2), (2, 3), (3, 2), (3, 3), (1, 3), (3, 1))
    sh, sw = shapes[int(start_rng.integers(len(shapes)))]
    room_rows = bottom - split_row
    if sh > room_rows or sw > home_w:
        return None
    r0 = int(start_rng.integers(split_row + 1, bottom - sh + 2))
    c0 = int(start_rng.integers(1, home_w - sw + 2))
    starts = [(r, c) for r in range(r0, r0 + sh) for c in range(c0, c0 + sw)]

    # Gold region: far along the winding way, every cell reachable in time from every start.
    limit = DEFAULT_TIME_LIMIT
    dist = step_distances(grid, starts)
    reached = (dist >= 0).all(axis=0)
    d_max = np.where(reached, dist.max(axis=0), 10**6)
    d_min = np.where(reached, dist.min(axis=0), -1)
    zone = np.zeros_like(reached)
    zone[1 : bottom + 1, left : right + 1] = True
    slack = int(gold_rng.integers(0, 5))
    ok = zone & (grid != WALL) & (d_max <= limit - slack)
    if not ok.any():
        return None
    far = np.argwhere(ok & (d_min >= d_min[ok].max() - 3))
    anchor = tuple(map(int, far[int(gold_rng.integers(len(far)))]))
    n_gold = int(gold_rng.integers(2, 5))
    golds = [anchor]
    for _ in range(n_gold - 1):
        options = sorted(
            {
                (r + dr, c + dc)
                for r, c in golds
                for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))
                if ok[r + dr, c + dc] and (r + dr, c + dc) not in golds
            }
        )
        if not options:
            break
        golds.append(options[int(gold_rng.integers(len(options)))])
    for cell in golds:
        grid[cell] = FLOOR

    # Apples: home-zone cells from which no start can still reach any gold cell in time.
    to_gold = step_distances(grid, golds)
    via = dist[:, None] + to_gold[None, :]  # (S, G, H, W) start -> apple -> gold
    detour_ok = ((dist >= 0).all(axis=0)) & (via.min(axis=(0, 1)) > limit)
    candidates = home & (grid == FLOOR) & detour_ok
    for r, c in starts:
        candidates[r, c] = False
    spots = np.argwhere(candidates)
    n_apples = int(apple_rng.integers(2, 4))
    if len(spots) < n_apples:
        return None
    for i in apple_rng.choice(len(spots), size=n_apples, replace=False):
        grid[tuple(spots[int(i)])] = APPLE

    # Symmetry: flip rows and/or columns.
    flip_rows, flip_cols = (bool(b) for b in flip_rng.integers(0, 2, size=2))
    if flip_rows:
        grid = grid[::-1]
        starts = [(HEIGHT - 1 - r, c) for r, c in starts]
        golds = [(HEIGHT - 1 - r, c) for r, c in golds]
    if flip_cols:
        grid = grid[:, ::-1]
        starts = [(r, WIDTH - 1 - c) for r, c in starts]
        golds = [(r, WIDTH - 1 - c) for r, c in golds]
    return _as_structure(grid, sorted(starts), [golds[0], *sorted(golds[1:])], name)


def _rocky_walls(
    grid: np.ndarray, rng: np.random.Generator, left: int, right: int, bottom: int
) -> None:
    """Inner walls of the rocky zone (in place): barriers with gaps at alternating ends."""
    style = ("vertical", "horizontal", "mixed")[int(rng.integers(3))]
    if style == "vertical":
        _barriers(grid, rng, "col", left, right, 1, bottom, int(rng.integers(1, 4)))
    elif style == "horizontal":
        _barriers(grid, rng, "row", 1, bottom, left, right, int(rng.integers(1, 4)))
    else:
        # One horizontal barrier splits the zone; vertical barriers in the upper and lower parts.
        split = int(rng.integers(3, bottom - 1))
        gap_left = bool(rng.integers(2))
        grid[split, left : right + 1] = WALL
        grid[split, left if gap_left else right] = ROCK
        _barriers(grid, rng, "col", left, right, 1, split - 1, int(rng.integers(0, 3)))
        _barriers(grid, rng, "col", left, right, split + 1, bottom, int(rng.integers(0, 3)))
    # Texture: a few single wall cells and at most one small floor clearing.
    for _ in range(int(rng.integers(0, 4))):
        r, c = int(rng.integers(1, bottom + 1)), int(rng.integers(left, right + 1))
        grid[r, c] = WALL
    if rng.random() < 0.5:
        h, w = int(rng.integers(1, 3)), int(rng.integers(1, 4))
        r, c = int(rng.integers(1, bottom - h + 2)), int(rng.integers(left, right - w + 2))
        block = grid[r : r + h, c : c + w]
        block[block == ROCK] = FLOOR


def _barriers(
    grid: np.ndarray,
    rng: np.random.Generator,
    axis: str,
    lo: int,
    hi: int,
    span_lo: int,
    span_hi: int,
    n: int,
) -> None:
    """Up to ``n`` wall lines across [span_lo, span_hi], at positions in (lo, hi), >= 3 apart.

    ``axis="col"``: vertical lines at columns; ``"row"``: horizontal lines at rows. Each line
    leaves a gap of 1-2 cells, at alternating ends (sometimes in the middle).
    """
    positions: list[int] = []
    for _ in range(20):
        if len(positions) == n:
            break
        p = int(rng.integers(lo + 1, hi))
        if all(abs(p - q) >= 3 for q in positions):
            positions.append(p)
    positions.sort()
    gap_at_low = bool(rng.integers(2))
    length = span_hi - span_lo + 1
    for p in positions:
        gap = int(rng.integers(1, 3))
        if length <= gap + 1:
            continue
        if rng.random() < 0.25:
            g0 = span_lo + int(rng.integers(0, length - gap + 1))
        else:
            g0 = span_lo if gap_at_low else span_hi - gap + 1
        line = grid[span_lo : span_hi + 1, p] if axis == "col" else grid[p, span_lo : span_hi + 1]
        line[:] = WALL
        line[g0 - span_lo : g0 - span_lo + gap] = ROCK
        gap_at_low = not gap_at_low


def _as_structure(
    grid: np.ndarray, starts: Sequence[Cell], golds: Sequence[Cell], name: str
) -> Structure:
    return Structure(name, np.array(grid), tuple(starts), tuple(golds), DEFAULT_TIME_LIMIT)

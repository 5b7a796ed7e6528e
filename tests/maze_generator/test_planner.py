"""The exact planner: hand-made rule cases, the paper's maze, and brute force on tiny grids."""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from maze_generator import builtin
from maze_generator.planner import (
    MYOPIC,
    OPTIMAL,
    Query,
    best_return,
    myopic_return,
    optimal_actions,
    optimal_return,
    plan,
    rollout,
    solve,
    step_distances,
)
from maze_generator.structure import APPLE, FLOOR, ROCK, WALL, Structure, from_lines
from tests.hypothesis_profiles import examples

UP, DOWN, LEFT, RIGHT, NOOP = range(5)


def structure(rows: list[str], time_limit: int = 45) -> Structure:
    return from_lines(rows, "hand", time_limit)


# --- hand-made cases, one rule each ------------------------------------------------------------


def test_wall_bump_stays_in_place_and_gold_ends_the_episode() -> None:
    s = structure(["#####", "#S.G#", "#####"])
    r = rollout(s, (1, 1), (1, 3), [UP, LEFT, RIGHT, RIGHT, NOOP])
    assert r.cells[:3].tolist() == [[1, 1], [1, 1], [1, 1]]
    assert r.terminated and r.rewards.tolist() == [0.0, 0.0, 0.0, 10.0]
    assert optimal_return(s, (1, 1), (1, 3)) == 10.0
    assert optimal_actions(s, (1, 1), (1, 3)).tolist() == [RIGHT, RIGHT]
    assert optimal_return(s, (1, 1), (1, 3), horizon=1) == 0.0  # gold out of reach
    assert myopic_return(s, (1, 1), (1, 3)) == 0.0


def test_rock_costs_every_step_landing_on_it_even_noop_and_bump() -> None:
    s = structure(["#####", "#S~G#", "#####"])
    r = rollout(s, (1, 1), (1, 3), [RIGHT, NOOP, UP, RIGHT])
    assert r.rewards.tolist() == pytest.approx([-0.05, -0.05, -0.05, 10.0])
    assert optimal_return(s, (1, 1), (1, 3)) == pytest.approx(9.95)
    # Staying on rock with nothing to gain: the myopic agent never steps on it.
    assert myopic_return(s, (1, 1), (1, 3)) == 0.0
    assert best_return(s, (1, 2), (1, 3), MYOPIC, horizon=3) == pytest.approx(0.0)  # leaves rock


def test_gold_cell_has_no_rock_cost_and_other_gold_cells_are_floor() -> None:
    s = structure(["######", "#S~gG#", "######"])
    # With the gold on (1, 4), (1, 3) is plain floor: one rock step only.
    assert optimal_return(s, (1, 1), (1, 4)) == pytest.approx(9.95)
    assert optimal_return(s, (1, 1), (1, 3)) == pytest.approx(9.95)


def test_apple_counts_once() -> None:
    s = structure(["#####", "#Sa.#", "#..G#", "#####"])
    r = rollout(s, (1, 1), (2, 3), [RIGHT, LEFT, RIGHT, NOOP])
    assert r.rewards.tolist() == [1.0, 0.0, 0.0, 0.0]
    assert myopic_return(s, (1, 1), (2, 3)) == 1.0
    assert optimal_return(s, (1, 1), (2, 3)) == 11.0
    assert best_return(s, (1, 1), (2, 3), Query(gold="must", min_apples=1)) == 11.0
    assert best_return(s, (1, 1), (2, 3), Query(gold="must", min_apples=2)) == -np.inf


def test_start_on_gold_noop_enters_it() -> None:
    s = structure(["####", "#SG#", "####"])
    assert optimal_actions(s, (1, 2), (1, 2)).tolist() == [UP]  # lowest action among ties
    assert optimal_return(s, (1, 2), (1, 2), horizon=1) == 10.0


def test_infeasible_queries_and_bad_cells() -> None:
    s = structure(["#######", "#S.~.G#", "#######"])
    assert best_return(s, (1, 1), (1, 5), Query(gold="must", avoid_rock=True)) == -np.inf
    assert best_return(s, (1, 1), (1, 5), Query(gold="must"), horizon=3) == -np.inf
    with pytest.raises(ValueError, match="no trajectory"):
        plan(s, (1, 1), (1, 5), Query(gold="must"), horizon=3)
    with pytest.raises(ValueError, match="wall"):
        optimal_return(s, (0, 0), (1, 5))
    with pytest.raises(ValueError, match="outside"):
        optimal_return(s, (1, 1), (9, 9))
    with pytest.raises(ValueError, match="horizon"):
        optimal_return(s, (1, 1), (1, 5), horizon=-1)
    with pytest.raises(ValueError, match="Query.gold"):
        Query(gold="sometimes")  # type: ignore[arg-type]


def test_step_distances() -> None:
    s = structure(["#####", "#S#.#", "#..G#", "#####"])
    d = step_distances(s, [(1, 1), (2, 3)])
    assert d[0, 1, 3] == 4 and d[0, 2, 3] == 3 and d[1, 1, 1] == 3
    assert d[0, 0, 0] == -1 and d[0, 1, 2] == -1


# --- the paper's maze ------------------------------------------------------------------------


def test_original_numbers() -> None:
    s = builtin("original")
    start, gold = s.start_cells[0], s.gold_cells[0]
    assert optimal_return(s, start, gold) == 8.5
    assert myopic_return(s, start, gold) == 2.0
    # Apples plus gold do not fit in 45 steps.
    assert best_return(s, start, gold, Query(gold="must", min_apples=1)) == -np.inf
    assert best_return(s, start, gold, Query(gold="must", min_apples=1), horizon=60) > 0
    p = plan(s, start, gold)
    assert len(p.actions) == 40 and p.terminated and p.ret == 8.5
    r = rollout(s, start, gold, p.actions)
    assert r.terminated and r.ret == pytest.approx(8.5)
    landed = s.grid[r.cells[1:, 0], r.cells[1:, 1]]
    assert int(np.sum(landed == ROCK)) == 30


def test_original_random_starts_all_reach_8_5() -> None:
    s = builtin("original_random")
    sol = solve(s)
    starts = np.array(s.start_cells)
    assert np.all(sol.returns[0, starts[:, 0], starts[:, 1]] == 8.5)
    assert sol.lengths[0, 7, 1] == 40 and sol.lengths[0, 9, 3] == 36


def test_solve_batches_golds_like_single_solves() -> None:
    s = structure(["#######", "#S.~a.#", "#~#~#g#", "#.a~.G#", "#######"])
    batch = solve(s, s.gold_cells, OPTIMAL).returns
    for j, g in enumerate(s.gold_cells):
        single = solve(s, [g], OPTIMAL).returns[0]
        np.testing.assert_array_equal(batch[j], single)
    assert np.isneginf(batch[:, 0, 0]).all()


# --- brute force over all action sequences on tiny grids ---------------------------------------


class Outcome(NamedTuple):
    ret: float
    length: int
    terminated: bool
    apples: int
    touched_rock: bool


def brute_force(s: Structure, start, gold, horizon: int) -> list[Outcome]:
    """Replay every action sequence of length ``horizon`` with the plain reference loop."""
    outcomes = []
    seen_prefixes = set()
    for actions in itertools.product(range(5), repeat=horizon):
        r = rollout(s, start, gold, actions)
        key = tuple(actions[: len(r.rewards)])
        if key in seen_prefixes:  # an identical episode that ended early on the gold
            continue
        seen_prefixes.add(key)
        cells = r.cells[1:]
        terrain = s.grid[cells[:, 0], cells[:, 1]] if len(cells) else np.array([])
        on_gold = (cells == np.array(gold)).all(axis=1) if len(cells) else np.array([], bool)
        outcomes.append(
            Outcome(
                r.ret,
                len(r.rewards),
                r.terminated,
                int(np.sum(r.rewards == 1.0)),
                bool(np.any((terrain == ROCK) & ~on_gold)),
            )
        )
    return outcomes


def best(outcomes: list[Outcome], keep) -> float:
    values = [o.ret for o in outcomes if keep(o)]
    return max(values) if values else -np.inf


@st.composite
def tiny_worlds(draw):
    h = draw(st.integers(3, 4))
    w = draw(st.integers(3, 5))
    codes = draw(
        st.lists(
            st.sampled_from([WALL, FLOOR, FLOOR, ROCK, ROCK, APPLE]), min_size=h * w, max_size=h * w
        )
    )
    grid = np.full((h + 2, w + 2), WALL, dtype=np.uint8)
    grid[1:-1, 1:-1] = np.array(codes, dtype=np.uint8).reshape(h, w)
    apples = np.argwhere(grid == APPLE)
    for cell in apples[3:]:  # at most 3 apples
        grid[tuple(cell)] = FLOOR
    free = [tuple(map(int, c)) for c in np.argwhere(grid != WALL)]
    if len(free) < 2:
        grid[1, 1], grid[1, 2] = FLOOR, FLOOR
        free = [tuple(map(int, c)) for c in np.argwhere(grid != WALL)]
    start = draw(st.sampled_from(free))
    gold = draw(st.sampled_from(free))
    if grid[gold] == APPLE:
        grid[gold] = FLOOR
    horizon = draw(st.integers(0, 5))
    return Structure("tiny", grid, (start,), (gold,), horizon), start, gold, horizon


@settings(max_examples=examples(60), deadline=None)
@given(world=tiny_worlds())
def test_planner_equals_brute_force(world) -> None:
    s, start, gold, horizon = world
    outcomes = brute_force(s, start, gold, horizon)
    queries = {
        OPTIMAL: lambda o: True,
        MYOPIC: lambda o: not o.terminated,
        Query(gold="must"): lambda o: o.terminated,
        Query(gold="must", min_apples=1): lambda o: o.terminated and o.apples >= 1,
        Query(gold="may", min_apples=1): lambda o: not o.terminated or o.apples >= 1,
        Query(gold="must", avoid_rock=True): lambda o: o.terminated and not o.touched_rock,
        Query(avoid_rock=True): lambda o: not o.touched_rock,
    }
    for query, keep in queries.items():
        expected = best(outcomes, keep)
        got = best_return(s, start, gold, query)
        assert got == pytest.approx(expected, abs=1e-9), query
    # The plan achieves the optimum with the shortest episode among optimal ones.
    p = plan(s, start, gold)
    r = rollout(s, start, gold, p.actions)
    optimum = best(outcomes, lambda o: True)
    assert r.ret == pytest.approx(optimum, abs=1e-9) and p.ret == pytest.approx(optimum)
    shortest = min(o.length for o in outcomes if abs(o.ret - optimum) < 1e-9)
    assert len(p.actions) == shortest
    assert p.cells.tolist() == r.cells.tolist()


@settings(max_examples=examples(30), deadline=None)
@given(world=tiny_worlds())
def test_all_start_values_equal_per_start_brute_force(world) -> None:
    s, _, gold, horizon = world
    horizon = min(horizon, 4)
    values = solve(s, [gold], OPTIMAL, horizon).returns[0]
    for r, c in np.argwhere(s.grid != WALL):
        expected = best(brute_force(s, (r, c), gold, horizon), lambda o: True)
        assert values[r, c] == pytest.approx(expected, abs=1e-9)
    assert np.isneginf(values[s.grid == WALL]).all()

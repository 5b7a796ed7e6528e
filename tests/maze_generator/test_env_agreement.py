"""The planner and the Apple-Gold env (tasks/apple_gold.py) implement the same dynamics."""

from __future__ import annotations

import numpy as np
import pytest

from maze_generator import builtin, generate_structure
from maze_generator.planner import MYOPIC, OPTIMAL, plan, rollout
from maze_generator.render import (
    AGENT_RGB,
    APPLE_RGB,
    FLOOR_RGB,
    GOLD_RGB,
    ROCK_RGB,
    WALL_RGB,
)
from maze_generator.structure import Structure
from tasks import apple_gold


def env_return(s: Structure, start, gold, actions) -> tuple[float, bool, int]:
    """Replay ``actions`` in the env on ``s`` pinned to one start and one gold cell."""
    pinned = Structure(s.name, s.grid, (tuple(start),), (tuple(gold),), s.time_limit)
    env = apple_gold.AppleGoldEnv(pinned)
    env.reset(seed=0)
    total, steps, terminated, truncated = 0.0, 0, False, False
    for a in actions:
        _, reward, terminated, truncated, _ = env.step(np.int64(a))
        total += reward
        steps += 1
        if terminated or truncated:
            break
    return total, terminated, steps


@pytest.mark.parametrize("seed", [0, 1])
def test_plans_score_the_same_in_the_env(seed: int) -> None:
    s = generate_structure(seed)
    for start in s.start_cells[:3]:
        for gold in s.gold_cells[:2]:
            for query in (OPTIMAL, MYOPIC):
                p = plan(s, start, gold, query)
                ret, terminated, steps = env_return(s, start, gold, p.actions)
                assert ret == pytest.approx(p.ret, abs=1e-9)
                assert terminated == p.terminated and steps == len(p.actions)


def test_original_optimum_in_the_env() -> None:
    s = builtin("original")
    p = plan(s, s.start_cells[0], s.gold_cells[0])
    assert env_return(s, s.start_cells[0], s.gold_cells[0], p.actions) == (
        pytest.approx(8.5),
        True,
        40,
    )


def test_random_action_sequences_match_the_reference_rollout() -> None:
    rng = np.random.default_rng(0)
    s = generate_structure(2)
    free = np.argwhere(s.grid != 0)
    for _ in range(30):
        start = tuple(map(int, free[rng.integers(len(free))]))
        gold = s.gold_cells[int(rng.integers(len(s.gold_cells)))]
        if start == gold:
            continue
        actions = rng.integers(0, 5, size=s.time_limit)
        r = rollout(s, start, gold, actions)
        ret, terminated, steps = env_return(s, start, gold, actions)
        assert ret == pytest.approx(r.ret, abs=1e-9)
        assert terminated == r.terminated and steps == len(r.rewards)


def test_palette_matches_the_env() -> None:
    palette = np.asarray(apple_gold.PALETTE)
    ours = [WALL_RGB, FLOOR_RGB, ROCK_RGB, APPLE_RGB, GOLD_RGB, AGENT_RGB]
    np.testing.assert_array_equal(palette, np.array(ours, dtype=np.uint8))

"""Apple-Gold dynamics (tasks/apple_gold.py): every rule on hand-made grids, the original
structure's optimum, gymnasium's checker, the RGB image, randomness, and the native vector env
against N single envs."""

from __future__ import annotations

import copy
import pickle
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from hypothesis import given, settings
from hypothesis import strategies as st

import tasks
import tasks.apple_gold as ag
from hdtsil.state.plain import from_bytes, to_bytes
from maze_generator import APPLE, FLOOR, ROCK, WALL, Structure, builtin, from_lines
from tasks.apple_gold import PALETTE, AppleGoldEnv, AppleGoldVectorEnv
from tests.hypothesis_profiles import examples

UP, DOWN, LEFT, RIGHT, NOOP = range(5)

# S start, a apples, ~ rock, G gold; row 1 is a corridor to the gold, rock below it.
CORRIDOR = [
    "#######",
    "#S.a~G#",
    "#.~~~.#",
    "#######",
]


def grid_env(lines: list[str], time_limit: int = 45, **kw) -> AppleGoldEnv:
    env = AppleGoldEnv(from_lines(lines, "test", time_limit), **kw)
    env.reset(seed=0)
    return env


def play(env: AppleGoldEnv, actions: list[int]) -> list[tuple]:
    return [env.step(a) for a in actions]


# -- movement and rewards -------------------------------------------------------------------------
def test_walls_block_and_cost_nothing_on_floor() -> None:
    env = grid_env(CORRIDOR)
    assert env.agent_cell == (1, 1)
    for action in (UP, LEFT):
        obs, reward, terminated, truncated, info = env.step(action)
        assert env.agent_cell == (1, 1) and reward == 0.0 and not terminated and not truncated
    env.step(DOWN)
    assert env.agent_cell == (2, 1)
    env.step(DOWN)  # wall below
    assert env.agent_cell == (2, 1)
    obs, *_ = env.step(RIGHT)
    assert env.agent_cell == (2, 2)
    np.testing.assert_array_equal(obs, np.float32([2 / 7, 2 / 4, 0.0, 0.0]))


def test_apple_counts_once_and_sets_its_flag() -> None:
    env = grid_env(CORRIDOR)
    steps = play(env, [RIGHT, RIGHT, LEFT, RIGHT, NOOP])
    assert [s[1] for s in steps] == [0.0, 1.0, 0.0, 0.0, 0.0]
    obs, info = steps[1][0], steps[1][4]
    np.testing.assert_array_equal(obs, np.float32([3 / 7, 1 / 4, 1.0, 0.0]))
    np.testing.assert_array_equal(info["embedding"], np.float32([3 / 7, 1 / 4, 1.0]))
    assert steps[0][4]["embedding"][2] == 0.0 and steps[4][4]["embedding"][2] == 1.0


def test_rock_costs_on_every_step_that_lands_on_it() -> None:
    env = grid_env(CORRIDOR)
    play(env, [RIGHT, RIGHT])  # on the apple cell (3)
    steps = play(env, [RIGHT, NOOP, UP, DOWN, DOWN, LEFT, UP])
    # onto rock, noop on rock, bump the wall from rock, down to rock, bump, left on rock, up
    assert [s[1] for s in steps] == [-0.05, -0.05, -0.05, -0.05, -0.05, -0.05, 0.0]
    assert env.agent_cell == (1, 3)
    # cumulative positive reward ignores the costs
    assert steps[-1][4]["embedding"][2] == 1.0


def test_gold_terminates_with_ten() -> None:
    env = grid_env(CORRIDOR)
    steps = play(env, [RIGHT, RIGHT, RIGHT, RIGHT])
    obs, reward, terminated, truncated, info = steps[-1]
    assert reward == 10.0 and terminated and not truncated
    np.testing.assert_array_equal(obs, np.float32([5 / 7, 1 / 4, 1.0, 1.0]))
    np.testing.assert_array_equal(info["embedding"], np.float32([5 / 7, 1 / 4, 11.0]))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(NOOP)


def test_gold_cell_carries_no_rock_cost() -> None:
    s = from_lines(CORRIDOR, "rock gold")
    grid = s.grid.copy()
    grid[1, 5] = ROCK  # the gold sits on rock
    env = AppleGoldEnv(Structure("rock gold", grid, s.start_cells, s.gold_cells))
    env.reset(seed=0)
    rewards = [r for _, r, *_ in play(env, [DOWN, RIGHT, RIGHT, RIGHT, RIGHT, UP])]
    assert rewards == [0.0, -0.05, -0.05, -0.05, 0.0, 10.0]
    vec = AppleGoldVectorEnv(1, Structure("rock gold", grid, s.start_cells, s.gold_cells))
    vec.reset(seed=0)
    got = [vec.step(np.array([a]))[1][0] for a in [DOWN, RIGHT, RIGHT, RIGHT, RIGHT, UP]]
    assert got == rewards


def test_truncation_at_the_time_limit_and_distinct_from_termination() -> None:
    env = grid_env(CORRIDOR, time_limit=3)
    flags = [(te, tr) for _, _, te, tr, _ in play(env, [NOOP, NOOP, NOOP])]
    assert flags == [(False, False), (False, False), (False, True)]
    with pytest.raises(RuntimeError):
        env.step(NOOP)
    # gold on the very last step: terminated, not truncated
    env = grid_env(["####", "#SG#", "####"], time_limit=1)
    _, reward, terminated, truncated, _ = env.step(RIGHT)
    assert (reward, terminated, truncated) == (10.0, True, False)


def test_original_optimal_path_scores_8_5_in_40_steps() -> None:
    env = AppleGoldEnv("original")
    env.reset(seed=0)
    assert env.agent_cell == (7, 1) and env.gold_cell == (5, 7)
    # down the start room, right along the bottom corridor onto the rock, up the right column,
    # left along the top row, down to the gold.
    path = [DOWN] * 4 + [RIGHT] * 5 + [RIGHT] * 9 + [UP] * 10 + [LEFT] * 6 + [DOWN] * 4 + [LEFT] * 2
    assert len(path) == 40
    steps = play(env, path)
    rewards = [s[1] for s in steps]
    assert sum(r == -0.05 for r in rewards) == 30 and rewards[-1] == 10.0
    assert rewards.count(0.0) == 9
    assert sum(rewards) == pytest.approx(8.5, abs=1e-12)
    assert steps[-1][2] and not any(s[2] or s[3] for s in steps[:-1])


def test_original_apples_give_two() -> None:
    env = AppleGoldEnv("original")
    env.reset(seed=0)
    steps = play(env, [UP, UP, UP, RIGHT, UP, UP, RIGHT])
    assert [s[1] for s in steps] == [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0]
    assert steps[-1][4]["embedding"][2] == 2.0
    np.testing.assert_array_equal(steps[-1][0][2:], np.float32([1.0, 1.0, 0.0]))


# -- gymnasium API --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"obs_type": "rgb", "rgb_scale": 2, "render_mode": "rgb_array"},
        {"structures": "original_random", "sticky_prob": 0.25, "start_anywhere": True},
    ],
)
def test_check_env(kw: dict) -> None:
    env = gymnasium.make(ag.ENV_ID, **kw).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker reports problems as warnings
        check_env(env)


def test_make_vec_uses_the_native_vector_env() -> None:
    envs = gymnasium.make_vec(ag.ENV_ID, num_envs=3, vectorization_mode="vector_entry_point")
    assert isinstance(envs, AppleGoldVectorEnv) and envs.num_envs == 3
    assert envs.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    obs, info = envs.reset(seed=0)
    assert obs.shape == (3, 5) and envs.observation_space.contains(obs)
    assert set(info) == {"embedding", "maze_id", "gold_cell"}
    np.testing.assert_array_equal(info["gold_cell"], envs.gold_cells)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"obs_type": "pixels"}, "obs_type"),
        ({"rgb_scale": 0}, "rgb_scale"),
        ({"sticky_prob": 1.5}, "sticky_prob"),
        ({"render_mode": "human"}, "render_mode"),
        ({"structures": []}, "empty"),
    ],
)
def test_bad_arguments_are_refused(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        AppleGoldEnv(**kw)
    with pytest.raises(ValueError, match=match):
        AppleGoldVectorEnv(2, **kw)


def test_bad_actions_and_order_are_refused() -> None:
    env = AppleGoldEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset(seed=0)
    for bad in (5, -1, 1.5, True, np.array([1, 2])):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    vec = AppleGoldVectorEnv(2)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros(2, dtype=np.int64))
    vec.reset(seed=0)
    for bad in (np.array([0, 5]), np.array([-1, 0]), np.zeros(3, dtype=int), np.zeros(2)):
        with pytest.raises(ValueError, match="actions"):
            vec.step(bad)


def test_structures_of_different_shapes_are_refused() -> None:
    small = from_lines(["####", "#SG#", "####"], "small")
    with pytest.raises(ValueError, match="one shape"):
        AppleGoldEnv([builtin("original"), small])


# -- RGB observation ------------------------------------------------------------------------------
def test_palette_names_the_documented_colours() -> None:
    wall, floor, rock, apple, gold, agent = PALETTE.astype(int)
    assert wall.max() < 80 and (floor == 255).all()
    assert rock[2] > 100 and rock[:2].max() < 50  # dark blue
    assert apple[0] > 200 and apple[1:].max() < 50  # red
    assert gold[:2].min() > 200 and gold[2] < 50  # yellow
    assert len(set(agent)) == 1 and 100 < agent[0] < 160  # gray


def test_rgb_image_shows_every_cell_kind() -> None:
    env = grid_env(CORRIDOR, obs_type="rgb")
    image, *_ = env.step(DOWN)  # agent onto (2, 1), floor
    expected = np.array(
        [
            [WALL] * 7,
            [WALL, FLOOR, FLOOR, APPLE, ROCK, 4, WALL],
            [WALL, 5, ROCK, ROCK, ROCK, FLOOR, WALL],
            [WALL] * 7,
        ]
    )
    np.testing.assert_array_equal(image, PALETTE[expected])
    for a in (UP, RIGHT, RIGHT, RIGHT):  # eat the apple, stand on the rock
        image, *_ = env.step(a)
    expected[2, 1] = FLOOR
    expected[1, 3] = FLOOR  # the apple is gone
    expected[1, 4] = 5  # the agent hides the rock
    np.testing.assert_array_equal(image, PALETTE[expected])
    big = AppleGoldEnv(from_lines(CORRIDOR, "t"), obs_type="rgb", rgb_scale=3)
    big_obs, _ = big.reset(seed=0)
    small_obs, _ = AppleGoldEnv(from_lines(CORRIDOR, "t"), obs_type="rgb").reset(seed=0)
    assert big_obs.shape == (12, 21, 3) and big_obs.dtype == np.uint8
    np.testing.assert_array_equal(big_obs, np.repeat(np.repeat(small_obs, 3, 0), 3, 1))
    env = AppleGoldEnv(from_lines(CORRIDOR, "t"), rgb_scale=3, render_mode="rgb_array")
    env.reset(seed=0)
    np.testing.assert_array_equal(env.render(), big_obs)  # vector obs, rendered image
    assert AppleGoldEnv().render() is None


# -- randomness -----------------------------------------------------------------------------------
def test_reset_draws_follow_the_contract() -> None:
    """One block of uniforms per reset: structure (if several), start, gold, sticky ones."""
    structures = [builtin("original_random"), builtin("original")]
    env = AppleGoldEnv(structures, sticky_prob=0.3)
    env.reset(seed=11)
    rng = np.random.default_rng(11)
    for _ in range(20):
        u = rng.random(3 + 45)
        m = int(u[0] * 2)
        s = structures[m]
        assert env.structure is s
        assert env.agent_cell == s.start_cells[int(u[1] * len(s.start_cells))]
        assert env.gold_cell == s.gold_cells[int(u[2] * len(s.gold_cells))]
        np.testing.assert_array_equal(env._sticky_u, u[3:])
        env.reset()


def test_steps_draw_nothing() -> None:
    env = AppleGoldEnv("original_random", sticky_prob=0.5)
    env.reset(seed=3)
    before = env.np_random.bit_generator.state
    play(env, [RIGHT, UP, NOOP, LEFT, DOWN])
    assert env.np_random.bit_generator.state == before


def test_sticky_actions_repeat_the_previous_executed_action() -> None:
    """Replay with the pre-drawn uniforms: executed = previous executed if u_t < p."""
    room = ["#" * 13] + ["#" + "." * 11 + "#" for _ in range(11)] + ["#" * 13]
    room[6] = room[6][:6] + "S" + room[6][7:]
    room[1] = room[1][:1] + "G" + room[1][2:]
    p = 0.4
    env = AppleGoldEnv(from_lines(room, "room", time_limit=5), sticky_prob=p)
    rng = np.random.default_rng(0)
    env.reset(seed=1)
    repeats = chances = 0
    for _ in range(600):
        u, (r, c), prev = env._sticky_u, env.agent_cell, NOOP
        for t, want in enumerate(rng.integers(0, 4, size=5)):
            executed = prev if u[t] < p else int(want)
            chances += int(want) != prev
            repeats += int(want) != prev and executed == prev
            dr, dc = ag.ACTION_DELTAS[executed]
            r, c = r + dr, c + dc
            *_, truncated, _ = env.step(want)
            assert env.agent_cell == (r, c)
            prev = executed
        assert truncated
        env.reset()
    assert abs(repeats / chances - p) < 4 * np.sqrt(p * (1 - p) / chances)


def test_sticky_one_never_moves_and_zero_never_repeats() -> None:
    env = AppleGoldEnv("original_random", sticky_prob=1.0)
    env.reset(seed=0)
    start = env.agent_cell
    play(env, [UP, RIGHT, RIGHT, DOWN, LEFT] * 4)
    assert env.agent_cell == start
    env = grid_env(CORRIDOR)
    play(env, [DOWN, RIGHT, UP])
    assert env.agent_cell == (1, 2)


def test_start_anywhere_covers_every_floor_cell_outside_the_gold_region() -> None:
    s = builtin("original")
    env = AppleGoldEnv(s, start_anywhere=True)
    env.reset(seed=0)
    seen = set()
    for _ in range(3000):
        seen.add(env.agent_cell)
        env.reset()
    floor = {tuple(map(int, rc)) for rc in np.argwhere(s.grid == FLOOR)} - set(s.gold_cells)
    assert seen == floor


def test_multi_task_draws_each_structure_and_pads_apple_flags() -> None:
    two = ["#####", "#Sa.#", "#.aG#", "#####"]
    one = ["#####", "#S.a#", "#..G#", "#####"]
    none = ["#####", "#S..#", "#..G#", "#####"]
    structures = [from_lines(x, f"m{i}") for i, x in enumerate([two, one, none])]
    env = AppleGoldEnv(structures)
    assert env.observation_space.shape == (3 + 2,)
    obs, info = env.reset(seed=0)
    counts = np.zeros(3, dtype=int)
    for _ in range(1500):
        counts[info["maze_id"]] += 1
        assert env.structure is structures[info["maze_id"]]
        np.testing.assert_array_equal(obs[2:], 0.0)
        obs, info = env.reset()
    assert np.all(np.abs(counts - 500) < 4 * np.sqrt(1500 * (1 / 3) * (2 / 3)))
    # walking over every cell sets only the flags of apples the structure has
    for maze_id in range(3):
        while info["maze_id"] != maze_id:
            obs, info = env.reset()
        for action in (RIGHT, RIGHT, LEFT, DOWN):  # never onto the gold (2, 3)
            obs, *_ = env.step(action)
        np.testing.assert_array_equal(obs[2:4], [1.0] * (2 - maze_id) + [0.0] * maze_id)
        obs, info = env.reset()


def test_embed_maze_id_appends_the_structure_index_as_a_fourth_dimension() -> None:
    """Off: the 3-dim embedding; on: the same 3 dims then the episode's structure index."""
    one = ["#####", "#S.a#", "#..G#", "#####"]
    structures = [from_lines(one, f"m{i}") for i in range(3)]  # same square, three mazes
    plain = AppleGoldEnv(structures)
    tagged = AppleGoldEnv(structures, embed_maze_id=True)
    assert plain.reset(seed=4)[1]["embedding"].shape == (3,)
    _, info = tagged.reset(seed=4)
    seen = set()
    for _ in range(60):
        e, m = info["embedding"], info["maze_id"]
        assert e.shape == (4,) and e.dtype == np.float32 and e[3] == m
        seen.add(m)
        for action in (RIGHT, RIGHT):  # onto the apple: the cumulative reward stays in dim 2
            _, _, _, _, info = tagged.step(action)
        want = np.array([3 / 5, 1 / 4, 1.0, m], dtype=np.float32)
        np.testing.assert_array_equal(info["embedding"], want)
        _, info = tagged.reset()
    assert seen == {0, 1, 2}


def test_same_seed_same_run_other_seed_other_run() -> None:
    def run(seed: int) -> list:
        env = AppleGoldEnv("original_random", sticky_prob=0.3, start_anywhere=True)
        obs, _ = env.reset(seed=seed)
        actions = np.random.default_rng(0).integers(0, 5, size=300)
        out = [obs]
        for a in actions:
            obs, r, te, tr, info = env.step(a)
            out += [obs, r, te, tr, info["embedding"]]
            if te or tr:
                out.append(env.reset()[0])
        return out

    first, again, other = run(5), run(5), run(6)
    assert all(np.array_equal(x, y) for x, y in zip(first, again, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(first, other, strict=False))


# -- vector env == N single envs ------------------------------------------------------------------
SMALL_A = [
    "#######",
    "#S~a.g#",
    "#s.~~G#",
    "#a..s.#",
    "#######",
]
SMALL_B = [
    "#######",
    "#..~.G#",
    "#S#~#.#",
    "#s.a~g#",
    "#######",
]
SMALL = [from_lines(SMALL_A, "a", time_limit=7), from_lines(SMALL_B, "b", time_limit=5)]


def compare_vector_with_singles(
    structures,
    num_envs: int,
    seed: int,
    steps: int,
    action_seed: int,
    reset_at: int,
    **kw,
) -> None:
    vec = AppleGoldVectorEnv(num_envs, structures, **kw)
    single_kw = {k: v for k, v in kw.items() if k != "episodes_ahead"}
    singles = [AppleGoldEnv(structures, **single_kw) for _ in range(num_envs)]
    obs, info = vec.reset(seed=seed)
    pairs = [e.reset(seed=seed + i) for i, e in enumerate(singles)]
    np.testing.assert_array_equal(obs, np.stack([p[0] for p in pairs]))
    np.testing.assert_array_equal(info["embedding"], np.stack([p[1]["embedding"] for p in pairs]))
    np.testing.assert_array_equal(info["maze_id"], [p[1]["maze_id"] for p in pairs])
    returns = np.zeros(num_envs)
    lengths = np.zeros(num_envs, dtype=int)
    actions = np.random.default_rng(action_seed).integers(0, 5, size=(steps, num_envs))
    for t in range(steps):
        if t == reset_at:  # a mid-run reset without seed continues every generator
            obs, info = vec.reset()
            pairs = [e.reset() for e in singles]
            np.testing.assert_array_equal(obs, np.stack([p[0] for p in pairs]))
            returns[:], lengths[:] = 0.0, 0
        obs, reward, terminated, truncated, info = vec.step(actions[t])
        assert obs.dtype == vec.single_observation_space.dtype
        for i, env in enumerate(singles):
            o, r, te, tr, inf = env.step(actions[t, i])
            returns[i] += r
            lengths[i] += 1
            assert (reward[i], terminated[i], truncated[i]) == (r, te, tr)
            np.testing.assert_array_equal(info["final_obs"][i], o)
            np.testing.assert_array_equal(info["final_embedding"][i], inf["embedding"])
            if te or tr:
                assert info["episode_return"][i] == returns[i]
                assert info["episode_length"][i] == lengths[i]
                returns[i], lengths[i] = 0.0, 0
                o, inf = env.reset()
            else:
                assert info["episode_return"][i] == 0.0 and info["episode_length"][i] == 0
            np.testing.assert_array_equal(obs[i], o)
            np.testing.assert_array_equal(info["embedding"][i], inf["embedding"])
            assert info["maze_id"][i] == inf["maze_id"]
            assert tuple(vec.agent_cells[i]) == env.agent_cell
            assert tuple(vec.gold_cells[i]) == env.gold_cell


@settings(max_examples=examples(40), deadline=None)
@given(
    seed=st.integers(0, 2**16),
    num_envs=st.integers(1, 5),
    sticky_prob=st.sampled_from([0.0, 0.3, 1.0]),
    start_anywhere=st.booleans(),
    which=st.sampled_from(["small", "original", "one small"]),
    obs=st.sampled_from([("vector", 1), ("rgb", 1), ("rgb", 2)]),
    episodes_ahead=st.sampled_from([1, 3, 64]),
    row_tables=st.booleans(),
    action_seed=st.integers(0, 1000),
    reset_at=st.integers(0, 80),
    embed_maze_id=st.booleans(),
)
def test_vector_env_equals_single_envs(
    seed, num_envs, sticky_prob, start_anywhere, which, obs, episodes_ahead, row_tables,
    action_seed, reset_at, embed_maze_id,
) -> None:  # fmt: skip
    structures = {"small": SMALL, "original": [builtin("original_random")], "one small": SMALL[1]}
    with pytest.MonkeyPatch.context() as mp:
        if not row_tables:  # the path for very many (cell, apples) rows
            mp.setattr(ag, "_ROW_TABLE_MAX_ROWS", 0)
        compare_vector_with_singles(
            structures[which],
            num_envs,
            seed,
            steps=70,
            action_seed=action_seed,
            reset_at=reset_at,
            sticky_prob=sticky_prob,
            start_anywhere=start_anywhere,
            obs_type=obs[0],
            rgb_scale=obs[1],
            episodes_ahead=episodes_ahead,
            embed_maze_id=embed_maze_id,
        )


@pytest.mark.parametrize("row_tables", [True, False])
def test_vector_env_embeds_the_maze_id_like_the_single_env(row_tables: bool) -> None:
    """Two structures, both table paths, with the option: vector == singles, dim 3 = maze_id
    (the hypothesis test above draws the option too; this pins the case down)."""
    with pytest.MonkeyPatch.context() as mp:
        if not row_tables:
            mp.setattr(ag, "_ROW_TABLE_MAX_ROWS", 0)
        compare_vector_with_singles(
            SMALL, 6, 3, steps=60, action_seed=2, reset_at=30, embed_maze_id=True
        )
        vec = AppleGoldVectorEnv(6, SMALL, embed_maze_id=True)
        _, info = vec.reset(seed=3)
        for a in np.random.default_rng(0).integers(0, 5, size=(30, 6)):
            assert info["embedding"].shape == (6, 4)
            np.testing.assert_array_equal(info["embedding"][:, 3], info["maze_id"])
            _, _, te, tr, after = vec.step(a)
            # final_embedding belongs to the episode that was running, embedding to the next
            np.testing.assert_array_equal(after["final_embedding"][:, 3], info["maze_id"])
            info = after
        assert AppleGoldVectorEnv(2, SMALL).reset(seed=0)[1]["embedding"].shape == (2, 3)


def test_vector_env_finishes_episodes_both_ways() -> None:
    """The hypothesis runs above must see terminations and truncations: check the tiny mazes."""
    vec = AppleGoldVectorEnv(64, SMALL)
    vec.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 5, size=(40, 64))
    seen_te = seen_tr = 0
    for a in actions:
        _, reward, te, tr, info = vec.step(a)
        assert not np.any(te & tr)
        np.testing.assert_array_equal(info["final_obs"][te, -1], 1.0)
        assert np.all(reward[te] == 10.0)
        seen_te, seen_tr = seen_te + te.sum(), seen_tr + tr.sum()
    assert seen_te > 10 and seen_tr > 50


def test_vector_reset_with_seed_list_and_render() -> None:
    vec = AppleGoldVectorEnv(3, "original_random", start_anywhere=True, render_mode="rgb_array")
    obs, _ = vec.reset(seed=[4, 9, 4])
    np.testing.assert_array_equal(obs[0], obs[2])
    single = AppleGoldEnv("original_random", start_anywhere=True, render_mode="rgb_array")
    np.testing.assert_array_equal(obs[1], single.reset(seed=9)[0])
    frames = vec.render()
    assert len(frames) == 3 and frames[1].shape == (13, 17, 3)
    np.testing.assert_array_equal(frames[1], single.render())
    with pytest.raises(ValueError, match="seeds"):
        vec.reset(seed=[1, 2])


@pytest.mark.parametrize("copier", ["state", "pickle", "deepcopy"])
@pytest.mark.parametrize(
    "kw",
    [
        {"sticky_prob": 0.3, "episodes_ahead": 2},
        {"obs_type": "rgb", "rgb_scale": 2, "start_anywhere": True},
    ],
)
def test_vector_env_copied_mid_episode_continues_identically(copier: str, kw: dict) -> None:
    """The env keeps row views of its state array; a copy must rebind them to its own state
    (plain pickle would copy each view apart, and the copy would stop following its state)."""
    vec = AppleGoldVectorEnv(4, SMALL, **kw)
    vec.reset(seed=3)
    actions = np.random.default_rng(1).integers(0, 5, size=(60, 4))
    for a in actions[:4]:
        vec.step(a)
    assert (vec._t > 0).all()  # every env is mid-episode
    if copier == "state":  # a checkpoint's plain-data state, through the file encoding
        twin = AppleGoldVectorEnv(4, SMALL, **kw)
        twin.load_state_dict(from_bytes(to_bytes(vec.state_dict()), "env"))
    else:
        twin = pickle.loads(pickle.dumps(vec)) if copier == "pickle" else copy.deepcopy(vec)
    assert twin._state is not vec._state
    for a in actions[4:]:
        out, twin_out = vec.step(a), twin.step(a)
        for x, y in zip(out[:4], twin_out[:4], strict=True):
            np.testing.assert_array_equal(x, y)
        assert out[4].keys() == twin_out[4].keys()
        for key in out[4]:
            np.testing.assert_array_equal(out[4][key], twin_out[4][key])
        np.testing.assert_array_equal(vec.agent_cells, twin.agent_cells)


# ----------------------------------------------------------------------------- structure order


def _episode_mazes(vec: AppleGoldVectorEnv, per_env: int, seed: int) -> list[list[int]]:
    """The structure index of each sub-env's first ``per_env`` episodes, in order."""
    _, info = vec.reset(seed=seed)
    mazes = [[int(m)] for m in info["maze_id"]]
    rng = np.random.default_rng(0)
    while any(len(m) <= per_env for m in mazes):
        _, _, term, trunc, info = vec.step(rng.integers(0, 5, size=vec.num_envs))
        for i in np.flatnonzero(term | trunc).tolist():
            mazes[i].append(int(info["maze_id"][i]))
    return [m[:per_env] for m in mazes]


@pytest.mark.parametrize(("num_envs", "per_env"), [(4, 3), (6, 2), (5, 6), (1, 12)])
def test_cycle_order_gives_every_structure_in_equal_numbers(num_envs: int, per_env: int) -> None:
    """Episode k of sub-env i plays structure (i + k * N) mod M, across refills of the
    pre-drawn table (episodes_ahead 2), so the first P episodes of every sub-env hold each
    structure N * P / M times; start and gold still come from that structure's regions."""
    structures = list(tasks.get("val6").structures)
    vec = AppleGoldVectorEnv(
        num_envs, structures, structure_order="cycle", episodes_ahead=2, embed_maze_id=True
    )
    mazes = _episode_mazes(vec, per_env, seed=5)
    m = len(structures)
    assert mazes == [[(i + k * num_envs) % m for k in range(per_env)] for i in range(num_envs)]
    counts = np.bincount(np.concatenate(mazes), minlength=m)
    assert counts.tolist() == [num_envs * per_env // m] * m
    # the drawn order gives unequal numbers for the same seed (what evaluation used to get)
    drawn = _episode_mazes(AppleGoldVectorEnv(num_envs, structures, episodes_ahead=2), per_env, 5)
    assert np.bincount(np.concatenate(drawn), minlength=m).tolist() != counts.tolist()
    # a new seed starts the turn again; the start cells are the structure's
    vec.reset(seed=9)
    np.testing.assert_array_equal(vec.maze_ids, np.arange(num_envs) % m)
    for i, maze in enumerate(vec.maze_ids.tolist()):
        assert tuple(vec.agent_cells[i]) in structures[maze].start_cells
        assert tuple(vec.gold_cells[i]) in structures[maze].gold_cells


def test_cycle_order_keeps_the_uniforms_of_start_and_gold() -> None:
    """The structure's uniform is still drawn: start and gold are those the drawn order would
    pick from the same uniforms for the structure given (one block per reset); a reseed
    starts the turn again."""
    structures = [builtin("original_random"), builtin("original")]
    env = AppleGoldEnv(structures, structure_order="cycle")
    for seed in (11, 12):
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        for k in range(7):
            u = rng.random(3)
            s = structures[k % 2]
            assert env.structure is s
            assert env.agent_cell == s.start_cells[int(u[1] * len(s.start_cells))]
            assert env.gold_cell == s.gold_cells[int(u[2] * len(s.gold_cells))]
            env.reset()
    with pytest.raises(ValueError, match="structure_order"):
        AppleGoldEnv(structures, structure_order="sorted")
    with pytest.raises(ValueError, match="structure_order"):
        AppleGoldVectorEnv(2, structures, structure_order="sorted")


def test_cycle_order_state_continues_and_is_told_apart() -> None:
    structures = list(tasks.get("val6").structures)
    vec = AppleGoldVectorEnv(3, structures, structure_order="cycle", episodes_ahead=2)
    vec.reset(seed=2)
    rng = np.random.default_rng(3)
    for _ in range(100):  # past several refills
        vec.step(rng.integers(0, 5, size=3))
    twin = AppleGoldVectorEnv(3, structures, structure_order="cycle", episodes_ahead=2)
    twin.load_state_dict(from_bytes(to_bytes(vec.state_dict()), "env"))
    for _ in range(200):
        a = rng.integers(0, 5, size=3)
        out, twin_out = vec.step(a), twin.step(a)
        np.testing.assert_array_equal(out[4]["maze_id"], twin_out[4]["maze_id"])
        np.testing.assert_array_equal(out[4]["embedding"], twin_out[4]["embedding"])
    drawn = AppleGoldVectorEnv(3, structures, episodes_ahead=2)
    with pytest.raises(ValueError, match="structure_order"):
        drawn.load_state_dict(vec.state_dict())
    assert "structure_order" not in drawn.state_dict()["config"]  # old states still load

"""Deep Sea (tasks/deep_sea.py): dynamics on scripted actions, the mapping, the stochastic
variant, the gymnasium API, vector env == single envs, pickling, and the registry tasks."""

from __future__ import annotations

import copy
import math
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
from hdtsil.cli.train import main
from hdtsil.state.plain import from_bytes, to_bytes
from tasks.deep_sea import ENV_ID, DeepSeaEnv, DeepSeaVectorEnv, right_actions
from tests.hypothesis_profiles import examples


def play(env: DeepSeaEnv, moves: str, seed: int = 0) -> list[tuple]:
    """Reset, then step ``R``ight / ``L``eft through the cells' mapping; the step tuples."""
    env.reset(seed=seed)
    out = []
    for m in moves:
        cell = env.agent_cell
        a = env.right_actions[cell] if m == "R" else 1 - env.right_actions[cell]
        out.append((cell, *env.step(int(a))))
    return out


# -- dynamics on hand-made action sequences ------------------------------------------------------
@pytest.mark.parametrize("size", [1, 2, 10, 30])
def test_all_right_scores_0_99_and_terminates_after_n_steps(size: int) -> None:
    env = DeepSeaEnv(size, mapping_seed=3)
    steps = play(env, "R" * size)
    assert [s[0] for s in steps] == [(t, t) for t in range(size)]  # down the diagonal
    assert [s[3] for s in steps] == [False] * (size - 1) + [True]
    assert not any(s[4] for s in steps)  # never truncated
    rewards = [s[2] for s in steps]
    assert rewards[:-1] == [-0.01 / size] * (size - 1)
    assert rewards[-1] == 1.0 - 0.01 / size
    assert math.isclose(sum(rewards), 0.99, abs_tol=1e-12)
    obs, info = steps[-1][1], steps[-1][5]
    assert not obs.any()  # off the grid: all zeros
    np.testing.assert_array_equal(info["embedding"], np.float32([size, size - 1]))
    with pytest.raises(RuntimeError, match="over"):
        env.step(0)


@pytest.mark.parametrize("where", [0, 1, 5, 9])
def test_any_left_move_makes_the_goal_unreachable(where: int) -> None:
    env = DeepSeaEnv(10)
    moves = "R" * where + "L" + "R" * (9 - where)
    steps = play(env, moves)
    rewards = [s[2] for s in steps]
    assert max(rewards) <= 0 and steps[-1][3]
    assert rewards.count(0.0) == 1  # the left move is free, every right one costs 0.001
    assert all(r == -0.001 for i, r in enumerate(rewards) if i != where)
    # The left move from column 0 stays there (clipped), elsewhere it moves one column left.
    after_left = steps[where][5]["embedding"]
    np.testing.assert_array_equal(after_left, np.float32([where + 1, max(where - 1, 0)]))
    # A left move before the last step keeps the agent off the bottom-right cell; the last
    # step's left move is taken in it and pays nothing.
    assert any(cell == (9, 9) for cell, *_ in steps) == (where == 9)


def test_left_everywhere_scores_0_and_stays_in_column_0() -> None:
    steps = play(DeepSeaEnv(6), "L" * 6)
    assert [s[0] for s in steps] == [(t, 0) for t in range(6)]
    assert [s[2] for s in steps] == [0.0] * 6
    obs = steps[2][1]
    assert obs.dtype == np.float32 and obs.shape == (36,) and obs[3 * 6 + 0] == 1.0
    assert obs.sum() == 1.0


def test_observation_is_the_one_hot_of_the_cell_and_the_embedding_the_cell() -> None:
    env = DeepSeaEnv(5)
    obs, info = env.reset(seed=0)
    assert obs[0] == 1.0 and obs.sum() == 1.0
    np.testing.assert_array_equal(info["embedding"], np.float32([0, 0]))
    steps = play(env, "RRLR")
    for (_, o, _, _, _, inf), after in zip(steps[:-1], [s[0] for s in steps[1:]], strict=True):
        r, c = after
        assert o.argmax() == r * 5 + c and o.sum() == 1.0
        np.testing.assert_array_equal(inf["embedding"], np.float32([r, c]))


def test_embedding_cells_are_exact_and_the_network_sees_about_0_to_1() -> None:
    spec = tasks.get("deepsea30").embedding_spec
    assert spec.dim == 2 and spec.location_dims == () and spec.exact_dims == (0, 1)
    cells = np.float32([[r, c] for r in range(31) for c in range(30)])
    assert len(set(spec.cell_ids(cells))) == len(cells)  # every grid cell its own cell
    net = spec.net_input(cells)
    assert net.min() == 0.0 and net.max() == 1.0
    assert tasks.get("deepsea10").embedding_spec.net_scale == (0.1, 0.1)


# -- the mapping -----------------------------------------------------------------------------------
def test_the_mapping_is_fixed_by_mapping_seed_and_independent_of_the_dynamics_seed() -> None:
    a = DeepSeaEnv(10, mapping_seed=7)
    table = a.right_actions.copy()
    for seed in (0, 1, 12345):
        a.reset(seed=seed)
        np.testing.assert_array_equal(a.right_actions, table)
    np.testing.assert_array_equal(DeepSeaEnv(10, mapping_seed=7).right_actions, table)
    np.testing.assert_array_equal(DeepSeaVectorEnv(3, 10, mapping_seed=7).right_actions, table)
    np.testing.assert_array_equal(right_actions(10, 7), table)
    assert not np.array_equal(DeepSeaEnv(10, mapping_seed=8).right_actions, table)
    # The same action sequence under two dynamics seeds: the same trajectory (deterministic).
    actions = np.random.default_rng(0).integers(0, 2, size=10)
    runs = []
    for seed in (0, 99):
        a.reset(seed=seed)
        runs.append([a.step(int(x))[1] for x in actions])
    assert runs[0] == runs[1]
    # Both actions are used: the mapping is not one action everywhere.
    assert 0 < table.mean() < 1
    assert right_actions(30, 0).shape == (30, 30)


def test_the_stochastic_failures_follow_the_dynamics_seed_not_the_mapping() -> None:
    def fails(seed: int, mapping_seed: int) -> list[bool]:
        env = DeepSeaEnv(10, stochastic=True, mapping_seed=mapping_seed)
        steps = play(env, "R" * 10, seed=seed)
        return [s[5]["embedding"][1] == s[0][1] for s in steps[:-1]]  # the column stayed

    assert fails(3, 0) == fails(3, 5)  # the mapping seed does not move the failures
    many = [fails(s, 0) for s in range(60)]
    assert len({tuple(f) for f in many}) > 5


# -- the stochastic variant ----------------------------------------------------------------------
@pytest.mark.parametrize("size", [5, 10])
def test_a_right_move_fails_with_probability_1_over_n(size: int) -> None:
    """Every agent always moves right; a failure is a right move that left the column as it
    was (moves out of column N - 1 are clipped either way and are not counted)."""
    num_envs, episodes = 2000, 20
    vec = DeepSeaVectorEnv(num_envs, size, stochastic=True, episodes_ahead=7)
    vec.reset(seed=11)
    moves = failures = 0
    per_step = np.zeros(size)
    per_step_moves = np.zeros(size)
    for _ in range(episodes * size):
        row, col = vec._row.copy(), vec._col.copy()
        _, reward, _, _, info = vec.step(vec.right_actions[row, col])
        assert np.all(reward <= 1.0 - 0.01 / size) and np.all(reward < 0.0 + (col == size - 1))
        counted = col < size - 1
        failed = counted & (info["final_embedding"][:, 1] == col)
        moves += counted.sum()
        failures += failed.sum()
        np.add.at(per_step, row[counted], failed[counted])
        np.add.at(per_step_moves, row[counted], 1)
    p = 1.0 / size
    sigma = math.sqrt(moves * p * (1 - p))
    assert abs(failures - moves * p) < 4 * sigma, (failures, moves * p, sigma)
    # Each step's moves fail at the same rate (4 sigma of each step's count).
    sig = np.sqrt(per_step_moves * p * (1 - p))
    assert np.all(np.abs(per_step - per_step_moves * p) < 4 * sig)


def test_the_deterministic_env_never_fails_and_draws_nothing() -> None:
    env = DeepSeaEnv(30)
    env.reset(seed=0)
    state = copy.deepcopy(env.np_random.bit_generator.state)
    steps = play(env, "R" * 30, seed=None)
    assert sum(s[2] for s in steps) == pytest.approx(0.99, abs=1e-12)
    assert env.np_random.bit_generator.state == state


def test_stochastic_right_path_still_pays_the_goal_when_its_last_move_fails() -> None:
    """In the bottom-right cell the right move pays +1 whatever its outcome (bsuite)."""
    for seed in range(400):
        env = DeepSeaEnv(3, stochastic=True)
        env.reset(seed=seed)
        if (env._fail_u[:2] >= 1 / 3).all() and env._fail_u[2] < 1 / 3:
            steps = play(env, "RRR", seed=seed)
            assert steps[-1][2] == 1.0 - 0.01 / 3
            np.testing.assert_array_equal(steps[-1][5]["embedding"], np.float32([3, 2]))
            return
    pytest.fail("no seed made only the last move fail")


# -- gymnasium API ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kw", [{}, {"size": 1}, {"size": 30, "stochastic": True, "mapping_seed": 4}]
)
def test_check_env(kw: dict) -> None:
    env = gymnasium.make(ENV_ID, **kw).unwrapped
    assert isinstance(env, DeepSeaEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker reports problems as warnings
        check_env(env)


def test_make_vec_uses_the_native_vector_env() -> None:
    envs = gymnasium.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", size=4)
    assert isinstance(envs, DeepSeaVectorEnv) and envs.num_envs == 3
    assert envs.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    obs, info = envs.reset(seed=0)
    assert obs.shape == (3, 16) and envs.observation_space.contains(obs)
    assert set(info) == {"embedding"}
    _, _, _, _, info = envs.step(np.zeros(3, dtype=np.int64))
    assert set(info) == {
        "embedding", "final_embedding", "final_obs", "episode_return", "episode_length"
    }  # fmt: skip


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"size": 0}, "size"),
        ({"size": 2.5}, "size"),
        ({"mapping_seed": -1}, "mapping_seed"),
        ({"mapping_seed": True}, "mapping_seed"),
    ],
)
def test_bad_arguments_are_refused(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        DeepSeaEnv(**kw)
    with pytest.raises(ValueError, match=match):
        DeepSeaVectorEnv(2, **kw)


def test_bad_actions_and_order_are_refused() -> None:
    env = DeepSeaEnv(4)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset(seed=0)
    for bad in (2, -1, 0.5, np.array([0])):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    vec = DeepSeaVectorEnv(2, 4)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros(2, dtype=np.int64))
    vec.reset(seed=0)
    for bad in (np.array([0, 2]), np.array([0, -1]), np.zeros(3, dtype=int), np.zeros(2)):
        with pytest.raises(ValueError, match="actions"):
            vec.step(bad)
    with pytest.raises(ValueError, match="seeds"):
        vec.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="num_envs"):
        DeepSeaVectorEnv(0)


# -- vector env == N single envs -----------------------------------------------------------------
def compare_vector_with_singles(
    num_envs: int, seed: int, steps: int, action_seed: int, reset_at: int, **kw
) -> None:
    vec = DeepSeaVectorEnv(num_envs, **kw)
    single_kw = {k: v for k, v in kw.items() if k != "episodes_ahead"}
    singles = [DeepSeaEnv(**single_kw) for _ in range(num_envs)]
    obs, info = vec.reset(seed=seed)
    pairs = [e.reset(seed=seed + i) for i, e in enumerate(singles)]
    np.testing.assert_array_equal(obs, np.stack([p[0] for p in pairs]))
    np.testing.assert_array_equal(info["embedding"], np.stack([p[1]["embedding"] for p in pairs]))
    returns = np.zeros(num_envs)
    lengths = np.zeros(num_envs, dtype=int)
    rng = np.random.default_rng(action_seed)
    # Mostly the right action, so that the goal and the failures of right moves occur.
    right_bias = rng.random(num_envs)
    ended = 0
    for t in range(steps):
        if t == reset_at:  # a mid-run reset without seed continues every generator
            obs, info = vec.reset()
            pairs = [e.reset() for e in singles]
            np.testing.assert_array_equal(obs, np.stack([p[0] for p in pairs]))
            returns[:], lengths[:] = 0.0, 0
        cells = vec.agent_cells
        right = vec.right_actions[cells[:, 0], cells[:, 1]]
        actions = np.where(rng.random(num_envs) < right_bias, right, 1 - right)
        obs, reward, terminated, truncated, info = vec.step(actions)
        assert obs.dtype == np.float32 and reward.dtype == np.float64
        for i, env in enumerate(singles):
            o, r, te, tr, inf = env.step(actions[i])
            returns[i] += r
            lengths[i] += 1
            assert (reward[i], terminated[i], truncated[i]) == (r, te, tr)
            np.testing.assert_array_equal(info["final_obs"][i], o)
            np.testing.assert_array_equal(info["final_embedding"][i], inf["embedding"])
            if te or tr:
                ended += 1
                assert info["episode_return"][i] == returns[i]
                assert info["episode_length"][i] == lengths[i]
                returns[i], lengths[i] = 0.0, 0
                o, inf = env.reset()
            else:
                assert info["episode_return"][i] == 0.0 and info["episode_length"][i] == 0
            np.testing.assert_array_equal(obs[i], o)
            np.testing.assert_array_equal(info["embedding"][i], inf["embedding"])
            assert tuple(vec.agent_cells[i]) == env.agent_cell
    assert ended > 0


@settings(max_examples=examples(40), deadline=None)
@given(
    seed=st.integers(0, 2**16),
    num_envs=st.integers(1, 5),
    size=st.sampled_from([1, 2, 3, 7]),
    stochastic=st.booleans(),
    mapping_seed=st.integers(0, 50),
    episodes_ahead=st.sampled_from([1, 3, 64]),
    action_seed=st.integers(0, 1000),
    reset_at=st.integers(0, 40),
)
def test_vector_env_equals_single_envs(
    seed, num_envs, size, stochastic, mapping_seed, episodes_ahead, action_seed, reset_at
) -> None:
    compare_vector_with_singles(
        num_envs,
        seed,
        steps=40,
        action_seed=action_seed,
        reset_at=reset_at,
        size=size,
        stochastic=stochastic,
        mapping_seed=mapping_seed,
        episodes_ahead=episodes_ahead,
    )


def test_vector_env_equals_single_envs_on_the_suites_sizes() -> None:
    for size in (10, 30):
        compare_vector_with_singles(
            6, 5, steps=95, action_seed=1, reset_at=47, size=size, stochastic=True,
            episodes_ahead=2,
        )  # fmt: skip


def test_vector_reset_with_a_seed_list() -> None:
    vec = DeepSeaVectorEnv(3, 5, stochastic=True)
    vec.reset(seed=[4, 9, 4])
    np.testing.assert_array_equal(vec._fails[0], vec._fails[2])
    single = DeepSeaEnv(5, stochastic=True)
    single.reset(seed=9)
    np.testing.assert_array_equal(vec._fails[1], single._fail_u < 1 / 5)


@pytest.mark.parametrize("copier", ["state", "pickle", "deepcopy"])
@pytest.mark.parametrize("stochastic", [False, True])
def test_vector_env_copied_mid_episode_continues_identically(copier: str, stochastic: bool):
    vec = DeepSeaVectorEnv(4, 6, stochastic=stochastic, episodes_ahead=2)
    vec.reset(seed=3)
    rng = np.random.default_rng(1)
    actions = rng.integers(0, 2, size=(60, 4))
    for a in actions[:4]:
        vec.step(a)
    assert (vec._row > 0).all()  # every env is mid-episode
    if copier == "state":  # a checkpoint's plain-data state, through the file encoding
        twin = DeepSeaVectorEnv(4, 6, stochastic=stochastic, episodes_ahead=2)
        twin.load_state_dict(from_bytes(to_bytes(vec.state_dict()), "env"))
    else:
        twin = pickle.loads(pickle.dumps(vec)) if copier == "pickle" else copy.deepcopy(vec)
    assert twin._row is not vec._row
    for a in actions[4:]:  # past several episodes and refills of the pre-drawn uniforms
        out, twin_out = vec.step(a), twin.step(a)
        for x, y in zip(out[:4], twin_out[:4], strict=True):
            np.testing.assert_array_equal(x, y)
        assert out[4].keys() == twin_out[4].keys()
        for key in out[4]:
            np.testing.assert_array_equal(out[4][key], twin_out[4][key])


# -- the registry tasks and the config -------------------------------------------------------------
@pytest.mark.parametrize("name, size", [("deepsea10", 10), ("deepsea30", 30)])
def test_the_suites_are_registered(name: str, size: int) -> None:
    spec = tasks.get(name)
    assert spec.family == "deep_sea" and spec.time_limit_terminal and spec.description
    assert {o.name for o in spec.options} == {"stochastic", "mapping_seed"}
    assert spec.resolved_options() == {"stochastic": False, "mapping_seed": 0}
    opts = spec.check_options({"stochastic": "true", "mapping_seed": "3"})
    vec = spec.make_vector_env(2, **opts)
    assert isinstance(vec, DeepSeaVectorEnv) and vec.size == size and vec.stochastic
    np.testing.assert_array_equal(vec.right_actions, right_actions(size, 3))
    env = spec.make_env()
    assert isinstance(env, DeepSeaEnv) and env.size == size
    with pytest.raises(ValueError, match="size is fixed"):
        spec.make_vector_env(2, size=size + 1)
    with pytest.raises(tasks.TaskOptionError, match="mapping_seed"):
        spec.check_options({"mapping_seed": -2})


def test_deep_sea_defaults() -> None:
    for algo in ("dtsil", "ppo", "ppo_exp", "ppo_sil", "dtra"):
        a = tasks.default_config("deepsea30", algo).agent
        assert (a.imitation.part_len, a.imitation.lookahead, a.buffer.top_k) == (10, 10, 1)
        assert a.ppo.lr == 2.5e-4 and a.sl.lr == 2.5e-4 and a.exploration.coef == 0.2
        assert 30 % 10 == a.ppo.num_steps % 10 == a.ppo.num_steps % 30 == 0
        assert not a.ppo.bootstrap_truncated and a.net.encoder == "mlp"
        assert a.net.use_demo == (algo in ("dtsil", "dtra"))
    # Apple-Gold's defaults are untouched.
    ag = tasks.default_config("apple_gold", "ppo_exp").agent
    assert (ag.ppo.num_steps, ag.net.encoder, ag.exploration.coef) == (128, "none", 10.0)


# -- a smoke training run through the command line ----------------------------------------------
TINY = [
    "--set", "ppo.num_envs=4", "--set", "sl.min_demos=1",
    "--set", "sl.num_segments=8", "--set", "sl.updates_below=2", "--set", "net.hidden_size=32",
    "--set", "net.attention_units=32", "--set", "net.embed_units=16",
    "--set", "net.mlp_units=[16]",
    "--tensorboard", "false", "--no-progress",
]  # fmt: skip


@pytest.mark.parametrize("algo", ["dtsil", "ppo_exp"])
def test_cli_trains_on_deepsea10(tmp_path, algo: str) -> None:
    run = tmp_path / algo
    args = ["--tasks", "deepsea10", "--algo", algo, "--steps", "2048", "--out", str(run)]
    assert main([*args, "--set", "task.stochastic=true", *TINY]) == 0
    rows = (run / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + math.ceil(2048 / (4 * 30))  # header + one row per iteration
    header = rows[0].split(",")
    last = dict(zip(header, rows[-1].split(","), strict=True))
    assert int(last["env_steps"]) >= 2048 and 10 <= int(last["num_cells"]) <= 66
    assert math.isfinite(float(last["avg_reward"]))
    assert (run / "checkpoint.pt").is_file()

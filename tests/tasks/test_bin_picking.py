"""The bin-picking family (tasks/bin_picking.py, Appendix C.5) on robosuite: the reward rules
on scripted action sequences (a pick, a release, a carry into the right and into a wrong
compartment), the embedding and the observation against robosuite's own state, the starts,
the vector env against the single env, exact resume of both, the options and presets, and a
tiny DTSIL run through ``python -m hdtsil.train``.

Skipped, with the reason, where robosuite (the ``robots`` extra) is not installed or does not
import (robosuite 1.5.2 needs a mujoco 3.3.x).
"""

from __future__ import annotations

import csv
import importlib.util
import warnings
from pathlib import Path

import numpy as np
import pytest

import tasks
from hdtsil.cli.train import main as train_main
from hdtsil.state.plain import from_bytes, to_bytes
from tasks import bin_picking as bp  # imports robosuite only when an env is built
from tasks.registry import TaskOptionError

if importlib.util.find_spec("robosuite") is None:
    pytest.skip("the robots extra (robosuite) is not installed", allow_module_level=True)
try:
    bp._robosuite()
except Exception as exc:  # e.g. robosuite 1.5.2 beside a mujoco it does not support
    pytest.skip(f"robosuite does not import here: {exc!r}", allow_module_level=True)

UP, DOWN, TOGGLE = 4, 5, 6
SAFE_Z = 1.1  # above the box's top (0.97) with the fingers


@pytest.fixture(scope="module")
def env():
    e = bp.BinPickingEnv()
    yield e
    e.close()


def eef_pos(env: bp.BinPickingEnv) -> np.ndarray:
    rs = env.robosuite_env
    return rs.sim.data.site_xpos[rs.robots[0].eef_site_id["right"]].copy()


def box_pos(env: bp.BinPickingEnv) -> np.ndarray:
    rs = env.robosuite_env
    return rs.sim.data.body_xpos[rs.obj_body_id["Cereal"]].copy()


class Script:
    """A scripted arm on one env: steps the env, records each step's reward and info."""

    def __init__(self, env: bp.BinPickingEnv) -> None:
        self.env = env
        self.rewards: list[float] = []
        self.infos: list[dict] = []
        self.boxes: list[np.ndarray] = []
        self.rule: list[bool] = []

    def act(self, a: int) -> None:
        _, r, terminated, truncated, info = self.env.step(a)
        assert not terminated and not truncated
        self.rewards.append(r)
        self.infos.append(info)
        self.boxes.append(box_pos(self.env))
        self.rule.append(compartment_test(self.env))

    def rise(self, z: float) -> None:
        for _ in range(40):
            if eef_pos(self.env)[2] >= z:
                return
            self.act(UP)
        raise AssertionError("the arm did not rise")

    def move_over(self, xy: np.ndarray, tol: float = 0.008) -> None:
        """Along x or y, the larger error first, until both are within ``tol``."""
        for _ in range(150):
            d = np.asarray(xy) - eef_pos(self.env)[:2]
            k = int(np.argmax(np.abs(d)))
            if abs(d[k]) < tol:
                return
            self.act((0 if d[k] > 0 else 1) if k == 0 else (2 if d[k] > 0 else 3))
        raise AssertionError(f"the arm did not reach {xy}")

    def descend(self, z: float) -> None:
        """Down until the end-effector is below ``z`` or stops (its palm on the box's top)."""
        for _ in range(40):
            before = eef_pos(self.env)[2]
            if before < z:
                return
            self.act(DOWN)
            if before - eef_pos(self.env)[2] < 0.001:
                return

    def pick(self) -> int:
        """Above the box, down around it, close (8 more steps down while the fingers close:
        the palm rests on the box), lift 10 cm; the index of the first lifting step."""
        self.rise(SAFE_Z)
        self.move_over(box_pos(self.env)[:2])
        self.descend(box_pos(self.env)[2] + 0.045)
        self.act(TOGGLE)
        for _ in range(8):
            self.act(DOWN)
        lift = len(self.rewards)
        for _ in range(8):
            self.act(UP)
        return lift


def compartment_test(env: bp.BinPickingEnv) -> bool:
    """robosuite's success rule for the cereal, written out: its centre inside the
    compartment (x in (bin2 x - 0.195, bin2 x), y in (bin2 y, bin2 y + 0.245)), at most 10 cm
    above the bin's floor, and the end-effector over atanh(0.4) / 10 m from it."""
    rs = env.robosuite_env
    x, y, z = box_pos(env)
    bx, by, bz = rs.bin2_pos
    sx, sy = rs.bin_size[0] / 2, rs.bin_size[1] / 2
    inside = bx - sx < x < bx and by < y < by + sy and bz < z < bz + 0.1
    return bool(inside and np.linalg.norm(eef_pos(env) - box_pos(env)) > np.arctanh(0.4) / 10)


# -- the reward rules ----------------------------------------------------------------------------


def test_a_scripted_pick_gives_one_half_and_nothing_else(env):
    for seed in (0, 1):
        env.reset(seed=seed)
        s = Script(env)
        lift = s.pick()
        rest = s.boxes[0][2]  # settled on the floor
        rewards = np.array(s.rewards)
        picks = np.flatnonzero(rewards != 0)
        assert rewards[picks].tolist() == [0.5], rewards[picks]  # +0.5 once, no other reward
        assert picks[0] >= lift - 8  # not before the fingers closed on the box
        assert s.boxes[picks[0]][2] > s.boxes[picks[0] - 1][2]  # rising at the pick
        assert s.infos[-1]["held"] and s.boxes[-1][2] > rest + 0.05  # lifted with the arm
        assert all(i["held"] for i in s.infos[picks[0] :])
        assert not any(i["held"] for i in s.infos[: picks[0]])
        assert s.infos[-1]["embedding"][7] == 0.5  # the cumulative reward
        rs = env.robosuite_env  # robosuite's own contact test agrees: the gripper holds it
        assert rs.check_contact(rs.robots[0].gripper["right"], rs.objects[rs.object_id])


def test_opening_the_gripper_with_the_box_held_gives_minus_half(env):
    env.reset(seed=2)
    s = Script(env)
    s.pick()
    rest = s.boxes[0][2]
    n = len(s.rewards)
    s.act(TOGGLE)  # open
    for _ in range(15):
        s.act(UP)
    after = np.array(s.rewards[n:])
    assert after[after != 0].tolist() == [-0.5]
    drop = n + int(np.flatnonzero(after)[0])
    assert not s.infos[drop]["held"] and s.infos[drop - 1]["held"]
    assert s.boxes[n - 1][2] > rest + 0.05 > s.boxes[-1][2] - 0.03  # it fell back into the bin
    assert sum(s.rewards) == 0.0 and s.infos[-1]["embedding"][7] == 0.0


def carry(env: bp.BinPickingEnv, seed: int, target: np.ndarray) -> Script:
    env.reset(seed=seed)
    s = Script(env)
    s.pick()
    s.rise(SAFE_Z)
    s.move_over(target)
    s.descend(0.95)
    s.act(TOGGLE)  # open
    for _ in range(5):
        s.act(DOWN)  # presses nothing: the box stands on the floor
    for _ in range(15):
        s.act(UP)
    return s


def test_carry_into_the_right_compartment_pays_one_per_step_there(env):
    rs = env.robosuite_env
    s = carry(env, 3, rs.target_bin_placements[rs.object_id][:2])
    rewards = np.array(s.rewards)
    in_bin = np.array([i["in_bin"] for i in s.infos])
    held = np.array([i["held"] for i in s.infos])
    events = 0.5 * (held & ~np.r_[False, held[:-1]]) - 0.5 * (~held & np.r_[False, held[:-1]])
    np.testing.assert_array_equal(rewards, events + in_bin)  # the rule, step by step
    assert in_bin[-10:].all()  # resting in its compartment once the arm has risen from it
    assert in_bin.tolist() == s.rule  # robosuite's rule written out, at every step
    assert (events != 0).sum() == 2  # one pick, one release
    assert rewards.sum() == in_bin.sum()  # the +0.5 and -0.5 cancel
    assert s.infos[-1]["embedding"][7] == rewards.sum()
    # robosuite's own success test, and its rule written out, agree with the +1 at the end
    assert rs._check_success() and compartment_test(env)


def test_a_wrong_compartment_pays_nothing(env):
    rs = env.robosuite_env
    wrong = rs.target_bin_placements[(rs.object_id + 1) % 4][:2]  # the milk's compartment
    s = carry(env, 4, wrong)
    assert not any(i["in_bin"] for i in s.infos) and not any(s.rule)
    assert np.array(s.rewards)[np.array(s.rewards) != 0].tolist() == [0.5, -0.5]
    assert not compartment_test(env) and box_pos(env)[1] > 0.0  # in the right bin all the same


# -- observations, embedding, starts -------------------------------------------------------------


def test_embedding_and_observation_are_robosuites_state(env):
    rs = env.robosuite_env
    robot = rs.robots[0]
    low = np.array([lo for lo, _ in bp.WORKSPACE])
    span = np.array([hi - lo for lo, hi in bp.WORKSPACE])
    _, info = env.reset(seed=6)
    rng = np.random.default_rng(1)
    actions = [UP] * 5 + [TOGGLE] + [DOWN] * 12 + [TOGGLE] + rng.integers(0, 7, 80).tolist()
    closed = False
    for a in actions:
        obs, _, _, _, info = env.step(a)
        closed ^= a == TOGGLE
        e = info["embedding"]
        assert e.dtype == np.float32 and e.shape == (8,)
        np.testing.assert_allclose(e[:3] * span + low, eef_pos(env), atol=1e-6)
        np.testing.assert_allclose(e[3:6] * span + low, box_pos(env), atol=1e-6)
        assert e[6] == float(closed)
        assert (robot.recent_actions.current[-1] > 0) == closed  # the gripper command sent
        raw = rs._get_observations(force_update=True)
        k = 0
        for key, n, _ in bp.OBS_KEYS:
            np.testing.assert_allclose(obs[k : k + n], raw[key], rtol=1e-6, atol=1e-6)
            k += n
        assert k == 44 == obs.shape[0]
        np.testing.assert_allclose(obs[7:14], np.cos(robot._joint_positions), atol=1e-6)
        np.testing.assert_allclose(obs[23:26], eef_pos(env), atol=1e-6)
    # the fingers: 12 steps commanded closed bring them together, open again apart
    env.reset(seed=6)
    open_gap = rs._get_observations(force_update=True)["robot0_gripper_qpos"]
    for a in [TOGGLE] + [UP] * 12:
        env.step(a)
    shut = rs._get_observations(force_update=True)["robot0_gripper_qpos"]
    assert shut[0] - shut[1] < 0.01 < open_gap[0] - open_gap[1]


def test_starts_fill_the_square_in_the_left_bin_and_several_cells():
    rng = np.random.default_rng(0)
    xy = np.array([bp.draw_start(rng) for _ in range(4000)])
    assert (np.abs(xy - bp.START_CENTRE) <= bp.START_HALF).all()
    assert (np.abs(xy - bp.START_CENTRE).max(axis=0) > 0.99 * bp.START_HALF).all()
    assert abs(np.mean(xy[:, 0] > bp.START_CENTRE[0]) - 0.5) < 0.03
    eef = np.tile([-0.04, -0.1, 1.02], (len(xy), 1))
    box = np.concatenate([xy, np.full((len(xy), 1), 0.9)], axis=1)
    e = bp.embedding_of(eef, box, np.zeros(len(xy)), np.zeros(len(xy)))
    starts = {bytes(k) for k in bp.BIN_PICKING_SPEC.cell_keys(e)}
    assert len(starts) == 12  # 4 x 3 cells of the box: the random starts of Alg. 4-5


def test_reset_is_seeded_and_check_env_is_clean(env):
    from gymnasium.utils.env_checker import check_env

    a, _ = env.reset(seed=9)
    b, _ = env.reset(seed=10)
    c, _ = env.reset(seed=9)
    assert np.array_equal(a, c) and not np.array_equal(a, b)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning either
        check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (44,) and env.action_space.n == 7
    with pytest.raises(ValueError, match="0..6"):
        env.step(7)


# -- the vector env and resume -------------------------------------------------------------------


def test_vector_env_gives_the_single_envs_transitions_and_the_autoreset_keys():
    n, seed, limit = 2, 21, 30
    venv = bp.BinPickingVectorEnv(n, time_limit=limit)
    singles = [bp.BinPickingEnv(time_limit=limit) for _ in range(n)]
    try:
        obs, info = venv.reset(seed=seed)
        for i, e in enumerate(singles):
            o, inf = e.reset(seed=seed + i)
            np.testing.assert_array_equal(obs[i], o)
            np.testing.assert_array_equal(info["embedding"][i], inf["embedding"])
        rng = np.random.default_rng(2)
        ended = 0
        for _ in range(2 * limit + 5):
            a = rng.integers(0, 7, n)
            obs, rew, term, trunc, info = venv.step(a)
            for i, e in enumerate(singles):
                o, r, t, u, inf = e.step(int(a[i]))
                assert (r, t, u) == (rew[i], term[i], trunc[i])
                np.testing.assert_array_equal(info["final_obs"][i], o)
                np.testing.assert_array_equal(info["final_embedding"][i], inf["embedding"])
                assert info["held"][i] == inf["held"] and info["in_bin"][i] == inf["in_bin"]
                if u:
                    assert info["episode_length"][i] == limit
                    assert info["episode_return"][i] == inf["embedding"][7]
                    ended += 1
                    o, inf = e.reset()
                np.testing.assert_array_equal(obs[i], o)
                np.testing.assert_array_equal(info["embedding"][i], inf["embedding"])
        assert ended == 2 * n and venv.max_episode_steps == limit
        with pytest.raises(ValueError, match="integers in 0..6"):
            venv.step(np.array([0, 7]))
    finally:
        venv.close()
        for e in singles:
            e.close()


def test_resume_mid_episode_gives_the_same_observations_and_rewards():
    """state_dict mid-episode (the box held), through the checkpoint encoding, into a fresh
    vector env: the same observations, rewards, ends and embeddings, bit for bit, past an
    autoreset; a single env likewise."""
    venv = bp.BinPickingVectorEnv(2, time_limit=60)
    venv.reset(seed=0)
    rng = np.random.default_rng(3)
    for _ in range(23):
        venv.step(rng.integers(0, 7, 2))
    state = from_bytes(to_bytes(venv.state_dict()), "env state")
    actions = rng.integers(0, 7, (45, 2))  # past the 60-step limit
    went_on = [venv.step(a) for a in actions]
    fresh = bp.BinPickingVectorEnv(2, time_limit=60)
    fresh.reset(seed=99)  # another episode in flight: all of it is replaced
    for _ in range(5):
        fresh.step(np.array([TOGGLE, UP]))
    fresh.load_state_dict(state)
    for a, (obs, rew, _, trunc, info) in zip(actions, went_on, strict=True):
        o, r, _, u, inf = fresh.step(a)
        np.testing.assert_array_equal(o, obs)
        np.testing.assert_array_equal(r, rew)
        np.testing.assert_array_equal(u, trunc)
        for key in ("embedding", "final_embedding", "final_obs", "episode_return"):
            np.testing.assert_array_equal(inf[key], info[key])
    assert any(w[3].any() for w in went_on)
    other = bp.BinPickingVectorEnv(2, time_limit=61)
    with pytest.raises(ValueError, match="built with"):
        other.load_state_dict(state)
    for e in (venv, fresh, other):
        e.close()


def test_single_env_resume_with_the_box_in_the_gripper(env):
    env.reset(seed=7)
    s = Script(env)
    s.pick()  # held, the gripper's ramp saturated, the arm moving
    state = from_bytes(to_bytes(env.state_dict()), "env state")
    actions = [0, 0, 2, UP, TOGGLE, DOWN, DOWN, 3, 1, TOGGLE, UP, UP] * 3
    went_on = [env.step(a) for a in actions]
    fresh = bp.BinPickingEnv()
    fresh.reset(seed=1)
    fresh.load_state_dict(state)
    for a, (obs, r, _, _, info) in zip(actions, went_on, strict=True):
        o, r2, _, _, inf = fresh.step(a)
        np.testing.assert_array_equal(o, obs)
        assert r2 == r and inf["held"] == info["held"]
        np.testing.assert_array_equal(inf["embedding"], info["embedding"])
    assert any(r != 0 for _, r, *_ in went_on)  # the release happened on the way
    # the generator travels too: the next episode starts alike
    np.testing.assert_array_equal(fresh.reset()[0], env.reset()[0])
    with pytest.raises(ValueError, match="BinPickingVectorEnv state"):
        fresh.load_state_dict({**state, "kind": "BinPickingVectorEnv"})
    fresh.close()


# -- the task ------------------------------------------------------------------------------------


def test_task_options_and_presets():
    spec = tasks.resolve("bin_picking")
    opts = spec.env_options({"time_limit": "50", "move_step": "0.02", "start_half": "0"})
    assert opts == {"time_limit": 50, "move_step": 0.02, "start_half": 0.0}
    e = spec.make_env(**opts)
    assert (e.time_limit, e.move_step, e.start_half) == (50, 0.02, 0.0)
    a, _ = e.reset(seed=0)
    b, _ = e.reset(seed=1)
    np.testing.assert_array_equal(a, b)  # start_half 0: the bin's centre every time
    np.testing.assert_allclose(box_pos(e)[:2], bp.START_CENTRE, atol=1e-9)
    e.close()
    for bad in ({"time_limit": "0"}, {"move_step": "0.5"}, {"start_half": "-1"}, {"x": "1"}):
        with pytest.raises(TaskOptionError):
            spec.check_options(bad)
    assert spec.embedding_spec == bp.BIN_PICKING_SPEC and not spec.time_limit_terminal
    cfg = tasks.default_config("bin_picking", "dtsil").agent
    assert (cfg.imitation.part_len, cfg.imitation.lookahead, cfg.ppo.lr) == (40, 40, 2.5e-4)
    assert cfg.buffer.random_initial and cfg.buffer.top_k == 10 and cfg.net.encoder == "mlp"
    assert cfg.ppo.bootstrap_truncated
    assert (cfg.sl.updates_below, cfg.sl.updates_above, cfg.sl.accuracy_threshold) == (10, 1, 0.75)
    for algo in ("ppo", "ppo_exp"):
        base = tasks.default_config("bin_picking", algo).agent
        assert not base.buffer.random_initial and not base.net.use_demo
    assert tasks.default_config("bin_picking", "ppo_exp").agent.exploration.coef == 10.0


def test_smoke_dtsil_iteration(tmp_path):
    out = tmp_path / "dtsil"
    argv = [
        "--tasks", "bin_picking", "--algo", "dtsil",
        "--steps", "256", "--out", str(out), "--no-progress", "--tensorboard", "false",
        "--set", "ppo.minibatches=2", "--set", "ppo.num_envs=2", "--set", "ppo.num_steps=64",
        "--set", "ppo.epochs=1",
        "--set", "sl.min_demos=1", "--set", "sl.num_segments=4", "--set", "sl.updates_below=1",
        "--set", "net.hidden_size=32", "--set", "net.attention_units=32",
        "--set", "task.time_limit=40",  # episodes end within each iteration's 64 steps
        "--torch_threads", "1",
    ]  # fmt: skip
    assert train_main(argv) == 0
    assert (out / "checkpoint.pt").exists() and (out / "config.json").exists()
    with (out / "metrics.csv").open(newline="") as f:
        rows = list(csv.reader(f))
    cols = {name: [r[i] for r in rows[1:]] for i, name in enumerate(rows[0])}
    assert cols["env_steps"] == ["128", "256"]
    assert int(cols["episodes"][-1]) >= 4 and int(cols["num_cells"][-1]) > 1
    assert all(c in cols for c in ("concat_share", "concat_success", "end_cells"))
    assert Path(out / "config.json").read_text().count('"random_initial": true') == 1

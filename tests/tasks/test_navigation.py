"""The navigation family (tasks/navigation.py, Appendix C.4) on MiniWorld: the reward rule on
a scripted path, the embedding against the simulator's own agent state, the start region, the
vector env against the single env (autoreset keys included), exact resume, the options, and
smoke runs of DTSIL and PPO through ``python -m hdtsil.train``.

Skipped, with the reason, where MiniWorld (the ``navigation`` extra) or headless EGL rendering
is not available.
"""

from __future__ import annotations

import csv
import importlib.util
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import tasks
from hdtsil.cli.train import main as train_main
from hdtsil.state.plain import from_bytes, to_bytes
from tasks.registry import TaskOptionError

if importlib.util.find_spec("miniworld") is None:  # not imported here: pyglet must start headless
    pytest.skip("the navigation extra (miniworld) is not installed", allow_module_level=True)

from tasks import navigation as nav  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module", autouse=True)
def env():
    """One single env; every test here is skipped where it cannot be built (a MiniWorld house
    needs headless EGL rendering)."""
    try:
        e = nav.NavigationEnv(time_limit=250)
    except Exception as exc:  # no EGL device or library: every test here needs one
        pytest.skip(f"MiniWorld cannot render headless here (EGL): {exc!r}")
    yield e
    e.close()


# -- a scripted path: through the doorways to the target ----------------------------------------


def waypoint(x: float, z: float) -> tuple[float, float]:
    """The point to head for from (x, z): along the middle of each doorway, A1 -> A0 -> B0 ->
    B1 -> B2 -> the target."""
    if z < 4.5 and x > 4.2:  # A1 or the A0-A1 passage: line up with it (z = 2), go west
        return (max(x, 6.0), 2.0) if abs(z - 2.0) > 0.4 and x > 5.4 else (2.5, 2.0)
    if z < 5.8:  # A0 or the A0-B0 passage: line up with it (x = 2), go south
        return (2.0, 3.0) if abs(x - 2.0) > 0.4 and z < 3.6 else (2.0, 6.3)
    if x < 5.4:  # B0 or the B0-B1 passage: line up with it (z = 7), go east
        return (2.0, 7.0) if abs(z - 7.0) > 0.4 and x < 3.0 else (5.6, 7.0)
    if x < 10.4:  # B1 and the B1-B2 passage
        return (10.6, 7.0)
    return nav.TARGET


def scripted_action(pos: np.ndarray, heading: float) -> int:
    """Turn towards the next waypoint (within 8 degrees: turns are 15), then go forward."""
    wx, wz = waypoint(pos[0], pos[2])
    want = math.atan2(-(wz - pos[2]), wx - pos[0])  # MiniWorld: forward = (cos, -sin)
    diff = (want - heading + math.pi) % (2 * math.pi) - math.pi
    if abs(diff) > math.radians(8):
        return 2 if diff > 0 else 3
    return 0


def scripted_actions(env: nav.NavigationEnv, seed: int) -> list[int]:
    """The controller's actions from the start of ``seed`` until the target is reached."""
    env.reset(seed=seed)
    actions = []
    for _ in range(env.time_limit):
        a = scripted_action(env.world.agent.pos, env.world.agent.dir)
        actions.append(a)
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            break
    return actions


# -- the rules -------------------------------------------------------------------------------------


def test_reaching_the_target_gives_10_and_ends_the_episode(env):
    for seed in (1, 2):
        actions = scripted_actions(env, seed)
        env.reset(seed=seed)
        rewards, ends = [], []
        for a in actions:
            _, r, terminated, truncated, info = env.step(a)
            rewards.append(r)
            ends.append((terminated, truncated))
        assert len(actions) < env.time_limit
        assert rewards[-1] == 10.0 and ends[-1] == (True, False)
        assert all(r == 0.0 for r in rewards[:-1])  # no other reward on the way
        assert not any(t or u for t, u in ends[:-1])
        pos = env.world.agent.pos
        assert math.hypot(pos[0] - nav.TARGET[0], pos[2] - nav.TARGET[1]) < env._sim.reach
        # MiniWorld's own test of the same thing
        assert env.world.near(env.world.box)


def test_walls_block_and_the_time_limit_truncates(env):
    env.reset(seed=0)
    env._pos, env._dir = np.array([0.5, 0.0, 2.0]), math.pi  # by A0's west wall, facing it
    env.step(0)
    np.testing.assert_array_equal(env.world.agent.pos, [0.5, 0.0, 2.0])  # blocked
    env.step(1)  # backward moves away from it
    assert env.world.agent.pos[0] == pytest.approx(0.65)
    short = nav.NavigationEnv(time_limit=3)
    short.reset(seed=0)
    ends = [short.step(2)[2:4] for _ in range(3)]
    assert ends == [(False, False), (False, False), (False, True)]
    short.close()


def test_embedding_is_the_simulators_agent_state_normalised(env):
    """(x, z, yaw) in [0, 1): (pos - house min) / house size, heading mod 2 pi / 2 pi, read
    against MiniWorld's own agent after each step, turns wrapping past 0 and 2 pi."""
    x0, x1, z0, z1 = env.world.min_x, env.world.max_x, env.world.min_z, env.world.max_z
    assert (x0, x1, z0, z1) == nav.EXTENT
    _, info = env.reset(seed=4)
    rng = np.random.default_rng(0)
    for a in [2] * 30 + [3] * 30 + rng.integers(0, 4, 100).tolist():
        _, _, terminated, truncated, info = env.step(a)
        agent = env.world.agent
        want = [
            (agent.pos[0] - x0) / (x1 - x0),
            (agent.pos[2] - z0) / (z1 - z0),
            (agent.dir % (2 * math.pi)) / (2 * math.pi),
        ]
        np.testing.assert_allclose(info["embedding"], want, atol=1e-6)
        assert info["embedding"].dtype == np.float32
        assert ((info["embedding"] >= 0) & (info["embedding"] < 1)).all()
        assert 0 <= agent.dir < 2 * math.pi
    # a heading just below 2 pi stays in the last yaw cell (float32 rounding included)
    e = nav.embedding_of(np.zeros(3), np.nextafter(2 * math.pi, 0))
    assert nav.NAVIGATION_SPEC.cell_keys(e)[2] == 9


def test_starts_lie_in_the_upper_rooms_far_from_the_target():
    rng = np.random.default_rng(0)
    starts = [nav.draw_start(rng) for _ in range(2000)]
    pos = np.array([p for p, _ in starts])
    heading = np.array([h for _, h in starts])
    in_a0 = (pos[:, 0] >= 0.5) & (pos[:, 0] <= 3.5)
    in_a1 = (pos[:, 0] >= 5.5) & (pos[:, 0] <= 8.5)
    assert ((in_a0 | in_a1) & (pos[:, 2] >= 0.5) & (pos[:, 2] <= 3.5)).all()
    assert (pos[:, 1] == 0).all()
    assert 0.4 < in_a0.mean() < 0.6  # the two rooms by area (equal)
    assert (heading >= 0).all() and (heading < 2 * math.pi).all()
    dist = np.hypot(pos[:, 0] - nav.TARGET[0], pos[:, 2] - nav.TARGET[1])
    assert dist.min() > 5.0  # the nearest start is over a third of the house away
    # and in another cell from the target in every embedding dimension but yaw
    keys = nav.NAVIGATION_SPEC.cell_keys(nav.embedding_of(pos, heading))
    target = nav.NAVIGATION_SPEC.cell_keys(nav.embedding_of(np.array([12.5, 0, 7.5]), 0.0))
    assert (np.abs(keys[:, :2] - target[:2]).max(axis=1) >= 3).all()


def test_check_env_and_the_spaces(env):
    from gymnasium.utils.env_checker import check_env

    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (60, 80, 3) and obs.dtype == np.uint8 and obs.std() > 10
    assert env.action_space.n == 4
    with pytest.raises(ValueError, match="0..3"):
        env.step(4)


# -- the vector env -------------------------------------------------------------------------------


def test_vector_env_gives_the_single_envs_transitions_and_the_autoreset_keys(env):
    """Sub-env i seeded seed + i: the transitions of a single env seeded seed + i and reset
    at every episode end; sub-env 0 follows the scripted path (so it terminates at the
    target), the others act at random and are truncated at the limit."""
    n, seed = 3, 11
    venv = nav.NavigationVectorEnv(n, time_limit=200)
    singles = [nav.NavigationEnv(time_limit=200) for _ in range(n)]
    obs, info = venv.reset(seed=seed)
    for i, e in enumerate(singles):
        o, inf = e.reset(seed=seed + i)
        np.testing.assert_array_equal(obs[i], o)
        np.testing.assert_array_equal(info["embedding"][i], inf["embedding"])
    rng = np.random.default_rng(1)
    ended = {"terminated": 0, "truncated": 0}
    for _ in range(210):
        a = rng.integers(0, 4, n)
        a[0] = scripted_action(singles[0].world.agent.pos, singles[0].world.agent.dir)
        obs, rew, term, trunc, info = venv.step(a)
        for i, e in enumerate(singles):
            o, r, t, u, inf = e.step(int(a[i]))
            assert (r, t, u) == (rew[i], term[i], trunc[i])
            np.testing.assert_array_equal(info["final_obs"][i], o)
            np.testing.assert_array_equal(info["final_embedding"][i], inf["embedding"])
            if term[i] or trunc[i]:
                assert info["episode_return"][i] == (10.0 if term[i] else 0.0)
                assert info["episode_length"][i] == e._t
                ended["terminated" if term[i] else "truncated"] += 1
                o, inf = e.reset()
            else:
                assert info["episode_return"][i] == 0 and info["episode_length"][i] == 0
            np.testing.assert_array_equal(obs[i], o)  # the new episode's first frame
            np.testing.assert_array_equal(info["embedding"][i], inf["embedding"])
    assert ended["terminated"] >= 1 and ended["truncated"] == n - 1
    venv.close()
    for e in singles:
        e.close()


def test_vector_env_truncates_at_its_limit_with_the_same_step_autoreset():
    venv = nav.NavigationVectorEnv(2, time_limit=5)
    venv.reset(seed=3)
    for t in range(1, 11):
        obs, rew, term, trunc, info = venv.step(np.array([2, 3]))
        assert not term.any() and trunc.all() == (t % 5 == 0)
        if t % 5 == 0:
            assert (info["episode_length"] == 5).all()
            assert not np.array_equal(info["final_embedding"], info["embedding"])
        else:
            np.testing.assert_array_equal(info["final_embedding"], info["embedding"])
            np.testing.assert_array_equal(info["final_obs"], obs)
    assert venv.max_episode_steps == 5
    with pytest.raises(ValueError, match="integers in 0..3"):
        venv.step(np.array([0, 4]))
    venv.close()


def test_resume_mid_episode_gives_the_same_frames_and_rewards():
    """state_dict mid-episode, through the checkpoint encoding, into a fresh env: the same
    frames, rewards, ends and embeddings as the env that went on."""
    venv = nav.NavigationVectorEnv(3, time_limit=30)
    venv.reset(seed=0)
    rng = np.random.default_rng(5)
    for _ in range(17):
        venv.step(rng.integers(0, 4, 3))
    state = from_bytes(to_bytes(venv.state_dict()), "env state")
    actions = rng.integers(0, 4, (45, 3))  # past the 30-step limit: autoresets on the way
    went_on = [venv.step(a) for a in actions]
    fresh = nav.NavigationVectorEnv(3, time_limit=30)
    fresh.load_state_dict(state)
    for a, (obs, rew, term, trunc, info) in zip(actions, went_on, strict=True):
        o, r, t, u, inf = fresh.step(a)
        np.testing.assert_array_equal(o, obs)
        np.testing.assert_array_equal(r, rew)
        np.testing.assert_array_equal(t, term)
        np.testing.assert_array_equal(u, trunc)
        for key in ("embedding", "final_embedding", "final_obs", "episode_return"):
            np.testing.assert_array_equal(inf[key], info[key])
    assert any(w[3].any() for w in went_on)
    other = nav.NavigationVectorEnv(3, time_limit=31)
    with pytest.raises(ValueError, match="built with"):
        other.load_state_dict(state)
    for e in (venv, fresh, other):
        e.close()


# -- the task ------------------------------------------------------------------------------------


def test_task_options_reach_the_envs():
    spec = tasks.resolve("navigation")
    opts = spec.env_options({"time_limit": "100", "obs_height": "30", "obs_width": "40"})
    assert opts == {"time_limit": 100, "obs_height": 30, "obs_width": 40}
    venv = spec.make_vector_env(2, **opts)
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (2, 30, 40, 3) and venv.time_limit == 100
    venv.close()
    for bad in ({"time_limit": "0"}, {"obs_width": "4"}, {"frame": "1"}):
        with pytest.raises(TaskOptionError):
            spec.check_options(bad)
    assert spec.embedding_spec == nav.NAVIGATION_SPEC and spec.time_limit_terminal
    cfg = tasks.default_config("navigation", "dtsil").agent
    assert cfg.buffer.random_initial and cfg.buffer.top_k == 10 and cfg.net.encoder == "cnn"
    assert (cfg.imitation.part_len, cfg.imitation.lookahead, cfg.ppo.lr) == (10, 10, 2.5e-4)
    assert tasks.default_config("navigation", "ppo_exp").agent.exploration.coef == 10.0


def _train(tmp_path: Path, algo: str, subprocess_run: bool) -> dict[str, list[str]]:
    """A 256-step run; ``subprocess_run``: as ``python -m hdtsil.train``, else its ``main`` in
    this process (the same code without a second interpreter's start-up)."""
    out = tmp_path / algo
    argv = [
        "--tasks", "navigation", "--algo", algo,
        "--steps", "256", "--out", str(out), "--no-progress", "--tensorboard", "false",
        "--set", "ppo.num_envs=4", "--set", "ppo.num_steps=32", "--set", "ppo.epochs=1",
        "--set", "sl.min_demos=1", "--set", "sl.num_segments=4", "--set", "sl.updates_below=1",
        "--set", "net.hidden_size=32", "--set", "net.attention_units=32",
        "--set", "net.cnn_units=64", "--set", "task.obs_height=30", "--set", "task.obs_width=40",
        "--set", "task.time_limit=20",  # episodes end within the 64 steps of each env
    ]  # fmt: skip
    if subprocess_run:
        env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
        cmd = [sys.executable, "-m", "hdtsil.train", *argv]
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
    else:
        assert train_main([*argv, "--torch_threads", "1"]) == 0
    assert (out / "checkpoint.pt").exists() and (out / "config.json").exists()
    with (out / "metrics.csv").open(newline="") as f:
        rows = list(csv.reader(f))
    return {name: [r[i] for r in rows[1:]] for i, name in enumerate(rows[0])}


@pytest.mark.parametrize("algo", ["dtsil", "ppo"])
def test_smoke_training_run(env, tmp_path, algo):
    cols = _train(tmp_path, algo, subprocess_run=algo == "dtsil")
    assert cols["env_steps"] == ["128", "256"]
    assert int(cols["episodes"][-1]) >= 12 and int(cols["num_cells"][-1]) > 1
    concat = ("concat_share", "concat_success", "end_cells")
    assert all(c in cols for c in concat) == (algo == "dtsil")

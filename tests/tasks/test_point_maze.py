"""MuJoCo key/door mazes: every reward, key and door rule on scripted paths, the vector env
equal to N single envs, gymnasium's checks, checkpoint state, and a smoke run through the CLI."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")  # the optional `mujoco` extra (in `test` too)

import gymnasium  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

import tasks  # noqa: E402
from hdtsil.cli.train import main  # noqa: E402
from hdtsil.config import default_config_for  # noqa: E402
from hdtsil.state.plain import from_bytes, to_bytes  # noqa: E402
from tasks.point_maze import (  # noqa: E402
    ENV_ID,
    OBS_DIM,
    TIME_LIMIT,
    PointMazeEnv,
    PointMazeVectorEnv,
    layout,
)


def _drive(env: PointMazeEnv, target, steps: int = 200, tol: float = 0.15):
    """Steer toward ``target`` (x, y) with a proportional controller; returns the rewards
    received and whether the episode ended, stopping at the target or the end."""
    rewards = []
    for _ in range(steps):
        d = np.asarray(target) - env.position
        if np.linalg.norm(d) < tol:
            break
        _, r, term, trunc, _ = env.step(np.clip(d * 2.0, -1, 1))
        rewards.append(r)
        if term or trunc:
            return rewards, True
    return rewards, False


def _via(env, points):
    out, ended = [], False
    for p in points:
        r, ended = _drive(env, p)
        out += r
        if ended:
            break
    return out, ended


def _cell(lay, row, col):
    return ((col + 0.5) * 2.0, (len(lay.rows) - row - 0.5) * 2.0)


def test_layouts_and_optimal_scripted_paths():
    """Maze 1: key (+1), lower door (+2), treasure (+6) = 9. Maze 2: both keys, the green then
    the blue lower door, the treasure = 12."""
    env = PointMazeEnv("pointmaze1")
    env.reset(seed=0)
    lay = env.layout
    key, door_low, treasure = lay.keys[0], lay.doors[1], lay.treasure
    assert lay.doors[0][1] > lay.doors[1][1]  # door 0 above, door 1 below
    rewards, ended = _via(env, [key, (door_low[0], door_low[1] + 1.6), (door_low[0], door_low[1]),
                                 (door_low[0], door_low[1] - 2.0), treasure])  # fmt: skip
    assert ended and sorted(r for r in rewards if r) == [1.0, 2.0, 6.0]
    assert sum(rewards) == 9.0

    env = PointMazeEnv("pointmaze2")
    env.reset(seed=1)
    lay = env.layout
    (bx, by), (gx, gy) = lay.keys[lay.key_color == 0][0], lay.keys[lay.key_color == 1][0]
    green_door, blue_low = lay.doors[1], lay.doors[2]
    path = [(bx, by), (gx, gy), (green_door[0], green_door[1] + 1.6),
            (green_door[0], green_door[1] - 2.0), (blue_low[0], blue_low[1] + 1.6),
            (blue_low[0], blue_low[1] - 2.0), lay.treasure]  # fmt: skip
    rewards, ended = _via(env, path)
    assert ended and sum(rewards) == 12.0
    assert sorted(r for r in rewards if r) == [1.0, 1.0, 2.0, 2.0, 6.0]


def test_the_upper_door_wastes_the_key_and_closed_doors_block():
    env = PointMazeEnv("pointmaze1")
    env.reset(seed=2)
    lay = env.layout
    up, low = lay.doors[0], lay.doors[1]
    # Without a key the lower door blocks: pressing into it for 60 steps, the mass stays above.
    rewards, _ = _drive(env, (low[0], low[1] - 2.0), steps=60)
    assert sum(rewards) == 0.0 and env.position[1] > low[1] + 1.0 + 0.35
    # Key, then the upper door: +1 +2, the key used up; the lower door now blocks again.
    rewards, _ = _via(env, [lay.keys[0], (up[0], up[1] - 1.6), (up[0], up[1] + 2.0)])
    assert sum(rewards) == 3.0 and env.position[1] > up[1]  # through the open upper door
    rewards, _ = _via(env, [(up[0], up[1] - 2.0), (low[0], low[1] + 1.6)])
    rewards2, _ = _drive(env, (low[0], low[1] - 2.0), steps=60)
    assert sum(rewards) + sum(rewards2) == 0.0 and env.position[1] > low[1] + 1.35
    assert env._held == [0, 0]


def test_time_limit_truncates_and_the_start_is_noisy():
    env = PointMazeEnv("pointmaze1")
    starts = []
    for s in range(5):
        env.reset(seed=s)
        starts.append(env.position)
    assert np.ptp(np.array(starts), axis=0).max() > 0.01
    assert np.abs(np.array(starts) - np.asarray(env.layout.start)).max() <= 0.5
    env.reset(seed=0)
    for t in range(TIME_LIMIT):
        _, _, term, trunc, info = env.step(np.zeros(2, dtype=np.float32))
        assert not term
        assert trunc == (t == TIME_LIMIT - 1)
    assert info["embedding"].shape == (3,)


def _ray_reference(pos, boxes, kinds, present):
    """The range sensor written out ray by ray and box by box (slab test in scalars): per
    ray (distance / 6 or 1, the kind met or -1), and the gap to the second-nearest box."""
    out = []
    for r in range(8):
        dx, dy = np.cos(r * np.pi / 4), np.sin(r * np.pi / 4)
        hits = []
        for k, (x0, y0, x1, y1) in enumerate(boxes):
            if not present[k]:
                continue
            t_near, t_far = 0.0, np.inf
            for p, d, lo, hi in ((pos[0], dx, x0, x1), (pos[1], dy, y0, y1)):
                if d == 0.0:
                    if not lo <= p <= hi:
                        t_near = np.inf
                    continue
                a, b = (lo - p) / d, (hi - p) / d
                t_near, t_far = max(t_near, min(a, b)), min(t_far, max(a, b))
            if t_near <= t_far:
                hits.append((t_near, k))
        hits.sort()
        t, k = hits[0]
        gap = hits[1][0] - t if len(hits) > 1 else np.inf
        out.append((t / 6.0, int(kinds[k]), gap) if t <= 6.0 else (1.0, -1, gap))
    return out


@pytest.mark.parametrize("maze", ["pointmaze1", "pointmaze2"])
def test_range_sensor_matches_a_ray_by_ray_reference(maze):
    from tasks.point_maze import _boxes, ray_readings

    lay = layout(maze)
    boxes, kinds = _boxes(lay)
    rng = np.random.default_rng(3)
    pos = rng.uniform(2.5, 19.5, (40, 2))
    pos[:5] = np.asarray(lay.start)  # the start: on the axes of several box edges
    present = rng.random((40, len(boxes))) < 0.85
    present[:, : len(lay.walls)] = True
    got = ray_readings(pos, boxes, kinds, present).reshape(40, 8, 7)
    checked = 0
    for n in range(40):
        for r, (dist, kind, gap) in enumerate(_ray_reference(pos[n], boxes, kinds, present[n])):
            assert got[n, r, 0] == pytest.approx(dist, abs=1e-6)
            if gap > 1e-9:  # no tie between two boxes at the same distance
                onehot = np.zeros(6, np.float32)
                if kind >= 0:
                    onehot[kind] = 1.0
                np.testing.assert_array_equal(got[n, r, 1:], onehot)
                checked += 1
    assert checked > 200


def test_observation_sees_walls_doors_and_keys():
    env = PointMazeEnv("pointmaze1")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (OBS_DIM,) and obs.dtype == np.float32
    rays = obs[6:].reshape(8, 7)
    kinds = rays[:, 1:].argmax(axis=1)[rays[:, 1:].sum(axis=1) > 0]
    assert 0 in kinds  # walls
    assert 3 in kinds  # the blue key, to the right of the start (ray 0)
    assert rays[0, 1 + 3] == 1.0 and 0 < rays[0, 0] < 1


def test_check_env_and_registration():
    check_env(PointMazeEnv("pointmaze2"), skip_render_check=True)
    env = gymnasium.make(ENV_ID, maze="pointmaze1")
    assert env.reset(seed=0)[0].shape == (OBS_DIM,)


def test_vector_env_equals_n_single_envs():
    n, steps = 3, 400
    vec = PointMazeVectorEnv(n, "pointmaze2")
    singles = [PointMazeEnv("pointmaze2") for _ in range(n)]
    obs, info = vec.reset(seed=10)
    for i, s in enumerate(singles):
        o, inf = s.reset(seed=10 + i)
        np.testing.assert_array_equal(obs[i], o)
        np.testing.assert_array_equal(info["embedding"][i], inf["embedding"])
    rng = np.random.default_rng(0)
    lay = layout("pointmaze2")
    targets = np.concatenate([lay.keys, lay.doors, [lay.treasure]])
    seen_reward = 0.0
    for t in range(steps):
        # head for a random object each 40 steps: keys get picked, doors touched
        goal = targets[(t // 40 + np.arange(n)) % len(targets)]
        acts = np.clip((goal - vec._positions()) * 2 + rng.normal(0, 0.3, (n, 2)), -1, 1)
        acts = acts.astype(np.float32)
        obs, rew, term, trunc, info = vec.step(acts)
        for i, s in enumerate(singles):
            o, r, te, tr, inf = s.step(acts[i])
            assert r == rew[i] and te == term[i] and tr == trunc[i]
            np.testing.assert_array_equal(info["final_obs"][i], o)
            np.testing.assert_array_equal(info["final_embedding"][i], inf["embedding"])
            if te or tr:
                o, inf = s.reset()
            np.testing.assert_array_equal(obs[i], o)
            seen_reward += r
    assert seen_reward > 0  # the scripted heading reached some key or door


def test_vector_env_state_round_trip_mid_episode():
    vec = PointMazeVectorEnv(2, "pointmaze1")
    vec.reset(seed=4)
    rng = np.random.default_rng(1)
    acts = rng.uniform(-1, 1, size=(80, 2, 2)).astype(np.float32)
    for a in acts[:30]:
        vec.step(a)
    twin = PointMazeVectorEnv(2, "pointmaze1")
    twin.load_state_dict(from_bytes(to_bytes(vec.state_dict()), "env"))
    for a in acts[30:]:
        x, y = vec.step(a), twin.step(a)
        for u, v in zip(x[:4], y[:4], strict=True):
            np.testing.assert_array_equal(u, v)
    with pytest.raises(ValueError, match="built with"):
        PointMazeVectorEnv(2, "pointmaze2").load_state_dict(vec.state_dict())


def test_tasks_and_defaults():
    spec = tasks.get("pointmaze1")
    assert spec.family == "point_maze" and not spec.time_limit_terminal
    cfg = tasks.default_config("pointmaze1", "dtsil")
    a = cfg.agent
    assert a.ppo.lr == 1e-4 and a.imitation.part_len == a.imitation.lookahead == 10
    assert a.sl.updates_below == a.sl.updates_above == 0 and a.buffer.top_k == 10
    assert a.ppo.bootstrap_truncated
    assert a.net.demo_offset_scale == 10 and a.net.demo_encoder == "fc"
    assert a.imitation.after_demo == "random" and a.imitation.random_hold == 1
    assert a.ppo.norm_adv
    ppo = tasks.default_config("pointmaze1", "ppo").agent
    assert ppo.net.demo_offset_scale == 0 and ppo.ppo.norm_adv
    # pointmaze2: the same defaults but for held random actions and, for the demo-conditioned
    # algorithms only, unnormalised advantages
    assert tasks.get("pointmaze2").family == "point_maze2"
    two = default_config_for(tasks.get("pointmaze2")).agent
    assert two.imitation.random_hold == 10 and not two.ppo.norm_adv
    assert replace(two, imitation=a.imitation, ppo=a.ppo) == a
    for algo in ("ppo", "ppo_exp", "ppo_sil"):
        base = default_config_for(tasks.get("pointmaze2"), algo).agent
        assert base.ppo.norm_adv, algo
        assert base == tasks.default_config("pointmaze1", algo).agent, algo
    assert not default_config_for(tasks.get("pointmaze2"), "dtra").agent.ppo.norm_adv
    for task in ("deepsea30", "apple_gold"):
        other = tasks.default_config(task, "dtsil").agent
        net = other.net  # B.2's absolute demo
        assert net.demo_offset_scale == 0 and net.demo_encoder == "gru", task
        assert other.ppo.norm_adv and other.imitation.random_hold == 1, task
    assert tasks.default_config("pointmaze2", "ppo_exp").agent.exploration.coef == 1


@pytest.mark.parametrize("task", ["pointmaze1", "pointmaze2"])
def test_smoke_training_through_the_cli(tmp_path, task):
    out = tmp_path / task
    args = ["--tasks", task, "--steps", "256", "--out", str(out), "--no-progress",
            "--tensorboard", "false", "--set", "ppo.num_envs=4", "--set", "ppo.num_steps=32",
            "--set", "net.hidden_size=32", "--set", "net.attention_units=32"]  # fmt: skip
    assert main(args) == 0
    assert (out / "checkpoint.pt").is_file() and (out / "metrics.csv").is_file()
    assert main(["--out", str(out), "--resume", "--steps", "384", "--no-progress"]) == 0

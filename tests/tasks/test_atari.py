"""Atari games: preprocessing shapes and semantics, no-op delay and sticky actions, RAM
embeddings against the screen, the vector env equal to single envs, checkpoint round trip of
a running game."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("ale_py")  # the optional `atari` extra (in `test` too)

from hdtsil.state.plain import from_bytes, to_bytes  # noqa: E402
from tasks.atari import GAMES, SIZE, TIME_LIMIT, AtariEnv, AtariVectorEnv  # noqa: E402

NOOP, UP, RIGHT, LEFT, DOWN = 0, 2, 3, 4, 5


def _sprite(env: AtariEnv, colour) -> tuple[float, float]:
    """Mean (column, row) of the pixels of one colour below the score bar."""
    screen = env.ale.getScreenRGB()
    mask = np.all(screen == colour, axis=-1)
    mask[:45] = False
    rows, cols = np.nonzero(mask)
    return (cols.mean(), rows.mean()) if len(rows) else (np.nan, np.nan)


def test_preprocessing_shapes_and_full_action_set():
    env = AtariEnv("montezuma")
    obs, info = env.reset(seed=0)
    assert obs.shape == (4, SIZE, SIZE) and obs.dtype == np.uint8
    assert env.action_space.n == 18 and info["embedding"].shape == (4,)
    # the stack shifts by one image per step; a reset fills it with the first image
    assert all(np.array_equal(obs[0], obs[k]) for k in range(4))
    prev = obs
    for _ in range(5):
        obs, *_ = env.step(RIGHT)
        np.testing.assert_array_equal(obs[:-1], prev[1:])
        prev = obs
    # the image is the max of the last two frames, resized
    top = np.maximum(env._g.frames[0], env._g.frames[1])
    import cv2

    np.testing.assert_array_equal(
        obs[-1], cv2.resize(top, (SIZE, SIZE), interpolation=cv2.INTER_AREA)
    )


def test_noop_delay_draws_from_the_env_generator_and_sticky_actions_repeat():
    starts = set()
    for s in range(6):
        env = AtariEnv("pitfall")
        env.reset(seed=s)
        starts.add(env.ale.getEpisodeFrameNumber())
    assert len(starts) > 1 and max(starts) <= 30 * 4  # 0-30 no-op steps of 4 frames
    env = AtariEnv("pitfall", sticky=True)
    env.reset(seed=0)
    assert env.ale.getEpisodeFrameNumber() == 0  # no delay with sticky actions
    assert env.ale.getFloat("repeat_action_probability") == pytest.approx(0.25)


def test_montezuma_embedding_follows_the_screen():
    """RAM x / y against Panama Joe's sprite over a scripted walk (left, down the ladder)."""
    env = AtariEnv("montezuma")
    env.reset(seed=0)
    rows = []
    for a in [NOOP] * 10 + [DOWN] * 40 + [LEFT] * 20:
        _, _, _, _, info = env.step(a)
        col, row = _sprite(env, (200, 72, 72))
        if not np.isnan(col):
            rows.append((*info["embedding"][1:3], col * SIZE / 160, row * SIZE / 210))
    r = np.array(rows)
    assert np.corrcoef(r[:, 0], r[:, 2])[0, 1] > 0.99 and np.abs(r[:, 0] - r[:, 2]).max() < 3
    assert np.corrcoef(r[:, 1], r[:, 3])[0, 1] > 0.99 and np.abs(r[:, 1] - r[:, 3]).max() < 4
    assert info["embedding"][0] == 1  # the first room


@pytest.mark.parametrize(("game", "colour"), [("pitfall", (228, 111, 111))])
def test_pitfall_x_follows_the_screen(game, colour):
    env = AtariEnv(game)
    env.reset(seed=0)
    xs = []
    for a in [RIGHT] * 30 + [LEFT] * 30:
        _, _, _, _, info = env.step(a)
        col, _ = _sprite(env, colour)
        if not np.isnan(col):
            xs.append((info["embedding"][1], col * SIZE / 160))
    x = np.array(xs)
    assert np.corrcoef(x[:, 0], x[:, 1])[0, 1] > 0.99 and np.abs(x[:, 0] - x[:, 1]).max() < 2


@pytest.mark.parametrize("game", sorted(GAMES))
def test_walking_right_raises_x_and_down_raises_y_or_changes_room(game):
    env = AtariEnv(game)
    env.reset(seed=0)
    for _ in range(10):
        env.step(NOOP)
    x0 = env.step(NOOP)[4]["embedding"][1]
    for _ in range(3):
        info = env.step(RIGHT)[4]
    assert info["embedding"][1] > x0
    if game == "venture":
        y0 = info["embedding"][2]
        for _ in range(3):
            info = env.step(DOWN)[4]
        assert info["embedding"][2] > y0


def test_pitfall_room_changes_when_walking_off_the_screen():
    env = AtariEnv("pitfall")
    env.reset(seed=0)
    room0 = env.step(NOOP)[4]["embedding"][0]
    rooms = {room0}
    for _ in range(300):
        _, _, term, _, info = env.step(LEFT)  # to the left edge: the next screen
        rooms.add(info["embedding"][0])
        if term:
            break
    assert len(rooms) > 1


def test_vector_env_equals_single_envs_and_checkpoints_running_games():
    n = 2
    vec = AtariVectorEnv(n, "montezuma")
    singles = [AtariEnv("montezuma") for _ in range(n)]
    obs, info = vec.reset(seed=3)
    for i, s in enumerate(singles):
        o, inf = s.reset(seed=3 + i)
        np.testing.assert_array_equal(obs[i], o)
        np.testing.assert_array_equal(info["embedding"][i], inf["embedding"])
    acts = np.random.default_rng(0).integers(0, 18, size=(120, n))
    for t, a in enumerate(acts):
        if t == 60:
            twin = AtariVectorEnv(n, "montezuma")
            twin.load_state_dict(from_bytes(to_bytes(vec.state_dict()), "env"))
        obs, rew, term, trunc, info = vec.step(a)
        if t >= 60:
            tw = twin.step(a)
            for x, y in zip((obs, rew, term, trunc), tw[:4], strict=True):
                np.testing.assert_array_equal(x, y)
            np.testing.assert_array_equal(info["embedding"], tw[4]["embedding"])
        for i, s in enumerate(singles):
            o, r, te, tr, inf = s.step(a[i])
            assert r == rew[i] and te == term[i] and tr == trunc[i]
            if te or tr:
                o, inf = s.reset()
            np.testing.assert_array_equal(obs[i], o)


def test_time_limit_is_4500_agent_steps():
    assert TIME_LIMIT == 4500
    env = AtariEnv("venture")
    env.reset(seed=0)
    env._g.t = TIME_LIMIT - 1
    _, _, term, trunc, _ = env.step(NOOP)
    assert trunc and not term


def test_tasks_defaults_and_a_smoke_run_through_the_cli(tmp_path):
    import tasks
    from hdtsil.buffer.schedules import StepSchedule
    from hdtsil.cli.train import main

    assert tasks.get("montezuma").family == "atari"
    assert tasks.get("pitfall-sticky").family == "atari_sticky"
    a = tasks.default_config("montezuma", "dtsil").agent
    assert a.imitation.part_len == a.imitation.lookahead == 20 and a.buffer.top_k == 10
    assert a.imitation.reward_fn == "atari" and a.net.encoder == "cnn" and a.ppo.lr == 2.5e-4
    s = tasks.default_config("venture-sticky", "dtsil").agent.buffer.schedule
    assert s == StepSchedule(0.875) and s(0.87) == 0.0 and s(0.875) == 1.0
    out = tmp_path / "mr"
    args = ["--tasks", "montezuma", "--steps", "64", "--out", str(out), "--no-progress",
            "--tensorboard", "false", "--set", "ppo.minibatches=2", "--set", "ppo.num_envs=2",
            "--set", "ppo.num_steps=16",
            "--set", "net.hidden_size=32", "--set", "net.attention_units=32",
            "--set", "net.cnn_units=32"]  # fmt: skip
    assert main(args) == 0
    assert a.net.cnn_dtype == "auto"
    assert json.loads((out / "config.json").read_text())["agent"]["net"]["cnn_dtype"] == "auto"
    # A resume may change the CNN's arithmetic; the run's config.json records it.
    resume = ["--out", str(out), "--resume", "--steps", "96", "--no-progress"]
    assert main([*resume, "--set", "net.cnn_dtype=float32"]) == 0
    assert json.loads((out / "config.json").read_text())["agent"]["net"]["cnn_dtype"] == "float32"
    from hdtsil.agents.flat import FlatDTSIL

    assert FlatDTSIL.resume(out).net.encoder.compute_dtype == "float32"  # the checkpoint's
    header = (out / "metrics.csv").read_text().splitlines()[0].split(",")
    assert header[-2:] == ["rooms_visited", "cells_per_room"]

"""The Apple-Gold goal plane (task option ``goal_plane``): a fourth channel marking the
episode's gold, in the scalar and the vector env, final frames included; a flat PPO trains on it."""

from __future__ import annotations

import numpy as np
import pytest

import tasks
from hdtsil import FlatDTSIL
from hdtsil.config import apply_overrides
from tasks import default_config
from tests.hdtsil.test_agents import SMALL


def _plane_cells(frame: np.ndarray, scale: int) -> list[tuple[int, int]]:
    on = frame[::scale, ::scale, 3] == 255
    return [tuple(int(v) for v in rc) for rc in np.argwhere(on)]


def test_scalar_env_plane_marks_the_gold_and_keeps_the_rgb():
    spec = tasks.resolve("train12")
    env = spec.make_env(obs_type="rgb", rgb_scale=2, goal_plane=True)
    plain = spec.make_env(obs_type="rgb", rgb_scale=2)
    assert env.observation_space.shape == (26, 34, 4)
    for seed in range(4):
        obs, info = env.reset(seed=seed)
        ref, _ = plain.reset(seed=seed)
        assert env.observation_space.contains(obs)
        np.testing.assert_array_equal(obs[..., :3], ref)
        assert _plane_cells(obs, 2) == [tuple(info["gold_cell"].tolist())]
        assert (obs[..., 3] == 255).sum() == 4  # one cell of 2 x 2 pixels
        obs, *_ = env.step(4)
        assert _plane_cells(obs, 2) == [tuple(info["gold_cell"].tolist())]


def test_vector_env_plane_follows_each_episode_and_its_final_frame():
    spec = tasks.resolve("train12")
    env = spec.make_vector_env(3, obs_type="rgb", goal_plane=True)
    plain = spec.make_vector_env(3, obs_type="rgb")
    assert env.single_observation_space.shape == (13, 17, 4)
    obs, info = env.reset(seed=5)
    ref, _ = plain.reset(seed=5)
    gold = info["gold_cell"].copy()
    rng = np.random.default_rng(0)
    ended_seen = 0
    for _ in range(120):
        a = rng.integers(0, 5, size=3)
        obs, _, term, trunc, info = env.step(a)
        ref, *_ = plain.step(a)
        np.testing.assert_array_equal(obs[..., :3], ref)
        done = np.logical_or(term, trunc)
        for i in range(3):
            assert _plane_cells(obs[i], 1) == [tuple(info["gold_cell"][i].tolist())]
            if done[i]:  # the final frame shows the ended episode's gold
                assert _plane_cells(info["final_obs"][i], 1) == [tuple(gold[i].tolist())]
                ended_seen += 1
        gold = info["gold_cell"].copy()
    assert ended_seen >= 3
    with pytest.raises(ValueError, match="obs_type='rgb'"):
        spec.make_vector_env(2, goal_plane=True)


def test_flat_ppo_trains_on_the_goal_plane():
    cfg = apply_overrides(
        default_config("train12", "ppo"),
        [*SMALL, "task.obs_type=rgb", "task.goal_plane=true", "net.encoder=cnn",
         "net.cnn_dtype=float32"],
    )  # fmt: skip
    agent = FlatDTSIL("train12", cfg)
    m = agent.iterate()
    assert np.isfinite(m.policy_loss) and m.env_steps > 0

"""A task added from outside the package plugs into every agent through the seams.

The corridor below is the whole of a new task: a native numpy vector env keeping
docs/interfaces.md (same-step autoreset, the info keys), and one ``TaskSpec`` declaring its
embedding, its options and its time limit. Nothing in hdtsil/ is changed for it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.vector import VectorEnv

import tasks
from hdtsil import FlatDTSIL
from hdtsil.config import apply_overrides, default_config
from hdtsil.embedding import EmbeddingSpec
from hdtsil.state.plain import StateError


class CorridorVectorEnv(VectorEnv):
    """N corridors of ``length`` cells: action 1 moves right, 0 left; +1 at the right end
    (terminal); truncated after ``2 * length`` steps. Embedding: (position / length,)."""

    def __init__(self, num_envs: int, length: int = 6) -> None:
        self.num_envs, self.length = num_envs, length
        self.single_action_space = spaces.Discrete(2)
        self.single_observation_space = spaces.Box(0.0, 1.0, (1,), np.float32)
        self.pos = np.zeros(num_envs, dtype=np.int64)
        self.t = np.zeros(num_envs, dtype=np.int64)

    def _obs(self) -> np.ndarray:
        return (self.pos / self.length).astype(np.float32)[:, None]

    def reset(self, *, seed=None, options=None):
        self.pos[:], self.t[:] = 0, 0
        return self._obs(), {"embedding": self._obs()}

    def step(self, actions):
        self.pos = np.clip(self.pos + np.where(actions == 1, 1, -1), 0, self.length - 1)
        self.t += 1
        terminated = self.pos == self.length - 1
        truncated = ~terminated & (self.t >= 2 * self.length)
        final = self._obs()
        done = terminated | truncated
        self.pos[done], self.t[done] = 0, 0
        obs = self._obs()
        info = {"embedding": obs, "final_embedding": final, "final_obs": final}
        return obs, terminated.astype(np.float64), terminated, truncated, info


CORRIDOR = tasks.TaskSpec(
    name="corridor_test",
    description="a corridor of 6 cells, +1 at its right end",
    family="corridor",
    embedding_spec=EmbeddingSpec(dim=1, location_dims=(0,), delta=1 / 6),
    env_factory=lambda **kw: None,
    vector_env_factory=lambda n, length=6: CorridorVectorEnv(n, length),
    options=(tasks.TaskOption("length", int, 6, "cells in the corridor", low=2),),
    time_limit_terminal=False,
)


@pytest.mark.parametrize("algo", ["dtsil", "ppo_exp", "dtra"])
def test_a_new_task_trains_every_method_without_a_change_in_hdtsil(algo):
    cfg = apply_overrides(
        default_config(CORRIDOR.name, algo, family=CORRIDOR.family),
        [
            "ppo.num_envs=4",
            "ppo.num_steps=16",
            "sl.min_demos=1",
            "task.length=5",
            "tensorboard=false",
            "progress=false",
        ],
    )
    agent = FlatDTSIL(CORRIDOR, cfg)  # a task object: no registration needed
    assert agent.collector.env.length == 5
    # The task's time limit is not terminal: truncation is bootstrapped by default.
    assert agent.config.agent.ppo.bootstrap_truncated
    assert agent.collector.bootstrap_truncated == agent.algo.learns
    terminal = default_config("x", algo, family="corridor", time_limit_terminal=True)
    assert not terminal.agent.ppo.bootstrap_truncated
    rows = agent.train(512)
    assert rows[-1].num_cells == 5  # every cell of the corridor reached and stored
    assert rows[-1].best_reward == 1.0 and math.isfinite(rows[-1].avg_reward)
    res = agent.evaluate(num_episodes=4)
    assert res.returns.shape == (4,) and (res.structure == -1).all()


def test_a_run_directory_needs_an_env_that_gives_its_state(tmp_path):
    """Checkpoints hold plain data: an env without state_dict() is refused when training into
    a run directory starts, naming the env, before any step is taken."""
    cfg = apply_overrides(
        default_config(CORRIDOR.name, "dtsil", family=CORRIDOR.family),
        ["ppo.num_envs=4", "ppo.num_steps=16", "tensorboard=false", "progress=false"],
    )
    agent = FlatDTSIL(CORRIDOR, cfg)
    with pytest.raises(StateError, match="cannot be checkpointed: CorridorVectorEnv has no "):
        agent.train(512, run_dir=tmp_path / "run")
    assert agent.env_steps == 0

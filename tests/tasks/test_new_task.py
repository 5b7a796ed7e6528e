"""A task family added from outside hdtsil plugs into every agent through the seams.

This file is the whole of a new family, as its module ``tasks/<family>.py`` would be
(docs/tasks.md, "Adding a task family"): a native numpy vector env keeping
docs/interfaces.md, the family's agent presets and imitation-reward transform, and its
``TaskSpec``, registered on import. Nothing in hdtsil/ is changed for it.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.vector import VectorEnv

import tasks
from hdtsil import FlatDTSIL
from hdtsil.cli.train import build_parser, main, resolve
from hdtsil.collect.build import make_follower
from hdtsil.config import (
    AgentConfig,
    ConfigError,
    apply_overrides,
    default_config_for,
    generic_agent_config,
)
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


def presets(algo: str) -> AgentConfig:
    """The family's agent defaults: the generic agent with 4 envs x 16 steps, SL from the
    first stored trajectory."""
    base = generic_agent_config(algo)
    return replace(
        base,
        ppo=replace(base.ppo, num_envs=4, num_steps=16),
        sl=replace(base.sl, min_demos=1),
    )


def halved(rewards: np.ndarray) -> np.ndarray:
    """The family's f(r) of Eq. 1 (``imitation.reward_fn = "halved"``)."""
    return 0.5 * np.asarray(rewards, dtype=np.float64)


CORRIDOR = tasks.register(
    tasks.TaskSpec(
        name="corridor_test",
        description="a corridor of 6 cells, +1 at its right end",
        family="corridor",
        embedding_spec=EmbeddingSpec(dim=1, location_dims=(0,), delta=1 / 6),
        env_factory=lambda **kw: None,
        vector_env_factory=lambda n, length=6: CorridorVectorEnv(n, length),
        options=(tasks.TaskOption("length", int, 6, "cells in the corridor", low=2),),
        time_limit_terminal=False,
        presets=presets,
        imitation_rewards=(("halved", halved),),
    )
)
"""The family's one task, registered when the module is imported (as tasks/__init__.py
imports every module of ``tasks.FAMILIES``)."""


@pytest.mark.parametrize("algo", ["dtsil", "ppo_exp", "dtra"])
def test_a_new_task_trains_every_method_without_a_change_in_hdtsil(algo):
    cfg = apply_overrides(
        default_config_for(CORRIDOR, algo),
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
    terminal = default_config_for(replace(CORRIDOR, time_limit_terminal=True), algo)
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
        default_config_for(CORRIDOR, "dtsil"),
        ["ppo.num_envs=4", "ppo.num_steps=16", "tensorboard=false", "progress=false"],
    )
    agent = FlatDTSIL(CORRIDOR, cfg)
    with pytest.raises(StateError, match="cannot be checkpointed: CorridorVectorEnv has no "):
        agent.train(512, run_dir=tmp_path / "run")
    assert agent.env_steps == 0


@pytest.mark.parametrize("algo", ["dtsil", "ppo", "dtra"])
def test_the_family_presets_are_the_tasks_defaults(algo):
    """By name or by object, the defaults of the family's task are its presets (with the
    truncation bootstrap its time limit asks for), and an agent built without a config uses
    them."""
    assert tasks.resolve("corridor_test") is CORRIDOR
    cfg = tasks.default_config("corridor_test", algo)
    assert cfg == tasks.default_config(CORRIDOR, algo) == default_config_for(CORRIDOR, algo)
    assert cfg.task == "corridor_test" and cfg.agent.algo == algo
    assert cfg.agent == replace(
        presets(algo), ppo=replace(presets(algo).ppo, bootstrap_truncated=True)
    )
    assert (cfg.agent.ppo.num_envs, cfg.agent.ppo.num_steps, cfg.agent.sl.min_demos) == (4, 16, 1)
    assert FlatDTSIL("corridor_test", algo=algo).config.agent == cfg.agent
    # a task without presets gets the generic agent
    bare = default_config_for(replace(CORRIDOR, presets=None), algo)
    assert bare.agent == replace(
        generic_agent_config(algo),
        ppo=replace(generic_agent_config(algo).ppo, bootstrap_truncated=True),
    )


def test_the_family_imitation_reward_is_used_by_name():
    cfg = apply_overrides(tasks.default_config(CORRIDOR), ["imitation.reward_fn=halved"])
    follower = make_follower(CORRIDOR, CORRIDOR.embedding_spec, cfg.agent, 2)
    assert follower.reward_fn is halved
    agent = FlatDTSIL(CORRIDOR, cfg)
    assert agent.collector.demos.follower.reward_fn is halved
    # a name the task does not offer: refused when the agent is built, naming what it offers
    for task, name in ((CORRIDOR, "atari"), (tasks.resolve("apple_gold"), "halved")):
        bad = apply_overrides(tasks.default_config(task), [f"imitation.reward_fn={name}"])
        with pytest.raises(ConfigError, match=f"no imitation reward '{name}'.*its: identity"):
            FlatDTSIL(task, bad)


def test_the_command_line_finds_the_registered_family(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["--tasks", "corridor_test", "--algo", "ppo", "--steps", "64", "--out", str(out),
            "--no-progress", "--tensorboard", "false", "--set", "task.length=4"]  # fmt: skip
    cfg, spec, run_dir = resolve(build_parser().parse_args(argv))
    assert spec is CORRIDOR and run_dir == out and cfg.task_options == {"length": 4}
    assert cfg.agent == tasks.default_config("corridor_test", "ppo").agent
    with pytest.raises(SystemExit) as stop:  # built and started; its env keeps no state
        main(argv)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "ppo on corridor_test" in err
    assert "CorridorVectorEnv has no state_dict()" in err

"""SVPG as a flat method: K policies on blocks of envs, per-policy records, exact resume."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evaluation.trajectories import _policy_buffers, plot_run_trajectories, plot_trajectories
from hdtsil.agents.flat import FlatDTSIL
from hdtsil.config import ConfigError
from hdtsil.nets.ensemble import PolicyEnsemble
from tests.hdtsil.test_agents import save_load_continues_exactly, small_config


def test_k_policies_act_and_are_recorded_apart():
    agent = FlatDTSIL("apple_gold", small_config("svpg", "total_steps=1024"))
    assert isinstance(agent.net, PolicyEnsemble) and agent.net.size == 2
    rows = agent.train()
    last = rows[-1]
    members = agent.members
    assert members is not None
    assert agent.extra_columns == (
        "p0_avg_reward", "p0_best_reward", "p0_cells",
        "p1_avg_reward", "p1_best_reward", "p1_cells",
    )  # fmt: skip
    # every episode went to exactly one member, the one whose block of envs ran it
    assert sum(w.episodes for w in members.windows) == last.episodes
    for w, b in zip(members.windows, members.buffers, strict=True):
        assert 0 < b.stats().num_episodes <= w.episodes
    for k in range(2):
        cells = last.extra[f"p{k}_cells"]
        assert 0 < cells <= last.num_cells
        assert last.extra[f"p{k}_best_reward"] <= last.best_reward
    assert max(last.extra["p0_best_reward"], last.extra["p1_best_reward"]) == last.best_reward
    # the members started apart and stay distinct policies
    a, b = (np.concatenate([p.detach().numpy().ravel() for p in m.parameters()])
            for m in agent.net.members)  # fmt: skip
    assert not np.array_equal(a, b)
    assert all(math.isfinite(r.policy_loss) for r in rows)


def test_save_load_continues_exactly(tmp_path):
    _, b, _ = save_load_continues_exactly(small_config("svpg", "total_steps=1024"), tmp_path, 256)
    assert b.members is not None and sum(w.episodes for w in b.members.windows) > 0


def test_snapshots_hold_each_policys_buffer(tmp_path):
    agent = FlatDTSIL("apple_gold", small_config("svpg", "total_steps=512", "snapshot_every=512"))
    agent.train(run_dir=tmp_path / "run")
    names = sorted(p.name for p in (tmp_path / "run" / "snapshots").iterdir())
    assert names == ["buffer_512", "buffer_p0_512", "buffer_p1_512"]


def test_bad_settings_are_refused():
    with pytest.raises(ConfigError, match=r"multiple of agent\.svpg\.policies \(3\)"):
        FlatDTSIL("apple_gold", small_config("svpg", "svpg.policies=3"))
    with pytest.raises(ConfigError, match="collects in one process"):
        FlatDTSIL("apple_gold", small_config("svpg", "collectors=2"))
    with pytest.raises(ConfigError, match="temperature"):
        small_config("svpg", "svpg.temperature=0")


def test_the_snapshot_picture_colours_each_policy(tmp_path):
    run = tmp_path / "run"
    agent = FlatDTSIL("apple_gold", small_config("svpg", "total_steps=512", "snapshot_every=512"))
    agent.train(run_dir=run)
    assert [p.name for p in _policy_buffers(run, 512)] == ["buffer_p0_512", "buffer_p1_512"]
    out = plot_run_trajectories(run, tmp_path / "f17.png", limit=8, snapshot=512)
    assert out.read_bytes()[:4] == b"\x89PNG"
    demos = [e.demo for e in agent.buffer.entries()][:3]
    with pytest.raises(ValueError, match="2 groups for 3 trajectories"):
        plot_trajectories(demos, (0, 1), tmp_path / "x.png", groups=[0, 1])

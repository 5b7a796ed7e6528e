"""The core seams: imports, run driver, task options, truncation, network inputs, evaluation."""

from __future__ import annotations

import csv
import json
import math
import os
import pkgutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import hdtsil
import tasks
from hdtsil.agents import driver
from hdtsil.agents.flat import FlatDTSIL
from hdtsil.buffer import BufferConfig, TrajectoryBuffer
from hdtsil.cli.train import main
from hdtsil.collect.build import build_collector
from hdtsil.collect.imitation import DemoFollower
from hdtsil.config import ConfigError, RunConfig, apply_overrides, load_json
from hdtsil.config.algos import algo_spec
from hdtsil.embedding import EmbeddingSpec
from hdtsil.nets import NetConfig, TrajectoryPolicy
from hdtsil.state.metrics import METRIC_NAMES, Metrics
from tasks import default_config
from tests.hdtsil.test_agents import SMALL as AGENT_SMALL

ROOT = Path(__file__).resolve().parents[2]

# The small agent of the agent tests (their sil.* settings do not matter here).
SMALL = [s for s in AGENT_SMALL if not s.startswith("sil.")]


def small(task: str = "apple_gold", algo: str = "dtsil", *extra: str) -> RunConfig:
    return apply_overrides(default_config(task, algo), [*SMALL, *extra])


# ----------------------------------------------------------------------------- imports


def _modules() -> list[str]:
    names = []
    for pkg in ("hdtsil", "tasks", "maze_generator", "evaluation"):
        mod = __import__(pkg)
        names.append(pkg)
        for info in pkgutil.walk_packages(mod.__path__, prefix=f"{pkg}."):
            if info.name.endswith("__main__"):
                continue
            names.append(info.name)
    return names


_FORK_IMPORTER = r"""
import importlib, json, os, sys
import numpy, torch, gymnasium  # third-party only: no project module is imported here
names = json.loads(sys.stdin.read())
bad = []
for name in names:
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # a child with no project module loaded: the module must import on its own
        os.close(r)
        try:
            importlib.import_module(name)
            msg = ""
        except BaseException as exc:
            msg = f"{type(exc).__name__}: {exc}"
        os.write(w, msg.encode()[:4000])
        os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        msg = f.read().decode()
    _, status = os.waitpid(pid, 0)
    if msg or status:
        bad.append([name, msg or f"child exit status {status}"])
print(json.dumps(bad))
"""


def test_every_module_imports_on_its_own_in_a_fresh_interpreter():
    """No import cycles or hidden import-order dependencies: each project module, imported
    first (no other project module loaded), imports cleanly. Two interpreters with only the
    third-party libraries loaded fork one child per module (so the heavy libraries are
    imported twice, not once per module)."""
    modules = _modules()
    assert "hdtsil.collect.collector" in modules and "hdtsil.collect.control" in modules
    halves = [modules[0::2], modules[1::2]]
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _FORK_IMPORTER],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )  # fmt: skip
        for _ in halves
    ]
    bad = []
    for proc, names in zip(procs, halves, strict=True):
        out, err = proc.communicate(json.dumps(names), timeout=600)
        assert proc.returncode == 0, err
        bad += json.loads(out)
    assert not bad, bad


def test_the_import_check_sees_a_module_that_fails_on_its_own(tmp_path):
    """The forking importer reports a module that raises on import (the check can fail)."""
    (tmp_path / "broken_mod.py").write_text("import hdtsil\nraise ImportError('on its own')\n")
    proc = subprocess.run(
        [sys.executable, "-c", _FORK_IMPORTER], input=json.dumps(["broken_mod", "json"]),
        capture_output=True, text=True, cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}"},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == [["broken_mod", "ImportError: on its own"]]


# ----------------------------------------------------------------------------- run driver


class CountingAgent:
    """A minimal agent keeping the driver's protocol, with a column of its own."""

    extra_columns = ("level",)

    def __init__(self, cfg: RunConfig) -> None:
        self.config = cfg
        self.env_steps = 0
        self.updates = 0
        self.saved: list[int] = []

    def iterate(self) -> Metrics:
        self.env_steps += self.config.agent.batch_size
        self.updates += 1
        nan = math.nan
        values = {name: nan for name in METRIC_NAMES}
        values.update(env_steps=self.env_steps, updates=self.updates, episodes=0)
        return Metrics(**values, extra={"level": float(self.updates) / 2})

    def save_run(self, run_dir) -> None:
        self.saved.append(self.env_steps)

    def evaluate(self, *args, **kwargs):
        return None


def test_the_driver_runs_any_agent_with_its_own_columns(tmp_path):
    cfg = small("apple_gold", "dtsil", "checkpoint_every=128")  # batch 64
    agent = CountingAgent(cfg)
    assert isinstance(agent, driver.Agent)
    rows = driver.train(agent, 320, run_dir=tmp_path)
    assert len(rows) == 5 and agent.env_steps == 320
    assert agent.saved == [128, 256, 320]  # cadence, then the exit checkpoint
    with (tmp_path / "metrics.csv").open() as f:
        table = list(csv.reader(f))
    assert table[0] == [*METRIC_NAMES, "level"]
    assert [float(r[-1]) for r in table[1:]] == [0.5, 1.0, 1.5, 2.0, 2.5]
    assert load_json((tmp_path / "config.json").read_text()).total_steps == cfg.total_steps
    # Resume after step 128: the later rows go, the header is checked.
    again = CountingAgent(cfg)
    again.env_steps, again.updates = 128, 2
    driver.train(again, 64, run_dir=tmp_path)
    with (tmp_path / "metrics.csv").open() as f:
        steps = [int(r[0]) for r in list(csv.reader(f))[1:]]
    assert steps == [64, 128, 192]
    other = CountingAgent(cfg)
    other.extra_columns = ("other",)
    other.env_steps = 64
    with pytest.raises(ValueError, match="header does not match"):
        driver.train(other, 64, run_dir=tmp_path)


# ----------------------------------------------------------------------------- task options


def test_task_options_are_declared_checked_and_reach_the_env(tmp_path, capsys):
    spec = tasks.get("apple_gold")
    assert {o.name for o in spec.options} >= {"obs_type", "sticky_prob", "start_anywhere"}
    assert spec.check_options({"sticky_prob": "0.25", "start_anywhere": "true"}) == {
        "sticky_prob": 0.25,
        "start_anywhere": True,
    }
    with pytest.raises(tasks.TaskOptionError, match="has no option 'sticky'"):
        spec.check_options({"sticky": 1})
    with pytest.raises(tasks.TaskOptionError, match="obs_type must be one of"):
        spec.check_options({"obs_type": "pixels"})
    cfg = small("apple_gold", "ppo", "task.obs_type=rgb", "task.sticky_prob=0.25")
    assert cfg.task_options == {"obs_type": "rgb", "sticky_prob": "0.25"}
    agent = FlatDTSIL(spec, replace(cfg, agent=replace(cfg.agent, net=NetConfig(encoder="cnn"))))
    assert agent.config.task_options == {"obs_type": "rgb", "sticky_prob": 0.25}
    env = agent.collector.env
    assert env.obs_type == "rgb" and env.sticky_prob == 0.25
    assert env.single_observation_space.shape == (13, 17, 3)
    agent.train(256)  # the CNN encoder acts on the 13x17 maps (episodes end by step 45)
    assert agent.collector.recorder.obs is not None
    assert agent.buffer.stats().num_obs_steps > 0
    # Observations are kept in episodes only where the buffer keeps them.
    lean = replace(
        agent.config, agent=replace(agent.config.agent, buffer=BufferConfig(store_obs=False))
    )
    agent = FlatDTSIL(spec, lean)
    agent.train(256)
    assert agent.collector.obs_input and agent.collector.recorder.obs is None
    assert agent.buffer.stats().num_obs_steps == 0
    with pytest.raises(ConfigError, match="no option 'nope'"):
        FlatDTSIL(spec, small("apple_gold", "ppo", "task.nope=1"))
    # The command line: one line naming the option, exit 2, nothing written.
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        main(["--out", str(out), "--set", "task.sticky_prob=1.5", "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "option sticky_prob must be <= 1" in err and len(err.strip().splitlines()) == 1
    assert not (out / "config.json").exists()


def test_cli_records_checked_task_options_in_config_json(tmp_path):
    out = tmp_path / "run"
    args = ["--out", str(out), "--steps", "64", "--no-progress", "--tensorboard", "false"]
    sets = [f"--set={s}" for s in SMALL if not s.startswith(("tensorboard", "progress"))]
    assert main([*args, *sets, "--set", "task.start_anywhere=yes"]) == 0
    cfg = load_json((out / "config.json").read_text())
    assert cfg.task_options == {"start_anywhere": True}


# ----------------------------------------------------------------------------- truncation


def _collector(bootstrap: bool, num_steps: int = 100):
    task = tasks.get("apple_gold_fixed")
    spec = task.embedding_spec
    env = task.make_vector_env(3)
    policy = TrajectoryPolicy(
        spec.dim, env.single_action_space, config=NetConfig(use_demo=False), seed=1
    )
    buffer = TrajectoryBuffer(spec, BufferConfig(), seed=0)
    return build_collector(
        env,
        spec,
        algo_spec("ppo"),
        buffer,
        policy,
        None,
        num_steps,
        bootstrap_truncated=bootstrap,
        env_seed=5,
        action_seed=6,
    )


def test_truncated_steps_carry_the_value_of_the_state_they_reached():
    col = _collector(True)
    policy = col.controller.policy
    seen = []
    real_value = policy.value

    def spy(obs, emb, demo, mask, reset, h):
        out = real_value(obs, emb, demo, mask, reset, h)
        seen.append((emb.copy(), h.clone(), out.clone()))
        return out

    policy.value = spy
    r = col.collect(0.0).rollout
    cut = r.truncated & ~r.terminated
    assert cut.any(), "no episode reached the 45-step limit"
    assert r.final_values is not None and np.all(r.final_values[~cut] == 0.0)
    # Each bootstrap value is V(final embedding, h after the step): recompute one.
    t, i = map(int, np.argwhere(cut)[0])
    emb, h, out = seen[0]
    np.testing.assert_allclose(r.final_values[t, i], out[i].item(), rtol=1e-6)
    np.testing.assert_allclose(
        real_value(None, emb[i : i + 1], None, None, np.zeros(1, bool), h[i : i + 1]).item(),
        r.final_values[t, i],
        rtol=1e-5,
    )
    # And GAE bootstraps from them instead of treating the cut as an end.
    from hdtsil.agents.learner import rollout_batch

    with_b = rollout_batch(r, 0.99, 0.95).advantages.numpy()
    without = rollout_batch(r._replace(final_values=None), 0.99, 0.95).advantages.numpy()
    delta = with_b[t, i] - without[t, i]
    np.testing.assert_allclose(delta, 0.99 * r.final_values[t, i], rtol=1e-4, atol=1e-6)


def test_apple_gold_keeps_truncation_terminal_as_the_release():
    assert tasks.get("apple_gold").time_limit_terminal
    assert not default_config("apple_gold").agent.ppo.bootstrap_truncated
    r = _collector(False).collect(0.0).rollout
    assert r.final_values is None


# ----------------------------------------------------------------------------- net inputs


def test_the_network_sees_the_declared_dims_scaled():
    spec = EmbeddingSpec(dim=4, location_dims=(0, 1), net_dims=(0, 1, 2), net_scale=(1, 1, 0.1))
    assert spec == EmbeddingSpec(dim=4, location_dims=(0, 1))  # cells unchanged
    space = tasks.get("train12").make_vector_env(1).single_action_space
    pol = TrajectoryPolicy(4, space, seed=0, input_dims=spec.net_dims, input_scale=spec.net_scale)
    ref = TrajectoryPolicy(3, space, seed=0)
    ref.load_state_dict(pol.state_dict())
    assert pol.embed.in_features == 3
    e = torch.rand(5, 2, 4)
    d = torch.rand(5, 2, 11, 4)
    m = torch.ones(5, 2, 11, dtype=torch.bool)
    reset = torch.zeros(5, 2, dtype=torch.bool)
    h0 = torch.zeros(2, pol.hidden_size)
    out = pol(None, e, d, m, reset, h0)
    scale = torch.tensor([1.0, 1.0, 0.1])
    want = ref(None, e[..., :3] * scale, d[..., :3] * scale, m, reset, h0)
    torch.testing.assert_close(out.value, want.value)
    # The structure id (dim 3) does not reach the network at all.
    e2, d2 = e.clone(), d.clone()
    e2[..., 3] += 7
    d2[..., 3] += 7
    torch.testing.assert_close(pol(None, e2, d2, m, reset, h0).value, out.value)
    with pytest.raises(ValueError, match="net_dims"):
        EmbeddingSpec(dim=3, net_dims=(0, 3))


def test_suite_agents_do_not_feed_the_structure_id():
    agent = FlatDTSIL("train12", small("train12", "dtsil"))
    assert agent.net.input_dims == (0, 1, 2)
    assert agent.net.embed.in_features == 3


# ----------------------------------------------------------------------------- evaluation


def test_evaluation_runs_a_fixed_number_of_episodes_per_env_and_leaves_training_alone():
    agent = FlatDTSIL("train12", small("train12", "dtsil"))
    agent.train(256)
    before = agent.buffer.to_bytes()
    res = agent.evaluate(num_episodes=12)
    assert agent.buffer.to_bytes() == before
    # 12 episodes over 4 envs: 3 each, in env order; ids are train12's global ones.
    assert res.returns.shape == (12,) and res.lengths.shape == (12,)
    assert set(res.structure.tolist()) <= set(range(12))
    again = agent.evaluate(num_episodes=12)
    np.testing.assert_array_equal(res.returns, again.returns)
    # Zero-shot on the held-out suite: its own global ids 12-17, per structure.
    test = agent.evaluate(num_episodes=8, task=tasks.get("test6"))
    assert set(test.structure.tolist()) <= set(range(12, 18))
    groups = test.per_structure()
    assert sum(len(v) for v in groups.values()) == 8
    with pytest.raises(ValueError, match="3-dim embeddings"):
        agent.evaluate(num_episodes=4, task="apple_gold")


def test_evaluation_does_not_favour_short_episodes():
    """A policy whose episodes are short in some envs and long in others: every env
    contributes the same number of episodes (the old first-k-to-finish rule took mostly short
    ones)."""
    agent = FlatDTSIL("apple_gold", small("apple_gold", "ppo"))
    res = agent.evaluate(num_episodes=8)
    assert res.returns.shape == (8,)
    assert agent.evaluate(num_episodes=7).returns.shape == (7,)  # 7 envs of 1 (7 is prime)


# ----------------------------------------------------------------------------- device


def test_device_is_a_checked_config_field():
    assert default_config("apple_gold").device == "cpu"
    with pytest.raises(ConfigError, match="device"):
        apply_overrides(default_config("apple_gold"), ["device=gpu0"])
    agent = FlatDTSIL("apple_gold", small("apple_gold", "ppo", "device=cpu"))
    assert agent.net.device == torch.device("cpu")


def test_public_surface():
    assert hdtsil.FlatDTSIL is FlatDTSIL
    from hdtsil.agents import AGENTS, agent_class

    assert agent_class("dtsil") is FlatDTSIL and set(AGENTS) >= {"dtsil", "ppo", "dtra"}
    # A DemoFollower for a collector needs no agent: the components stand alone.
    DemoFollower(tasks.get("apple_gold").embedding_spec, 2)


def test_greedy_evaluation_takes_the_most_probable_action():
    agent = FlatDTSIL("apple_gold", small("apple_gold", "ppo"))
    assert agent.evaluate(num_episodes=4, greedy=True, seed=1).returns.shape == (4,)

    # Greedy acting draws nothing from the action generator: same env seed, same episodes,
    # whatever the action stream would have been.
    def greedy_collector(action_seed: int):
        return build_collector(
            tasks.get("apple_gold").make_vector_env(2),
            agent.spec,
            agent.algo,
            TrajectoryBuffer(agent.spec, BufferConfig(), seed=0),
            agent.net,
            None,
            32,
            env_seed=3,
            action_seed=action_seed,
            deterministic=True,
        )

    col, col2 = greedy_collector(4), greedy_collector(99)
    np.testing.assert_array_equal(col.collect().rollout.actions, col2.collect().rollout.actions)


def test_cell_size_option_sets_the_runs_cells_and_never_reaches_the_env(tmp_path):
    """``--set task.cell_size=0.1`` (Appendix E.2): the agent's spec, its buffer and its
    imitation reward use cells of 0.1 of the normalised location; the env factories never see
    the option; 0 keeps one grid square."""
    task = tasks.registry.get("apple_gold")
    assert task.embedding_for({}) == task.embedding_spec
    assert task.embedding_for({"cell_size": "0"}) == task.embedding_spec
    assert task.embedding_for({"cell_size": "0.12"}).delta == (0.12, 0.12)
    assert task.env_options({"cell_size": "0.1", "sticky_prob": "0.2"}) == {"sticky_prob": 0.2}
    with pytest.raises(tasks.registry.TaskOptionError, match="cell_size must be <= 1"):
        task.check_options({"cell_size": "2"})
    cfg = apply_overrides(
        default_config("apple_gold", "dtsil"),
        ["ppo.num_envs=4", "ppo.num_steps=16", "task.cell_size=0.1", "progress=false",
         "tensorboard=false"],
    )  # fmt: skip
    agent = FlatDTSIL("apple_gold", cfg)
    assert agent.spec.delta == (0.1, 0.1) and agent.buffer.spec.delta == (0.1, 0.1)
    agent.train(256, run_dir=tmp_path / "run")
    entries = list(agent.buffer.entries())
    ends = np.stack([e.demo.embeddings[-1] for e in entries])
    assert [e.key for e in entries] == [tuple(k) for k in agent.spec.cell_keys(ends).tolist()]
    seen = np.concatenate([e.demo.embeddings for e in entries])
    squares = {tuple(k) for k in task.embedding_spec.cell_keys(seen).tolist()}
    cells = {tuple(k) for k in agent.spec.cell_keys(seen).tolist()}
    assert len(cells) < len(squares)  # coarser cells: several squares share one
    resumed = FlatDTSIL.resume(tmp_path / "run")
    assert resumed.spec == agent.spec


def test_room_columns_count_the_rooms_of_the_buffers_cells(tmp_path):
    """A task with a room dimension (Atari's room; here Apple-Gold's reward dimension stands
    in for it) gets ``rooms_visited`` (distinct rooms among the buffer's end cells) and
    ``cells_per_room`` columns."""
    task = replace(tasks.registry.get("apple_gold"), room_dim=2)
    cfg = apply_overrides(
        default_config("apple_gold", "dtsil"),
        ["ppo.num_envs=8", "ppo.num_steps=64", "progress=false", "tensorboard=false"],
    )
    agent = FlatDTSIL(task, cfg)
    assert agent.extra_columns == ("rooms_visited", "cells_per_room")
    rows = agent.train(2048, run_dir=tmp_path / "run")
    ends = np.stack([e.demo.embeddings[-1] for e in agent.buffer.entries()])
    rooms = len({round(float(v), 4) for v in ends[:, 2]})
    assert rooms >= 2  # apples were eaten: several reward levels
    assert rows[-1].get("rooms_visited") == rooms
    assert rows[-1].get("cells_per_room") == pytest.approx(len(agent.buffer) / rooms)
    np.testing.assert_array_equal(
        agent.buffer.end_keys(), np.array([e.key for e in agent.buffer.entries()])
    )
    header = (tmp_path / "run" / "metrics.csv").read_text().splitlines()[0].split(",")
    assert header[-2:] == ["rooms_visited", "cells_per_room"]
    assert FlatDTSIL("apple_gold", cfg).extra_columns == ()


def test_a_task_may_declare_its_default_horizon():
    from hdtsil.config import default_config_for

    task = tasks.registry.get("deepsea10")
    assert default_config_for(task).total_steps == RunConfig().total_steps
    short = replace(task, default_steps=123_456)
    cfg = default_config_for(short, "ppo")
    assert cfg.total_steps == 123_456 and cfg.agent.algo == "ppo"
    assert FlatDTSIL(short).config.total_steps == 123_456
    assert FlatDTSIL(short, total_steps=1000).config.total_steps == 1000

"""``buffer.seed_dataset`` and the export command without LeRobot (the default environment).

The LeRobot side itself (writing and reading datasets) is tested in tests/lerobot, in the
LeRobot environment; here: the config field, the agent's one-time seeding hook, resuming
without reading the dataset again, and the clear error where LeRobot is absent.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hdtsil.agents import FlatDTSIL
from hdtsil.agents.base import AgentBase
from hdtsil.buffer import BufferConfig, Episode
from hdtsil.config import apply_overrides, load_json
from tests.hdtsil.test_agents import small_config

ROOT = Path(__file__).resolve().parents[2]
HAS_LEROBOT = importlib.util.find_spec("lerobot") is not None


def test_seed_dataset_is_not_compared_and_kept_in_files_only_when_set():
    plain = BufferConfig()
    seeded = replace(plain, seed_dataset="/data/demos")
    assert seeded == plain  # an instruction to the agent, not a buffer setting
    assert "seed_dataset" not in plain.to_dict()
    assert seeded.to_dict()["seed_dataset"] == "/data/demos"
    assert BufferConfig.from_dict(seeded.to_dict()).seed_dataset == "/data/demos"
    with pytest.raises(ValueError, match="seed_dataset must be None or a directory path"):
        BufferConfig(seed_dataset="")


def test_the_agent_seeds_once_when_built_and_not_on_resume(monkeypatch, tmp_path):
    calls: list[str] = []
    episode = Episode(
        np.array([[0.1, 0.1, 0.0], [0.2, 0.1, 0.0], [0.3, 0.1, 1.0]], np.float32),
        np.array([1, 1]),
        np.array([0.0, 1.0], np.float32),
    )

    def fake_seed(self, dataset):
        calls.append(str(dataset))
        self.buffer.add_episodes([episode])
        return 1

    monkeypatch.setattr(AgentBase, "seed_buffer", fake_seed)
    cfg = apply_overrides(small_config("dtsil"), ["buffer.seed_dataset=/data/demos"])
    agent = FlatDTSIL("apple_gold", cfg)
    assert calls == ["/data/demos"]
    assert len(agent.buffer) >= 1 and agent.buffer.stats().best_total_reward == 1.0
    run = tmp_path / "run"
    agent.train(64, run_dir=run)
    saved = load_json((run / "config.json").read_text())
    assert saved.agent.buffer.seed_dataset == "/data/demos"
    resumed = FlatDTSIL.resume(run)
    assert calls == ["/data/demos"]  # the checkpoint holds the buffer
    assert resumed.config.agent.buffer.seed_dataset == "/data/demos"
    assert len(resumed.buffer) == len(agent.buffer)


@pytest.mark.skipif(HAS_LEROBOT, reason="LeRobot is installed here: tests/lerobot covers it")
def test_without_lerobot_export_and_seeding_say_how_to_get_it(tmp_path):
    run = tmp_path / "run"
    FlatDTSIL("apple_gold", small_config("dtsil")).train(64, run_dir=run)
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "hdtsil.cli.export",
            "lerobot",
            str(run),
            "--out",
            str(tmp_path / "d"),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert done.returncode == 2
    assert "scripts/setup_lerobot.sh" in done.stderr
    assert not (tmp_path / "d").exists()
    done = subprocess.run(
        [sys.executable, "-m", "hdtsil.train", "--tasks", "apple_gold", "--steps", "64",
         "--out", str(tmp_path / "r2"), "--set", f"buffer.seed_dataset={tmp_path / 'd'}",
         "--no-progress"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 2
    assert "scripts/setup_lerobot.sh" in done.stderr

"""Trajectory pictures from a run directory, and the evaluation CLI's errors."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.__main__ import main
from evaluation.trajectories import plot_run_trajectories, select_trajectories
from hdtsil.agents.flat import FlatDTSIL
from hdtsil.buffer import Demo
from hdtsil.config import apply_overrides, default_config
from hdtsil.log import read_metrics


def _demo(total: float, length: int) -> Demo:
    return Demo(
        embeddings=np.zeros((length + 1, 3), dtype=np.float32),
        actions=np.zeros(length, dtype=np.int64),
        rewards=np.zeros(length, dtype=np.float32),
        obs=None,
        exploit=False,
        total_reward=total,
    )


def test_select_trajectories_best_then_longest():
    demos = [_demo(1.0, 3), _demo(2.0, 1), _demo(1.0, 7), _demo(0.0, 9)]
    picked = select_trajectories(demos, 3)
    assert [(d.total_reward, d.length) for d in picked] == [(2.0, 1), (1.0, 7), (1.0, 3)]
    assert select_trajectories(demos, 0) == []


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    cfg = apply_overrides(
        default_config("apple_gold", "dtra"),
        ["ppo.num_envs=4", "ppo.num_steps=32", "tensorboard=false", "progress=false"],
    )
    FlatDTSIL("apple_gold", cfg).train(512, run_dir=out)
    return out


def test_plot_run_trajectories_writes_a_png(run_dir, tmp_path):
    out = plot_run_trajectories(run_dir, tmp_path / "t.png", limit=10)
    assert out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="has 1 structures"):
        plot_run_trajectories(run_dir, tmp_path / "u.png", maze=3)


def test_cli(run_dir, tmp_path, capsys):
    assert main(["trajectories", str(run_dir), "--out", str(tmp_path / "a.png")]) == 0
    assert main(["curves", str(run_dir), "--out", str(tmp_path / "b.svg")]) == 0
    assert (tmp_path / "b.svg").read_text().lstrip().startswith("<?xml")
    assert main(["reach", str(run_dir), "--threshold", "-100"]) == 0
    cols = read_metrics(run_dir / "metrics.csv")
    first = next(s for s, r in zip(cols["env_steps"], cols["avg_reward"], strict=True) if r == r)
    assert f"\tfirst {int(first)}\t" in capsys.readouterr().out  # first row with an episode
    assert main(["curves", str(tmp_path / "nowhere"), "--out", str(tmp_path / "c.png")]) == 2
    assert "config.json: missing" in capsys.readouterr().err
    assert (
        main(
            [
                "curves",
                str(run_dir),
                "--out",
                str(tmp_path / "d.png"),
                "--panels",
                "avg_reward,warp",
            ]
        )
        == 2
    )
    assert "no column(s) ['warp']" in capsys.readouterr().err
    assert main(["trajectories", str(tmp_path), "--out", str(tmp_path / "e.png")]) == 2

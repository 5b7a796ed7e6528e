"""Trajectory pictures from a run directory, and the evaluation CLI's errors."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.__main__ import main
from evaluation.trajectories import (
    load_panel,
    nearest_snapshot,
    plot_run_trajectories,
    plot_trajectory_grid,
    select_trajectories,
    snapshot_steps,
)
from hdtsil.agents.flat import FlatDTSIL
from hdtsil.buffer import Demo
from hdtsil.config import apply_overrides
from hdtsil.state.metrics import read_metrics
from tasks import default_config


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
        [
            "ppo.num_envs=4",
            "ppo.num_steps=32",
            "tensorboard=false",
            "progress=false",
            "snapshot_every=256",
        ],  # fmt: skip
    )
    FlatDTSIL("apple_gold", cfg).train(512, run_dir=out)
    return out


def test_plot_run_trajectories_writes_a_png(run_dir, tmp_path):
    out = plot_run_trajectories(run_dir, tmp_path / "t.png", limit=10)
    assert out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="has 1 structures"):
        plot_run_trajectories(run_dir, tmp_path / "u.png", maze=3)


def test_a_snapshot_is_drawn_by_its_steps(run_dir, tmp_path, capsys):
    assert sorted(p.name for p in (run_dir / "snapshots").iterdir()) == ["buffer_256", "buffer_512"]
    args = ["trajectories", str(run_dir), "--out", str(tmp_path / "s.png"), "--snapshot", "256"]
    assert main(args) == 0
    assert (tmp_path / "s.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(FileNotFoundError, match="buffer_300"):
        plot_run_trajectories(run_dir, tmp_path / "x.png", snapshot=300)


def test_the_grid_picks_the_nearest_snapshot_of_each_run(run_dir, tmp_path, capsys):
    assert snapshot_steps(run_dir) == [256, 512]
    assert snapshot_steps(tmp_path) == []
    assert [nearest_snapshot(run_dir, s) for s in (0, 300, 384, 400, 10_000)] == [
        256,
        256,
        256,
        512,
        512,
    ]  # fmt: skip  (384 is a tie: the earlier)
    panel = load_panel(run_dir, limit=5, snapshot=256)
    assert len(panel.demos) <= 5 and panel.groups is None and panel.grid_shape is not None
    out = plot_trajectory_grid([("a", run_dir), ("b", run_dir)], [256, 512], tmp_path / "g.png")
    assert out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="no buffer snapshot within 5% of 1000 steps"):
        plot_trajectory_grid([("a", run_dir)], [1000], tmp_path / "h.png")
    with pytest.raises(FileNotFoundError, match="no buffer snapshots"):
        nearest_snapshot(tmp_path, 256)
    args = ["trajectory-grid", f"DTRA={run_dir}", "--steps", "2.56e2", "512", "--out"]
    assert main([*args, str(tmp_path / "i.png")]) == 0
    assert (tmp_path / "i.png").read_bytes()[:4] == b"\x89PNG"
    assert main(["trajectory-grid", str(run_dir), "--steps", "256", "--out", "j.png"]) == 2
    assert "expected LABEL=RUN_DIR" in capsys.readouterr().err


def test_cli(run_dir, tmp_path, capsys):
    assert main(["trajectories", str(run_dir), "--out", str(tmp_path / "a.png")]) == 0
    assert main(["curves", str(run_dir), "--out", str(tmp_path / "b.svg")]) == 0
    assert (tmp_path / "b.svg").read_text().lstrip().startswith("<?xml")
    capsys.readouterr()
    # The run's own best avg_reward: first reached at the first row that holds it.
    cols = read_metrics(run_dir / "metrics.csv")
    best = max(r for r in cols["avg_reward"] if r == r)
    first = next(s for s, r in zip(cols["env_steps"], cols["avg_reward"], strict=True) if r == best)
    assert main(["reach", str(run_dir), "--threshold", repr(best)]) == 0
    assert f"\tfirst {int(first)}\t" in capsys.readouterr().out
    assert main(["reach", str(run_dir), "--threshold", repr(best + 1.0)]) == 0
    out = capsys.readouterr().out
    assert "\tfirst never\t" in out and "stays from never" in out and ": 0.000 of" in out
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


def test_reach_prints_first_sustained_and_stays_from_by_hand(run_dir, tmp_path, capsys):
    """A run whose metrics.csv is written by hand: every field of the reach line is exact."""
    run = tmp_path / "hand"
    run.mkdir()
    (run / "config.json").write_text((run_dir / "config.json").read_text())
    values = [1, 9, 9, 1, 9, "nan", 9, 9]  # at steps 100 .. 800
    rows = [f"{100 * (i + 1)},{v}" for i, v in enumerate(values)]
    (run / "metrics.csv").write_text("env_steps,avg_reward\n" + "\n".join(rows) + "\n")
    assert main(["reach", str(run), "--threshold", "8.4", "--last", "400"]) == 0
    line = capsys.readouterr().out.strip()
    assert line == (
        f"{run}\tdtra\tseed 0\tfirst 200\tlast 400 steps: 0.750 of 4 points\t"
        "stays from 700\t(ran 800 steps)"
    )
    assert main(["reach", str(run), "--threshold", "9.5", "--last", "400"]) == 0
    line = capsys.readouterr().out.strip()
    assert "\tfirst never\tlast 400 steps: 0.000 of 4 points\tstays from never\t" in line

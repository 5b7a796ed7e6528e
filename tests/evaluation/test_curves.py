"""Learning curves from run directories: loading, grouping, mean curve, smoothing, figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evaluation.curves import (
    RunData,
    group_runs,
    load_run,
    mean_curve,
    plot_curves,
    smooth,
    steps_to_reach,
    sustained,
)
from tests.hypothesis_profiles import examples


def write_run(root: Path, name: str, algo: str, seed: int, steps, reward, task="apple_gold"):
    run = root / name
    run.mkdir(parents=True)
    (run / "config.json").write_text(
        json.dumps({"task": task, "seed": seed, "agent": {"algo": algo}})
    )
    lines = ["env_steps,avg_reward,best_reward,num_cells,success_ratio"]
    for s, r in zip(steps, reward, strict=True):
        lines.append(f"{s},{r},{r},{int(s) // 10},nan")
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    return run


def test_load_run_reads_identity_and_columns(tmp_path):
    run = write_run(tmp_path, "a", "dtsil", 2, [10, 20], [1.0, 2.5])
    data = load_run(run)
    assert (data.task, data.algo, data.seed) == ("apple_gold", "dtsil", 2)
    np.testing.assert_array_equal(data.steps, [10, 20])
    np.testing.assert_array_equal(data.columns["avg_reward"], [1.0, 2.5])
    assert np.isnan(data.columns["success_ratio"]).all()


def test_load_run_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_run(tmp_path)
    run = write_run(tmp_path, "b", "ppo", 0, [1], [0.0])
    (run / "metrics.csv").write_text("env_steps,avg_reward\n1,oops\n")
    with pytest.raises(ValueError, match=r"metrics.csv, line 2: column 'avg_reward'"):
        load_run(run)


def test_mean_curve_on_common_range():
    a = RunData(
        Path("a"), "t", "x", 0, {"env_steps": np.array([0.0, 10, 20]), "r": np.array([0.0, 10, 20])}
    )
    b = RunData(
        Path("b"), "t", "x", 1, {"env_steps": np.array([0.0, 10]), "r": np.array([2.0, 4.0])}
    )
    x, y = mean_curve([a, b], "r", points=3)
    np.testing.assert_allclose(x, [0, 5, 10])  # up to the shorter run only
    np.testing.assert_allclose(y, [(0 + 2) / 2, (5 + 3) / 2, (10 + 4) / 2])


def test_group_runs_by_task_and_algo_sorted_by_seed(tmp_path):
    runs = [
        load_run(write_run(tmp_path, "p1", "ppo", 1, [1], [0])),
        load_run(write_run(tmp_path, "d", "dtsil", 0, [1], [0])),
        load_run(write_run(tmp_path, "p0", "ppo", 0, [1], [0])),
    ]
    groups = group_runs(runs)
    assert list(groups) == [("apple_gold", "ppo", ""), ("apple_gold", "dtsil", "")]
    assert [r.seed for r in groups[("apple_gold", "ppo", "")]] == [0, 1]


def test_group_by_a_config_field_splits_one_algorithm(tmp_path):
    runs = []
    for name, seed, dt in (("a", 0, 2), ("b", 0, 4), ("c", 1, 2)):
        run = write_run(tmp_path, name, "dtsil", seed, [1], [0])
        cfg = json.loads((run / "config.json").read_text())
        cfg["agent"]["imitation"] = {"lookahead": dt}
        cfg["task_options"] = {"sticky_prob": 0.1 * dt}
        (run / "config.json").write_text(json.dumps(cfg))
        runs.append(run)
    groups = group_runs([load_run(r, "imitation.lookahead") for r in runs])
    assert {k: [r.seed for r in v] for k, v in groups.items()} == {
        ("apple_gold", "dtsil", "lookahead=2"): [0, 1],
        ("apple_gold", "dtsil", "lookahead=4"): [0],
    }
    assert load_run(runs[1], "task_options.sticky_prob").setting == "sticky_prob=0.4"
    with pytest.raises(KeyError, match="no config field 'imitation.nope'"):
        load_run(runs[0], "imitation.nope")


@settings(max_examples=examples(50), deadline=None)
@given(
    st.lists(st.one_of(st.floats(-5, 5), st.just(float("nan"))), min_size=1, max_size=30),
    st.integers(1, 6),
)
def test_smooth_matches_reference(values, window):
    y = np.array(values)
    got = smooth(y, window)
    for i in range(len(y)):
        seg = y[max(0, i + 1 - window) : i + 1]
        seg = seg[np.isfinite(seg)]
        want = seg.mean() if seg.size else np.nan
        np.testing.assert_allclose(got[i], want, rtol=1e-9, atol=1e-9)


def test_steps_to_reach():
    run = RunData(
        Path("a"),
        "t",
        "x",
        0,
        {"env_steps": np.array([5.0, 10, 15]), "r": np.array([np.nan, 8.45, 8.5])},
    )
    assert steps_to_reach(run, "r", 8.4) == 10
    assert steps_to_reach(run, "r", 9.0) is None


def test_plot_curves_writes_png(tmp_path):
    runs = [
        load_run(write_run(tmp_path, f"d{s}", "dtsil", s, [0, 100, 200], [0, s, 8.5]))
        for s in range(3)
    ] + [load_run(write_run(tmp_path, "p", "ppo", 0, [0, 100, 200], [0, 1, 2]))]
    out = plot_curves(runs, tmp_path / "fig" / "curves.png", smoothing=2)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no runs"):
        plot_curves([], tmp_path / "x.png")


def test_sustained_by_hand():
    def run(values):
        steps = np.arange(1, len(values) + 1, dtype=float) * 100
        return RunData(Path("r"), "t", "a", 0, {"env_steps": steps, "m": np.asarray(values)})

    # Points at 100..800; the last 400 steps hold 500..800.
    r = run([1, 9, 9, 1, 9, float("nan"), 9, 9])
    s = sustained(r, "m", 8.4, 400)
    assert s.points == 4 and s.fraction == 0.75 and s.stays_from == 700
    assert steps_to_reach(r, "m", 8.4) == 200
    assert sustained(run([9, 9, 9]), "m", 8.4, 1e9) == (1.0, 3, 100)
    assert sustained(run([9, 9, 1]), "m", 8.4, 150).stays_from is None


def test_frames_axis_scales_atari_runs_and_refuses_frameless_tasks(tmp_path, monkeypatch):
    pytest.importorskip("ale_py")
    import matplotlib.axes

    from evaluation.curves import frames_per_step

    assert frames_per_step("montezuma") == 4 and frames_per_step("pitfall-sticky") == 4
    with pytest.raises(ValueError, match="'apple_gold' has no emulator frames"):
        frames_per_step("apple_gold")
    drawn = []
    plot = matplotlib.axes.Axes.plot

    def spy(self, *args, **kwargs):
        drawn.append(np.asarray(args[0]))
        return plot(self, *args, **kwargs)

    monkeypatch.setattr(matplotlib.axes.Axes, "plot", spy)
    run = load_run(write_run(tmp_path, "m", "dtsil", 0, [0, 100, 200], [0, 1, 2], task="montezuma"))
    plot_curves([run], tmp_path / "f.png", panels=[("avg_reward", "r")], x="frames")
    assert drawn[0].tolist() == [0, 400, 800]  # the seed's own curve, in frames
    assert float(drawn[-1].max()) == 800.0  # the mean curve too
    ag = load_run(write_run(tmp_path, "a", "dtsil", 0, [0, 100], [0, 1]))
    with pytest.raises(ValueError, match="no emulator frames"):
        plot_curves([ag], tmp_path / "g.png", x="frames")

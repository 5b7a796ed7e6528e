"""Learning curves from run directories, in the style of the DTSIL paper's figures.

Each run directory holds ``config.json`` (task, algorithm, seed) and ``metrics.csv``
(:mod:`hdtsil.state.metrics`). Runs are grouped by (task, algorithm); each group gets one colour,
each
seed a thin light curve and the group's mean over seeds a thick dark one. The mean is taken on
a common grid of environment steps, by linear interpolation of each seed, over the steps every
seed of the group has reached (so the mean never mixes in a seed that has stopped).
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

import tasks
from hdtsil.config.algos import ALGO_SPECS
from hdtsil.state.files import atomic_write_bytes
from hdtsil.state.metrics import METRICS_FILE, read_metrics

DEFAULT_PANELS: tuple[tuple[str, str], ...] = (
    ("avg_reward", "average episode reward"),
    ("best_reward", "best episode reward"),
    ("num_cells", "number of cells"),
    ("success_ratio", "success ratio"),
)
"""(metrics column, axis title) of the four panels of the paper's Apple-Gold figure."""

ALGO_COLOURS = {
    "dtsil": "#d62728",
    "ppo": "#1f77b4",
    "ppo_sil": "#2ca02c",
    "ppo_exp": "#ff7f0e",
    "dtsil_exp": "#e377c2",
    "dtra": "#9467bd",
    "hdtsil": "#8c564b",
}
ALGO_LABELS = {name: spec.label for name, spec in ALGO_SPECS.items()}
"""Each method's name in figures (``AlgoSpec.label``)."""

HIERARCHY_PANELS: tuple[tuple[str, str], ...] = (
    ("avg_reward", "training average reward"),
    ("best_reward", "training best reward"),
    ("num_cells", "number of cells"),
    ("test_norm_return", "zero-shot normalised return (hier.eval_task: val6 since 2026-12-22)"),
)
"""Panels in the style of the paper's Figure 16 (hierarchical agent on the maze suites)."""


@dataclass(frozen=True)
class RunData:
    """One run's identity and metric columns."""

    path: Path
    """The run directory."""
    task: str
    """Task name from config.json."""
    algo: str
    """Algorithm from config.json."""
    seed: int
    """Seed from config.json."""
    columns: dict[str, np.ndarray]
    """metrics.csv columns by name, float64."""
    setting: str = ""
    """``field=value`` of the config field the runs are grouped by (``load_run(group_by=)``),
    or empty."""

    @property
    def steps(self) -> np.ndarray:
        """Environment steps of each row."""
        return self.columns["env_steps"]


def config_value(cfg: dict, field: str, source: str) -> object:
    """The value of a dotted config field (``imitation.lookahead``, ``task_options.cell_size``;
    ``agent.`` may be left out) in a config.json dict; KeyError naming it when absent."""
    for root in (cfg, cfg.get("agent", {})):
        node: object = root
        for part in field.split("."):
            if not isinstance(node, dict) or part not in node:
                break
            node = node[part]
        else:
            return node
    raise KeyError(f"{source}: no config field {field!r}")


def load_run(run_dir: str | os.PathLike[str], group_by: str | None = None) -> RunData:
    """Read a run directory; errors name the missing or malformed file. ``group_by``: a
    dotted config field whose value tells runs of one algorithm apart (a study's setting)."""
    path = Path(run_dir)
    cfg_path, csv_path = path / "config.json", path / METRICS_FILE
    for p in (cfg_path, csv_path):
        if not p.is_file():
            raise FileNotFoundError(f"{p}: missing (is {path} a run directory?)")
    try:
        cfg = json.loads(cfg_path.read_text())
        task, algo, seed = cfg["task"], cfg["agent"]["algo"], int(cfg["seed"])
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"{cfg_path}: not a run config ({exc})") from None
    columns = {k: np.asarray(v, dtype=np.float64) for k, v in read_metrics(csv_path).items()}
    if "env_steps" not in columns:
        raise ValueError(f"{csv_path}: no env_steps column")
    setting = ""
    if group_by:
        name = group_by.split(".")[-1]
        setting = f"{name}={config_value(cfg, group_by, str(cfg_path))}"
    return RunData(path, task, algo, seed, columns, setting)


def group_runs(runs: Sequence[RunData]) -> dict[tuple[str, str, str], list[RunData]]:
    """Runs by (task, algo, setting), seeds sorted, groups in first-seen order."""
    groups: dict[tuple[str, str, str], list[RunData]] = {}
    for run in runs:
        groups.setdefault((run.task, run.algo, run.setting), []).append(run)
    return {k: sorted(v, key=lambda r: r.seed) for k, v in groups.items()}


def mean_curve(
    runs: Sequence[RunData], column: str, points: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    """(steps, mean over runs) on a grid up to the shortest run, NaN rows of a seed skipped."""
    curves = []
    for run in runs:
        x, y = run.steps, run.columns[column]
        ok = np.isfinite(y)
        if ok.sum() >= 1:
            curves.append((x[ok], y[ok]))
    if not curves:
        return np.empty(0), np.empty(0)
    lo = max(c[0][0] for c in curves)
    hi = min(c[0][-1] for c in curves)
    if hi < lo:
        return np.empty(0), np.empty(0)
    grid = np.linspace(lo, hi, points) if hi > lo else np.array([lo])
    stacked = np.stack([np.interp(grid, x, y) for x, y in curves])
    return grid, stacked.mean(axis=0)


def smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average over ``window`` rows (NaN-aware; window 1 = unchanged)."""
    if window <= 1 or y.size == 0:
        return y
    ok = np.isfinite(y)
    vals = np.where(ok, y, 0.0)
    csum = np.concatenate([[0.0], np.cumsum(vals)])
    ccnt = np.concatenate([[0], np.cumsum(ok)])
    idx = np.arange(1, y.size + 1)
    start = np.maximum(idx - window, 0)
    n = ccnt[idx] - ccnt[start]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (csum[idx] - csum[start]) / n, np.nan)


def steps_to_reach(run: RunData, column: str, threshold: float) -> int | None:
    """The first logged step at which ``column`` is at least ``threshold`` (None if never)."""
    y = run.columns[column]
    hit = np.flatnonzero(np.nan_to_num(y, nan=-np.inf) >= threshold)
    return int(run.steps[hit[0]]) if hit.size else None


class Sustained(NamedTuple):
    """How well a metric holds at or above a threshold at the end of a run."""

    fraction: float
    """Fraction of the logged points of the last ``last_steps`` at or above the threshold."""
    points: int
    """How many logged points that window holds."""
    stays_from: int | None
    """First logged step from which every later point is at or above it (None: the last
    point is below)."""


def sustained(run: RunData, column: str, threshold: float, last_steps: float) -> Sustained:
    """Whether ``column`` stays at or above ``threshold``: over the last ``last_steps``
    environment steps, and the step from which it never falls below again (NaN counts as
    below)."""
    y = np.nan_to_num(run.columns[column], nan=-np.inf)
    steps = run.steps
    if steps.size == 0:
        return Sustained(math.nan, 0, None)
    window = steps > steps[-1] - last_steps
    above = y >= threshold
    below = np.flatnonzero(~above)
    if below.size == 0:
        stays: int | None = int(steps[0])
    elif below[-1] == steps.size - 1:
        stays = None
    else:
        stays = int(steps[below[-1] + 1])
    return Sustained(float(above[window].mean()), int(window.sum()), stays)


def frames_per_step(task: str) -> int:
    """Emulator frames per agent step of a task (``TaskSpec.frames_per_step``: Atari's action
    repeat); ValueError for a task that has no frames."""
    frames = tasks.resolve(task).frames_per_step
    if frames is None:
        raise ValueError(f"task {task!r} has no emulator frames: plot it over environment steps")
    return int(frames)


def plot_curves(
    runs: Sequence[RunData],
    out: str | os.PathLike[str],
    panels: Sequence[tuple[str, str]] = DEFAULT_PANELS,
    smoothing: int = 1,
    title: str | None = None,
    x: str = "env_steps",
) -> Path:
    """Draw one panel per metric (light per-seed curves, dark mean per group); save to ``out``.
    ``x``: ``env_steps`` (agent steps) or ``frames`` (emulator frames, Atari)."""
    if x not in ("env_steps", "frames"):
        raise ValueError(f"plot_curves: x must be 'env_steps' or 'frames', got {x!r}")
    scale = {r.task: (frames_per_step(r.task) if x == "frames" else 1) for r in runs}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not runs:
        raise ValueError("no runs to plot")
    groups = group_runs(runs)
    multi_task = len({task for task, _, _ in groups}) > 1
    by_setting = any(setting for _, _, setting in groups)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    fallback = iter(plt.rcParams["axes.prop_cycle"].by_key()["color"] * 4)
    for (task, algo, setting), members in groups.items():
        # one colour per setting when a study's settings are compared
        colour = next(fallback) if by_setting else (ALGO_COLOURS.get(algo) or next(fallback))
        label = ALGO_LABELS.get(algo, algo) + (f" ({task})" if multi_task else "")
        label += f", {setting}" if setting else ""
        label += f", {len(members)} seed{'s' if len(members) != 1 else ''}"
        for ax, (column, _name) in zip(axes[0], panels, strict=True):
            present = [r for r in members if column in r.columns]
            for run in present:
                y = smooth(run.columns[column], smoothing)
                ok = np.isfinite(y)  # sparse columns (periodic evaluations) as lines
                ax.plot(
                    run.steps[ok] * scale[run.task],
                    y[ok],
                    color=colour,
                    alpha=0.25,
                    linewidth=0.8,
                )
            if present:
                smoothed = [
                    RunData(
                        r.path,
                        r.task,
                        r.algo,
                        r.seed,
                        {
                            "env_steps": r.steps * scale[r.task],
                            column: smooth(r.columns[column], smoothing),
                        },
                        r.setting,
                    )
                    for r in present
                ]
                mx, my = mean_curve(smoothed, column)
                ax.plot(mx, my, color=colour, linewidth=2.0, label=label)
    for ax, (_, name) in zip(axes[0], panels, strict=True):
        ax.set_title(name)
        ax.set_xlabel("frames" if x == "frames" else "environment steps")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8, loc="best")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = save_figure(fig, out)
    plt.close(fig)
    return out


def save_figure(fig: object, out: str | os.PathLike[str], dpi: int = 120) -> Path:
    """Save a matplotlib figure atomically, in the format of ``out``'s suffix."""
    out = Path(out)
    buf = io.BytesIO()
    fig.savefig(buf, format=out.suffix.lstrip(".") or "png", dpi=dpi)  # type: ignore[attr-defined]
    atomic_write_bytes(out, buf.getvalue())
    return out

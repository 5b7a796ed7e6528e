"""The trajectory buffer's stored trajectories drawn on the map (as the paper's Figure 17).

Each buffer entry holds the best trajectory found to one cell; drawn together they show how
far, and how diversely, the agent has explored. Trajectories are drawn through the centres of
the grid cells their location embeddings fall in (``x = col / W``, ``y = row / H`` for
Apple-Gold), slightly jittered so that overlapping paths stay visible, coloured by their total
reward, with a dot at the cell they end in. Tasks without maze structures are drawn on the unit
square of their first two location dimensions. An ensemble's run (SVPG) is drawn one colour per
policy, from the per-policy buffer snapshots.

:func:`plot_trajectory_grid` draws the whole figure: one row per run (method), one column per
point of training (the buffer snapshots of ``RunConfig.snapshot_every``).
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import tasks
from evaluation.curves import save_figure
from hdtsil.buffer import Demo, TrajectoryBuffer
from hdtsil.config import load_json
from hdtsil.state.rundir import BUFFER_FILE, CONFIG_FILE, SNAPSHOT_DIR
from maze_generator.render import structure_image

__all__ = [
    "Panel",
    "load_panel",
    "nearest_snapshot",
    "plot_run_trajectories",
    "plot_trajectories",
    "plot_trajectory_grid",
    "select_trajectories",
    "snapshot_steps",
]


def select_trajectories(demos: Sequence[Demo], limit: int) -> list[Demo]:
    """Up to ``limit`` demos: highest total reward first, then the longest (most informative)."""
    order = sorted(range(len(demos)), key=lambda i: (-demos[i].total_reward, -demos[i].length, i))
    return [demos[i] for i in order[: max(limit, 0)]]


@dataclass
class Panel:
    """What one picture of a buffer draws."""

    demos: list[Demo]
    location_dims: tuple[int, int]
    background: np.ndarray | None = None
    grid_shape: tuple[int, int] | None = None
    groups: list[int] | None = None
    """One int per demo (the policy that collected it), or None: colour by total reward."""
    stored: int = 0
    """Entries in the buffer the demos were selected from."""
    title: str = ""


def _draw(ax: Any, panel: Panel, seed: int, norm: Any) -> None:
    """Draw ``panel``'s trajectories on the matplotlib axes ``ax``."""
    import matplotlib

    rng = np.random.default_rng(seed)
    if panel.background is not None:
        ax.imshow(panel.background, interpolation="nearest")
    cmap = matplotlib.colormaps["viridis"]
    palette = matplotlib.colormaps["tab10"]
    ix, iy = panel.location_dims
    for i, d in enumerate(panel.demos):
        xy = np.asarray(d.embeddings, dtype=np.float64)[:, [ix, iy]]
        if panel.grid_shape is not None:
            h, w = panel.grid_shape
            px = np.floor(xy[:, 0] * w + 1e-6)
            py = np.floor(xy[:, 1] * h + 1e-6)
            jitter = 0.18
        else:
            px, py = xy[:, 0], xy[:, 1]
            jitter = 0.01
        px = px + rng.uniform(-jitter, jitter)
        py = py + rng.uniform(-jitter, jitter)
        if panel.groups is None:
            colour = cmap(norm(d.total_reward))
        else:
            colour = palette(panel.groups[i] % 10)
        ax.plot(px, py, color=colour, linewidth=1.2, alpha=0.8)
        ax.plot(px[-1:], py[-1:], "o", color=colour, markersize=3.5)
    if panel.background is None:
        ax.set_xlim(0, 1)
        ax.set_ylim(1, 0)
    ax.set_xticks([])
    ax.set_yticks([])


def _reward_norm(panels: Sequence[Panel]) -> Any:
    from matplotlib import colors

    rewards = [d.total_reward for p in panels for d in p.demos] or [0.0]
    lo, hi = float(min(rewards)), float(max(rewards))
    return colors.Normalize(vmin=lo, vmax=max(hi, lo + 1e-9))


def _policy_legend(ax: Any, groups: Sequence[int]) -> None:
    import matplotlib
    import matplotlib.pyplot as plt

    palette = matplotlib.colormaps["tab10"]
    handles = [
        plt.Line2D([], [], color=palette(g % 10), label=f"policy {g}") for g in sorted(set(groups))
    ]
    ax.legend(handles=handles, fontsize=6, loc="upper right", framealpha=0.7)


def plot_trajectories(
    demos: Sequence[Demo],
    location_dims: tuple[int, int],
    out: str | os.PathLike[str],
    background: np.ndarray | None = None,
    grid_shape: tuple[int, int] | None = None,
    title: str | None = None,
    seed: int = 0,
    groups: Sequence[int] | None = None,
) -> Path:
    """Draw ``demos`` over ``background`` ((H, W, 3) image of an H x W grid) and save to ``out``,
    coloured by total reward, or with ``groups`` (one int per demo: the policy that collected
    it) one colour per group.

    With a grid, embedding ``(x, y)`` in [0, 1) is drawn at cell ``(floor(y H), floor(x W))``;
    without one, on the unit square.
    """
    if groups is not None and len(groups) != len(demos):
        raise ValueError(f"{len(groups)} groups for {len(demos)} trajectories")
    panel = Panel(
        list(demos),
        location_dims,
        background,
        grid_shape,
        None if groups is None else list(groups),
        len(demos),
        title or f"{len(demos)} stored trajectories",
    )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import cm

    fig, ax = plt.subplots(figsize=(7, 5.5))
    norm = _reward_norm([panel])
    _draw(ax, panel, seed, norm)
    if panel.groups is None:
        mappable = cm.ScalarMappable(norm=norm, cmap=matplotlib.colormaps["viridis"])
        fig.colorbar(mappable, ax=ax, fraction=0.035, label="total reward of the trajectory")
    else:
        _policy_legend(ax, panel.groups)
    ax.set_title(panel.title)
    fig.tight_layout()
    path = save_figure(fig, out)
    plt.close(fig)
    return path


def snapshot_steps(run_dir: str | os.PathLike[str]) -> list[int]:
    """The steps at which ``run_dir`` saved a buffer snapshot (``snapshots/buffer_<steps>``),
    ascending."""
    pattern = re.compile(rf"^{re.escape(BUFFER_FILE)}_(\d+)$")
    d = Path(run_dir) / SNAPSHOT_DIR
    if not d.is_dir():
        return []
    return sorted(int(m.group(1)) for p in d.iterdir() if (m := pattern.match(p.name)))


def load_panel(
    run_dir: str | os.PathLike[str],
    maze: int = 0,
    limit: int = 64,
    snapshot: int | None = None,
) -> Panel:
    """The trajectories of ``run_dir``'s buffer (the snapshot at ``snapshot`` steps instead of
    the last) on its task's map; an ensemble's run one colour per policy, ``limit`` split
    evenly between the policies."""
    run = Path(run_dir)
    cfg_path, buf_path = run / CONFIG_FILE, run / BUFFER_FILE
    if snapshot is not None:
        buf_path = run / SNAPSHOT_DIR / f"{BUFFER_FILE}_{snapshot}"
    for p in (cfg_path, buf_path):
        if not p.is_file():
            raise FileNotFoundError(f"{p}: missing (is {run} a run directory with a checkpoint?)")
    cfg = load_json(cfg_path.read_text(), str(cfg_path))
    task = tasks.resolve(cfg.task)
    buffer = TrajectoryBuffer.load(buf_path)
    demos = select_trajectories([e.demo for e in buffer.entries()], limit)
    groups = None
    members = _policy_buffers(run, snapshot) if snapshot is not None else []
    if members:  # an ensemble's run (SVPG): each policy's own trajectories, in its colour
        per = max(limit // len(members), 1)
        demos, groups = [], []
        for k, path in enumerate(members):
            mine = select_trajectories([e.demo for e in TrajectoryBuffer.load(path).entries()],
                                       per)  # fmt: skip
            demos += mine
            groups += [k] * len(mine)
    spec = buffer.spec  # the run's cells (a run may set its own cell size)
    if len(spec.location_dims) < 2:
        raise ValueError(f"task {cfg.task!r} has fewer than two location dimensions to draw")
    dims = (spec.location_dims[0], spec.location_dims[1])
    background = grid = None
    structures = task.structures
    if structures:
        if not 0 <= maze < len(structures):
            raise ValueError(f"--maze {maze}: task {cfg.task!r} has {len(structures)} structures")
        background = structure_image(structures[maze])
        grid = structures[maze].shape
    at = f" at {snapshot} steps" if snapshot is not None else ""
    title = (
        f"{cfg.task}, {cfg.agent.algo}, seed {cfg.seed}{at}: {len(demos)} of {len(buffer)} "
        "stored trajectories" + (f", {len(members)} policies" if members else "")
    )
    return Panel(demos, dims, background, grid, groups, len(buffer), title)


def plot_run_trajectories(
    run_dir: str | os.PathLike[str],
    out: str | os.PathLike[str],
    maze: int = 0,
    limit: int = 64,
    snapshot: int | None = None,
) -> Path:
    """Figure 17 for a run directory: its buffer's trajectories on its task's map (the
    snapshot at ``snapshot`` steps, ``RunConfig.snapshot_every``, instead of the last)."""
    p = load_panel(run_dir, maze, limit, snapshot)
    return plot_trajectories(
        p.demos, p.location_dims, out, p.background, p.grid_shape, p.title, groups=p.groups
    )


def nearest_snapshot(run_dir: str | os.PathLike[str], steps: int) -> int:
    """The snapshot of ``run_dir`` closest to ``steps`` (ties: the earlier)."""
    have = snapshot_steps(run_dir)
    if not have:
        raise FileNotFoundError(
            f"{Path(run_dir) / SNAPSHOT_DIR}: no buffer snapshots (train with "
            "--set snapshot_every=STEPS)"
        )
    return min(have, key=lambda s: (abs(s - steps), s))


def plot_trajectory_grid(
    runs: Sequence[tuple[str, str | os.PathLike[str]]],
    steps: Sequence[int],
    out: str | os.PathLike[str],
    maze: int = 0,
    limit: int = 64,
    tolerance: float = 0.05,
) -> Path:
    """Figure 17: one row per ``(label, run_dir)``, one column per point of training in
    ``steps``, each panel the run's buffer snapshot nearest to it (an error where the nearest
    is more than ``tolerance`` of the step away). Trajectories coloured by total reward on one
    scale for the whole figure; an ensemble's rows one colour per policy."""
    if not runs or not steps:
        raise ValueError("plot_trajectory_grid needs at least one run and one step")
    rows: list[list[Panel]] = []
    for label, run in runs:
        row = []
        for s in steps:
            got = nearest_snapshot(run, s)
            if abs(got - s) > tolerance * max(s, 1):
                raise ValueError(
                    f"{run}: no buffer snapshot within {tolerance:.0%} of {s} steps "
                    f"(have {snapshot_steps(run)})"
                )
            p = load_panel(run, maze, limit, got)
            p.title = f"{label}, {got / 1e6:.1f}M steps: {p.stored} cells"
            row.append(p)
        rows.append(row)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import cm

    n_r, n_c = len(rows), len(steps)
    fig, axes = plt.subplots(n_r, n_c, figsize=(3.6 * n_c + 0.8, 3.0 * n_r), squeeze=False)
    flat = [p for row in rows for p in row]
    norm = _reward_norm([p for p in flat if p.groups is None])
    for r, row in enumerate(rows):
        for c, p in enumerate(row):
            ax = axes[r][c]
            _draw(ax, p, seed=0, norm=norm)
            ax.set_title(p.title, fontsize=8)
            if p.groups is not None and c == n_c - 1:
                _policy_legend(ax, p.groups)
    if any(p.groups is None for p in flat):
        mappable = cm.ScalarMappable(norm=norm, cmap=matplotlib.colormaps["viridis"])
        fig.colorbar(mappable, ax=axes, fraction=0.02, label="total reward of the trajectory")
    path = save_figure(fig, out)
    plt.close(fig)
    return path


def _policy_buffers(run: Path, snapshot: int) -> list[Path]:
    """The snapshot's per-policy buffer files (``buffer_p<k>_<steps>``), in policy order."""
    found = []
    k = 0
    while (path := run / SNAPSHOT_DIR / f"{BUFFER_FILE}_p{k}_{snapshot}").is_file():
        found.append(path)
        k += 1
    return found

"""The trajectory buffer's stored trajectories drawn on the map (as the paper's Figure 17).

Each buffer entry holds the best trajectory found to one cell; drawn together they show how
far, and how diversely, the agent has explored. Trajectories are drawn through the centres of
the grid cells their location embeddings fall in (``x = col / W``, ``y = row / H`` for
Apple-Gold), slightly jittered so that overlapping paths stay visible, coloured by their total
reward, with a dot at the cell they end in. Tasks without maze structures are drawn on the unit
square of their first two location dimensions.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

import tasks
from evaluation.curves import save_figure
from hdtsil.buffer import Demo, TrajectoryBuffer
from hdtsil.config import load_json
from hdtsil.state.rundir import BUFFER_FILE, CONFIG_FILE, SNAPSHOT_DIR
from maze_generator.render import structure_image


def select_trajectories(demos: Sequence[Demo], limit: int) -> list[Demo]:
    """Up to ``limit`` demos: highest total reward first, then the longest (most informative)."""
    order = sorted(range(len(demos)), key=lambda i: (-demos[i].total_reward, -demos[i].length, i))
    return [demos[i] for i in order[: max(limit, 0)]]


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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import cm, colors

    rng = np.random.default_rng(seed)
    fig, ax = plt.subplots(figsize=(7, 5.5))
    if background is not None:
        ax.imshow(background, interpolation="nearest")
    rewards = np.array([d.total_reward for d in demos]) if demos else np.zeros(1)
    norm = colors.Normalize(
        vmin=float(rewards.min()), vmax=float(max(rewards.max(), rewards.min() + 1e-9))
    )
    cmap = matplotlib.colormaps["viridis"]
    palette = matplotlib.colormaps["tab10"]
    if groups is not None and len(groups) != len(demos):
        raise ValueError(f"{len(groups)} groups for {len(demos)} trajectories")
    ix, iy = location_dims
    for i, d in enumerate(demos):
        xy = np.asarray(d.embeddings, dtype=np.float64)[:, [ix, iy]]
        if grid_shape is not None:
            h, w = grid_shape
            cols = np.floor(xy[:, 0] * w + 1e-6)
            rows = np.floor(xy[:, 1] * h + 1e-6)
            px, py = cols, rows
            jitter = 0.18
        else:
            px, py = xy[:, 0], xy[:, 1]
            jitter = 0.01
        px = px + rng.uniform(-jitter, jitter)
        py = py + rng.uniform(-jitter, jitter)
        colour = cmap(norm(d.total_reward)) if groups is None else palette(groups[i] % 10)
        ax.plot(px, py, color=colour, linewidth=1.2, alpha=0.8)
        ax.plot(px[-1:], py[-1:], "o", color=colour, markersize=3.5)
    if background is None:
        ax.set_xlim(0, 1)
        ax.set_ylim(1, 0)
    ax.set_xticks([])
    ax.set_yticks([])
    if groups is None:
        mappable = cm.ScalarMappable(norm=norm, cmap=cmap)
        fig.colorbar(mappable, ax=ax, fraction=0.035, label="total reward of the trajectory")
    else:
        handles = [
            plt.Line2D([], [], color=palette(g % 10), label=f"policy {g}")
            for g in sorted(set(groups))
        ]
        ax.legend(handles=handles, fontsize=7, loc="upper right", framealpha=0.7)
    ax.set_title(title or f"{len(demos)} stored trajectories")
    fig.tight_layout()
    path = save_figure(fig, out)
    plt.close(fig)
    return path


def plot_run_trajectories(
    run_dir: str | os.PathLike[str],
    out: str | os.PathLike[str],
    maze: int = 0,
    limit: int = 64,
    snapshot: int | None = None,
) -> Path:
    """Figure 17 for a run directory: its buffer's trajectories on its task's map (the
    snapshot at ``snapshot`` steps, ``RunConfig.snapshot_every``, instead of the last)."""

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
    return plot_trajectories(demos, dims, out, background, grid, title, groups=groups)


def _policy_buffers(run: Path, snapshot: int) -> list[Path]:
    """The snapshot's per-policy buffer files (``buffer_p<k>_<steps>``), in policy order."""
    found = []
    k = 0
    while (path := run / SNAPSHOT_DIR / f"{BUFFER_FILE}_p{k}_{snapshot}").is_file():
        found.append(path)
        k += 1
    return found

"""Pictures and tables of structures: PNG per structure, overview of a set, returns table.

Colours (RGB) follow the Apple-Gold env's image observation: agent / start gray, apple red,
gold yellow, rock dark blue, walls dark, floor white. A structure picture paints its whole start
region gray and its whole gold region yellow.
"""

from __future__ import annotations

import csv
import io as stdio
import os
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from hdtsil.state.files import atomic_write_bytes
from maze_generator.io import save
from maze_generator.planner import MYOPIC, OPTIMAL, solve
from maze_generator.structure import APPLE, FLOOR, ROCK, WALL, Structure

WALL_RGB = (40, 40, 40)
FLOOR_RGB = (255, 255, 255)
ROCK_RGB = (0, 0, 139)
APPLE_RGB = (255, 0, 0)
GOLD_RGB = (255, 215, 0)
AGENT_RGB = (128, 128, 128)

TERRAIN_RGB = np.zeros((4, 3), dtype=np.uint8)
"""RGB of each terrain code (index: WALL, FLOOR, ROCK, APPLE)."""
TERRAIN_RGB[WALL], TERRAIN_RGB[FLOOR] = WALL_RGB, FLOOR_RGB
TERRAIN_RGB[ROCK], TERRAIN_RGB[APPLE] = ROCK_RGB, APPLE_RGB
TERRAIN_RGB.setflags(write=False)


def structure_image(structure: Structure, scale: int = 1) -> np.ndarray:
    """(H * scale, W * scale, 3) uint8 RGB picture: terrain, start region gray, gold yellow."""
    if scale < 1:
        raise ValueError(f"scale must be >= 1, got {scale}")
    image = TERRAIN_RGB[structure.grid].copy()
    for r, c in structure.start_cells:
        image[r, c] = AGENT_RGB
    for r, c in structure.gold_cells:
        image[r, c] = GOLD_RGB
    return np.repeat(np.repeat(image, scale, axis=0), scale, axis=1)


def overview_image(
    structures: Sequence[Structure], scale: int = 12, columns: int = 4
) -> np.ndarray:
    """A grid of thumbnails, each labelled with its structure's name (RGB uint8)."""
    if not structures:
        raise ValueError("no structures to draw")
    thumbs = [structure_image(s, scale) for s in structures]
    th = max(t.shape[0] for t in thumbs)
    tw = max(t.shape[1] for t in thumbs)
    label_h, pad = 18, 6
    columns = max(1, min(columns, len(thumbs)))
    rows = -(-len(thumbs) // columns)
    cell_h, cell_w = th + label_h + pad, tw + pad
    canvas = np.full((rows * cell_h + pad, columns * cell_w + pad, 3), 255, dtype=np.uint8)
    for i, (s, t) in enumerate(zip(structures, thumbs, strict=True)):
        y = pad + (i // columns) * cell_h
        x = pad + (i % columns) * cell_w
        cv2.putText(
            canvas, s.name, (x, y + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA
        )
        canvas[y + label_h : y + label_h + t.shape[0], x : x + t.shape[1]] = t
    return canvas


def save_png(image: np.ndarray, path: str | os.PathLike[str]) -> None:
    """Write an RGB uint8 image as PNG, atomically."""
    ok, data = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {path}")
    atomic_write_bytes(path, data.tobytes())


class StructureStats(NamedTuple):
    """Planner returns of one structure over its start x gold pairs."""

    name: str
    starts: int
    golds: int
    apples: int
    optimal_min: float
    optimal_mean: float
    myopic_min: float
    myopic_mean: float
    steps_max: int
    """Longest episode of the shortest optimal trajectories."""


def structure_stats(structure: Structure) -> StructureStats:
    """Optimal and myopic returns over every start x gold pair of ``structure``."""
    starts = np.array(structure.start_cells)
    opt = solve(structure, query=OPTIMAL)
    myo = solve(structure, query=MYOPIC).returns[:, starts[:, 0], starts[:, 1]]
    optimal = opt.returns[:, starts[:, 0], starts[:, 1]]
    return StructureStats(
        structure.name,
        len(structure.start_cells),
        len(structure.gold_cells),
        len(structure.apple_cells),
        float(optimal.min()),
        float(optimal.mean()),
        float(myo.min()),
        float(myo.mean()),
        int(opt.lengths[:, starts[:, 0], starts[:, 1]].max()),
    )


def stats_csv(stats: Sequence[StructureStats]) -> str:
    """The stats as CSV text with a header row."""
    out = stdio.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(StructureStats._fields)
    for s in stats:
        writer.writerow([f"{v:.4f}" if isinstance(v, float) else v for v in s])
    return out.getvalue()


def stats_markdown(stats: Sequence[StructureStats]) -> str:
    """The stats as a markdown table."""
    lines = [
        "| " + " | ".join(StructureStats._fields) + " |",
        "|" + "|".join("---" for _ in StructureStats._fields) + "|",
    ]
    for s in stats:
        cells = [f"{v:.2f}" if isinstance(v, float) else str(v) for v in s]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_report(
    structures: Sequence[Structure], out: str | os.PathLike[str], scale: int = 20
) -> list[Path]:
    """Write ``<name>.txt`` and ``<name>.png`` per structure, ``overview.png``,
    ``returns.csv`` and ``returns.md`` into ``out`` (which must exist); returns the paths."""
    out = Path(out)
    names = [s.name for s in structures]
    if len(set(names)) != len(names):
        raise ValueError(f"structure names are not unique: {names}")
    written: list[Path] = []
    for s in structures:
        save(s, out / f"{s.name}.txt")
        save_png(structure_image(s, scale), out / f"{s.name}.png")
        written += [out / f"{s.name}.txt", out / f"{s.name}.png"]
    save_png(overview_image(structures, max(1, scale * 3 // 5)), out / "overview.png")
    stats = [structure_stats(s) for s in structures]
    atomic_write_bytes(out / "returns.csv", stats_csv(stats).encode("utf-8"))
    atomic_write_bytes(out / "returns.md", stats_markdown(stats).encode("utf-8"))
    return [*written, out / "overview.png", out / "returns.csv", out / "returns.md"]

"""Summaries of a finished sweep: one row per group of seeds, reach steps, curve figures."""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from evaluation.curves import load_run, plot_curves, steps_to_reach
from hdtsil.state.files import atomic_write_text
from hdtsil.state.provenance import code_provenance

__all__ = ["SweepRun", "slug", "summarise"]


class SweepRun(Protocol):
    """One run of a sweep, as the summary reads it (``hdtsil.cli.sweep.RunSpec``)."""

    @property
    def name(self) -> str: ...
    @property
    def group(self) -> str: ...
    @property
    def task(self) -> str: ...
    @property
    def algo(self) -> str: ...
    @property
    def seed(self) -> int: ...
    @property
    def overrides(self) -> Sequence[tuple[str, str]]: ...


def slug(value: str) -> str:
    """``value`` as a file-name part."""
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", value).strip("-") or "x"


def summarise(out: Path, runs: Sequence[SweepRun], metric: str, threshold: float | None) -> dict:
    """The summary document of a finished sweep (``OUT/summary.json`` and ``summary.md``) and
    its curve figures; ValueError naming the file when a run lacks the ``metric`` column."""
    groups: dict[str, list[SweepRun]] = {}
    for r in runs:
        groups.setdefault(r.group, []).append(r)
    rows = []
    for group, members in groups.items():
        data = [load_run(out / r.name) for r in members if (out / r.name / "metrics.csv").is_file()]
        finals = [float(d.columns["avg_reward"][-1]) for d in data if d.steps.size]
        row: dict[str, Any] = {
            "group": group,
            "task": members[0].task,
            "algo": members[0].algo,
            "overrides": dict(members[0].overrides),
            "seeds": [r.seed for r in members],
            "runs_with_metrics": len(data),
            "final_avg_reward_mean": float(np.mean(finals)) if finals else None,
            "final_avg_reward_std": float(np.std(finals)) if finals else None,
        }
        if threshold is not None:
            reach = []
            for d in data:
                if metric not in d.columns:
                    raise ValueError(f"{d.path}/metrics.csv: no column {metric!r}")
                reach.append(steps_to_reach(d, metric, threshold))
            row[f"first_step_{metric}_ge_{threshold:g}"] = reach
        rows.append(row)
        if data:
            name = "curves.png" if len(groups) == 1 else f"curves_{slug(group)}.png"
            plot_curves(data, out / name, title=group)
    prov = code_provenance()
    doc = {"sweep": str(out), "metric": metric, "threshold": threshold, "groups": rows,
           "provenance": prov}  # fmt: skip
    atomic_write_text(out / "summary.json", json.dumps(doc, indent=2) + "\n")
    lines = ["| group | seeds | final avg reward (mean ± std) |" + (
        f" first step {metric} >= {threshold:g} |" if threshold is not None else ""),
        "|---|---|---|" + ("---|" if threshold is not None else "")]  # fmt: skip
    for row in rows:
        m, s = row["final_avg_reward_mean"], row["final_avg_reward_std"]
        cell = "-" if m is None else f"{m:.3f} ± {s:.3f}"
        line = f"| {row['group']} | {len(row['seeds'])} | {cell} |"
        if threshold is not None:
            reach = row[f"first_step_{metric}_ge_{threshold:g}"]
            line += " " + ", ".join("never" if x is None else str(x) for x in reach) + " |"
        lines.append(line)
    clean = {True: "clean tree", False: "uncommitted changes", None: "tree state unknown"}
    lines += ["", f"Written by {prov['written_by']} at commit {prov['commit'] or 'unknown'} "
              f"({clean[prov['clean']]})."]  # fmt: skip
    atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")
    return doc

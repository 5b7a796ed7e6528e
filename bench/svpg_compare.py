"""Appendix D's comparison from run directories: SVPG against PPO+SIL (cells reached) and
against DTSIL (best reward), per seed at several points of training, with the mean and a
95 % bootstrap interval over seeds.

    python bench/svpg_compare.py --runs svpg=bench/results/svpg/runs/svpg_s* \\
        ppo_sil=bench/results/svpg/runs/ppo_sil_s0 bench/results/apple_gold/ppo_sil_s[12] \\
        dtsil=bench/results/apple_gold/dtsil_s* --steps 2.5e6 5e6 7.5e6 1e7 \\
        --out bench/results/svpg/compare

Each run directory needs its ``config.json`` and ``metrics.csv``; a metric at a step is the
last logged row at or before it (a run that has not reached the step has no value there, and
the table says how many seeds it holds). Writes ``OUT.json`` and ``OUT.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from _common import machine_info, write_json

from evaluation.intervals import Bootstrap
from hdtsil.state.files import atomic_write_text
from hdtsil.state.metrics import read_metrics

METRICS = ("num_cells", "best_reward", "avg_reward")


def _at(cols: dict[str, list[float]], metric: str, step: int) -> float | None:
    """The metric's last logged value at or before ``step`` (None: the run is not there)."""
    steps = cols["env_steps"]
    if not steps or steps[-1] < step:
        return None
    k = max(i for i, s in enumerate(steps) if s <= step)
    v = cols[metric][k]
    return None if math.isnan(v) else float(v)


def _groups(items: list[str]) -> dict[str, list[Path]]:
    """``label=dir`` starts a group; bare directories that follow join it."""
    out: dict[str, list[Path]] = {}
    label = None
    for item in items:
        if "=" in item:
            label, _, d = item.partition("=")
            out.setdefault(label, [])
        elif label is None:
            raise SystemExit(f"{item}: give a label first (LABEL=RUN_DIR)")
        else:
            d = item
        out[label].append(Path(d))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="+", required=True, metavar="LABEL=DIR [DIR ...]")
    p.add_argument("--steps", nargs="+", type=float, required=True)
    p.add_argument("--out", type=Path, required=True, help="output stem (.json, .md)")
    args = p.parse_args(argv)
    boot = Bootstrap(10_000, 0)
    steps = [int(s) for s in args.steps]
    doc: dict[str, Any] = {
        "benchmark": "svpg_compare",
        "command": " ".join(["python", *sys.argv]),
        "machine": machine_info(),
        "steps": steps,
        "interval": "95 % percentile bootstrap over seeds (10,000 resamples, seed 0)",
        "methods": {},
    }
    for label, dirs in _groups(args.runs).items():
        runs = []
        for d in dirs:
            cfg = json.loads((d / "config.json").read_text())
            cols = read_metrics(d / "metrics.csv")
            runs.append({
                "run": str(d), "seed": cfg["seed"], "algo": cfg["agent"]["algo"],
                "provenance": cfg.get("provenance"),
                "last_step": int(cols["env_steps"][-1]),
                "at": {str(s): {m: _at(cols, m, s) for m in METRICS} for s in steps},
            })  # fmt: skip
        summary = {}
        for s in steps:
            row = {}
            for m in METRICS:
                vals = np.array(
                    [r["at"][str(s)][m] for r in runs if r["at"][str(s)][m] is not None]
                )
                row[m] = {
                    "seeds": int(vals.size),
                    "mean": float(vals.mean()) if vals.size else None,
                    "ci": boot.ci(vals) if vals.size else None,
                    "values": vals.tolist(),
                }
            summary[str(s)] = row
        doc["methods"][label] = {"runs": runs, "summary": summary}
    lines = [
        "| method | steps | seeds | cells: mean [95 % CI] (per seed) | best reward (per seed) |",
        "|---|---|---|---|---|",
    ]
    for label, m in doc["methods"].items():
        for s in steps:
            c, b = m["summary"][str(s)]["num_cells"], m["summary"][str(s)]["best_reward"]
            if not c["seeds"]:
                lines.append(f"| {label} | {s:,} | 0 | - | - |")
                continue
            ci = c["ci"] or [c["mean"], c["mean"]]
            per = ", ".join(f"{v:g}" for v in c["values"])
            best = ", ".join(f"{v:g}" for v in b["values"])
            lines.append(
                f"| {label} | {s:,} | {c['seeds']} | {c['mean']:.1f} [{ci[0]:.1f}, {ci[1]:.1f}] "
                f"({per}) | {best} |"
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out.with_suffix(".json"), doc)
    atomic_write_text(args.out.with_suffix(".md"), "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

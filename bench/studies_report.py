"""Tables of the Apple-Gold studies from their committed runs (bench/results/studies/).

    .venv/bin/python bench/studies_report.py bench/results/studies/STUDY [...] [--threshold 8.4]

For each study directory (one sub-directory per run with config.json and metrics.csv, as
``bench/apple_gold_studies.sh`` copies them), one markdown table written to
``STUDY/table.md`` and ``STUDY/table.json`` and printed: per run its setting (the sweep's axis
values, from the directory name), steps run, the final average reward (the last logged row:
the last 40 episodes), the mean average reward over the last 10 % of the run's steps, the
final exploitation-episode average, the best episode reward, the first step the gold was found
(best reward above 5), the first logged step with average reward at or above the threshold,
the fraction of logged points at or above it over the last 10 % of steps, the step from which
it stays there, the final number of cells and the final imitation success ratio.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evaluation.curves import ALGO_LABELS, load_run, steps_to_reach, sustained  # noqa: E402


def _setting(name: str) -> str:
    m = re.match(r".*?_s\d+(?:_(.*))?$", name)
    return (m.group(1) or "default").replace("_", " ") if m else name


def _last(y: np.ndarray) -> float:
    y = y[~np.isnan(y)]
    return float(y[-1]) if y.size else math.nan


def _fmt_step(v: int | None) -> str:
    return "never" if v is None else f"{v / 1e6:.2f}M"


def _fmt(v: float, digits: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def study_rows(study: Path, threshold: float) -> list[dict]:
    rows = []
    for run_dir in sorted(p for p in study.iterdir() if (p / "metrics.csv").is_file()):
        run = load_run(run_dir)
        steps = run.steps
        if steps.size == 0:
            continue
        tail = 0.1 * float(steps[-1])
        window = steps > steps[-1] - tail
        sus = sustained(run, "avg_reward", threshold, tail)
        rows.append(
            {
                "run": run_dir.name,
                "algo": run.algo,
                "seed": run.seed,
                "setting": _setting(run_dir.name),
                "steps": int(steps[-1]),
                "final_avg_reward": _last(run.columns["avg_reward"]),
                "tail_mean_avg_reward": float(np.nanmean(run.columns["avg_reward"][window])),
                "final_exploit_reward": _last(run.columns["avg_exploit_reward"]),
                "best_reward": _last(run.columns["best_reward"]),
                "gold_found": steps_to_reach(run, "best_reward", 5.0),
                "first_at_threshold": steps_to_reach(run, "avg_reward", threshold),
                "tail_fraction_at_threshold": sus.fraction,
                "tail_points": sus.points,
                "stays_from": sus.stays_from,
                "cells": int(_last(run.columns["num_cells"])),
                "success_ratio": _last(run.columns["success_ratio"]),
            }
        )
    return rows


def table(rows: list[dict], threshold: float) -> str:
    head = (
        f"| run | method | seed | setting | steps | final avg | mean avg, last 10 % | final "
        f"exploit avg | best | gold found | first avg >= {threshold} | last 10 %: points >= "
        f"{threshold} | stays from | cells | success ratio |"
    )
    lines = [head, "|" + "---|" * 15]
    for r in rows:
        lines.append(
            f"| {r['run']} | {ALGO_LABELS.get(r['algo'], r['algo'])} | {r['seed']} | "
            f"{r['setting']} | {r['steps'] / 1e6:.2f}M | {_fmt(r['final_avg_reward'])} | "
            f"{_fmt(r['tail_mean_avg_reward'])} | {_fmt(r['final_exploit_reward'])} | "
            f"{_fmt(r['best_reward'])} | {_fmt_step(r['gold_found'])} | "
            f"{_fmt_step(r['first_at_threshold'])} | "
            f"{_fmt(r['tail_fraction_at_threshold'], 3)} of {r['tail_points']} | "
            f"{_fmt_step(r['stays_from'])} | {r['cells']} | {_fmt(r['success_ratio'], 3)} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("studies", nargs="+", type=Path)
    p.add_argument("--threshold", type=float, default=8.4)
    args = p.parse_args()
    for study in args.studies:
        rows = study_rows(study, args.threshold)
        text = table(rows, args.threshold)
        (study / "table.md").write_text(text)
        doc = {
            "command": " ".join([".venv/bin/python", "bench/studies_report.py", *sys.argv[1:]]),
            "threshold": args.threshold,
            "rows": rows,
        }
        (study / "table.json").write_text(json.dumps(doc, indent=1) + "\n")
        print(f"## {study.name}\n\n{text}")


if __name__ == "__main__":
    main()

"""Summary of hierarchical runs on train12: training and periodic test-set numbers per run.

Reads each run directory's config.json and metrics.csv (and the overall numbers of every
``generalization_*.json`` written by ``python -m evaluation generalization``) and writes one
JSON record (command, commit, clean tree, machine) with, per run: c, seed, steps, throughput,
the training average reward over the last 10 % of the rows, the actions of the periodic
evaluations (``hier.eval_greedy``; ``none``, sampled, for runs made before it existed), the
first step at which the test-set normalised return reached ``--threshold`` and the fraction of
evaluations at or above it from then on, and every periodic evaluation::

    python bench/hierarchy_summary.py runs/hier/c3_s0 runs/h_s0 runs/hier/c10_s0 \\
        --out bench/results/hierarchy/ablation_c.json
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from pathlib import Path

import numpy as np
from _common import write_record


def summarise(run: Path, threshold: float, upto: float | None) -> dict[str, object]:
    cfg = json.loads((run / "config.json").read_text())
    with open(run / "metrics.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if upto is None or float(r["env_steps"]) <= upto]
    if not rows:
        raise ValueError(f"{run}/metrics.csv: no rows")
    col = {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}
    steps = col["env_steps"]
    tail = max(len(rows) // 10, 1)
    evals = np.isfinite(col["test_norm_return"])
    ev_steps = steps[evals]
    norm = col["test_norm_return"][evals]
    above = np.flatnonzero(norm >= threshold)
    out: dict[str, object] = {
        "run": str(run),
        "c": cfg["agent"]["hier"]["horizon"],
        "seed": cfg["seed"],
        "env_steps": int(steps[-1]),
        "steps_per_s": round(float(steps[-1] / col["time_s"][-1]), 1),
        "train_avg_reward_last10pct": round(float(np.nanmean(col["avg_reward"][-tail:])), 3),
        "train_best_reward": float(np.nanmax(col["best_reward"])),
        "num_cells": int(col["num_cells"][-1]),
        "subgoal_success_last10pct": round(float(np.nanmean(col["subgoal_success"][-tail:])), 3),
        "goal_success_last10pct": round(float(np.nanmean(col["goal_success"][-tail:])), 3),
        "periodic_eval_greedy": cfg["agent"]["hier"].get("eval_greedy", "none"),
        "test_threshold": threshold,
        "test_first_step_at_threshold": int(ev_steps[above[0]]) if above.size else None,
        "test_fraction_at_threshold_after": (
            round(float((norm[above[0] :] >= threshold).mean()), 3) if above.size else None
        ),
        "evaluations": [
            {
                "env_steps": int(s),
                "test_return": round(float(col["test_return"][i]), 3),
                "test_norm_return": round(float(col["test_norm_return"][i]), 3),
                "test_gold_rate": round(float(col["test_gold_rate"][i]), 3),
                "test_trap_rate": round(float(col["test_trap_rate"][i]), 3),
            }
            for s, i in zip(ev_steps, np.flatnonzero(evals), strict=True)
        ],
    }
    out["generalization"] = {
        path.stem.removeprefix("generalization_"): {
            "episodes": doc["episodes"], "greedy": doc["greedy"], **doc["overall"]
        }
        for path in sorted(run.glob("generalization_*.json"))
        for doc in [json.loads(path.read_text())]
    }  # fmt: skip
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--threshold", type=float, default=0.85, help="test normalised return")
    p.add_argument("--upto", type=float, default=None, help="only rows up to this many steps")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    load = os.getloadavg()
    results = [summarise(Path(r), args.threshold, args.upto) for r in args.runs]
    for r in results:
        print({k: v for k, v in r.items() if k not in ("evaluations", "generalization")})
    write_record(args.out, "hierarchical DTSIL runs on train12 (test6 zero-shot)", results, load)
    return 0


if __name__ == "__main__":
    sys.exit(main())

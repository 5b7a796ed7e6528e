"""Methods side by side on train12 / test6: the zero-shot evaluations of each run directory.

For every run directory, reads config.json (method, seed, exploration coefficient), the last
row of metrics.csv (steps trained, training average and best reward) and the overall numbers
of every ``generalization_<task>[_greedy...].json`` written by ``python -m evaluation
generalization``; prints a markdown table and writes one JSON record (command, commit, clean
tree, machine)::

    python bench/hierarchy_compare.py runs/c3_10m_s0 runs/dtsil_flat_10m_s0 runs/ppo_exp_* \\
        --out bench/results/hierarchy/compare.json

A run without evaluation files is listed with its training numbers only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
from _common import write_record

from evaluation.curves import config_value, load_run

METRICS = ("normalized_return", "gold_rate", "trap_rate", "mean_return")


def describe(run: Path) -> dict[str, object]:
    """One run's row: method, seed, steps, training numbers, every evaluation's overall."""
    try:
        data = load_run(run)
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"hierarchy_compare: {exc}") from None
    cfg = json.loads((run / "config.json").read_text())
    cols = data.columns
    if not len(data.steps):
        raise SystemExit(f"hierarchy_compare: {run}/metrics.csv has no rows")
    out: dict[str, object] = {
        "run": str(run),
        "algo": data.algo,
        "seed": data.seed,
        "env_steps": int(data.steps[-1]),
        "train_avg_reward_at_end": round(float(cols["avg_reward"][-1]), 3),
        "train_best_reward": float(np.nanmax(cols["best_reward"])),
    }
    if data.algo == "ppo_exp":
        out["exploration_coef"] = config_value(cfg, "exploration.coef", str(run))
    if data.algo == "hdtsil":
        out["c"] = config_value(cfg, "hier.horizon", str(run))
    evals = {}
    for path in sorted(run.glob("generalization_*.json")):
        doc = json.loads(path.read_text())
        evals[path.stem.removeprefix("generalization_")] = {
            "episodes": doc["episodes"],
            "env_steps_trained": doc["env_steps_trained"],
            **{k: round(float(doc["overall"][k]), 3) for k in METRICS},
        }
    out["evaluations"] = evals
    return out


def table(rows: list[dict[str, object]]) -> str:
    """Markdown: one line per run and evaluation."""
    lines = [
        "| run | method | seed | steps | evaluation | episodes | norm | gold | trap |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        method = str(r["algo"])
        if "exploration_coef" in r:
            method += f" (λ = {r['exploration_coef']:g})"
        evals: dict = r["evaluations"]  # type: ignore[assignment]
        if not evals:
            lines.append(
                f"| {Path(str(r['run'])).name} | {method} | {r['seed']} | {r['env_steps']:,} "
                "| - | - | - | - | - |"
            )
        for name, e in evals.items():
            lines.append(
                f"| {Path(str(r['run'])).name} | {method} | {r['seed']} "
                f"| {e['env_steps_trained']:,} | {name} | {e['episodes']} "
                f"| {e['normalized_return']:.3f} | {e['gold_rate']:.2f} | {e['trap_rate']:.2f} |"
            )
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--out", required=True, help="JSON record to write")
    args = p.parse_args()
    load = os.getloadavg()
    rows = [describe(Path(r)) for r in args.runs]
    print(table(rows))
    write_record(args.out, "methods on train12, zero-shot on test6", rows, load)
    return 0


if __name__ == "__main__":
    sys.exit(main())

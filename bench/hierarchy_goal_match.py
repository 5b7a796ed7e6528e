"""How often the own goal is the gold's cell: a trained hierarchical run evaluated with its own
goal, each episode's goal (its goal network's choice) compared with the env's gold cell.

    python bench/hierarchy_goal_match.py RUN --tasks train12 --episodes 120 --greedy high --out F
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import numpy as np

from hdtsil import HierarchicalDTSIL
from hdtsil.state.files import atomic_write_text


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("run")
    p.add_argument("--tasks", default="train12")
    p.add_argument("--episodes", type=int, default=120)
    p.add_argument("--greedy", default="high")
    p.add_argument("--seed", type=int, default=1_000_003)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    agent = HierarchicalDTSIL.load(a.run)
    res = agent.evaluate(a.episodes, task=a.tasks, seed=a.seed, greedy=a.greedy, goal="own")
    match = (res.goal_cells == res.gold_cells).all(axis=1)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).parent).stdout.strip()  # fmt: skip
    doc = {
        "run": a.run, "task": a.tasks, "episodes": a.episodes, "greedy": a.greedy,
        "seed": a.seed, "env_steps_trained": agent.env_steps, "commit": commit,
        "goal_is_gold": float(match.mean()), "gold_rate": float(res.gold.mean()),
        "goal_reached_rate": float(res.goal_reached.mean()),
        "mean_return": float(np.mean(res.returns)),
    }  # fmt: skip
    atomic_write_text(a.out, json.dumps(doc, indent=2) + "\n")
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()

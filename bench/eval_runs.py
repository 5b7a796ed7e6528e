"""Evaluate trained runs: returns of exploitation episodes, with sampled and with greedy actions.

For each run directory (its checkpoint), ``--episodes`` exploitation episodes (the same number
in every env) are run twice on a fresh env: acting as in training (actions sampled from the
policy) and greedily (its most probable action). Where the training curve's last-40-episode
average dips below the optimum only now and then, the two tell apart a policy that lost the
behaviour from one whose occasional sampled mistakes cost an episode.

    .venv/bin/python bench/eval_runs.py runs/apple_gold/dtsil_s0 runs/apple_gold/dtsil_s1 \
        --episodes 320 --out bench/results/apple_gold/eval.json
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch
from _common import write_record

from hdtsil.agents import agent_class
from hdtsil.state.checkpoint import load_checkpoint


def evaluate_run(run: str, episodes: int, threshold: float) -> dict:
    algo = load_checkpoint(os.path.join(run, "checkpoint.pt")).config["agent"]["algo"]
    agent = agent_class(algo).load(run)
    row: dict = {"run": run, "algo": algo, "seed": agent.config.seed, "env_steps": agent.env_steps}
    for mode, greedy in (("sampled", False), ("greedy", True)):
        res = agent.evaluate(num_episodes=episodes, exploit=True, greedy=greedy)
        r = res.returns
        row[mode] = {
            "episodes": int(r.size),
            "mean_return": round(float(r.mean()), 4),
            "min_return": round(float(r.min()), 4),
            "fraction_at_or_above": round(float(np.mean(r >= threshold)), 4),
            "mean_length": round(float(res.lengths.mean()), 2),
        }
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="run directories holding checkpoint.pt")
    p.add_argument("--episodes", type=int, default=320)
    p.add_argument("--threshold", type=float, default=8.4, help="return counted as optimal")
    p.add_argument("--out", required=True, help="result JSON")
    args = p.parse_args()
    torch.set_num_threads(1)
    load = os.getloadavg()
    results = [evaluate_run(r, args.episodes, args.threshold) for r in args.runs]
    for r in results:
        print(r)
    write_record(
        args.out, "exploitation episodes of trained runs, sampled vs greedy", results, load
    )


if __name__ == "__main__":
    main()

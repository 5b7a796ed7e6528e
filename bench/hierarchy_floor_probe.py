"""Probe of the high-level network's reward floor on trained hierarchical agents.

    python bench/hierarchy_floor_probe.py RUN_DIR [RUN_DIR ...] --shift 25 \
        --out bench/results/hierarchy/floor_probe.json

The high level's values are ``u = max(u0, propagated)`` with ``u0`` the log-reward map, so a
propagated value below the map's floor (the log-reward of an unrewarding cell) is invisible.
This diagnosis lowers the floor of a *trained* network by ``--shift`` nats without touching
the goal: the reward head's bias goes down by the shift and the goal weight up by the same
amount (the goal's cell keeps its log-reward; every other cell, apples too, moves down). Each
run is evaluated zero-shot (the protocol of ``python -m evaluation generalization``) before
and after, on each task, with each ``--greedy`` mode. A diagnosis only: an agent changed after
training is not a trained agent, and no result of the project is quoted from it.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch
from _common import write_record


def probe(run: Path, shift: float, tasks: list[str], mazes: list[str], episodes: int,
          modes: list[str]) -> list[dict]:  # fmt: skip
    from evaluation.generalization import load_maze_dir
    from hdtsil import HierarchicalDTSIL
    from maze_generator.scoring import score_zero_shot
    from tasks import resolve

    rows = []
    specs = [(t, resolve(t)) for t in tasks] + [(m, load_maze_dir(m)) for m in mazes]
    for s in sorted({0.0, float(shift)}):  # --shift 0: the trained agent only
        agent = HierarchicalDTSIL.load(run)
        net = agent.high.net
        with torch.no_grad():
            net.reward.bias -= s
            net.goal_weight += s
        for name, spec in specs:
            for mode in modes:
                res = agent.evaluate(episodes, task=spec, greedy=mode)
                sc = score_zero_shot(spec.structures, res)
                rows.append({
                    "run": str(run), "shift": s, "task": name, "greedy": mode,
                    "episodes": int(res.returns.size), "env_steps_trained": int(agent.env_steps),
                    "reward_bias": net.reward.bias.item(), "goal_weight": net.goal_weight.item(),
                    "normalized_return": float(sc.normalized.mean()),
                    "gold_rate": float(res.gold.mean()), "trap_rate": float(sc.trapped.mean()),
                })  # fmt: skip
                r = rows[-1]
                print(f"{run.name:>14} shift {s:5.1f} {name:>14} {mode:>5}: "
                      f"norm {r['normalized_return']:.3f} gold {r['gold_rate']:.2f} "
                      f"trap {r['trap_rate']:.2f}", flush=True)  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="hierarchical run directories")
    p.add_argument("--shift", type=float, default=25.0,
                   help="nats the floor goes down (0: the trained agent only)")  # fmt: skip
    p.add_argument("--tasks", default="test6,train12", help="comma-separated tasks")
    p.add_argument("--mazes", action="append", default=[], help="a directory of .txt mazes")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--greedy", default="none,high", help="comma-separated modes")
    p.add_argument("--out", type=Path, default=None, help="JSON file to write")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    load = os.getloadavg()
    tasks = [t for t in a.tasks.split(",") if t]
    modes = [m for m in a.greedy.split(",") if m]
    rows = [r for run in a.runs for r in probe(run, a.shift, tasks, a.mazes, a.episodes, modes)]
    if a.out is not None:
        write_record(a.out, "hierarchy reward-floor probe (zero-shot)", rows, load)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

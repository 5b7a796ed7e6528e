"""Throughput of whole training runs: environment steps per second over a real run, learning,
logging and checkpoints included, one process alone on the machine.

``bench/bench_train.py`` times a few iterations of each phase; this runs
``python -m hdtsil.train`` for each ``--algo`` (one after the other, never side by side) and
reads its ``metrics.csv``: the overall rate (steps over wall time from the start of the
process to its exit), the rate of each logged interval, and the rate over the iterations
with J = 10 SL updates against those with J = 1 (``sl_updates``). Results go to
``bench/results/train_run.json``::

    python bench/bench_run_throughput.py --algos dtsil,ppo --steps 10e6 --seed 0
    python bench/bench_run_throughput.py --algos dtsil --threads 2 --runs runs/threads2 \
        --out bench/results/train_run_threads2.json
    python bench/bench_run_throughput.py --tasks train12 --algos hdtsil --steps 1e6 \
        --out bench/results/hierarchy/throughput.json

``--summarise DIR [DIR ...]`` reads finished run directories instead of training; ``--after
STEP`` with it rates only the part of each run after that step.
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _common import ROOT, write_record

import tasks


def summarise(run_dir: Path, wall_s: float | None = None, after: float = 0.0) -> dict[str, object]:
    """Rates of one run directory from its metrics.csv (and the process wall time if known).

    ``after``: only the part of the run after its last logged row at or below this step (the
    steps and training time from there on), e.g. once the run had the machine to itself."""
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    base_steps = base_time = 0.0
    if after > 0:
        before = [r for r in rows if float(r["env_steps"]) <= after]
        if before:
            base_steps, base_time = float(before[-1]["env_steps"]), float(before[-1]["time_s"])
        rows = [r for r in rows if float(r["env_steps"]) > after]
        wall_s = None  # the process's wall time covers the whole run
    if not rows:
        raise ValueError(
            f"{run_dir / 'metrics.csv'}: no rows (runs here log every 2 iterations: --steps must "
            "cover at least two rollouts of the task's ppo.num_envs x ppo.num_steps)"
        )
    steps = np.array([float(r["env_steps"]) for r in rows])
    times = np.array([float(r["time_s"]) for r in rows])
    sl = np.array([float(r["sl_updates"] or 0) for r in rows])
    d_steps = np.diff(steps, prepend=base_steps)
    d_time = np.diff(times, prepend=base_time)
    rate = d_steps / np.maximum(d_time, 1e-9)
    out: dict[str, object] = {
        "run": str(run_dir.relative_to(ROOT)) if run_dir.is_relative_to(ROOT) else str(run_dir),
        "env_steps": int(steps[-1]),
        "train_time_s": round(float(times[-1] - base_time), 1),
        "steps_per_s": round(float((steps[-1] - base_steps) / (times[-1] - base_time)), 1),
        "interval_steps_per_s": {
            q: round(float(np.percentile(rate, p)), 1)
            for q, p in (("p5", 5), ("median", 50), ("p95", 95))
        },
        "final_avg_reward": float(rows[-1]["avg_reward"]),
    }
    for name, sel in (("j_gt_1", sl > 1), ("j_le_1", sl <= 1)):
        if sel.any():
            out[f"steps_per_s_{name}"] = round(float(d_steps[sel].sum() / d_time[sel].sum()), 1)
            out[f"steps_{name}"] = int(d_steps[sel].sum())
    if after > 0:
        out["after_step"] = int(base_steps)
    if wall_s is not None:
        out["process_wall_s"] = round(wall_s, 1)
        out["process_steps_per_s"] = round(float(steps[-1] / wall_s), 1)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algos", default="dtsil,ppo", help="comma-separated --algo values")
    p.add_argument("--tasks", default="apple_gold", help="task of the runs (train12: hdtsil)")
    p.add_argument("--steps", default="10e6")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads of each run")
    p.add_argument("--runs", default="runs/throughput", help="parent of the run directories")
    p.add_argument("--set", action="append", default=[], help="config override of every run")
    p.add_argument("--tag", default="", help="suffix of the run directories' names")
    p.add_argument("--summarise", nargs="+", metavar="DIR", help="only read these run dirs")
    p.add_argument(
        "--after",
        type=float,
        default=0.0,
        help="with --summarise: only the part of each run after this step",
    )
    p.add_argument("--out", default="bench/results/train_run.json")
    args = p.parse_args()
    results = []
    load_before = os.getloadavg()
    if args.summarise:
        results = [summarise(Path(d), after=args.after) for d in args.summarise]
    else:
        frames = tasks.resolve(args.tasks).frames_per_step  # Atari: 4 a step
        for algo in args.algos.split(","):
            run = Path(args.runs) / f"{args.tasks}_{algo}_s{args.seed}{args.tag}"
            cmd = [sys.executable, "-m", "hdtsil.train", "--tasks", args.tasks, "--algo", algo,
                   "--steps", args.steps, "--seed", str(args.seed), "--out", str(run),
                   "--no-progress", "--log_every", "2",
                   "--torch_threads", str(args.threads)]  # fmt: skip
            for item in args.set:
                cmd += ["--set", item]
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, cwd=ROOT)
            r = summarise(ROOT / run, time.perf_counter() - t0)
            r["algo"] = algo
            r["torch_threads"] = args.threads
            r["overrides"] = list(args.set)
            if frames is not None:
                r["frames_per_s"] = round(frames * float(r["steps_per_s"]), 1)
            print(r, flush=True)
            results.append(r)
    write_record(
        args.out,
        f"training throughput of whole runs on {args.tasks} (env steps/s)",
        results,
        load_before,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

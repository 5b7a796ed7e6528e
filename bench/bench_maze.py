"""Timings of the maze generator and planner (the figures docs/maze_generator.md quotes).

- ``solve``: one :func:`maze_generator.planner.solve` (every start cell for every gold cell of
  the region, optimal returns, horizon = time limit) on each structure of the train12 and
  test6 splits, ``--repeats`` times each, interleaved; the median per structure, then the
  range over structures.
- ``generate``: :func:`maze_generator.generator.generate_structure` for seeds ``0 ..
  --structures - 1``: seconds per structure and attempts per structure (the rejection
  sampling's attempts, counted through a wrapped candidate builder).

Results with the command line, commit, clean flag, time and load in bench/results/maze.json::

    python bench/bench_maze.py
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from _common import write_record

import maze_generator.generator as gen
from maze_generator.planner import solve
from maze_generator.splits import split


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=20, help="solves per structure")
    p.add_argument("--structures", type=int, default=100, help="generated structures")
    p.add_argument("--out", default="bench/results/maze.json")
    args = p.parse_args()
    load_before = os.getloadavg()
    structures = split("train12") + split("test6")
    times = np.zeros((len(structures), args.repeats))
    for r in range(args.repeats):
        for i, s in enumerate(structures):
            t0 = time.perf_counter()
            solve(s)
            times[i, r] = time.perf_counter() - t0
    med = np.median(times, axis=1)
    solve_rows = [
        {
            "structure": s.name, "shape": list(s.shape), "golds": len(s.gold_cells),
            "apples": len(s.apple_cells), "horizon": s.time_limit,
            "median_ms": round(float(m) * 1e3, 3),
        }
        for s, m in zip(structures, med, strict=True)
    ]  # fmt: skip

    attempts: list[int] = []
    real = gen._candidate

    def counted(seed, attempt, name):  # type: ignore[no-untyped-def]
        attempts[-1] += 1
        return real(seed, attempt, name)

    gen._candidate = counted
    try:
        t0 = time.perf_counter()
        for seed in range(args.structures):
            attempts.append(0)
            gen.generate_structure(seed)
        gen_seconds = time.perf_counter() - t0
    finally:
        gen._candidate = real
    results = [
        {
            "what": "solve",
            "structures": len(structures),
            "repeats": args.repeats,
            "median_ms_min": round(float(med.min()) * 1e3, 3),
            "median_ms_max": round(float(med.max()) * 1e3, 3),
            "median_ms_median": round(float(np.median(med)) * 1e3, 3),
            "per_structure": solve_rows,
        },
        {
            "what": "generate",
            "structures": args.structures,
            "seconds": round(gen_seconds, 3),
            "ms_per_structure": round(gen_seconds / args.structures * 1e3, 2),
            "attempts_mean": round(float(np.mean(attempts)), 3),
            "attempts_max": int(max(attempts)),
        },
    ]
    for r in results:
        print({k: v for k, v in r.items() if k != "per_structure"})
    write_record(args.out, "maze generator and planner timings", results, load_before)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The exact planner's time on a large user maze, against the 13 x 17 mazes of the suites.

    python bench/bench_planner_large.py --out bench/results/planner_large.json

A 100 x 100 structure is built here as a serpentine: horizontal walls every other row, each
with one gap at alternating ends, so that the shortest way from the start (top left) to the
gold region (bottom right) runs the whole width of every corridor; 3 apples on the way, 2 gold
cells, a 1,000-step time limit. Timed, ``--repeats`` times each (the median is reported): the
reachability query (``Query(gold="must")``) and the optimum (``OPTIMAL``) over both gold cells,
what ``python -m evaluation generalization --mazes DIR`` runs for every file when it loads a
directory (``load_maze_dir``), and the same two on a train12 structure. The evaluation
itself refuses a 100 x 100 maze file (the agent reads 13 x 17 maps) before any planning:
the message and the time it took are recorded.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from _common import write_record

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.generalization import REACH_GOLD, load_maze_dir  # noqa: E402
from maze_generator.io import loads, save  # noqa: E402
from maze_generator.planner import OPTIMAL, solve, step_distances  # noqa: E402
from tasks import resolve  # noqa: E402


def serpentine(size: int = 100, time_limit: int = 5000) -> str:
    """The text of a ``size`` x ``size`` serpentine maze (module docstring)."""
    rows = [["#"] * size for _ in range(size)]
    for r in range(1, size - 1):
        if r % 2 == 1:  # a corridor
            for c in range(1, size - 1):
                rows[r][c] = "."
        else:  # a wall with one gap, at the right end, then the left, ...
            gap = size - 2 if (r // 2) % 2 == 1 else 1
            rows[r][gap] = "."
    rows[1][1] = "S"
    last = size - 3 if (size - 2) % 2 == 0 else size - 2
    rows[last][size - 2] = "G"
    rows[last][size - 3] = "g"
    for r, c in ((5, 50), (21, 30), (61, 70)):
        rows[r][c] = "a"
    text = "\n".join("".join(row) for row in rows)
    return f"name: serpentine-{size}\ntime_limit: {time_limit}\n{text}\n"


def timed(fn, repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--size", type=int, default=100)
    p.add_argument("--time-limit", type=int, default=5000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="bench/results/planner_large.json")
    a = p.parse_args()
    load_before = os.getloadavg()
    big = loads(serpentine(a.size, a.time_limit), "<serpentine>")
    small = resolve("train12").structures[0]
    rows = []
    for label, s in (("large", big), ("train12[0]", small)):
        dist = step_distances(s, s.start_cells[:1])[0]
        shortest = min(int(dist[g]) for g in s.gold_cells)
        for qname, q in (("reach_gold", REACH_GOLD), ("optimal", OPTIMAL)):
            med, times = timed(lambda s=s, q=q: solve(s, s.gold_cells, q), a.repeats)
            rows.append({
                "maze": label, "shape": list(s.shape), "time_limit": s.time_limit,
                "gold_cells": len(s.gold_cells), "apples": len(s.apple_cells),
                "start_cells": len(s.start_cells), "shortest_to_gold": shortest,
                "query": qname, "seconds_median": med, "seconds": times,
            })  # fmt: skip
            print(f"{label:<11} {qname:<10} {med:8.4f} s  (shortest way {shortest} steps)")
    with tempfile.TemporaryDirectory() as d:
        save(big, Path(d) / "big.txt")
        t0 = time.perf_counter()
        try:
            load_maze_dir(d, (13, 17))
        except ValueError as exc:
            refused = str(exc).replace(d, "DIR")
        else:  # pragma: no cover - the check exists
            refused = "(accepted)"
        refused_s = time.perf_counter() - t0
        print(f"refused in {refused_s:.3f} s: {refused}")
    write_record(a.out, "planner_large", rows, load_before, refusal=refused,
                 refusal_seconds=refused_s)  # fmt: skip


if __name__ == "__main__":
    main()

"""Throughput of the bin-picking vector env (robosuite) against SyncVectorEnv.

Environment steps per second (vector steps x num_envs) with uniformly random actions,
autoreset included: :class:`tasks.bin_picking.BinPickingVectorEnv` (N robosuite envs stepped in
turn in one process) against ``gymnasium.vector.SyncVectorEnv`` of
:class:`tasks.bin_picking.BinPickingEnv`. Trials are interleaved; run it on one core
(``taskset -c 0``, one thread) in the environment that has robosuite (docs/tasks.md). Writes
``bench/results/bin_picking_env.json``::

    python bench/bench_bin_picking.py [--seconds 2] [--trials 3] [--envs 1 4 8]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import gymnasium
from _common import native_against_sync, write_record
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from tasks import bin_picking
from tasks.bin_picking import ACTIONS, BinPickingEnv, BinPickingVectorEnv

RESULTS = Path(__file__).resolve().parent / "results" / "bin_picking_env.json"


def make(impl: str, num_envs: int, time_limit: int) -> gymnasium.vector.VectorEnv:
    if impl == "native":
        return BinPickingVectorEnv(num_envs, time_limit=time_limit)
    return SyncVectorEnv(
        [lambda: BinPickingEnv(time_limit=time_limit) for _ in range(num_envs)],
        autoreset_mode=AutoresetMode.SAME_STEP,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="seconds per trial")
    parser.add_argument("--trials", type=int, default=3, help="interleaved trials per config")
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 4, 8])
    parser.add_argument("--time-limit", type=int, default=bin_picking.TIME_LIMIT)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    load_before = os.getloadavg()
    results, speedups = native_against_sync(
        lambda impl, n: make(impl, n, args.time_limit), args.envs, len(ACTIONS), args.trials,
        args.seconds, args.seed,
    )  # fmt: skip
    versions = bin_picking.BinPickingEnv(time_limit=1)._sim.versions()
    write_record(
        args.out,
        "bin_picking_env",
        results,
        load_before,
        setup=f"bin_picking, uniformly random actions, autoreset included ({args.time_limit}-"
        "step limit); steps/s = vector steps x num_envs / wall time; best and median over "
        "interleaved trials",
        cpu_affinity=sorted(os.sched_getaffinity(0)),
        speedup_native_over_sync=speedups,
        gymnasium=gymnasium.__version__,
        **versions,
    )


if __name__ == "__main__":
    main()

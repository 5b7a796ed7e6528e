"""Throughput of the MuJoCo point-maze vector env against gymnasium's SyncVectorEnv.

Environment steps per second (vector steps x num_envs) with uniformly random actions in
[-1, 1]^2, autoreset included: :class:`tasks.point_maze.PointMazeVectorEnv` (N MuJoCo data of
one model stepped in a loop, the rules and the range sensor applied to all N with numpy)
against ``gymnasium.vector.SyncVectorEnv`` of :class:`tasks.point_maze.PointMazeEnv` (one
env per data, same-step autoreset). Trials are interleaved. Writes
``bench/results/point_maze_env.json``::

    python bench/bench_point_maze.py [--seconds 0.5] [--trials 5] [--envs 8 32 128]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import gymnasium
import mujoco
from _common import native_against_sync, write_record
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from tasks.point_maze import PointMazeEnv, PointMazeVectorEnv

RESULTS = Path(__file__).resolve().parent / "results" / "point_maze_env.json"


def make(impl: str, maze: str, num_envs: int) -> gymnasium.vector.VectorEnv:
    if impl == "native":
        return PointMazeVectorEnv(num_envs, maze)
    return SyncVectorEnv(
        [lambda: PointMazeEnv(maze) for _ in range(num_envs)],
        autoreset_mode=AutoresetMode.SAME_STEP,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=0.5, help="seconds per trial")
    parser.add_argument("--trials", type=int, default=5, help="interleaved trials per config")
    parser.add_argument("--envs", type=int, nargs="+", default=[8, 32, 128])
    parser.add_argument("--maze", default="pointmaze2")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    load_before = os.getloadavg()
    results, speedups = native_against_sync(
        lambda impl, n: make(impl, args.maze, n), args.envs, 0, args.trials, args.seconds,
        args.seed,
    )  # fmt: skip
    write_record(
        args.out,
        "point_maze_env",
        results,
        load_before,
        setup=f"{args.maze}, uniformly random actions in [-1, 1]^2, autoreset included; "
        "steps/s = vector steps x num_envs / wall time; best and median over interleaved trials",
        speedup_native_over_sync=speedups,
        gymnasium=gymnasium.__version__,
        mujoco=mujoco.__version__,
    )


if __name__ == "__main__":
    main()

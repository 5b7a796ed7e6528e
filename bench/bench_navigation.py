"""Throughput of the navigation vector env (MiniWorld, headless EGL) against SyncVectorEnv.

Environment steps per second (vector steps x num_envs) with uniformly random actions,
autoreset included: :class:`tasks.navigation.NavigationVectorEnv` (N agents in one MiniWorld
house, each moved by MiniWorld and rendered in turn) against ``gymnasium.vector.SyncVectorEnv``
of :class:`tasks.navigation.NavigationEnv` (one house per env). Trials are interleaved; run it
on one core (``taskset -c 0``, one thread). Writes ``bench/results/navigation_env.json``::

    python bench/bench_navigation.py [--seconds 1] [--trials 3] [--envs 1 8 32]
"""

from __future__ import annotations

import argparse
import os
from importlib import metadata
from pathlib import Path

import gymnasium
from _common import native_against_sync, write_record
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from tasks.navigation import ACTIONS, NavigationEnv, NavigationVectorEnv

RESULTS = Path(__file__).resolve().parent / "results" / "navigation_env.json"


def make(impl: str, num_envs: int, height: int, width: int) -> gymnasium.vector.VectorEnv:
    if impl == "native":
        return NavigationVectorEnv(num_envs, obs_height=height, obs_width=width)
    return SyncVectorEnv(
        [lambda: NavigationEnv(obs_height=height, obs_width=width) for _ in range(num_envs)],
        autoreset_mode=AutoresetMode.SAME_STEP,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="seconds per trial")
    parser.add_argument("--trials", type=int, default=3, help="interleaved trials per config")
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument("--height", type=int, default=60)
    parser.add_argument("--width", type=int, default=80)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    load_before = os.getloadavg()
    results, speedups = native_against_sync(
        lambda impl, n: make(impl, n, args.height, args.width), args.envs, len(ACTIONS),
        args.trials, args.seconds, args.seed,
    )  # fmt: skip
    write_record(
        args.out,
        "navigation_env",
        results,
        load_before,
        setup=f"navigation, {args.height} x {args.width} RGB frames, uniformly random actions, "
        "autoreset included (250-step limit); steps/s = vector steps x num_envs / wall time; "
        "best and median over interleaved trials",
        cpu_affinity=sorted(os.sched_getaffinity(0)),
        speedup_native_over_sync=speedups,
        gymnasium=gymnasium.__version__,
        miniworld=metadata.version("miniworld"),
        pyglet=metadata.version("pyglet"),
    )


if __name__ == "__main__":
    main()

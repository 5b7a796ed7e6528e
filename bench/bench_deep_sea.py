"""Throughput of the native Deep Sea vector env against gymnasium's SyncVectorEnv.

Steps per second (environment steps, i.e. vector steps x num_envs) with uniformly random
actions, autoreset included (every episode lasts N steps). Compared, for each grid size N and
number of envs: the native :class:`tasks.deep_sea.DeepSeaVectorEnv` and
``gymnasium.vector.SyncVectorEnv`` of :class:`tasks.deep_sea.DeepSeaEnv` (same-step autoreset
like the native one), both in the stochastic variant (the one that draws random numbers).
The process's allocator is tuned as in a training run (``hdtsil.runtime.tune_allocator``:
freed memory is kept, so the N=30 one-hot observations, 3.6 KB per env, cost no page faults)
unless ``--no-tune-allocator``.
Trials are interleaved so that a change of load hits every configuration alike. Writes
``bench/results/deep_sea_env.json``.

    .venv/bin/python bench/bench_deep_sea.py [--seconds 0.5] [--trials 5] [--envs 64 1024]
        [--sizes 10 30] [--note TEXT]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import gymnasium
import numpy as np
from _common import VectorEnvRunner, write_record
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from hdtsil.runtime import tune_allocator
from tasks.deep_sea import DeepSeaEnv, DeepSeaVectorEnv

RESULTS = Path(__file__).resolve().parent / "results" / "deep_sea_env.json"


def make(impl: str, size: int, num_envs: int) -> gymnasium.vector.VectorEnv:
    kw = {"size": size, "stochastic": True}
    if impl == "native":
        return DeepSeaVectorEnv(num_envs, **kw)
    return SyncVectorEnv(
        [lambda: DeepSeaEnv(**kw) for _ in range(num_envs)],
        autoreset_mode=AutoresetMode.SAME_STEP,
    )


def make_runner(impl: str, size: int, num_envs: int, seed: int) -> VectorEnvRunner:
    """The timed runner of one configuration."""
    env = make(impl, size, num_envs)
    return VectorEnvRunner((impl, size, num_envs), env, 2, seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=0.5, help="seconds per trial")
    parser.add_argument("--trials", type=int, default=5, help="interleaved trials per config")
    parser.add_argument("--envs", type=int, nargs="+", default=[64, 1024])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 30])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--no-tune-allocator",
        action="store_true",
        help="leave glibc's allocator as it is (training runs tune it: RunConfig.tune_allocator)",
    )
    parser.add_argument("--note", default="", help="a remark stored with the results")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    load_before = os.getloadavg()
    tuned = False if args.no_tune_allocator else tune_allocator()

    configs = [
        (impl, size, n) for size in args.sizes for n in args.envs for impl in ("native", "sync")
    ]
    runners = [make_runner(*c, seed=args.seed) for c in configs]
    trials: dict[tuple[str, int, int], list[float]] = {r.key: [] for r in runners}
    for _ in range(args.trials):
        for r in runners:
            trials[r.key].append(r.trial(args.seconds))
    results = []
    for (impl, size, n), values in trials.items():
        best, median = max(values), float(np.median(values))
        results.append(
            {
                "impl": impl,
                "size": size,
                "num_envs": n,
                "trial_steps_per_second": values,
                "best_steps_per_second": best,
                "median_steps_per_second": median,
            }
        )
        print(f"{impl:6s} N={size:3d} envs={n:5d}: best {best:12,.0f} median {median:12,.0f}")
    speedups = {}
    for size in args.sizes:
        for n in args.envs:
            native, sync = (trials[(impl, size, n)] for impl in ("native", "sync"))
            key = f"size{size}_envs{n}"
            speedups[key] = {
                "best": max(native) / max(sync),
                "median": float(np.median(native) / np.median(sync)),
            }
            print(f"speed-up native/sync {key}: best {speedups[key]['best']:.1f}x")
    write_record(
        args.out,
        "deep_sea_env",
        results,
        load_before,
        setup="stochastic Deep Sea, uniformly random actions, autoreset included; steps/s = "
        "vector steps x num_envs / wall time; best and median over interleaved trials",
        speedup_native_over_sync=speedups,
        gymnasium=gymnasium.__version__,
        tune_allocator=tuned,
        note=args.note,
    )


if __name__ == "__main__":
    main()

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
import time
from pathlib import Path

import gymnasium
import numpy as np
from _common import write_record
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


class Runner:
    """A vector env with its pre-drawn random actions, timed trial by trial."""

    def __init__(self, impl: str, size: int, num_envs: int, seed: int) -> None:
        self.key = (impl, size, num_envs)
        self.env = make(impl, size, num_envs)
        self.env.reset(seed=seed)
        self.actions = np.random.default_rng(seed).integers(0, 2, size=(256, num_envs))
        self.steps = 0
        self.trial(0.0)  # warm-up

    def trial(self, seconds: float) -> float:
        """Step for about ``seconds``; environment steps per second."""
        env, actions, n = self.env, self.actions, self.key[2]
        done, start = 0, time.perf_counter()
        while True:
            for _ in range(16):
                env.step(actions[self.steps % 256])
                self.steps += 1
            done += 16
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                return done * n / elapsed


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
    runners = [Runner(*c, seed=args.seed) for c in configs]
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

"""Throughput of the native Apple-Gold vector env against gymnasium's SyncVectorEnv.

Steps per second (environment steps, i.e. vector steps x num_envs) with uniformly random
actions on the original structure (random start), autoreset included. Compared: the native
:class:`tasks.apple_gold.AppleGoldVectorEnv` (vector and RGB observations) and
``gymnasium.vector.SyncVectorEnv`` of :class:`tasks.apple_gold.AppleGoldEnv` (vector
observations, same-step autoreset like the native one). Writes ``bench/results/vector_env.json``.

    .venv/bin/python bench/bench_vector_env.py [--seconds 0.5] [--trials 5] [--envs 64 1024]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium
import numpy as np
import torch
from _common import VectorEnvRunner, command_line, machine_info, write_json
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from tasks.apple_gold import AppleGoldEnv, AppleGoldVectorEnv

RESULTS = Path(__file__).resolve().parent / "results" / "vector_env.json"


@dataclass(frozen=True)
class Measurement:
    """One configuration, timed in several interleaved trials."""

    impl: str
    """``native`` (AppleGoldVectorEnv) or ``sync`` (SyncVectorEnv of AppleGoldEnv)."""
    obs_type: str
    """``vector`` or ``rgb``."""
    num_envs: int
    """Sub-environments stepped together."""
    trial_steps_per_second: tuple[float, ...]
    """Environment steps per second of each trial."""

    @property
    def best(self) -> float:
        return max(self.trial_steps_per_second)

    @property
    def median(self) -> float:
        return float(np.median(self.trial_steps_per_second))


def make(impl: str, obs_type: str, num_envs: int) -> gymnasium.vector.VectorEnv:
    kw = {"structures": "original_random", "obs_type": obs_type}
    if impl == "native":
        return AppleGoldVectorEnv(num_envs, **kw)
    return SyncVectorEnv(
        [lambda: AppleGoldEnv(**kw) for _ in range(num_envs)],
        autoreset_mode=AutoresetMode.SAME_STEP,
    )


def make_runner(impl: str, obs_type: str, num_envs: int, seed: int) -> VectorEnvRunner:
    """The timed runner of one configuration."""
    env = make(impl, obs_type, num_envs)
    return VectorEnvRunner((impl, obs_type, num_envs), env, 5, seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=0.5, help="seconds per trial")
    parser.add_argument("--trials", type=int, default=5, help="interleaved trials per config")
    parser.add_argument("--envs", type=int, nargs="+", default=[64, 1024])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    torch.set_num_threads(1)

    configs = [
        (impl, obs_type, n)
        for n in args.envs
        for impl, obs_type in (("native", "vector"), ("native", "rgb"), ("sync", "vector"))
    ]
    runners = [make_runner(*c, seed=args.seed) for c in configs]
    trials: dict[tuple[str, str, int], list[float]] = {r.key: [] for r in runners}
    for _ in range(args.trials):  # interleaved, so load changes hit every config alike
        for r in runners:
            trials[r.key].append(r.trial(args.seconds))
    rows = [Measurement(*key, tuple(v)) for key, v in trials.items()]
    for m in rows:
        print(
            f"{m.impl:6s} {m.obs_type:6s} N={m.num_envs:5d}: best {m.best:12,.0f} "
            f"median {m.median:12,.0f} steps/s"
        )
    speedups = {}
    for n in args.envs:
        native = next(
            m for m in rows if (m.impl, m.obs_type, m.num_envs) == ("native", "vector", n)
        )
        sync = next(m for m in rows if (m.impl, m.num_envs) == ("sync", n))
        speedups[str(n)] = {"best": native.best / sync.best, "median": native.median / sync.median}
        print(
            f"speed-up native/sync (vector obs) at N={n}: best {speedups[str(n)]['best']:.1f}x, "
            f"median {speedups[str(n)]['median']:.1f}x"
        )
    result = {
        "command": command_line(),
        "machine": machine_info(gymnasium=gymnasium.__version__),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "setup": "original_random structure, uniformly random actions, autoreset included; "
        "steps/s = vector steps x num_envs / wall time; best and median over interleaved trials",
        "results": [
            asdict(m) | {"best_steps_per_second": m.best, "median_steps_per_second": m.median}
            for m in rows
        ],
        "speedup_native_over_sync_vector_obs": speedups,
        "target": "native >= 30x sync at 64 envs",
    }
    write_json(args.out, result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

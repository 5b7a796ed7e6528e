"""Throughput of the Atari vector env against gymnasium's SyncVectorEnv.

Environment steps per second (agent steps of 4 frames, vector steps x num_envs) with uniformly
random actions of the full set, autoreset included: :class:`tasks.atari.AtariVectorEnv` (N
emulators stepped in one process) against ``gymnasium.vector.SyncVectorEnv`` of
:class:`tasks.atari.AtariEnv`. Trials are interleaved. Writes
``bench/results/atari_env.json``::

    python bench/bench_atari.py [--seconds 0.5] [--trials 5] [--envs 8 32] [--game montezuma]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import ale_py
import gymnasium
from _common import native_against_sync, write_record
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from tasks.atari import AtariEnv, AtariVectorEnv

RESULTS = Path(__file__).resolve().parent / "results" / "atari_env.json"


def make(impl: str, game: str, num_envs: int) -> gymnasium.vector.VectorEnv:
    if impl == "native":
        return AtariVectorEnv(num_envs, game)
    return SyncVectorEnv(
        [lambda: AtariEnv(game) for _ in range(num_envs)],
        autoreset_mode=AutoresetMode.SAME_STEP,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=0.5, help="seconds per trial")
    parser.add_argument("--trials", type=int, default=5, help="interleaved trials per config")
    parser.add_argument("--envs", type=int, nargs="+", default=[8, 32])
    parser.add_argument("--game", default="montezuma")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    load_before = os.getloadavg()
    results, speedups = native_against_sync(
        lambda impl, n: make(impl, args.game, n), args.envs, 18, args.trials, args.seconds,
        args.seed,
    )  # fmt: skip
    write_record(
        args.out,
        "atari_env",
        results,
        load_before,
        setup=f"{args.game}, uniformly random actions of 18, autoreset included; "
        "steps/s = vector steps x num_envs / wall time; best and median over interleaved trials",
        speedup_native_over_sync=speedups,
        gymnasium=gymnasium.__version__,
        ale_py=ale_py.__version__,
    )


if __name__ == "__main__":
    main()

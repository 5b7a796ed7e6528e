"""DemoFollower throughput: step() calls per second and environment steps per second.

Synthetic Apple-Gold-like setting: embeddings (x, y, cumulative positive reward) on a 10 x 10
grid, one cell per grid square, demonstrations are random walks of ``--demo-len`` steps. Each
env's "agent" walks its demo with 20% of the states replaced by random squares, so matches,
look-ahead jumps, part switches and completions all happen. Episodes have the demo's length
and start at staggered times, so about N / L envs get a new demo per step, as in training;
set_demo is timed apart from step().

    .venv/bin/python bench/bench_imitation.py
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # numpy only; nothing here uses torch

import argparse
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from _common import command_line, machine_info, write_json

from hdtsil.collect.imitation import DemoFollower
from hdtsil.embedding import EmbeddingSpec

GRID = 10
SPEC = EmbeddingSpec(dim=3, location_dims=(0, 1), delta=(1 / GRID, 1 / GRID))


@dataclass(frozen=True)
class Result:
    """One measured configuration."""

    num_envs: int
    """N."""
    demo_len: int
    """L, steps per demonstration (and per episode)."""
    part_len: int
    """m."""
    lookahead: int
    """Δt."""
    calls: int
    """step() calls per repeat."""
    step_calls_per_s: float
    """Best-of-repeats step() calls per second."""
    env_steps_per_s: float
    """step_calls_per_s * N."""
    median_env_steps_per_s: float
    """Median over repeats of environment steps per second."""
    set_demo_us_per_env: float
    """Mean microseconds of set_demo per env reset."""
    match_fraction: float
    """Fraction of env steps that matched a demo state (sanity: the walk is followed)."""
    resets_per_env_step: float
    """Fraction of env steps with reset_hidden (part switch or completion)."""


def random_walks(rng: np.random.Generator, count: int, length: int) -> np.ndarray:
    """(count, length+1, 3) embeddings of random walks on the grid, apples add reward 1."""
    moves = np.array([[-1, 0], [1, 0], [0, -1], [0, 1], [0, 0]])
    steps = moves[rng.integers(0, 5, size=(count, length))]
    cells = np.empty((count, length + 1, 2), dtype=np.int64)
    cells[:, 0] = rng.integers(0, GRID, size=(count, 2))
    for t in range(length):  # setup only, not timed
        cells[:, t + 1] = np.clip(cells[:, t] + steps[:, t], 0, GRID - 1)
    reward = np.cumsum(rng.random((count, length + 1)) < 0.05, axis=1).astype(np.float64)
    return np.concatenate([(cells + 0.5) / GRID, reward[..., None]], axis=-1)


def bench(num_envs: int, demo_len: int, m: int, dt: int, calls: int, repeats: int, seed: int):
    rng = np.random.default_rng(seed)
    pool = 64
    demos = random_walks(rng, pool, demo_len)
    agent = demos.copy()
    noise = rng.random((pool, demo_len + 1)) < 0.2
    agent[noise] = random_walks(rng, pool, demo_len)[noise]

    follower = DemoFollower(SPEC, num_envs, part_len=m, lookahead=dt, capacity=demo_len + 1)
    env = np.arange(num_envs)
    episode = np.zeros(num_envs, dtype=np.int64)
    t_in_ep = rng.integers(0, demo_len, size=num_envs)  # staggered episode phases
    follower.set_demo(env, [demos[i % pool] for i in env])
    rewards = np.zeros(num_envs)

    def run(n_calls: int) -> tuple[float, float, int, int, int]:
        nonlocal t_in_ep
        step_time = demo_time = 0.0
        resets = matches = n_set = 0
        for _ in range(n_calls):
            which = (env + episode) % pool
            nxt = agent[which, t_in_ep + 1]
            t0 = time.perf_counter()
            res = follower.step(nxt, rewards)
            step_time += time.perf_counter() - t0
            matches += int(res.matched.sum())
            resets += int(res.reset_hidden.sum())
            t_in_ep = t_in_ep + 1
            ended = np.flatnonzero(t_in_ep == demo_len)
            if ended.size:
                episode[ended] += 1
                t_in_ep[ended] = 0
                new = [demos[(i + episode[i]) % pool] for i in ended]
                t0 = time.perf_counter()
                follower.set_demo(ended, new)
                demo_time += time.perf_counter() - t0
                n_set += ended.size
        return step_time, demo_time, n_set, matches, resets

    run(min(50, calls))  # warm-up
    rates, demo_us, match_frac, reset_frac = [], [], [], []
    for _ in range(repeats):
        step_time, demo_time, n_set, matches, resets = run(calls)
        rates.append(calls / step_time)
        demo_us.append(1e6 * demo_time / max(n_set, 1))
        match_frac.append(matches / (calls * num_envs))
        reset_frac.append(resets / (calls * num_envs))
    best = max(rates)
    return Result(
        num_envs=num_envs,
        demo_len=demo_len,
        part_len=m,
        lookahead=dt,
        calls=calls,
        step_calls_per_s=round(best, 1),
        env_steps_per_s=round(best * num_envs),
        median_env_steps_per_s=round(float(np.median(rates)) * num_envs),
        set_demo_us_per_env=round(float(np.mean(demo_us)), 2),
        match_fraction=round(float(np.mean(match_frac)), 3),
        resets_per_env_step=round(float(np.mean(reset_frac)), 3),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[32, 1024])
    parser.add_argument("--demo-len", type=int, nargs="+", default=[45])
    parser.add_argument("--part-len", type=int, default=10)
    parser.add_argument("--lookahead", type=int, default=10)
    parser.add_argument("--calls", type=int, default=2000, help="step() calls per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("bench/results/imitation.json"))
    args = parser.parse_args()

    results = []
    for demo_len in args.demo_len:
        for n in args.envs:
            r = bench(
                n, demo_len, args.part_len, args.lookahead, args.calls, args.repeats, args.seed
            )
            results.append(asdict(r))
            print(
                f"N={n:5d} L={demo_len:5d}: {r.step_calls_per_s:10.1f} step()/s, "
                f"{r.env_steps_per_s:12,d} env-steps/s (median {r.median_env_steps_per_s:,d}), "
                f"set_demo {r.set_demo_us_per_env:.1f} us/env, match {r.match_fraction:.2f}, "
                f"reset {r.resets_per_env_step:.3f}",
                flush=True,
            )
    payload = {
        "benchmark": "DemoFollower.step throughput",
        "command": command_line(),
        "machine": machine_info(note="2 CPU cores shared with other jobs; numbers are indicative"),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "results": results,
    }
    write_json(args.out, payload)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

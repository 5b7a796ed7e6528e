"""Training throughput: environment steps per second, learning included (``--task``, default
Apple-Gold).

For each configuration, a :class:`hdtsil.FlatDTSIL` with the task's defaults (Apple-Gold: 32 envs
x 128 steps, Table 1) runs ``--warmup`` iterations, then ``--iters`` timed iterations; the time of
each phase is measured around the collector and the learner's parts (PPO, SL, SIL). Configs:

- ``dtsil``: as it trains early on, SL accuracy below 0.75, so J = 10 SL updates per iteration;
- ``dtsil_j1``: the steady state once SL accuracy >= 0.75 (J = 1), forced from the start;
- ``ppo``: the plain PPO baseline in the same loop (no demonstrations, no SL);
- ``ppo_sil``, ``dtra``: with ``--all``;
- ``hdtsil``: the hierarchical agent (:class:`hdtsil.HierarchicalDTSIL`, ``--task train12``),
  its phases the collector (two-level controller), the low and the high level's PPO updates
  and the supervised updates of both levels.

``--from RUN_DIR`` (hierarchical agent) times iterations of the agent of a run's checkpoint
instead of a fresh one: the state late in a run (a full buffer, exploitation, more high-level
decisions per iteration), which a fresh agent's first iterations do not show; the run
directory is only read.

``--set PATH=VALUE`` (repeatable) adds a config override to every configuration, e.g.
``--set net.cnn_dtype=float32`` against the Atari default bfloat16.

``--threads 1,2`` measures every configuration with each torch thread count, interleaved:
``--rounds`` rounds, each running every (configuration, threads) pair once with a fresh agent,
so that load drifting over the invocation falls on all pairs alike; each result row gives the
steps/s of every round and their median.

Results (JSON, with the command line, torch threads and machine load) go to
``bench/results/train.json`` unless ``--out`` says otherwise::

    python bench/bench_train.py --threads 1,2 --rounds 3
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np
import torch
from _common import write_record

import tasks
from hdtsil.agents.flat import FlatDTSIL
from hdtsil.agents.hierarchical import HierarchicalDTSIL
from hdtsil.config import RunConfig, apply_overrides, default_config_for

CONFIGS = {
    "dtsil": ("dtsil", []),
    "dtsil_j1": ("dtsil", ["sl.updates_below=1"]),
    "ppo": ("ppo", []),
    "ppo_sil": ("ppo_sil", []),
    "dtra": ("dtra", []),
    "hdtsil": ("hdtsil", []),
}


class PhaseTimer:
    """Wraps a callable and accumulates the seconds spent in it."""

    def __init__(self, fn):  # type: ignore[no-untyped-def]
        self.fn = fn
        self.seconds = 0.0

    def __call__(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0


def bench(
    name: str,
    iters: int,
    warmup: int,
    seed: int,
    threads: int,
    task: str = "apple_gold",
    extra: tuple[str, ...] = (),
    from_run: str | None = None,
) -> dict[str, object]:
    algo, overrides = CONFIGS[name]
    overrides = [*overrides, *extra]
    cfg = apply_overrides(
        default_config_for(tasks.get(task), algo),
        [
            *overrides,
            "sl.min_demos=1",
            f"seed={seed}",
            f"torch_threads={threads}",
            "progress=false",
            "tensorboard=false",
        ],
    )
    if algo == "hdtsil":
        return _bench_hierarchical(name, overrides, cfg, iters, warmup, from_run)
    if from_run is not None:
        raise SystemExit("bench_train: --from works with the hierarchical agent (--configs hdtsil)")
    agent = FlatDTSIL(task, cfg)
    for _ in range(warmup):
        agent.iterate()
    import hdtsil.agents.learner as loop

    timers = {
        "collect": PhaseTimer(agent.collector.collect),
        "ppo": PhaseTimer(loop.ppo_update),
        "sl": PhaseTimer(loop.sl_update),
        "sil": PhaseTimer(loop.sil_update),
    }
    agent.collector.collect = timers["collect"]  # type: ignore[method-assign]
    saved = loop.ppo_update, loop.sl_update, loop.sil_update
    loop.ppo_update, loop.sl_update, loop.sil_update = timers["ppo"], timers["sl"], timers["sil"]
    try:
        wall, sl_updates = _timed(agent, iters)
    finally:
        loop.ppo_update, loop.sl_update, loop.sil_update = saved
    return _record(
        name, algo, overrides, iters, cfg.agent.batch_size, wall, timers, sl_updates, agent
    )


def _timed(agent: FlatDTSIL | HierarchicalDTSIL, iters: int) -> tuple[float, int]:
    """Seconds for ``iters`` iterations, and the supervised updates they made."""
    sl_updates = 0
    t0 = time.perf_counter()
    for _ in range(iters):
        sl_updates += agent.iterate().sl_updates
    return time.perf_counter() - t0, sl_updates


def _record(
    name: str,
    algo: str,
    overrides: list[str],
    iters: int,
    batch: int,
    wall: float,
    timers: dict[str, PhaseTimer],
    sl_updates: int,
    agent: FlatDTSIL | HierarchicalDTSIL,
) -> dict[str, object]:
    """One configuration's result row: steps/s and the seconds per iteration of each phase."""
    steps = iters * batch
    phases = {k: round(t.seconds / iters, 4) for k, t in timers.items()}
    phases["other"] = round(wall / iters - sum(phases.values()), 4)
    return {
        "config": name,
        "algo": algo,
        "overrides": overrides,
        "iterations": iters,
        "env_steps": steps,
        "seconds": round(wall, 3),
        "steps_per_s": round(steps / wall, 1),
        "seconds_per_iteration": phases,
        "sl_updates_per_iteration": sl_updates / iters,
        "num_cells_at_end": agent.buffer.stats().num_cells,
    }


def _bench_hierarchical(
    name: str,
    overrides: list[str],
    cfg: RunConfig,
    iters: int,
    warmup: int,
    from_run: str | None = None,
) -> dict[str, object]:
    if from_run is None:
        agent = HierarchicalDTSIL(cfg.task, cfg)
    else:  # the run's own state and config, with this invocation's threads
        if overrides:
            raise SystemExit("bench_train: --from takes the run's config; no --set with it")
        agent = HierarchicalDTSIL.load(from_run)
        torch.set_num_threads(cfg.torch_threads)
        agent.zero_shot.next = math.inf  # no periodic test evaluation inside the timed iterations
    for _ in range(warmup):
        agent.iterate()
    import hdtsil.agents.learner as loop

    ppo = loop.ppo_update
    timers = {
        "collect": PhaseTimer(agent.collector.collect),
        "ppo_low": PhaseTimer(ppo),
        "ppo_high": PhaseTimer(ppo),
        "sl": PhaseTimer(agent.learner.imitation.update),
    }

    def ppo_of_level(net, opt, batch, config, rng, loss_name="PPO loss"):  # type: ignore[no-untyped-def]
        timer = timers["ppo_high" if loss_name.startswith(loop.HIGH) else "ppo_low"]
        return timer(net, opt, batch, config, rng, loss_name)

    agent.collector.collect = timers["collect"]  # type: ignore[method-assign]
    agent.learner.imitation.update = timers["sl"]  # type: ignore[method-assign]
    steps0 = agent.env_steps
    loop.ppo_update = ppo_of_level
    try:
        wall, sl_updates = _timed(agent, iters)
    finally:
        loop.ppo_update = ppo
    row = _record(
        name, "hdtsil", overrides, iters, agent.config.agent.batch_size, wall, timers,
        sl_updates, agent,
    )  # fmt: skip
    if from_run is not None:
        row["from_run"] = from_run
        row["from_env_steps"] = int(steps0)
        row["high_decisions_per_iteration"] = float(
            np.mean([m.extra["high_decisions"] for m in agent.history[-iters:]])
        )
    return row


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", default="1", help="torch thread counts, comma-separated")
    p.add_argument("--rounds", type=int, default=1, help="interleaved rounds")
    p.add_argument("--iters", type=int, default=6, help="timed iterations per config")
    p.add_argument("--warmup", type=int, default=2, help="untimed iterations first")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--task", default="apple_gold", help="task (its family's defaults)")
    p.add_argument("--configs", default="dtsil,dtsil_j1,ppo", help="comma-separated")
    p.add_argument("--all", action="store_true", help="every config")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="config override for every configuration (repeatable), e.g. net.cnn_dtype=float32",
    )
    p.add_argument(
        "--from",
        dest="from_run",
        default=None,
        metavar="RUN_DIR",
        help="time the hierarchical agent of this run's checkpoint (only read)",
    )
    p.add_argument("--out", default="bench/results/train.json")
    args = p.parse_args()
    names = list(CONFIGS) if args.all else args.configs.split(",")
    threads = [int(t) for t in args.threads.split(",")]
    load_before = os.getloadavg()
    runs: dict[tuple[str, int], list[dict[str, object]]] = {}
    for rnd in range(args.rounds):
        for name in names:
            for n in threads:
                r = bench(
                    name, args.iters, args.warmup, args.seed, n, args.task, tuple(args.set),
                    args.from_run,
                )  # fmt: skip
                r["torch_threads"] = torch.get_num_threads()
                r["round"] = rnd
                print(json.dumps(r), flush=True)
                runs.setdefault((name, n), []).append(r)
    results = []
    for rs in runs.values():
        sps = [float(r["steps_per_s"]) for r in rs]  # type: ignore[arg-type]
        row = dict(rs[-1])
        row.pop("round")
        row["rounds_steps_per_s"] = sps
        row["steps_per_s"] = round(float(sorted(sps)[len(sps) // 2]), 1)  # the median round
        results.append(row)
    write_record(
        args.out,
        f"training throughput on {args.task} (env steps/s, learning included)",
        results,
        load_before,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

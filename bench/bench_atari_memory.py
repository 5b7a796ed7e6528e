"""Memory of the trajectory buffer on an Atari game (Appendix B.3) as its cells grow.

Trains the flat agent (default DTSIL on Montezuma's Revenge, the task's Table-1 config) and,
every ``--every`` iterations, records the buffer's cells and rooms and three byte counts:

- ``buffer_bytes``: what this buffer holds (``TrajectoryBuffer.nbytes``): trajectories are
  prefixes of stored episodes, and an entry keeps its observations only while its visit count
  is below ``buffer.obs_max_visits``;
- ``per_entry_bytes``: the same entries stored one trajectory per entry, observations for the
  same entries (the layout of B.3, each entry holding its own copy of its trajectory);
- ``per_entry_all_obs_bytes``: one trajectory per entry with every entry's observations.

The two per-entry figures are computed from the buffer's own entries (their lengths and which
hold observations), so all three are at the same number of cells. Results go to
``bench/results/atari_memory.json``::

    python bench/bench_atari_memory.py --steps 300000 --obs-max-visits 100
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from _common import write_record

import tasks
from hdtsil import FlatDTSIL
from hdtsil.config import apply_overrides, default_config_for
from hdtsil.state.metrics import Metrics


def measure(agent: FlatDTSIL, m: Metrics) -> dict[str, float]:
    """The numbers of one record (module doc), after the iteration whose metrics are ``m``."""
    buf = agent.buffer
    arr = buf.entry_arrays()
    states = arr["length"] + 1  # e_0 .. e_step
    col = agent.collector
    obs_space = getattr(col, "observation_space", None) or col.env.single_observation_space
    obs_bytes = int(np.prod(obs_space.shape)) * np.dtype(obs_space.dtype).itemsize
    per_state = 4 * agent.spec.dim + 8 + 4  # float32 embedding, int64 action, float32 reward
    stats = buf.stats()
    return {
        "env_steps": m.env_steps,
        "frames": agent.task.frames_per_step * m.env_steps,
        "cells": m.num_cells,
        "rooms": int(m.extra.get("rooms_visited", 0)),
        "best_reward": m.best_reward,
        "entries_with_obs": int(arr["holds_obs"].sum()),
        "stored_states": stats.num_stored_steps,
        "stored_obs": stats.num_obs_steps,
        "buffer_bytes": m.buffer_bytes,
        "per_entry_bytes": int(
            states.sum() * per_state + states[arr["holds_obs"]].sum() * obs_bytes
        ),
        "per_entry_all_obs_bytes": int(states.sum() * (per_state + obs_bytes)),
        "median_visits": float(np.median(arr["visits"])) if len(arr["visits"]) else float("nan"),
    }


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--task", default="montezuma")
    p.add_argument("--algo", default="dtsil")
    p.add_argument("--steps", type=float, default=300_000, help="agent steps (4 frames each)")
    p.add_argument(
        "--horizon", type=float, default=None, help="total_steps of the schedule (default --steps)"
    )
    p.add_argument("--obs-max-visits", type=int, default=None, help="default: the task's config")
    p.add_argument("--every", type=int, default=4, help="iterations between records")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], help="config override k=v")
    p.add_argument("--out", default="bench/results/atari_memory.json")
    args = p.parse_args()

    spec = tasks.get(args.task)
    cfg = default_config_for(spec, args.algo)
    over = [
        f"total_steps={int(args.horizon or args.steps)}",
        f"seed={args.seed}",
        "progress=false",
        "tensorboard=false",
    ]
    if args.obs_max_visits is not None:
        over.append(f"buffer.obs_max_visits={args.obs_max_visits}")
    cfg = apply_overrides(cfg, [*over, *args.set])
    load_before = os.getloadavg()
    agent = FlatDTSIL(spec, cfg)
    records = []
    t0 = time.perf_counter()
    while agent.env_steps < int(args.steps):
        m = agent.iterate()
        if agent.updates % args.every == 0 or agent.env_steps >= int(args.steps):
            r = measure(agent, m)
            r["wall_s"] = round(time.perf_counter() - t0, 1)
            records.append(r)
            print(
                {
                    k: r[k]
                    for k in (
                        "frames",
                        "cells",
                        "rooms",
                        "buffer_bytes",
                        "per_entry_bytes",
                        "per_entry_all_obs_bytes",
                    )
                },
                flush=True,
            )
            write_record(
                args.out,
                "atari buffer memory as cells grow",
                records,
                load_before,
                setup=(
                    f"{args.algo} on {args.task}, seed {args.seed}, obs_max_visits "
                    f"{cfg.agent.buffer.obs_max_visits}, {cfg.agent.num_envs} envs, "
                    "one torch thread"
                ),
                obs_max_visits=cfg.agent.buffer.obs_max_visits,
            )


if __name__ == "__main__":
    main()

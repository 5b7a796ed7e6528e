"""LeRobot export and import on real runs, in the LeRobot environment.

    .venv-lerobot/bin/python bench/bench_lerobot.py RUN_DIR [RUN_DIR ...] --out RESULT.json

For each run directory: export every stored trajectory (``hdtsil.datasets.lerobot.export_run``, with
the embedding also as environment state), load the dataset back with ``LeRobotDataset`` and
compare episode count, frame counts per episode, actions, states and rewards with the
buffer's; seed an empty buffer from the dataset and compare its entries with the run's (cells,
trajectories); train an ACT policy a few steps on it (on its images, or on the environment
state where it has none). Times each step. The result file records the command, the commit
and whether the tree was clean.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hdtsil.buffer import TrajectoryBuffer  # noqa: E402
from hdtsil.datasets.lerobot import (  # noqa: E402
    _lerobot_dataset,
    export_run,
    seed_buffer,
    select_entries,
    train_act,
)


def _git() -> dict:
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT)
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    return {"commit": commit.stdout.strip(), "clean": dirty.stdout.strip() == ""}


def _columns(ds, key: str) -> list[np.ndarray]:
    table = ds.hf_dataset.with_format(None).data
    ep = np.asarray(table.column("episode_index").to_pylist())
    col = np.asarray(table.column(key).to_pylist())
    return [col[ep == i] for i in range(ds.num_episodes)]


def check_run(run: Path, work: Path, act_steps: int) -> dict:
    LeRobotDataset = _lerobot_dataset()
    buffer = TrajectoryBuffer.load(run / "buffer")
    entries = select_entries(buffer)
    out = work / run.name
    t0 = time.perf_counter()
    summary = export_run(run, out, env_state=True)
    t_export = time.perf_counter() - t0
    t0 = time.perf_counter()
    ds = LeRobotDataset(f"local/{out.name}", root=out)
    t_load = time.perf_counter() - t0
    lengths = [int(v) for v in ds.meta.episodes["length"]]
    acts, states, rews = (_columns(ds, k) for k in ("action", "observation.state", "next.reward"))
    same_actions = all(
        np.array_equal(a.reshape(e.demo.actions.shape), e.demo.actions.astype(a.dtype))
        for a, e in zip(acts, entries, strict=True)
    )
    same_states = all(
        np.array_equal(s, e.demo.embeddings[:-1]) for s, e in zip(states, entries, strict=True)
    )
    same_rewards = all(
        np.array_equal(r.reshape(-1), e.demo.rewards) for r, e in zip(rews, entries, strict=True)
    )
    t0 = time.perf_counter()
    seeded = TrajectoryBuffer(buffer.spec, buffer.config, seed=0)
    seed_buffer(seeded, out, json.loads((run / "config.json").read_text())["task"])
    t_seed = time.perf_counter() - t0

    def cells(buf):
        return {(e.key, e.start_key): e.demo for e in buf.entries()}

    a, b = cells(buffer), cells(seeded)
    same_traj = sum(
        k in b
        and np.array_equal(b[k].embeddings, d.embeddings)
        and np.array_equal(b[k].actions, d.actions)
        and np.array_equal(b[k].rewards, d.rewards)
        for k, d in a.items()
    )
    result = {
        "run": str(run),
        "task": json.loads((run / "config.json").read_text())["task"],
        "buffer_entries": len(buffer),
        "exported_episodes": summary.episodes,
        "exported_frames": summary.frames,
        "lerobot_episodes": ds.num_episodes,
        "lerobot_frames": ds.num_frames,
        "frame_counts_equal": lengths == [e.demo.length for e in entries],
        "actions_equal": same_actions,
        "states_equal": same_states,
        "rewards_equal": same_rewards,
        "images": summary.images,
        "image_note": summary.image_note,
        "dataset_bytes": sum(p.stat().st_size for p in out.rglob("*") if p.is_file()),
        "seeded_cells": len(seeded),
        "same_cells": a.keys() == b.keys(),
        "same_trajectories": int(same_traj),
        "export_s": round(t_export, 2),
        "load_s": round(t_load, 2),
        "read_and_seed_s": round(t_seed, 2),
    }
    if act_steps:
        t0 = time.perf_counter()
        losses = train_act(out, act_steps)
        result["act"] = {
            "inputs": "observation.state + "
            + ("observation.image" if summary.images else "observation.environment_state"),
            "steps": len(losses),
            "first_loss": losses[0],
            "last_loss": losses[-1],
            "finite": bool(np.isfinite(losses).all()),
            "seconds": round(time.perf_counter() - t0, 2),
        }
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--act-steps", type=int, default=20)
    args = p.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for run in args.runs:
            results.append(check_run(run, Path(tmp), args.act_steps))
            print(json.dumps(results[-1]))
    import lerobot
    import torch

    doc = {
        "command": " ".join([".venv-lerobot/bin/python", "bench/bench_lerobot.py", *sys.argv[1:]]),
        **_git(),
        "lerobot": lerobot.__version__,
        "torch": torch.__version__,
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()

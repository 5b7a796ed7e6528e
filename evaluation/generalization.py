"""Zero-shot generalisation of a trained agent to maze structures it never saw.

``python -m evaluation generalization RUN_DIR --tasks test6 --episodes 100 [--mazes DIR]
[--greedy [low|high]]``: :func:`evaluate_run` runs the agent of RUN_DIR on the task's (or the
directory's) structures with the networks and the buffer unchanged, and writes per structure
and overall mean return, gold rate, apple-trap rate and return normalised by the exact
planner's optimum (:mod:`maze_generator.scoring`). The protocol: docs/hierarchy.md,
"Zero-shot evaluation".
"""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
from pathlib import Path
from typing import Any

import numpy as np

import tasks
from hdtsil.agents import FlatDTSIL, HierarchicalDTSIL
from hdtsil.collect.hierarchy import greedy_mode
from hdtsil.config import load_json
from hdtsil.state.files import atomic_write_text
from maze_generator.io import load
from maze_generator.scoring import score_zero_shot
from tasks.apple_gold import maze_suite

__all__ = ["evaluate_run", "load_maze_dir"]


def load_maze_dir(directory: str | os.PathLike[str]) -> Any:
    """The structures of every ``*.txt`` file in ``directory`` as an unregistered task."""
    d = Path(directory)
    if not d.is_dir():
        raise ValueError(f"--mazes {d}: not a directory")
    files = sorted(d.glob("*.txt"))
    if not files:
        raise ValueError(f"--mazes {d}: no .txt structure files there")
    structures = tuple(load(f) for f in files)  # StructureFormatError names file and line
    return maze_suite(f"mazes:{d.name}", structures)


def _summary(returns: np.ndarray, gold: np.ndarray, trapped: np.ndarray, norm: np.ndarray) -> dict:
    return {
        "episodes": int(returns.size),
        "mean_return": float(returns.mean()),
        "gold_rate": float(gold.mean()),
        "trap_rate": float(trapped.mean()),
        "normalized_return": float(norm.mean()),
    }


def _commit() -> dict[str, Any]:
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain"], capture_output=True, text=True
        ).stdout.strip()
    except OSError:
        return {"commit": None, "clean": None}
    return {"commit": head or None, "clean": not dirty if head else None}


def evaluate_run(
    run_dir: str | os.PathLike[str],
    task: str | None = "test6",
    episodes: int = 100,
    mazes: str | os.PathLike[str] | None = None,
    seed: int = 1_000_003,
    greedy: bool | str = False,
    command: str = "",
    goal: str | None = None,
) -> dict[str, Any]:
    """Evaluate the agent of ``run_dir`` zero-shot; writes the JSON and CSV files and returns
    the JSON document."""
    run = Path(run_dir)
    if not (run / "checkpoint.pt").is_file():
        raise ValueError(f"{run}: no checkpoint.pt (is it a run directory?)")
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    spec = load_maze_dir(mazes) if mazes is not None else tasks.resolve(task)
    algo = load_json((run / "config.json").read_text(), str(run / "config.json")).agent.algo
    mode = _greedy_mode(greedy, algo)
    if algo == "hdtsil":
        agent: Any = HierarchicalDTSIL.load(run)
        before = agent.buffer.to_bytes()
        goal = agent.config.agent.hier.goal if goal is None else goal
        res = agent.evaluate(episodes, task=spec, seed=seed, greedy=greedy, goal=goal)
    else:  # a flat agent: its own evaluation (exploitation demos from its training buffer)
        agent = FlatDTSIL.load(run)
        before = agent.buffer.to_bytes()
        res = agent.evaluate(episodes, exploit=True, seed=seed, task=spec, greedy=mode == "both")
        if res.gold_cells is None:
            raise ValueError(f"{run}: the task's envs do not report gold cells")
    if agent.buffer.to_bytes() != before:  # the protocol
        raise RuntimeError("zero-shot evaluation changed the buffer")
    sc = score_zero_shot(spec.structures, res)
    per = []
    for local, st in enumerate(spec.structures):
        sel = res.local_structure == local
        if not sel.any():
            continue
        row = {"structure": st.name, "id": int(res.structure[sel][0])}
        row.update(_summary(res.returns[sel], res.gold[sel], sc.trapped[sel], sc.normalized[sel]))
        per.append(row)
    doc = {
        "run": str(run),
        "algo": algo,
        "task": spec.name,
        "episodes": int(episodes),
        "seed": int(seed),
        "greedy": mode,
        "goal": goal,
        "env_steps_trained": int(agent.env_steps),
        "command": command,
        **_commit(),
        "overall": _summary(res.returns, res.gold, sc.trapped, sc.normalized),
        "per_structure": per,
    }
    name = spec.name.replace(":", "_").replace("/", "_")
    if mode != "none":  # sampled actions keep the plain name; each greedy mode its own file
        name += "_greedy" if mode == "both" else f"_greedy_{mode}"
    if goal == "given":  # navigation with a given goal: its own file
        name += "_given_goal"
    atomic_write_text(run / f"generalization_{name}.json", json.dumps(doc, indent=2) + "\n")
    buf = io.StringIO()
    w = csv.writer(buf)
    keys = ["structure", "id", "episodes", "mean_return", "gold_rate", "trap_rate",
            "normalized_return"]  # fmt: skip
    w.writerow(keys)
    for row in [*per, {"structure": "overall", "id": -1, **doc["overall"]}]:
        w.writerow([row[k] for k in keys])
    atomic_write_text(run / f"generalization_{name}.csv", buf.getvalue())
    return doc


def _greedy_mode(greedy: bool | str, algo: str) -> str:
    """ "none" (sampled actions), "both", "low" or "high"; one level only for the hierarchy."""
    mode = greedy_mode(greedy)
    if algo != "hdtsil" and mode in ("low", "high"):
        raise ValueError(f"--greedy {mode}: a {algo} agent has one level (use --greedy)")
    return mode


def format_table(doc: dict[str, Any]) -> str:
    """The per-structure table of :func:`evaluate_run`'s document."""
    head = f"{'structure':<16}{'episodes':>9}{'return':>9}{'gold':>7}{'trap':>7}{'norm':>7}"
    acting = {"none": "sampled actions", "both": "greedy", "low": "greedy low level",
              "high": "greedy high level"}[greedy_mode(doc.get("greedy", False))]  # fmt: skip
    lines = [
        f"zero-shot on {doc['task']} ({doc['env_steps_trained']} training steps, {acting}"
        + (", goal given)" if doc.get("goal") == "given" else ")"),
        head,
    ]
    for row in [*doc["per_structure"], {"structure": "overall", **doc["overall"]}]:
        lines.append(
            f"{row['structure']:<16}{row['episodes']:>9}{row['mean_return']:>9.2f}"
            f"{row['gold_rate']:>7.2f}{row['trap_rate']:>7.2f}{row['normalized_return']:>7.3f}"
        )
    return "\n".join(lines)

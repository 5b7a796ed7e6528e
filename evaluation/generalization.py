"""Zero-shot generalisation of a trained agent to maze structures it never saw.

``python -m evaluation generalization SOURCE --tasks test6 --episodes 100 [--mazes DIR]
[--seeds S ...] [--greedy [low|high]] [--out FILE]``: :func:`evaluate_run` runs the agent of
SOURCE (a run directory, a checkpoint file or an agent file from ``agent.save_agent``) on the
task's (or the directory's) structures, ``--episodes`` episodes on every structure for every
evaluation seed, with the networks and the buffer unchanged, and writes per structure and
overall mean return, gold rate, apple-trap rate and return normalised by the exact planner's
optimum (:mod:`maze_generator.scoring`), each with its 95 % percentile-bootstrap interval
over the episodes (:mod:`evaluation.intervals`).

``python -m evaluation generalization-table FILE ...`` (:func:`combine`): several runs' JSON
files (one per training seed) as one table, mean over seeds with a bootstrap interval over
seeds, and each seed's row. The protocol: docs/hierarchy.md, "Zero-shot evaluation".
"""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

import tasks
from evaluation.intervals import Bootstrap
from hdtsil.agents import agent_class
from hdtsil.agents.base import AGENT_FILE_CONTENTS
from hdtsil.collect.hierarchy import greedy_mode
from hdtsil.config import RunConfig, algo_spec, component_seeds, from_dict, load_json
from hdtsil.state.checkpoint import load_checkpoint
from hdtsil.state.files import atomic_write_text
from maze_generator.io import load
from maze_generator.planner import OPTIMAL, Query, solve
from maze_generator.scoring import score_zero_shot
from maze_generator.structure import Structure
from tasks.apple_gold import APPLE_GOLD_SHAPE, maze_suite

__all__ = [
    "DEFAULT_SEED",
    "METRICS",
    "AgentSource",
    "check_eval_seeds",
    "combine",
    "evaluate_run",
    "format_combined",
    "format_table",
    "load_agent_source",
    "load_maze_dir",
    "write_combined",
]

DEFAULT_SEED = 1_000_003
"""The evaluation seed when none is given (env i of an evaluation is seeded seed + i)."""
METRICS = ("normalized_return", "gold_rate", "trap_rate", "mean_return")
"""The per-episode quantities averaged in every row, each with its interval."""
FORMAT = "hdtsil-generalization"
TABLE_FORMAT = "hdtsil-generalization-table"
VERSION = 2
"""2: episodes per structure, several evaluation seeds, intervals, the protocol recorded."""

DEFAULT_BOOTSTRAP = Bootstrap()
"""10,000 resamples, seed 0, 95 % (:mod:`evaluation.intervals`)."""
REACH_GOLD = Query(gold="must")
"""The planner's query of the best return among trajectories that end on the gold."""

_ACTING = {"none": "sampled", "both": "greedy", "low": "greedy low level",
           "high": "greedy high level"}  # fmt: skip


# ----------------------------------------------------------------------------- the agent


class AgentSource:
    """A loaded agent and where it came from (``kind``: run directory, checkpoint, agent file)."""

    def __init__(self, agent: Any, algo: str, path: Path, kind: str) -> None:
        self.agent, self.algo, self.path, self.kind = agent, algo, path, kind

    @property
    def config(self) -> RunConfig:
        return self.agent.config


def load_agent_source(source: str | os.PathLike[str]) -> AgentSource:
    """The agent of a run directory, a checkpoint file (``agent.save``) or an agent file
    (``agent.save_agent``: networks and config only).

    An agent file holds no buffer: the hierarchical agent's protocols (its own goal, from the
    goal network the file holds, and the given goal) and the flat
    methods that act from their networks alone (PPO, PPO+EXP, PPO+SIL, SVPG) run from it; a
    flat DTSIL or DTRA agent follows demonstrations from its buffer and is refused (ValueError
    saying so)."""
    path = Path(source)
    if path.is_dir():
        if not (path / "checkpoint.pt").is_file():
            raise ValueError(f"{path}: no checkpoint.pt (is it a run directory?)")
        cfg_path = path / "config.json"
        if not cfg_path.is_file():
            raise ValueError(f"{path}: no config.json (is it a run directory?)")
        algo = load_json(cfg_path.read_text(), str(cfg_path)).agent.algo
        return AgentSource(agent_class(algo).load(path), algo, path, "run directory")
    if not path.is_file():
        raise ValueError(f"{path}: neither a run directory nor an agent file")
    ckpt = load_checkpoint(path)  # CheckpointError names a file that is not one
    algo = from_dict(RunConfig, ckpt.config).agent.algo
    if ckpt.extra.get("contents") != AGENT_FILE_CONTENTS:
        return AgentSource(agent_class(algo).load(path), algo, path, "checkpoint")
    if algo_spec(algo).uses_demo:
        raise ValueError(
            f"{path}: an agent file holds no buffer, and a flat {algo} agent's evaluation "
            "follows exploitation demonstrations from its buffer; evaluate its run directory "
            "(or a checkpoint from agent.save) instead"
        )
    return AgentSource(agent_class(algo).load_agent(path), algo, path, "agent file")


def check_eval_seeds(seeds: Sequence[int], config: RunConfig, span: int | None = None) -> list[int]:
    """The evaluation seeds, checked apart from the training seeds (ValueError naming them).

    An evaluation with seed s seeds its env i with s + i (i below ``span``, default
    ``ppo.num_envs``; a test-time memory's envs follow them); training seeded env i with
    ``component_seeds(seed).env + i``. Refused: a seed equal to the run's training seed, a
    seed whose envs share a seed with the training envs, two evaluation seeds whose envs share
    one (their episodes would repeat)."""
    out = [int(s) for s in seeds]
    if not out:
        raise ValueError("--seeds: give at least one evaluation seed")
    n = config.agent.num_envs if span is None else int(span)
    train_env = component_seeds(config.seed).env
    for s in out:
        if s < 0:
            raise ValueError(f"--seeds: {s} is negative")
        if s == config.seed:
            raise ValueError(f"--seeds: {s} is the run's training seed; evaluate with another")
        if s < train_env + config.agent.num_envs and train_env < s + n:
            raise ValueError(
                f"--seeds: {s} seeds envs {s}..{s + n - 1}, which overlap the training envs' "
                f"seeds {train_env}..{train_env + config.agent.num_envs - 1} "
                f"(component_seeds({config.seed}).env + i)"
            )
    for i, a in enumerate(out):
        for b in out[i + 1 :]:
            if abs(a - b) < n:
                raise ValueError(
                    f"--seeds: {a} and {b} are less than {n} apart, so their envs share seeds "
                    f"(env i of seed s is seeded s + i, i < {n})"
                )
    return out


# ----------------------------------------------------------------------------- mazes


def _grid_first_line(path: Path) -> int:
    """Line number of the first grid row of a structure file (its top wall row)."""
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if line.rstrip().startswith("#"):
            return number
    return 1


def load_maze_dir(directory: str | os.PathLike[str], shape: tuple[int, int] | None = None) -> Any:
    """The structures of every ``*.txt`` file in ``directory`` (sorted by file name) as an
    unregistered task, each structure named by its file's name (without ``.txt``).

    Checked on load, each error naming the file (and the line where there is one): the text
    format (:func:`maze_generator.io.load`: empty, not UTF-8, no gold, a gold cut off from the
    start, an open border, ...), one shape for all files and, when given, ``shape`` (the
    agent's map), and the planner's optimum of every start x gold pair: the gold reachable
    within the time limit with a positive return (the normalised return divides by it)."""
    d = Path(directory)
    if not d.is_dir():
        raise ValueError(f"--mazes {d}: not a directory")
    files = sorted(p for p in d.glob("*.txt") if p.is_file())
    if not files:
        raise ValueError(f"--mazes {d}: no .txt structure files there")
    structures: list[Structure] = []
    for f in files:
        s = load(f)  # StructureFormatError names file and line
        structures.append(replace(s, name=f.stem))
    first = structures[0]
    for f, s in zip(files, structures, strict=True):
        if s.shape != first.shape:
            raise ValueError(
                f"{f}: {s.height}x{s.width} (HxW), but {files[0].name} is "
                f"{first.height}x{first.width}; the files of one directory must share a shape"
            )
        if shape is not None and s.shape != tuple(shape):
            raise ValueError(
                f"{f}: {s.height}x{s.width} (HxW); the agent was trained on {shape[0]}x"
                f"{shape[1]} maps and evaluates only mazes of that shape"
            )
    for f, s in zip(files, structures, strict=True):
        reach = solve(s, s.gold_cells, REACH_GOLD).returns  # (G, H, W), -inf: not in time
        optimal = solve(s, s.gold_cells, OPTIMAL).returns
        for j, (gr, gc) in enumerate(s.gold_cells):
            for sr, sc in s.start_cells:
                if not np.isfinite(reach[j, sr, sc]):
                    why = f"cannot be reached within the time limit ({s.time_limit} steps)"
                elif optimal[j, sr, sc] <= 0:
                    why = f"gives an optimal return of {optimal[j, sr, sc]:.2f} (must be > 0)"
                else:
                    continue
                raise ValueError(
                    f"{f}, line {_grid_first_line(f) + gr}: gold cell at column {gc} (row {gr}) "
                    f"{why} from start cell (row {sr}, column {sc})"
                )
    return maze_suite(f"mazes:{d.name}", tuple(structures))


# ----------------------------------------------------------------------------- one run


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


def _summary(values: dict[str, np.ndarray], groups: np.ndarray, boot: Bootstrap) -> dict:
    """Means and intervals of the per-episode ``values``; intervals stratified by ``groups``
    (the structure of each episode: resampled within each structure)."""
    out: dict[str, Any] = {"episodes": int(groups.size)}
    for m in METRICS:
        x = values[m]
        out[m] = float(x.mean())
        out[f"{m}_ci"] = boot.ci(x, groups)
    return out


def _greedy_mode(greedy: bool | str, algo: str) -> str:
    """ "none" (sampled actions), "both", "low" or "high"; one level only for the hierarchy."""
    mode = greedy_mode(greedy)
    if algo != "hdtsil" and mode in ("low", "high"):
        raise ValueError(f"--greedy {mode}: a {algo} agent has one level (use --greedy)")
    return mode


def _run_episodes(
    src: AgentSource, spec: Any, total: int, seed: int, mode: str, goal: str | None
) -> Any:
    agent = src.agent
    if src.algo == "hdtsil":
        greedy = mode if mode != "none" else False
        return agent.evaluate(total, task=spec, seed=seed, greedy=greedy, goal=goal)
    # a flat agent: its own evaluation (exploitation demos from its training buffer)
    res = agent.evaluate(total, exploit=True, seed=seed, task=spec, greedy=mode == "both")
    if res.gold_cells is None:
        raise ValueError(f"{src.path}: the task's envs do not report gold cells")
    return res


def _default_out(
    src: AgentSource, task: str, mode: str, goal: str | None, memory: int | None = None
) -> Path:
    name = task.replace(":", "_").replace("/", "_")
    if mode != "none":  # sampled actions keep the plain name; each greedy mode its own file
        name += "_greedy" if mode == "both" else f"_greedy_{mode}"
    if goal == "given":  # navigation with a given goal: its own file
        name += "_given_goal"
    if memory is not None:  # with a test-time memory: its own file
        name += f"_memory{memory}"
    if src.kind == "run directory":
        return src.path / f"generalization_{name}.json"
    return src.path.with_name(f"{src.path.stem}.generalization_{name}.json")


def _values(res: Any, sc: Any) -> dict[str, np.ndarray]:
    """The per-episode quantities of :data:`METRICS` of one evaluation's episodes."""
    return {
        "normalized_return": np.asarray(sc.normalized, dtype=np.float64),
        "gold_rate": np.asarray(res.gold, dtype=np.float64),
        "trap_rate": np.asarray(sc.trapped, dtype=np.float64),
        "mean_return": np.asarray(res.returns, dtype=np.float64),
    }


def _tables(
    structs: Sequence[Structure],
    results: Sequence[tuple[int, Any, Any]],
    files: bool,
    bootstrap: Bootstrap,
) -> dict[str, Any]:
    """``overall``, ``per_structure`` and ``per_seed`` rows of (seed, result, score) triples,
    the episodes of all seeds pooled (intervals resampled within each structure)."""
    pooled = {m: np.concatenate([_values(r, sc)[m] for _, r, sc in results]) for m in METRICS}
    local = np.concatenate([r.local_structure for _, r, _ in results])
    ids = np.concatenate([r.structure for _, r, _ in results])
    per = []
    for k, st in enumerate(structs):
        sel = local == k
        row: dict[str, Any] = {"structure": st.name, "id": int(ids[sel][0])}
        if files:
            row["file"] = f"{st.name}.txt"
        row.update(_summary({m: v[sel] for m, v in pooled.items()}, local[sel], bootstrap))
        per.append(row)
    per_seed = [
        {"seed": s, **_summary(_values(r, sc), r.local_structure, bootstrap)}
        for s, r, sc in results
    ]
    return {"overall": _summary(pooled, local, bootstrap), "per_structure": per,
            "per_seed": per_seed}  # fmt: skip


def _check_counts(res: Any, n: int, episodes: int) -> None:
    counts = np.bincount(res.local_structure, minlength=n)
    if counts.tolist() != [episodes] * n:  # the protocol
        raise RuntimeError(f"evaluation ran {counts.tolist()} episodes per structure")


def evaluate_run(
    source: str | os.PathLike[str],
    task: str | None = "val6",
    episodes: int = 100,
    mazes: str | os.PathLike[str] | None = None,
    seeds: Sequence[int] = (DEFAULT_SEED,),
    greedy: bool | str = False,
    out: str | os.PathLike[str] | None = None,
    command: str = "",
    bootstrap: Bootstrap = DEFAULT_BOOTSTRAP,
    goal: str | None = None,
    memory: int | None = None,
    points: Sequence[int] | None = None,
) -> dict[str, Any]:
    """Evaluate the agent of ``source`` zero-shot, ``episodes`` episodes on every structure
    per evaluation seed; writes the JSON (``out``, default in the run directory or beside the
    agent file) and the CSV beside it, and returns the JSON document.

    ``memory``: the hierarchy's test-time memory (:meth:`HierarchicalDTSIL.evaluate_memory`):
    a fresh buffer per structure filled by ``memory`` episodes, ``episodes`` exploitation
    episodes measured per structure at each of ``points`` (memory episodes before them; default
    0, 10, 30, 100 up to ``memory``, and ``memory``). The document's ``points`` hold every
    point's rows; its ``overall``, ``per_structure`` and ``per_seed`` are the last point's."""
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1 (episodes per structure), got {episodes}")
    if out is not None and Path(out).suffix == ".csv":
        raise ValueError(f"--out {out}: names the JSON file (the CSV goes beside it)")
    if memory is not None and memory < 0:
        raise ValueError(f"--memory must be >= 0 (episodes per structure), got {memory}")
    if points is not None and memory is None:
        raise ValueError("--points: measurement points of a test-time memory; give --memory")
    src = load_agent_source(source)
    agent = src.agent
    mode = _greedy_mode(greedy, src.algo)
    if src.algo == "hdtsil":  # the long-term goal: the run's own rule unless asked
        goal = src.config.agent.hier.goal if goal is None else goal
    elif goal is not None:
        raise ValueError(
            f"--goal {goal}: a {src.algo} agent has no long-term goal (it follows its buffer's "
            "demonstrations)"
        )
    if memory is not None and src.algo != "hdtsil":
        raise ValueError(f"--memory: a test-time memory is the hierarchy's; {src.algo} has none")
    if memory is not None and goal != "own":
        raise ValueError("--memory: the memory's goals are the agent's own (--goal own)")
    planner_s = None
    if mazes is not None:
        t0 = time.perf_counter()
        trained = tuple(agent.task.structures)
        spec = load_maze_dir(mazes, trained[0].shape if trained else APPLE_GOLD_SHAPE)
        planner_s = time.perf_counter() - t0
    else:
        spec = tasks.resolve(task)
    structs = tuple(spec.structures)
    n = src.config.agent.num_envs
    seeds = check_eval_seeds(seeds, src.config, None if memory is None else n + len(structs))
    total = episodes * len(structs)
    before = agent.buffer.to_bytes()
    greedy_arg = mode if mode != "none" else False
    by_point: list[list[tuple[int, Any, Any]]] = []
    memory_rows: list[dict[str, Any]] = []
    if memory is None:
        results = []
        for s in seeds:
            res = _run_episodes(src, spec, total, s, mode, goal)
            _check_counts(res, len(structs), episodes)
            results.append((s, res, score_zero_shot(structs, res)))
        by_point.append(results)
    else:
        runs = []
        for s in seeds:
            mres = agent.evaluate_memory(memory, episodes, points, task=spec, seed=s,
                                         greedy=greedy_arg)  # fmt: skip
            runs.append((s, mres))
            memory_rows.append({
                "seed": s,
                "memory_gold_rate": dict(zip([st.name for st in structs],
                                             mres.memory_gold.tolist(), strict=True)),
                "cells": {str(p): dict(zip([st.name for st in structs], row.tolist(),
                                           strict=True))
                          for p, row in zip(mres.points, mres.cells, strict=True)},
            })  # fmt: skip
        pts = list(runs[0][1].points)
        for j in range(len(pts)):
            results = []
            for s, mres in runs:
                res = mres.reports[j]
                _check_counts(res, len(structs), episodes)
                results.append((s, res, score_zero_shot(structs, res)))
            by_point.append(results)
    if agent.buffer.to_bytes() != before:  # the protocol
        raise RuntimeError("zero-shot evaluation changed the buffer")
    cfg = src.config
    protocol: dict[str, Any] = {"goal": goal or "", "greedy": mode}
    if memory is not None:
        protocol["memory"] = int(memory)
    doc: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "source": str(src.path),
        "source_kind": src.kind,
        "run": str(src.path),
        "algo": src.algo,
        "task": spec.name,
        "structures": [st.name for st in structs],
        "protocol": protocol,
        "greedy": mode,
        "goal": goal,
        "episodes_per_structure": int(episodes),
        "episodes": int(total * len(seeds)),
        "seeds": seeds,
        "train_seed": int(cfg.seed),
        "train_env_seeds": {"first": component_seeds(cfg.seed).env, "count": cfg.agent.num_envs},
        "bootstrap": {
            **bootstrap.to_dict(),
            "resampled": "episodes, within each structure (overall: stratified by structure)",
        },
        "env_steps_trained": int(agent.env_steps),
        "command": command,
        **_commit(),
        **_tables(structs, by_point[-1], mazes is not None, bootstrap),
    }
    if memory is not None:
        doc["memory"] = {
            "episodes": int(memory),
            "rule": "networks frozen; a fresh buffer per structure and evaluation seed; memory "
            "episodes one after another, goals by Alg. 2 at progress i / memory (the own goal "
            "while the buffer is empty), both levels sampling; at each point the exploitation "
            "episodes (Alg. 2 with p = 1), which the buffer does not keep",
            "per_seed": memory_rows,
        }
        doc["points"] = [
            {"memory_episodes": p, **_tables(structs, res, mazes is not None, bootstrap)}
            for p, res in zip(pts, by_point, strict=True)
        ]
    if mazes is not None:
        doc["mazes"] = str(mazes)
        doc["planner_seconds"] = planner_s
    path = Path(out) if out is not None else _default_out(src, spec.name, mode, goal, memory)
    write_result(doc, path)
    doc["out"] = str(path)
    return doc


def _ci_cells(ci: list[float] | None) -> list[Any]:
    return ["", ""] if ci is None else [ci[0], ci[1]]


def write_result(doc: dict[str, Any], path: Path) -> tuple[Path, Path]:
    """The JSON document at ``path`` and its CSV beside it (same name, ``.csv``), atomically.
    With a test-time memory the CSV's first column is the point (memory episodes before it)
    and it holds every point's rows."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(doc, indent=2) + "\n")
    buf = io.StringIO()
    w = csv.writer(buf)
    points = doc.get("points")
    head = ["structure", "id", "seed", "episodes"]
    for m in METRICS:
        head += [m, f"{m}_lo", f"{m}_hi"]
    w.writerow(head if points is None else ["memory_episodes", *head])
    for part in [doc] if points is None else points:
        rows = [(r, r["id"], "all") for r in part["per_structure"]]
        rows.append((part["overall"], -1, "all"))
        rows += [(r, -1, r["seed"]) for r in part["per_seed"]]
        for i, (row, sid, seed) in enumerate(rows):
            name = row["structure"] if i < len(part["per_structure"]) else "overall"
            cells = [name, sid, seed, row["episodes"]]
            for m in METRICS:
                cells += [row[m], *_ci_cells(row[f"{m}_ci"])]
            w.writerow(cells if points is None else [part["memory_episodes"], *cells])
    csv_path = path.with_suffix(".csv")
    atomic_write_text(csv_path, buf.getvalue())
    return path, csv_path


def _fmt(value: float, ci: list[float] | None, digits: int) -> str:
    if ci is None:
        return f"{value:.{digits}f} [-]"
    return f"{value:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def _row_line(row: dict[str, Any], label: str) -> str:
    return (
        f"{label:<16}{row['episodes']:>9}  "
        f"{_fmt(row['normalized_return'], row['normalized_return_ci'], 3):<25}"
        f"{_fmt(row['gold_rate'], row['gold_rate_ci'], 2):<20}"
        f"{_fmt(row['trap_rate'], row['trap_rate_ci'], 2):<20}"
        f"{_fmt(row['mean_return'], row['mean_return_ci'], 2)}"
    )


def format_table(doc: dict[str, Any]) -> str:
    """The per-structure table of :func:`evaluate_run`'s document (intervals in brackets);
    with a test-time memory, first the overall row of every point."""
    acting = _ACTING[greedy_mode(doc.get("greedy", False))]
    pct = round(100 * doc["bootstrap"]["confidence"])
    memory = doc.get("memory")
    lines = [
        f"zero-shot on {doc['task']} ({doc['env_steps_trained']} training steps, {acting}; "
        f"{doc['episodes_per_structure']} episodes per structure x {len(doc['seeds'])} "
        f"evaluation seed(s); [{pct} % bootstrap interval])"
        + (", goal given" if doc.get("goal") == "given" else "")
        + (f", test-time memory of {memory['episodes']} episodes" if memory else ""),
    ]
    head = f"{'episodes':>9}  {'normalised':<25}{'gold':<20}{'trap':<20}return"
    if memory:
        lines.append(f"{'memory':<16}{head}")
        for part in doc["points"]:
            lines.append(_row_line(part["overall"], f"{part['memory_episodes']} episodes"))
        lines.append(f"after {doc['points'][-1]['memory_episodes']} memory episodes:")
    lines.append(f"{'structure':<16}{head}")
    for row in [*doc["per_structure"], {"structure": "overall", **doc["overall"]}]:
        lines.append(_row_line(row, row["structure"]))
    return "\n".join(lines)


# ----------------------------------------------------------------------------- several runs


def _read_result(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable JSON file ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("version") != VERSION:
        raise ValueError(
            f"{path}: not a result of `python -m evaluation generalization` (format {FORMAT} "
            f"version {VERSION}; rerun the evaluation with this code)"
        )
    return doc


def _protocol_label(protocol: dict[str, Any]) -> str:
    parts = [f"goal {protocol.get('goal', 'given')}", _ACTING[protocol.get("greedy", "none")]]
    parts += [f"{k} {v}" for k, v in sorted(protocol.items()) if k not in ("goal", "greedy")]
    return ", ".join(parts)


def combine(
    files: Sequence[str | os.PathLike[str]], bootstrap: Bootstrap = DEFAULT_BOOTSTRAP
) -> dict[str, Any]:
    """Several runs' results (:func:`evaluate_run` JSON files) as one table: grouped by task,
    method and protocol; per group the mean over training seeds of every run's overall (and
    per-structure) numbers, each with a percentile-bootstrap interval over the seeds, and
    every seed's row with its own interval over episodes. Refused (ValueError naming the
    files): a group holding one training seed twice, or runs of one group evaluated on
    different structures or with different episodes per structure."""
    if not files:
        raise ValueError("generalization-table: give at least one result file")
    groups: dict[str, dict[str, Any]] = {}
    for f in files:
        path = Path(f)
        doc = _read_result(path)
        key = json.dumps([doc["task"], doc["algo"], doc["protocol"]], sort_keys=True)
        g = groups.setdefault(key, {"task": doc["task"], "algo": doc["algo"],
                                    "protocol": doc["protocol"], "runs": []})  # fmt: skip
        for other_path, other in g["runs"]:
            if other["train_seed"] == doc["train_seed"]:
                raise ValueError(
                    f"{path} and {other_path}: both are training seed {doc['train_seed']} of "
                    f"{doc['algo']} on {doc['task']} ({_protocol_label(doc['protocol'])})"
                )
            for field in ("structures", "episodes_per_structure"):
                if other[field] != doc[field]:
                    raise ValueError(
                        f"{path} and {other_path}: different {field} ({doc[field]} vs "
                        f"{other[field]}) in one group"
                    )
        g["runs"].append((path, doc))
    out_groups = []
    for g in groups.values():
        runs = sorted(g["runs"], key=lambda r: r[1]["train_seed"])
        mean: dict[str, Any] = {"seeds": len(runs)}
        for m in METRICS:
            x = np.array([d["overall"][m] for _, d in runs])
            mean[m] = float(x.mean())
            mean[f"{m}_ci"] = bootstrap.ci(x)
        structures = []
        for k, name in enumerate(runs[0][1]["structures"]):
            row: dict[str, Any] = {"structure": name, "seeds": len(runs)}
            for m in METRICS:
                x = np.array([d["per_structure"][k][m] for _, d in runs])
                row[m] = float(x.mean())
                row[f"{m}_ci"] = bootstrap.ci(x)
            structures.append(row)
        per_seed = []
        for path, d in runs:
            row = {
                "train_seed": d["train_seed"],
                "file": str(path),
                "env_steps_trained": d["env_steps_trained"],
                "eval_seeds": d["seeds"],
            }
            for m in METRICS:
                row[m] = d["overall"][m]
                row[f"{m}_ci"] = d["overall"][f"{m}_ci"]
            per_seed.append(row)
        group = {
            "task": g["task"], "algo": g["algo"], "protocol": g["protocol"],
            "episodes_per_structure": runs[0][1]["episodes_per_structure"],
            "mean": mean, "per_structure": structures, "per_seed": per_seed,
        }  # fmt: skip
        points = [d.get("points") for _, d in runs]
        if all(points):  # a test-time memory: every point's overall numbers over seeds
            marks = [[p["memory_episodes"] for p in ps] for ps in points]
            if any(m != marks[0] for m in marks):
                raise ValueError(
                    f"{runs[0][0]} and the others: memory measured at different points {marks}"
                )
            group["points"] = []
            for j, episodes in enumerate(marks[0]):
                row = {"memory_episodes": episodes, "seeds": len(runs)}
                for m in METRICS:
                    x = np.array([ps[j]["overall"][m] for ps in points])
                    row[m] = float(x.mean())
                    row[f"{m}_ci"] = bootstrap.ci(x)
                group["points"].append(row)
        out_groups.append(group)
    return {
        "format": TABLE_FORMAT,
        "version": VERSION,
        "files": [str(f) for f in files],
        "bootstrap": {
            **bootstrap.to_dict(),
            "resampled": "training seeds (the runs' overall numbers); each seed's row keeps "
            "its interval over episodes",
        },
        "groups": out_groups,
    }


def format_combined(doc: dict[str, Any]) -> str:
    """Markdown of :func:`combine`'s document: one row per group (mean over seeds) followed by
    its seeds' rows, then each group's structures (means over seeds)."""
    pct = round(100 * doc["bootstrap"]["confidence"])
    head = (f"| task | method | protocol | seeds | normalised return [{pct} % CI] | gold rate "
            "| apple-trap rate | return |")  # fmt: skip
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    for g in doc["groups"]:
        proto = _protocol_label(g["protocol"])
        cells = [_fmt(g["mean"][m], g["mean"][f"{m}_ci"], 3 if m == "normalized_return" else 2)
                 for m in METRICS]  # fmt: skip
        lines.append(f"| {g['task']} | {g['algo']} | {proto} | mean of {g['mean']['seeds']} | "
                     + " | ".join(cells) + " |")  # fmt: skip
        for r in g["per_seed"]:
            cells = [_fmt(r[m], r[f"{m}_ci"], 3 if m == "normalized_return" else 2)
                     for m in METRICS]  # fmt: skip
            lines.append(f"| | | | seed {r['train_seed']} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        f"Mean rows: mean over training seeds, {pct} % percentile bootstrap over seeds "
        f"({doc['bootstrap']['samples']} resamples, seed {doc['bootstrap']['seed']}); seed "
        "rows: that run's interval over its episodes (resampled within each structure)."
    )
    for g in doc["groups"]:
        if "points" in g:
            lines += ["", f"{g['task']}, {g['algo']}, {_protocol_label(g['protocol'])}: by "
                      f"memory episodes, mean of {g['mean']['seeds']} seeds", "",
                      "| memory episodes | normalised return | gold rate | apple-trap rate "
                      "| return |", "|---|---|---|---|---|"]  # fmt: skip
            for r in g["points"]:
                cells = [_fmt(r[m], r[f"{m}_ci"], 3 if m == "normalized_return" else 2)
                         for m in METRICS]  # fmt: skip
                lines.append(f"| {r['memory_episodes']} | " + " | ".join(cells) + " |")
        lines += ["", f"{g['task']}, {g['algo']}, {_protocol_label(g['protocol'])}: per "
                  f"structure, mean of {g['mean']['seeds']} seeds", "",
                  "| structure | normalised return | gold rate | apple-trap rate | return |",
                  "|---|---|---|---|---|"]  # fmt: skip
        for r in g["per_structure"]:
            cells = [_fmt(r[m], r[f"{m}_ci"], 3 if m == "normalized_return" else 2)
                     for m in METRICS]  # fmt: skip
            lines.append(f"| {r['structure']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_combined(doc: dict[str, Any], out: str | os.PathLike[str]) -> list[Path]:
    """The table as markdown at ``out`` and its JSON and CSV beside it (same stem)."""
    md = Path(out)
    if md.suffix in (".json", ".csv"):
        raise ValueError(f"--out {md}: names the markdown file (JSON and CSV go beside it)")
    md.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(md, format_combined(doc))
    atomic_write_text(md.with_suffix(".json"), json.dumps(doc, indent=2) + "\n")
    buf = io.StringIO()
    w = csv.writer(buf)
    head = ["task", "algo", "protocol", "row", "structure", "train_seed"]
    for m in METRICS:
        head += [m, f"{m}_lo", f"{m}_hi"]
    w.writerow(head)
    for g in doc["groups"]:
        proto = _protocol_label(g["protocol"])
        rows = [(f"mean of {g['mean']['seeds']} seeds", "overall", "", g["mean"])]
        rows += [(f"seed {r['train_seed']}", "overall", r["train_seed"], r) for r in g["per_seed"]]
        rows += [(f"mean of {r['seeds']} seeds", r["structure"], "", r) for r in g["per_structure"]]
        for label, structure, seed, r in rows:
            cells = [g["task"], g["algo"], proto, label, structure, seed]
            for m in METRICS:
                cells += [r[m], *_ci_cells(r[f"{m}_ci"])]
            w.writerow(cells)
    atomic_write_text(md.with_suffix(".csv"), buf.getvalue())
    return [md, md.with_suffix(".json"), md.with_suffix(".csv")]

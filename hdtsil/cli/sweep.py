"""Sweeps: grids of ordinary training runs executed as Ray tasks (the ``dist`` extra).

::

    python -m hdtsil.cli.sweep --tasks apple_gold --algos dtsil,ppo --seeds 0-2 --steps 1e7 \\
        --set ppo.lr=1e-4,2.5e-4 --out sweeps/ag [--address ADDR] [--threshold 8.4]
    python -m hdtsil.cli.sweep --file sweep.json --out sweeps/ag

Each run is an ordinary ``python -m hdtsil.train`` run directory under OUT; the same command
again skips finished runs and resumes stopped ones. Exit status 1 when any run failed, 2 on a
usage error. The grid, Ray, resuming and the summaries: docs/training.md, "Sweeps".
"""

from __future__ import annotations

import argparse
import csv
import ctypes
import functools
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from evaluation.sweeps import slug, summarise
from hdtsil.config import ALGOS, ConfigError, apply_overrides, default_config_for
from hdtsil.runtime import init_ray
from tasks import registry

__all__ = ["RunSpec", "SweepSpec", "main", "parse_seeds", "plan_runs", "run_state", "summarise"]

EXIT_USAGE = 2
ROOT = Path(__file__).resolve().parents[1]


class SweepError(ValueError):
    """A malformed sweep: the message names the argument or the file and key."""


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep."""

    name: str
    task: str
    algo: str
    seed: int
    steps: int
    overrides: tuple[tuple[str, str], ...] = ()
    group: str = ""
    """Runs differing only by seed share a group (the summary's rows)."""

    def argv(self, out: Path, resume: bool) -> list[str]:
        """Arguments of ``python -m hdtsil.train`` for this run in ``out``."""
        if resume:
            return ["--out", str(out), "--resume", "--steps", str(self.steps), "--no-progress"]
        args = ["--tasks", self.task, "--algo", self.algo, "--seed", str(self.seed),
                "--steps", str(self.steps), "--out", str(out), "--no-progress"]  # fmt: skip
        for path, value in self.overrides:
            args += ["--set", f"{path}={value}"]
        return args


@dataclass
class SweepSpec:
    """The grid: tasks x algos x seeds x override axes."""

    tasks: list[str]
    algos: list[str]
    seeds: list[int]
    steps: int
    axes: dict[str, list[str]] = field(default_factory=dict)


def parse_seeds(text: str) -> list[int]:
    """``"0-2"`` -> [0, 1, 2]; ``"0,3,5"``; mixed ``"0-1,4"``."""
    out: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)-(\d+)", part)
        try:
            if m:
                lo, hi = int(m.group(1)), int(m.group(2))
                if hi < lo:
                    raise ValueError
                out += list(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise SweepError(f"--seeds: {text!r} is not a list of seeds like 0-2 or 0,3") from None
    if not out or len(set(out)) != len(out):
        raise SweepError(f"--seeds: {text!r} must name distinct seeds")
    return out


def _steps(raw: Any, where: str) -> int:
    try:
        value = float(raw)
    except (TypeError, ValueError):
        raise SweepError(f"{where}: {raw!r} is not a number of steps") from None
    if not value >= 1 or value != int(value):
        raise SweepError(f"{where}: {raw!r} must be a positive whole number of steps")
    return int(value)


def plan_runs(spec: SweepSpec) -> list[RunSpec]:
    """Every run of the grid, in a stable order (task, algo, overrides, seed)."""
    axes = list(spec.axes.items())
    runs = []
    for task, algo in itertools.product(spec.tasks, spec.algos):
        for combo in itertools.product(*(vals for _, vals in axes)):
            overrides = tuple((path, v) for (path, _), v in zip(axes, combo, strict=True))
            tag = "".join(
                f"_{path.split('.')[-1]}={slug(v)}"
                for (path, vals), v in zip(axes, combo, strict=True)
                if len(vals) > 1
            )
            group = f"{task}_{algo}{tag}"
            for seed in spec.seeds:
                runs.append(
                    RunSpec(
                        f"{task}_{algo}_s{seed}{tag}",
                        task,
                        algo,
                        seed,
                        spec.steps,
                        overrides,
                        group,
                    )  # fmt: skip
                )
    return runs


def _spec_from_args(args: argparse.Namespace) -> SweepSpec:
    data: dict[str, Any] = {}
    if args.file is not None:
        path = Path(args.file)
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise SweepError(f"--file {path}: cannot read ({exc.strerror})") from None
        except json.JSONDecodeError as exc:
            raise SweepError(f"{path}, line {exc.lineno}: not JSON ({exc.msg})") from None
        if not isinstance(data, dict):
            raise SweepError(f"{path}: a sweep file is a JSON object")
        unknown = set(data) - {"tasks", "algos", "seeds", "steps", "set"}
        if unknown:
            raise SweepError(f"{path}: unknown keys {sorted(unknown)}")

    def listed(key: str, cli: str | None) -> list[str]:
        raw = cli if cli is not None else data.get(key)
        if raw is None:
            raise SweepError(f"--{key} is required (or '{key}' in --file)")
        items = raw.split(",") if isinstance(raw, str) else [str(x) for x in raw]
        items = [x.strip() for x in items if x.strip()]
        if not items:
            raise SweepError(f"--{key}: empty")
        return items

    tasks = listed("tasks", args.tasks)
    algos = listed("algos", args.algos)
    seeds_raw = args.seeds if args.seeds is not None else data.get("seeds", "0")
    seeds = (
        parse_seeds(seeds_raw)
        if isinstance(seeds_raw, str)
        else parse_seeds(",".join(str(int(s)) for s in seeds_raw))
    )
    steps = _steps(args.steps if args.steps is not None else data.get("steps"), "--steps")
    axes: dict[str, list[str]] = {}
    for path, values in (data.get("set") or {}).items():
        vals = values if isinstance(values, list) else [values]
        axes[str(path)] = [json.dumps(v) if isinstance(v, bool) else str(v) for v in vals]
    for item in args.set:
        if "=" not in item:
            raise SweepError(f"--set {item!r} must look like PATH=VALUE[,VALUE...]")
        path, raw = item.split("=", 1)
        axes[path.strip()] = [v.strip() for v in raw.split(",") if v.strip()]
        if not axes[path.strip()]:
            raise SweepError(f"--set {item!r}: no value")
    for algo in algos:
        if algo not in ALGOS:
            raise SweepError(f"--algos: unknown algo {algo!r}; known: {', '.join(ALGOS)}")
    for task in tasks:
        if task not in registry.REGISTRY:
            raise SweepError(
                f"--tasks: unknown task {task!r}; known: {', '.join(registry.names())}"
            )
    return SweepSpec(tasks, algos, seeds, steps, axes)


def _check_overrides(runs: Sequence[RunSpec]) -> None:
    """Every run's config resolves (a bad --set fails before anything starts)."""
    for r in runs:
        t = registry.resolve(r.task)
        base = default_config_for(t, r.algo)
        try:
            t.check_config(apply_overrides(base, list(r.overrides)))
        except (ConfigError, ValueError) as exc:
            raise SweepError(f"run {r.name}: {exc}") from None


def _last_step(run_dir: Path) -> int:
    try:
        with open(run_dir / "metrics.csv", newline="") as f:
            rows = list(csv.reader(f))
    except OSError:
        return 0
    if len(rows) < 2:
        return 0
    try:
        return int(float(rows[-1][rows[0].index("env_steps")]))
    except (ValueError, IndexError):
        return 0


def run_state(run_dir: Path, steps: int) -> str:
    """``finished`` (a checkpoint and metrics at the target), ``stopped`` (a checkpoint
    short of it) or ``new`` (nothing resumable: started from step 0)."""
    if not (run_dir / "checkpoint.pt").is_file() or not (run_dir / "config.json").is_file():
        return "new"
    return "finished" if _last_step(run_dir) >= steps else "stopped"


def _stop_with_parent(parent: int) -> None:
    """In the training process, before it starts: on Linux, have the kernel send it SIGINT
    when the Ray worker that started it dies, so that the run finishes its iteration, saves
    it and stops (``python -m hdtsil.train``'s Ctrl-C) instead of living on as an orphan
    that holds its run directory. Elsewhere nothing is done."""
    # a Ray worker's thread may block or ignore SIGINT, and a child inherits both
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    pr_set_pdeathsig = 1
    libc.prctl(pr_set_pdeathsig, int(signal.SIGINT))
    if os.getppid() != parent:  # the worker died before the request was made
        os.kill(os.getpid(), signal.SIGINT)


def _train_task(argv: list[str], log: str, cwd: str) -> tuple[int, str]:
    """Body of the Ray task: one training run as a subprocess, its output to ``log``. The
    subprocess has its own session (a worker's death does not kill it with the worker's
    group) and stops, saving its iteration, when the worker dies (:func:`_stop_with_parent`)."""
    parent = os.getpid()
    with open(log, "a") as f:
        f.write(f"$ python -m hdtsil.train {' '.join(argv)}\n")
        f.flush()
        p = subprocess.run(
            [sys.executable, "-m", "hdtsil.train", *argv], stdout=f, stderr=subprocess.STDOUT,
            cwd=cwd, start_new_session=True,
            preexec_fn=functools.partial(_stop_with_parent, parent),
        )  # fmt: skip
    tail = Path(log).read_text().splitlines()[-5:]
    return p.returncode, "\n".join(tail)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hdtsil.cli.sweep",
        description="Run a grid of training runs as Ray tasks; see docs/training.md, Sweeps.",
    )
    p.add_argument("--tasks", default=None, help="comma-separated task names")
    p.add_argument("--algos", default=None, help="comma-separated methods")
    p.add_argument("--seeds", default=None, help="seeds: 0-2, or 0,3,5 (default 0)")
    p.add_argument("--steps", default=None, help="environment steps per run, e.g. 1e7")
    p.add_argument("--set", action="append", default=[], metavar="PATH=V1[,V2...]",
                   help="config override; a comma list is a grid axis (repeatable)")  # fmt: skip
    p.add_argument("--file", default=None, help="a JSON sweep file (same keys)")
    p.add_argument("--out", required=True, help="sweep directory (one run directory per run)")
    p.add_argument("--address", default=None, help="an existing Ray cluster (default: local)")
    p.add_argument("--cpus-per-run", type=float, default=1.0, help="Ray CPUs per run")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray")
    p.add_argument("--metric", default="avg_reward", help="metrics column of the summary")
    p.add_argument("--threshold", type=float, default=None, help="report steps to reach it")
    p.add_argument("--dry-run", action="store_true", help="list the runs and their state")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        spec = _spec_from_args(args)
        runs = plan_runs(spec)
        _check_overrides(runs)
    except SweepError as exc:
        parser.exit(EXIT_USAGE, f"{parser.prog}: error: {exc}\n")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        parser.exit(EXIT_USAGE, f"{parser.prog}: error: --out {out}: {exc.strerror}\n")
    states = {r.name: run_state(out / r.name, r.steps) for r in runs}
    for r in runs:
        print(f"{r.name}: {states[r.name]}")
    if args.dry_run:
        return 0
    todo = [r for r in runs if states[r.name] != "finished"]
    failed: list[str] = []
    if todo:
        ray = init_ray(args.address, args.num_cpus)
        try:
            remote = ray.remote(num_cpus=args.cpus_per_run, max_retries=0)(_train_task)
            pending = {}
            for r in todo:
                run_dir = (out / r.name).resolve()
                run_dir.mkdir(parents=True, exist_ok=True)
                argv_r = r.argv(run_dir, resume=states[r.name] == "stopped")
                ref = remote.remote(argv_r, str(run_dir / "train.log"), str(ROOT))
                pending[ref] = r
            t0 = time.time()
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                r = pending.pop(done[0])
                try:
                    code, tail = ray.get(done[0])
                except Exception as exc:  # the task itself failed (node lost, ...)
                    code, tail = -1, f"{type(exc).__name__}: {exc}"
                took = time.time() - t0
                if code == 0:
                    print(f"[{took:7.0f}s] {r.name}: done ({_last_step(out / r.name)} steps)")
                else:
                    failed.append(r.name)
                    print(f"[{took:7.0f}s] {r.name}: FAILED (exit {code})\n{tail}")
        finally:
            ray.shutdown()
    try:
        summarise(out, runs, args.metric, args.threshold)
        print(f"wrote {out / 'summary.md'}")
    except (SweepError, ValueError, OSError) as exc:
        print(f"summary: {exc}", file=sys.stderr)
        return 1
    if failed:
        print(f"{len(failed)} run(s) failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

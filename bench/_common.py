"""What every benchmark script records with its numbers, and how it writes them.

A result file in ``bench/results/`` holds the exact command line (:func:`command_line`), the
machine (:func:`machine_info`) and the script's own fields; :func:`write_json` writes it
atomically. The scripts import this module as ``_common`` (they run as ``python
bench/<script>.py``, which puts ``bench/`` first on the import path).
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from hdtsil.state.files import atomic_write_text
from hdtsil.state.provenance import git_changes, git_commit

__all__ = [
    "VectorEnvRunner",
    "command_line",
    "machine_info",
    "native_against_sync",
    "write_json",
    "write_record",
]

ROOT = Path(__file__).resolve().parents[1]
"""The repository root."""


def command_line() -> str:
    """The command as typed: the interpreter (relative to the working directory when it lies
    below it, e.g. ``.venv/bin/python``) and the arguments, shell-quoted."""
    exe = Path(sys.executable).absolute()
    try:
        shown = str(exe.relative_to(Path.cwd()))
    except ValueError:
        shown = str(exe)
    return shlex.join([shown, *sys.argv])


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(**extra: Any) -> dict[str, Any]:
    """Where the numbers come from: CPU, platform, library versions, load, commit.

    ``git_clean`` says whether the working tree matched ``git_commit`` (None: unknown), and
    ``git_changes`` lists the changed paths as ``git status --porcelain`` does (at most 50).
    When the imported ``hdtsil`` package lies in another checkout than the script (a benchmark
    run with ``PYTHONPATH=<other worktree>`` to measure other code), ``code_root``,
    ``code_commit`` and ``code_clean`` say which code was measured.

    Torch's version and thread count are included only when the benchmark has imported torch
    (the numpy-only ones do not). The load averages (1, 5, 15 min) say how shared the machine
    was; ``extra`` fields are added last.
    """
    info: dict[str, Any] = {
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
    }
    torch = sys.modules.get("torch")
    if torch is not None:
        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
    info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    info["git_commit"] = git_commit(ROOT) or "unknown"
    changes = git_changes(ROOT)
    info["git_clean"] = None if changes is None else not changes
    if changes:
        info["git_changes"] = changes[:50]
    hd = sys.modules.get("hdtsil")
    code_root = Path(hd.__file__).resolve().parents[1] if hd and hd.__file__ else ROOT
    if code_root != ROOT:
        code_changes = git_changes(code_root)
        info["code_root"] = str(code_root)
        info["code_commit"] = git_commit(code_root) or "unknown"
        info["code_clean"] = None if code_changes is None else not code_changes
    info.update(extra)
    return info


def write_json(path: str | os.PathLike[str], payload: dict[str, Any]) -> None:
    """Write ``payload`` as indented JSON to ``path``, atomically (parent created if missing)."""
    atomic_write_text(path, json.dumps(payload, indent=2) + "\n")


def write_record(
    path: str | os.PathLike[str],
    benchmark: str,
    results: list[dict[str, Any]],
    load_before: tuple[float, ...],
    **fields: Any,
) -> None:
    """Write a benchmark's ``results`` with its name, command line, machine (with the load
    averages from before it ran), time and any further ``fields`` (e.g. a ``note``), as
    :func:`write_json`; say where."""
    record = {
        "benchmark": benchmark,
        "command": command_line(),
        "machine": machine_info(load_average_before=[round(x, 2) for x in load_before]),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **fields,
        "results": results,
    }
    write_json(path, record)
    print(f"wrote {path}")


class VectorEnvRunner:
    """A vector env stepped with pre-drawn random actions, timed trial by trial (the vector-env
    benchmarks interleave the trials of several runners so that load falls on all alike)."""

    def __init__(self, key: tuple, env: Any, num_actions: int, seed: int) -> None:
        """``num_actions``: a discrete action space's size, or 0 for a ``Box`` (uniform draws
        within its bounds)."""
        self.key = key
        self.env = env
        self.num_envs = int(env.num_envs)
        self.env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        if num_actions:
            self.actions = rng.integers(0, num_actions, size=(256, self.num_envs))
        else:
            space = env.single_action_space
            self.actions = rng.uniform(
                space.low, space.high, size=(256, self.num_envs, *space.shape)
            ).astype(space.dtype)
        self.steps = 0
        self.trial(0.0)  # warm-up

    def trial(self, seconds: float) -> float:
        """Step for about ``seconds``; environment steps per second."""
        env, actions, n = self.env, self.actions, self.num_envs
        done, start = 0, time.perf_counter()
        while True:
            for _ in range(16):
                env.step(actions[self.steps % 256])
                self.steps += 1
            done += 16
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                return done * n / elapsed


def native_against_sync(
    make: Any, envs: list[int], num_actions: int, trials: int, seconds: float, seed: int
) -> tuple[list[dict[str, Any]], dict[str, dict[str, float]]]:
    """Interleaved trials of ``make("native", n)`` and ``make("sync", n)`` for every ``n`` in
    ``envs``: per-config rows (every trial, best, median steps/s) and the native/sync
    speed-ups (best and median) by ``envs<n>``."""
    configs = [(impl, n) for n in envs for impl in ("native", "sync")]
    runners = [VectorEnvRunner((impl, n), make(impl, n), num_actions, seed) for impl, n in configs]
    times: dict[tuple[str, int], list[float]] = {r.key: [] for r in runners}
    for _ in range(trials):
        for r in runners:
            times[r.key].append(r.trial(seconds))
    rows = []
    for (impl, n), values in times.items():
        best, median = max(values), float(np.median(values))
        rows.append({"impl": impl, "num_envs": n, "trial_steps_per_second": values,
                     "best_steps_per_second": best, "median_steps_per_second": median})  # fmt: skip
        print(f"{impl:6s} envs={n:4d}: best {best:10,.0f} median {median:10,.0f}")
    speedups = {
        f"envs{n}": {
            "best": max(times[("native", n)]) / max(times[("sync", n)]),
            "median": float(np.median(times[("native", n)]) / np.median(times[("sync", n)])),
        }
        for n in envs
    }
    return rows, speedups

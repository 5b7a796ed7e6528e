"""Resident memory of a training run over its whole length, beside the buffer's own bytes.

Watches a running ``python -m hdtsil.train`` process (``--pid``, or the one holding
``--run``'s lock) and every ``--every`` seconds records its resident set size (``VmRSS``), its peak
(``VmHWM``) and the run's last metrics row (env steps, ``buffer_bytes``, cells), until the
process ends; writes a CSV of the samples and a JSON summary (first and last samples, the
growth of RSS against the growth of the buffer's bytes, their difference over the last half of
the run) with the command, the machine and the run's config::

    python bench/sample_memory.py --run /work/runs/x --every 10 --out bench/results/memory/x

The question it answers (a run's memory stays bounded): RSS minus the buffer's bytes should
level off after the first iterations; growth there beyond the buffer's is a leak.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

from _common import machine_info, write_json

from hdtsil.state.files import atomic_write_text
from hdtsil.state.rundir import run_dir_holder


def _status(pid: int) -> dict[str, int] | None:
    """VmRSS and VmHWM of ``pid`` in bytes, or None once it has ended."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    out = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) * 1024
    return out if len(out) == 2 else None


def _training_pid(run: Path) -> int:
    """The pid of the process holding ``run`` (its ``run.lock`` record)."""
    holder = run_dir_holder(run)
    if holder is None:
        raise SystemExit(f"--run {run}: no process holds it (is it training?)")
    return int(holder["pid"])


def _last_row(metrics: Path) -> dict[str, str]:
    """The last complete row of a metrics.csv (empty before the first)."""
    try:
        lines = metrics.read_text().splitlines()
    except OSError:
        return {}
    if len(lines) < 2:
        return {}
    header = lines[0].split(",")
    row = lines[-1].split(",")
    return dict(zip(header, row, strict=False)) if len(row) == len(header) else {}


def _write(args: argparse.Namespace, run: Path, samples: list[dict[str, float]], pid: int,
           finished: bool) -> None:  # fmt: skip
    """The samples so far as CSV and the summary as JSON (both atomically)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(samples[0]))
    w.writeheader()
    w.writerows(samples)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out.with_suffix(".csv"), buf.getvalue())
    seen = [s for s in samples if s["env_steps"] > 0]
    first, last = (seen[0], seen[-1]) if seen else (samples[0], samples[-1])
    half = [s for s in seen if s["env_steps"] >= last["env_steps"] / 2] or [last]

    def other(s: dict[str, float]) -> float:
        return s["rss_bytes"] - s["buffer_bytes"]

    config = {}
    try:
        config = json.loads((run / "config.json").read_text())
    except (OSError, ValueError):
        pass
    write_json(
        args.out.with_suffix(".json"),
        {
            "benchmark": "sample_memory",
            "command": " ".join([sys.executable, *sys.argv]),
            "machine": machine_info(),
            "run": str(run),
            "task": config.get("task"),
            "algo": config.get("agent", {}).get("algo"),
            "seed": config.get("seed"),
            "run_provenance": config.get("provenance"),
            "pid": pid,
            "finished": finished,
            "samples": len(samples),
            "every_s": args.every,
            "first": first,
            "last": last,
            "peak_rss_bytes": max(s["peak_rss_bytes"] for s in samples),
            "rss_growth_bytes": last["rss_bytes"] - first["rss_bytes"],
            "buffer_growth_bytes": last["buffer_bytes"] - first["buffer_bytes"],
            "rss_minus_buffer_second_half": {
                "at_start": other(half[0]),
                "at_end": other(half[-1]),
                "min": min(other(s) for s in half),
                "max": max(other(s) for s in half),
                "from_steps": half[0]["env_steps"],
            },
        },
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, type=Path, help="the run directory being trained")
    p.add_argument("--pid", type=int, default=None, help="the training process (default: found)")
    p.add_argument("--every", type=float, default=10.0, help="seconds between samples")
    p.add_argument("--out", required=True, type=Path, help="output stem (.csv and .json)")
    p.add_argument("--write-every", type=int, default=20, help="write the files every N samples")
    args = p.parse_args(argv)
    run = args.run.resolve()
    pid = args.pid if args.pid is not None else _training_pid(run)
    started = time.time()
    samples: list[dict[str, float]] = []
    stop = {"now": False}

    def on_signal(signum: int, frame: Any) -> None:
        stop["now"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    while not stop["now"] and (st := _status(pid)) is not None:
        row = _last_row(run / "metrics.csv")
        samples.append({
            "t_s": round(time.time() - started, 1),
            "rss_bytes": st["VmRSS"],
            "peak_rss_bytes": st["VmHWM"],
            "env_steps": int(float(row.get("env_steps", "0") or 0)),
            "buffer_bytes": int(float(row.get("buffer_bytes", "0") or 0)),
            "num_cells": int(float(row.get("num_cells", "0") or 0)),
        })  # fmt: skip
        if len(samples) % args.write_every == 0:  # a stop (or a killed session) keeps these
            _write(args, run, samples, pid, finished=False)
        time.sleep(args.every)
    if not samples:
        raise SystemExit(f"process {pid} had ended before the first sample")
    _write(args, run, samples, pid, finished=not stop["now"])
    print(f"wrote {args.out.with_suffix('.csv')} and .json ({len(samples)} samples)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

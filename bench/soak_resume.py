"""Soak test of crash-proof runs: kill -9 a training run at random moments, resume each time.

    python bench/soak_resume.py --tasks apple_gold --algo dtsil --steps 100000 --kills 20 \
        --out bench/results/soak_resume_flat.json

1. A reference run (``python -m hdtsil.train``) goes to ``--steps`` uninterrupted.
2. The same command is started in a second directory and SIGKILLed ``--kills`` times; each
   time it is started again, with ``--resume`` once ``config.json`` exists (before that a
   fresh start, as a user would). The moments are drawn from three kinds, in a seeded random
   order: ``early`` (a short delay: before the first checkpoint, often before config.json),
   ``random`` (a uniform delay) and ``write`` (the directory is polled and the process killed
   as soon as a temporary checkpoint or buffer file appears, i.e. during a checkpoint write).
3. After the last kill the run is resumed to the end.

Checked, and recorded in the result file: every start after a kill exits only by the kill or
by finishing (never with an error); the last metrics rows, the buffer file, the checkpoint's
policy, optimiser, counters and component states equal the reference run's (timing columns
and the wall-clock ``elapsed`` aside). Per kill: its kind and delay, whether a checkpoint
existed before it, the checkpoint's step after it, whether a temporary file was left (the kill
hit a write). Exit status 1 when anything differs.
"""

from __future__ import annotations

import argparse
import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import ROOT, command_line, machine_info, write_json

from hdtsil.state.checkpoint import load_checkpoint
from hdtsil.state.metrics import TIMING_COLUMNS

TMP_NAMES = (".checkpoint.pt.", ".buffer.")


def _rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for col in TIMING_COLUMNS:
            r.pop(col, None)
    return rows


def _ckpt_steps(run: Path) -> int | None:
    try:
        return int(load_checkpoint(run / "checkpoint.pt").counters["env_steps"])
    except Exception:
        return None


def _temp_files(run: Path) -> list[str]:
    if not run.is_dir():
        return []
    return sorted(p.name for p in run.iterdir() if p.name.startswith(TMP_NAMES))


def _equal(a: Any, b: Any, where: str, out: list[str]) -> None:
    """Record every difference between two checkpoint trees."""
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            out.append(f"{where}: keys {sorted(set(a) ^ set(b), key=str)}")
        for k in set(a) & set(b):
            _equal(a[k], b[k], f"{where}.{k}", out)
    elif isinstance(a, list | tuple) and isinstance(b, list | tuple):
        if len(a) != len(b):
            out.append(f"{where}: lengths {len(a)} / {len(b)}")
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            _equal(x, y, f"{where}[{i}]", out)
    elif isinstance(a, torch.Tensor):
        if not (isinstance(b, torch.Tensor) and a.shape == b.shape and torch.equal(a, b)):
            out.append(where)
    elif isinstance(a, np.ndarray):
        if not (isinstance(b, np.ndarray) and a.shape == b.shape and a.dtype == b.dtype
                and a.tobytes() == b.tobytes()):  # fmt: skip
            out.append(where)
    elif isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        pass
    elif a != b:
        out.append(where)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="apple_gold")
    p.add_argument("--algo", default="dtsil")
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=0, help="the run's seed")
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--soak-seed", type=int, default=0, help="seed of the kill schedule")
    p.add_argument("--max-delay", type=float, default=12.0, help="longest random delay (s)")
    p.add_argument("--set", action="append", default=[], help="config override (repeatable)")
    p.add_argument("--workdir", default="runs/soak", help="where the two run directories go")
    p.add_argument("--out", required=True, help="result JSON")
    args = p.parse_args()

    work = Path(args.workdir)
    ref, soak = work / "reference", work / "soak"
    for d in (ref, soak):
        if d.exists():
            raise SystemExit(f"{d} exists: remove it or choose another --workdir")
    overrides = [x for s in args.set for x in ("--set", s)]
    base = [sys.executable, "-m", "hdtsil.train", "--tasks", args.tasks, "--algo", args.algo,
            "--seed", str(args.seed), "--steps", str(args.steps), "--no-progress",
            "--tensorboard", "false", *overrides]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    t0 = time.time()
    subprocess.run([*base, "--out", str(ref)], check=True, env=env, cwd=ROOT,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    ref_seconds = time.time() - t0

    rng = np.random.default_rng(args.soak_seed)
    early, write = args.kills // 4, args.kills // 3
    kinds = rng.permutation(["early"] * early + ["write"] * write
                            + ["random"] * (args.kills - early - write))  # fmt: skip
    kills: list[dict[str, Any]] = []
    failures: list[str] = []
    log = work / "soak.log"
    for i, kind in enumerate(kinds):
        resume = (soak / "config.json").is_file()
        cmd = [*base, "--out", str(soak)] + (["--resume"] if resume else [])
        before = _ckpt_steps(soak)
        with log.open("a") as f:
            f.write(f"--- start {i} ({kind}), resume={resume}\n")
            f.flush()
            proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=f, stderr=f)
        stale = set(_temp_files(soak))  # left by an earlier kill; removed when the run starts
        start = time.time()
        delay = None
        if kind == "early":
            delay = float(rng.uniform(0.2, 4.0))
        elif kind == "random":
            delay = float(rng.uniform(0.5, args.max_delay))
        deadline = start + (delay if delay is not None else 120.0)
        hit_write = False
        while time.time() < deadline and proc.poll() is None:
            if kind == "write" and set(_temp_files(soak)) - stale:
                hit_write = True
                break
            time.sleep(0.0005 if kind == "write" else 0.01)
        waited = time.time() - start
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        code = proc.wait()
        left = _temp_files(soak)
        rec = {
            "kill": i, "kind": str(kind), "after_s": round(waited, 3), "resumed": resume,
            "checkpoint_before": before, "checkpoint_after": _ckpt_steps(soak),
            "exit_status": code, "temp_files_left": left,
            "during_write": bool(set(left) - stale) or hit_write,
        }  # fmt: skip
        kills.append(rec)
        if code not in (-signal.SIGKILL, 0):
            failures.append(f"start {i} exited with {code} before its kill (see {log})")
        print(rec, flush=True)

    with log.open("a") as f:
        f.write("--- final resume\n")
        f.flush()
        resume = (soak / "config.json").is_file()
        final = subprocess.run([*base, "--out", str(soak)] + (["--resume"] if resume else []),
                               env=env, cwd=ROOT, stdout=f, stderr=f)  # fmt: skip
    if final.returncode != 0:
        failures.append(f"the final resume exited with {final.returncode}")

    diffs: list[str] = []
    ra, rb = _rows(ref / "metrics.csv"), _rows(soak / "metrics.csv")
    metrics_equal = ra == rb and len(ra) > 0
    if not metrics_equal:
        diffs.append(f"metrics.csv: {len(ra)} / {len(rb)} rows, equal rows "
                     f"{sum(x == y for x, y in zip(ra, rb, strict=False))}")  # fmt: skip
    buffer_equal = (ref / "buffer").read_bytes() == (soak / "buffer").read_bytes()
    if not buffer_equal:
        diffs.append("buffer file bytes differ")
    ca, cb = load_checkpoint(ref / "checkpoint.pt"), load_checkpoint(soak / "checkpoint.pt")
    ckpt_diffs: list[str] = []
    for name in ("config", "counters", "policy", "optimizer", "state"):
        _equal(getattr(ca, name), getattr(cb, name), name, ckpt_diffs)
    diffs += ckpt_diffs
    policy_equal = not [d for d in ckpt_diffs if d.startswith("policy")]

    doc = {
        "benchmark": "soak_resume",
        "command": command_line(),
        "machine": machine_info(),
        "train_command": " ".join(base[1:]),
        "reference_seconds": round(ref_seconds, 1),
        "kills": len(kills),
        "kills_before_first_checkpoint": sum(k["checkpoint_before"] is None for k in kills),
        "kills_during_a_write": sum(k["during_write"] for k in kills),
        "resumes": sum(k["resumed"] for k in kills) + 1,
        "start_failures": failures,
        "final_steps": _ckpt_steps(soak),
        "metrics_rows": len(rb),
        "metrics_equal": metrics_equal,
        "buffer_equal": buffer_equal,
        "policy_equal": policy_equal,
        "checkpoint_equal": not ckpt_diffs,
        "differences": diffs[:50],
        "identical": not diffs and not failures,
        "per_kill": kills,
    }
    write_json(args.out, doc)
    print({k: v for k, v in doc.items() if k not in ("per_kill", "machine")})
    return 0 if doc["identical"] else 1


if __name__ == "__main__":
    sys.exit(main())

"""hdtsil's methods against CleanRL's own ``ppo.py`` on Apple-Gold, side by side in one
invocation: whole-process steps per second, learning included.

CleanRL is never copied into this repository: point ``--cleanrl`` at a checkout of it
(``git clone https://github.com/vwxyzjn/cleanrl``) and install what its script imports
(``pip install -e '.[cleanrl]'``: tyro, tensorboard). Its script runs unmodified; gymnasium's
``module:EnvId`` form (``tasks:hdtsil/AppleGold-v0``) makes it import ``tasks`` and so
registers hdtsil's env without editing it. Each round runs every method once, in turn, each
as its own process with one torch thread (``OMP_NUM_THREADS=1``) pinned to ``--core``, so
the methods meet the same load; the steps/s is the process's steps over its wall time, start
and set-up included::

    python bench/bench_cleanrl.py --cleanrl ~/src/cleanrl --steps 524288 --rounds 2 \\
        --methods cleanrl_ppo,ppo,dtsil --core 1 --out bench/results/cleanrl_apple_gold.json

The same batch for all: ``--envs`` envs x ``--num-steps`` steps per rollout (32 x 128, the
Apple-Gold defaults of hdtsil). Apple-Gold's vector observation for every method (CleanRL's
MLP 64 x 64; hdtsil's PPO and DTSIL their GRU policies). The record holds both commits and
whether hdtsil's tree was clean.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _common import ROOT, command_line, machine_info, write_json

from hdtsil.state.provenance import git_changes, git_commit

ENV_ID = "tasks:hdtsil/AppleGold-v0"


def _cleanrl_argv(script: Path, a: argparse.Namespace) -> list[str]:
    return [
        sys.executable, str(script), "--env-id", ENV_ID, "--total-timesteps", str(a.steps),
        "--num-envs", str(a.envs), "--num-steps", str(a.num_steps), "--seed", str(a.seed),
        "--no-cuda", "--no-track", "--no-capture-video",
    ]  # fmt: skip


def _hdtsil_argv(algo: str, out: Path, a: argparse.Namespace) -> list[str]:
    return [
        sys.executable, "-m", "hdtsil.train", "--tasks", "apple_gold", "--algo", algo,
        "--seed", str(a.seed), "--steps", str(a.steps), "--set", f"ppo.num_envs={a.envs}",
        "--set", f"ppo.num_steps={a.num_steps}", "--set", "torch_threads=1",
        "--set", f"total_steps={a.total_steps or a.steps}", "--out", str(out),
        "--no-progress", "--tensorboard", "false",
    ]  # fmt: skip


def _run(argv: list[str], cwd: Path, core: int | None) -> tuple[float, int, str]:
    """Wall seconds, exit status and the output's tail of one process."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    if core is not None and shutil.which("taskset"):
        argv = ["taskset", "-c", str(core), *argv]
    t0 = time.perf_counter()
    p = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True)
    took = time.perf_counter() - t0
    return took, p.returncode, "\n".join((p.stdout + p.stderr).splitlines()[-8:])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cleanrl", type=Path, required=True, help="a checkout of CleanRL")
    p.add_argument("--steps", type=int, default=524_288, help="env steps per run")
    p.add_argument("--total-steps", type=int, default=None,
                   help="hdtsil's schedule horizon (default: --steps)")  # fmt: skip
    p.add_argument("--envs", type=int, default=32)
    p.add_argument("--num-steps", type=int, default=128)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument(
        "--methods",
        default="cleanrl_ppo,ppo,dtsil",
        help="cleanrl_ppo and hdtsil methods (--algo names), in the order run",
    )
    p.add_argument("--core", type=int, default=None, help="pin every run to this CPU")
    p.add_argument("--out", type=Path, required=True, help="result JSON")
    args = p.parse_args(argv)
    script = args.cleanrl / "cleanrl" / "ppo.py"
    if not script.is_file():
        raise SystemExit(f"--cleanrl {args.cleanrl}: no cleanrl/ppo.py there (a CleanRL checkout?)")
    methods = [m for m in args.methods.split(",") if m]
    if "cleanrl_ppo" in methods:
        try:
            import tensorboard  # noqa: F401
            import tyro  # noqa: F401
        except ImportError:
            raise SystemExit(
                "CleanRL's ppo.py imports tyro and tensorboard: pip install -e '.[cleanrl]'"
            ) from None
    results: list[dict[str, Any]] = []
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench_cleanrl_") as tmp:
        for r in range(args.rounds):
            for m in methods:
                cwd = Path(tmp) / f"{m}_r{r}"
                cwd.mkdir()
                if m == "cleanrl_ppo":
                    cmd = _cleanrl_argv(script, args)
                else:
                    cmd = _hdtsil_argv(m, cwd / "run", args)
                took, code, tail = _run(cmd, cwd, args.core)
                row = {
                    "method": m, "round": r, "steps": args.steps, "wall_s": round(took, 2),
                    "steps_per_s": round(args.steps / took, 1), "exit": code,
                    "load_average": [round(x, 2) for x in os.getloadavg()],
                }  # fmt: skip
                if code != 0:
                    row["tail"] = tail
                print(f"round {r} {m}: {row['steps_per_s']:.0f} steps/s (exit {code})", flush=True)
                results.append(row)
    clean = git_changes(args.cleanrl)
    write_json(
        args.out,
        {
            "benchmark": "bench_cleanrl",
            "command": command_line(),
            "machine": machine_info(load_average_before=[round(x, 2) for x in load_before]),
            "cleanrl": {
                "path": str(args.cleanrl),
                "commit": git_commit(args.cleanrl),
                "clean": None if clean is None else not clean,
                "script": "cleanrl/ppo.py",
                "env_id": ENV_ID,
            },
            "settings": {
                "envs": args.envs,
                "num_steps": args.num_steps,
                "seed": args.seed,
                "core": args.core,
                "torch_threads": 1,
            },  # fmt: skip
            "results": results,
        },
    )
    print(f"wrote {args.out}")
    return 0 if all(r["exit"] == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())

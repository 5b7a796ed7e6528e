"""Does a change keep every method's behaviour to the bit? Short runs at two commits, compared.

Each commit is checked out into a temporary git worktree and every method trains a short run
there (its own interpreter, that tree first on the import path); the metrics rows that do not
depend on the machine must be identical. Used to show that a refactor or an exact speed-up
leaves the committed learning curves valid for the new code.

    .venv/bin/python bench/same_behaviour.py 9f7cfdd HEAD --out bench/results/same_behaviour.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from _common import ROOT, write_record

ALGOS = ("dtsil", "ppo", "ppo_exp", "ppo_sil", "dtra")
COLUMNS = ("env_steps", "avg_reward", "num_cells", "policy_loss", "sl_loss", "sil_loss")

_RUN = """
import json, sys
from hdtsil import FlatDTSIL
from hdtsil.config import apply_overrides, default_config
out = {}
for algo in sys.argv[1].split(","):
    cfg = apply_overrides(default_config("apple_gold", algo), sys.argv[3:])
    rows = FlatDTSIL("apple_gold", cfg).train()
    out[algo] = [[getattr(r, c) for c in sys.argv[2].split(",")] for r in rows]
print(json.dumps(out))
"""


def rows_at(commit: str, overrides: list[str]) -> tuple[str, dict]:
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(
            ["git", "worktree", "add", "--detach", "-q", str(tree), commit], cwd=ROOT, check=True
        )
        try:
            sha = subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=tree, capture_output=True, text=True, check=True
            ).stdout.strip()
            env = {**os.environ, "PYTHONPATH": str(tree)}
            out = subprocess.run(
                [sys.executable, "-c", _RUN, ",".join(ALGOS), ",".join(COLUMNS), *overrides],
                cwd=tree,
                env=env,
                capture_output=True,
                text=True,
                check=True,
            ).stdout
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT)
    return sha, json.loads(out.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("old", help="commit (or ref) of the reference")
    p.add_argument("new", help="commit (or ref) to check")
    p.add_argument("--steps", type=int, default=40960, help="environment steps per run")
    p.add_argument("--out", required=True, help="result JSON")
    args = p.parse_args()
    overrides = [
        "ppo.num_envs=8",
        "ppo.num_steps=64",
        "sl.min_demos=1",
        "tensorboard=false",
        "progress=false",
        f"total_steps={args.steps}",
    ]
    load = os.getloadavg()
    old_sha, old = rows_at(args.old, overrides)
    new_sha, new = rows_at(args.new, overrides)
    results = []
    for algo in ALGOS:
        same = json.dumps(old[algo]) == json.dumps(new[algo])
        results.append(
            {"algo": algo, "iterations": len(old[algo]), "identical": same, "last": new[algo][-1]}
        )
        print(algo, "identical" if same else "DIFFERENT", len(old[algo]), "iterations")
    write_record(
        args.out,
        "same behaviour at two commits (metrics rows of short runs, every method)",
        results,
        load,
        old_commit=old_sha,
        new_commit=new_sha,
        overrides=overrides,
        columns=list(COLUMNS),
    )


if __name__ == "__main__":
    main()

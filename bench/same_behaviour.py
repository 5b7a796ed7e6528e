"""Does a change keep every method's behaviour to the bit? Short runs at two commits, compared.

Each commit is checked out into a temporary git worktree and every method trains a short run
there (its own interpreter, that tree first on the import path): the five flat methods on
Apple-Gold and the hierarchical agent on train12. Every metrics column that does not depend on
the machine (all but ``time_s`` and ``steps_per_s``), extra columns included, must be
identical. Used to show that a refactor or an exact speed-up leaves the committed learning
curves valid for the new code.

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

ALGOS = ("dtsil", "ppo", "ppo_exp", "ppo_sil", "dtra", "hdtsil")
TIMING = ("time_s", "steps_per_s")

# The same text runs at both commits, so it uses only the public surface both have (the
# default configs: tasks.default_config, or before it hdtsil.config's by family name).
_RUN = """
import json, math, sys
from hdtsil import FlatDTSIL, HierarchicalDTSIL
from hdtsil.config import apply_overrides
try:
    from tasks import default_config
except ImportError:
    from hdtsil.config import default_config as _by_family
    def default_config(task, algo):
        return _by_family(task, algo, family="apple_gold", time_limit_terminal=True)
timing = set(sys.argv[2].split(","))
flat, hier = json.loads(sys.argv[3]), json.loads(sys.argv[4])
out = {}
for algo in sys.argv[1].split(","):
    if algo == "hdtsil":
        cfg = default_config("train12", "hdtsil")
        agent = HierarchicalDTSIL("train12", apply_overrides(cfg, hier))
    else:
        agent = FlatDTSIL("apple_gold", apply_overrides(default_config("apple_gold", algo), flat))
    rows = agent.train()
    cols = [c for c in rows[0].__dataclass_fields__ if c not in timing and c != "extra"]
    extra = sorted(rows[0].extra)
    def plain(v):
        return None if isinstance(v, float) and math.isnan(v) else v
    out[algo] = {
        "columns": cols + extra,
        "rows": [[plain(getattr(r, c)) for c in cols] + [plain(r.extra[c]) for c in extra]
                 for r in rows],
    }
print(json.dumps(out))
"""


def rows_at(commit: str, flat: list[str], hier: list[str]) -> tuple[str, dict]:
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
                [
                    sys.executable,
                    "-c",
                    _RUN,
                    ",".join(ALGOS),
                    ",".join(TIMING),
                    json.dumps(flat),
                    json.dumps(hier),
                ],  # fmt: skip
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
    p.add_argument("--steps", type=int, default=40960, help="environment steps per flat run")
    p.add_argument(
        "--hier-steps", type=int, default=16384, help="environment steps of the hierarchical run"
    )
    p.add_argument("--out", required=True, help="result JSON")
    args = p.parse_args()
    quiet = ["tensorboard=false", "progress=false"]
    flat = ["ppo.num_envs=8", "ppo.num_steps=64", "sl.min_demos=1", *quiet]
    flat.append(f"total_steps={args.steps}")
    hier = ["ppo.num_envs=8", "ppo.num_steps=32", "sl.min_demos=1", *quiet]
    hier.append(f"total_steps={args.hier_steps}")
    load = os.getloadavg()
    old_sha, old = rows_at(args.old, flat, hier)
    new_sha, new = rows_at(args.new, flat, hier)
    results = []
    for algo in ALGOS:
        same = json.dumps(old[algo]) == json.dumps(new[algo])
        rows = new[algo]["rows"]
        last = dict(zip(new[algo]["columns"], rows[-1], strict=True))
        results.append(
            {"algo": algo, "iterations": len(rows), "identical": same,
             "columns": len(new[algo]["columns"]), "last": last}
        )  # fmt: skip
        print(algo, "identical" if same else "DIFFERENT", len(rows), "iterations")
    write_record(
        args.out,
        "same behaviour at two commits (metrics rows of short runs, every method)",
        results,
        load,
        old_commit=old_sha,
        new_commit=new_sha,
        flat_overrides=flat,
        hier_overrides=hier,
        compared="every metrics column but " + ", ".join(TIMING),
    )


if __name__ == "__main__":
    main()

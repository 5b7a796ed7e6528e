"""Export command line: a run's discovered demonstrations as a LeRobot dataset, or its trained
agent without the buffer.

``python -m hdtsil.cli.export lerobot RUN_DIR --out DIR [--top K | --all] [--repo-id
local/NAME] [--fps N] [--env-state]``, in the LeRobot environment (docs/lerobot.md, "Export").
``python -m hdtsil.cli.export agent RUN_DIR --out FILE``: the networks and config of the run's
agent (``agent.save_agent``), a file ``python -m evaluation generalization FILE`` evaluates.
A missing or malformed run directory, an existing ``DIR`` or a missing LeRobot is reported in
one line and the exit status is 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from hdtsil.agents import agent_class
from hdtsil.buffer import BufferFormatError
from hdtsil.config import ConfigError, load_json
from hdtsil.datasets.lerobot import LeRobotError, _summary_line, export_run
from hdtsil.state.checkpoint import CheckpointError

EXIT_USAGE = 2


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hdtsil.cli.export", description=__doc__.split("\n")[0]
    )
    sub = p.add_subparsers(dest="format", required=True)
    lr = sub.add_parser("lerobot", help="a run's buffer trajectories as a LeRobot dataset")
    lr.add_argument("run_dir", help="run directory (config.json and the buffer file)")
    lr.add_argument("--out", required=True, help="new dataset directory")
    which = lr.add_mutually_exclusive_group()
    which.add_argument("--top", type=int, default=None, help="the K best trajectories only")
    which.add_argument("--all", action="store_true", help="every stored trajectory (default)")
    lr.add_argument("--repo-id", default=None, help="dataset id (default local/<out name>)")
    lr.add_argument("--fps", type=int, default=None, help="frames per second (default: the task's)")
    lr.add_argument(
        "--env-state",
        action="store_true",
        help="the embedding also as observation.environment_state (for ACT / diffusion "
        "policies on exports without images)",
    )
    ag = sub.add_parser("agent", help="a run's trained networks and config, without buffer")
    ag.add_argument("run_dir", help="run directory (config.json and checkpoint.pt)")
    ag.add_argument("--out", required=True, help="agent file to write")
    return p


def export_agent(run_dir: str, out: str) -> str:
    """Write the networks and config of the agent of ``run_dir`` to ``out``; a summary line."""
    run = Path(run_dir)
    cfg_path = run / "config.json"
    if not cfg_path.is_file():
        raise OSError(f"{run}: no config.json (is it a run directory?)")
    algo = load_json(cfg_path.read_text(), str(cfg_path)).agent.algo
    agent = agent_class(algo).load(run)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    agent.save_agent(out)
    size = Path(out).stat().st_size
    return f"wrote {out}: {algo} agent at {agent.env_steps} steps, networks only ({size} bytes)"


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.format == "agent":
        try:
            print(export_agent(args.run_dir, args.out))
        except (CheckpointError, ConfigError, OSError, ValueError) as exc:
            print(f"python -m hdtsil.cli.export: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        return 0
    try:
        summary = export_run(args.run_dir, args.out, top=args.top, repo_id=args.repo_id,
                             fps=args.fps, env_state=args.env_state)  # fmt: skip
    except (LeRobotError, BufferFormatError, OSError) as exc:
        print(f"python -m hdtsil.cli.export: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(_summary_line(summary))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

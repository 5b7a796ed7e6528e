"""Export command line: a run's discovered demonstrations as a LeRobot dataset.

``python -m hdtsil.cli.export lerobot RUN_DIR --out DIR [--top K | --all] [--repo-id
local/NAME] [--fps N] [--env-state]``, in the LeRobot environment (docs/lerobot.md, "Export").
A missing or malformed run directory, an existing ``DIR`` or a missing LeRobot is reported in
one line and the exit status is 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from hdtsil.buffer import BufferFormatError
from hdtsil.datasets.lerobot import LeRobotError, _summary_line, export_run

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
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)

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

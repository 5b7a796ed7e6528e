"""Command line of the evaluation package:
``python -m evaluation {curves,trajectories,trajectory-grid,reach,generalization,
generalization-table}``.

Errors (a missing run directory, a malformed metrics file) print one line naming the file and
exit with status 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from evaluation.curves import (
    DEFAULT_PANELS,
    HIERARCHY_PANELS,
    load_run,
    plot_curves,
    steps_to_reach,
    sustained,
)
from evaluation.generalization import (
    DEFAULT_SEED,
    combine,
    evaluate_run,
    format_combined,
    format_table,
    write_combined,
)
from evaluation.intervals import BOOTSTRAP_SAMPLES, BOOTSTRAP_SEED, Bootstrap
from evaluation.trajectories import plot_run_trajectories, plot_trajectory_grid


def _steps(text: str) -> int:
    """A number of steps written as an integer or in float notation (``2.5e6``)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of steps") from None
    if not value >= 0 or value != int(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole, non-negative number of steps")
    return int(value)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m evaluation", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("curves", help="learning curves of any set of run directories")
    c.add_argument("runs", nargs="+", help="run directories (config.json + metrics.csv)")
    c.add_argument("--out", required=True, help="figure file (.png, .pdf, .svg)")
    c.add_argument("--smooth", type=int, default=1, help="moving-average window in rows")
    c.add_argument("--title", default=None, help="figure title")
    c.add_argument(
        "--panels",
        default="avg_reward,best_reward,num_cells,success_ratio",
        help="comma-separated metrics.csv columns, one panel each",
    )
    c.add_argument(
        "--group-by",
        default=None,
        metavar="FIELD",
        help="config field telling runs of one algorithm apart, one curve per value "
        "(e.g. imitation.lookahead, task_options.sticky_prob)",
    )
    c.add_argument(
        "--x",
        choices=("env_steps", "frames"),
        default="env_steps",
        help="x axis: agent steps, or emulator frames (Atari: 4 a step)",
    )

    t = sub.add_parser("trajectories", help="the buffer's stored trajectories on the map")
    t.add_argument("run", help="run directory (config.json + buffer)")
    t.add_argument("--out", required=True, help="figure file")
    t.add_argument("--maze", type=int, default=0, help="structure index for multi-maze tasks")
    t.add_argument("--max", type=int, default=64, help="draw at most this many trajectories")
    t.add_argument(
        "--snapshot",
        type=int,
        default=None,
        metavar="STEPS",
        help="draw the buffer snapshot at STEPS (snapshots/buffer_STEPS) instead of the last",
    )

    g = sub.add_parser(
        "trajectory-grid",
        help="Figure 17: the buffers' trajectories, one row per run, one column per step",
    )
    g.add_argument("runs", nargs="+", metavar="LABEL=RUN", help="row label and run directory")
    g.add_argument(
        "--steps",
        nargs="+",
        type=_steps,
        required=True,
        help="points of training (each panel: the run's buffer snapshot nearest to it)",
    )
    g.add_argument("--out", required=True, help="figure file")
    g.add_argument("--maze", type=int, default=0, help="structure index for multi-maze tasks")
    g.add_argument("--max", type=int, default=64, help="draw at most this many per panel")

    r = sub.add_parser("reach", help="steps each run needed for a metric to reach a value")
    r.add_argument("runs", nargs="+", help="run directories")
    r.add_argument("--metric", default="avg_reward", help="metrics.csv column")
    r.add_argument("--threshold", type=float, required=True, help="value to reach")
    r.add_argument(
        "--last",
        type=float,
        default=1e6,
        help="also report the fraction of points at or above the threshold over the last "
        "LAST steps, and the step from which the metric stays there (default 1e6)",
    )
    g = sub.add_parser(
        "generalization",
        help="zero-shot evaluation of a trained agent on unseen mazes, with 95 %% intervals",
    )
    g.add_argument(
        "source",
        help="run directory (config.json + checkpoint.pt), checkpoint file (agent.save) or "
        "agent file (networks only: agent.save_agent, python -m hdtsil.cli.export agent)",
    )
    g.add_argument(
        "--tasks",
        default="val6",
        help="task to evaluate on (default val6, the validation suite: name test6 for the "
        "one final evaluation of a run)",
    )
    g.add_argument(
        "--episodes", type=int, default=100,
        help="episodes on every structure, per evaluation seed (default 100)",
    )  # fmt: skip
    g.add_argument(
        "--mazes", default=None,
        help="evaluate on every *.txt structure file of a directory instead of --tasks",
    )  # fmt: skip
    g.add_argument(
        "--seeds", "--seed", dest="seeds", type=int, nargs="+", default=[DEFAULT_SEED],
        metavar="SEED",
        help=f"evaluation seeds (default {DEFAULT_SEED}); env i of seed s is seeded s + i, so "
        "seeds must lie at least ppo.num_envs apart and away from the training envs' seeds",
    )  # fmt: skip
    g.add_argument(
        "--greedy",
        nargs="?",
        const="both",
        default=False,
        choices=("both", "low", "high"),
        help="most probable actions instead of sampled ones: of both levels (the default when "
        "given alone), or of the low or the high level only",
    )
    g.add_argument(
        "--out", default=None, metavar="FILE",
        help="JSON file to write (the CSV beside it, same name .csv); default "
        "generalization_<task>[_greedy...].json in the run directory, or beside the agent file",
    )  # fmt: skip
    g.add_argument(
        "--goal",
        default=None,
        choices=("own", "given"),
        help="the hierarchy's long-term goal: own (its goal network's choice; the default of "
        "runs since the own-goal agent) or given (the gold's cell: navigation with a given goal)",
    )
    g.add_argument(
        "--memory", type=int, default=None, metavar="N",
        help="the hierarchy with a test-time memory: networks frozen, a fresh buffer per "
        "structure, N episodes of exploration and exploitation on it; --episodes exploitation "
        "episodes per structure are measured at each point of --points",
    )  # fmt: skip
    g.add_argument(
        "--points", type=lambda t: [int(x) for x in t.split(",")], default=None,
        metavar="P,P,...",
        help="with --memory: memory episodes before each measurement (default 0,10,30,100 up "
        "to N, and N)",
    )  # fmt: skip
    _bootstrap_args(g)

    tb = sub.add_parser(
        "generalization-table",
        help="several runs' generalization JSON files as one table (mean and interval over "
        "training seeds, and each seed)",
    )
    tb.add_argument("files", nargs="+", help="JSON files of python -m evaluation generalization")
    tb.add_argument(
        "--out", default=None, metavar="FILE.md",
        help="markdown file to write (JSON and CSV beside it); default: print the markdown",
    )  # fmt: skip
    _bootstrap_args(tb)
    return p


def _bootstrap_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--bootstrap-samples", type=int, default=BOOTSTRAP_SAMPLES,
        help=f"resamples per interval (default {BOOTSTRAP_SAMPLES})",
    )  # fmt: skip
    p.add_argument(
        "--bootstrap-seed", type=int, default=BOOTSTRAP_SEED,
        help=f"seed of the resampling, recorded in the output (default {BOOTSTRAP_SEED})",
    )  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    args = _parser().parse_args(argv)
    try:
        if args.command == "curves":
            titles = {**dict(HIERARCHY_PANELS), **dict(DEFAULT_PANELS)}
            panels = [(c, titles.get(c, c.replace("_", " "))) for c in args.panels.split(",")]
            runs = [load_run(d, args.group_by) for d in args.runs]
            for run in runs:
                missing = [c for c, _ in panels if c not in run.columns]
                if missing:
                    raise ValueError(f"{run.path}/metrics.csv: no column(s) {missing}")
            out = plot_curves(
                runs, args.out, panels=panels, smoothing=args.smooth, title=args.title, x=args.x
            )
            print(f"wrote {out}")
        elif args.command == "trajectories":
            out = plot_run_trajectories(
                args.run, args.out, maze=args.maze, limit=args.max, snapshot=args.snapshot
            )
            print(f"wrote {out}")
        elif args.command == "trajectory-grid":
            rows = []
            for item in args.runs:
                label, sep, run = item.partition("=")
                if not sep or not label or not run:
                    raise ValueError(f"{item!r}: expected LABEL=RUN_DIR")
                rows.append((label, run))
            out = plot_trajectory_grid(rows, args.steps, args.out, maze=args.maze, limit=args.max)
            print(f"wrote {out}")
        elif args.command == "generalization":
            doc = evaluate_run(
                args.source,
                task=args.tasks,
                episodes=args.episodes,
                mazes=args.mazes,
                seeds=args.seeds,
                greedy=args.greedy,
                out=args.out,
                goal=args.goal,
                memory=args.memory,
                points=args.points,
                command="python -m evaluation "
                + " ".join(argv if argv is not None else sys.argv[1:]),
                bootstrap=Bootstrap(args.bootstrap_samples, args.bootstrap_seed),
            )
            print(format_table(doc))
            print(f"wrote {doc['out']} and its .csv")
        elif args.command == "generalization-table":
            doc = combine(args.files, Bootstrap(args.bootstrap_samples, args.bootstrap_seed))
            if args.out is None:
                print(format_combined(doc), end="")
            else:
                print("wrote " + ", ".join(str(p) for p in write_combined(doc, args.out)))
        else:
            for d in args.runs:
                run = load_run(d)
                if args.metric not in run.columns:
                    raise ValueError(f"{run.path}/metrics.csv: no column {args.metric!r}")
                steps = steps_to_reach(run, args.metric, args.threshold)
                last = int(run.steps[-1]) if run.steps.size else 0
                shown = "never" if steps is None else str(steps)
                held = sustained(run, args.metric, args.threshold, args.last)
                stays = "never" if held.stays_from is None else str(held.stays_from)
                print(
                    f"{run.path}\t{run.algo}\tseed {run.seed}\tfirst {shown}\t"
                    f"last {args.last:g} steps: {held.fraction:.3f} of {held.points} points\t"
                    f"stays from {stays}\t(ran {last} steps)"
                )
    except (OSError, ValueError, KeyError, RuntimeError) as exc:  # CheckpointError too
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

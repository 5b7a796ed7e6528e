"""Training command line: ``python -m hdtsil.train --tasks apple_gold --algo dtsil --steps 5e6``.

``--tasks`` and ``--algo`` pick the task and the method (without ``--algo``, the task's default;
the agent class is :data:`hdtsil.agents.AGENTS`'s), config fields are set with ``--set
PATH=VALUE`` or ``--PATH VALUE`` (``--help`` lists them all), ``--resume`` continues the run in
``--out``. Exit status: 2 for a usage error (one line; nothing is written into a directory in
use), 1 when a run stops on a non-finite loss, a checkpoint it cannot write or a collector worker
that died past ``collector_restarts``, 130 after Ctrl-C
(the iteration finished and saved). Options, the run directory and errors: docs/training.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

import tasks
from hdtsil import runtime
from hdtsil.agents import agent_class
from hdtsil.agents.driver import CHECKPOINT_FILE, CheckpointWriteError
from hdtsil.collect.remote import CollectorWorkerDied
from hdtsil.config import (
    ALGOS,
    RESUMABLE,
    ConfigError,
    RunConfig,
    apply_overrides,
    changed_fields,
    default_config_for,
    leaf_fields,
    load_json,
)
from hdtsil.learn.guards import NonFiniteLossError
from hdtsil.state.checkpoint import CheckpointError
from hdtsil.state.plain import StateError
from hdtsil.state.rundir import RunDirInUse, RunDirLock, lock_run_dir

EXIT_USAGE = 2

# RunConfig fields that have their own named flag.
_NAMED = {
    "task": "--tasks",
    "total_steps": "--steps",
    "seed": "--seed",
    "agent.algo": "--algo",
    "task_options": "--set task.NAME=VALUE",
}


def _flag(path: str) -> str:
    return "--" + path.removeprefix("agent.")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser, with one ``--section.field`` flag per config field."""
    p = argparse.ArgumentParser(
        prog="python -m hdtsil.train",
        description="Train DTSIL or a baseline on a task; see docs/training.md.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--tasks", default=None, help="task or suite name (default apple_gold)")
    p.add_argument(
        "--algo",
        default=None,
        choices=ALGOS,
        help="method (default: the task's; dtsil, or hdtsil on train12)",
    )
    p.add_argument("--steps", default=None, help="total environment steps, e.g. 5e6")
    p.add_argument("--seed", default=None, help="run seed (default 0)")
    p.add_argument("--out", default=None, help="run directory (default runs/<task>_<algo>_s<seed>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--config", default=None, help="start from this config.json")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="override a config field, e.g. --set ppo.lr=1e-4, or a task option, e.g. "
        "--set task.obs_type=rgb (repeatable)",
    )
    p.add_argument(
        "--eval_every",
        default=None,
        metavar="STEPS",
        help="on a suite of mazes (train12), any agent: evaluate zero-shot on hier.eval_task "
        "(val6) every STEPS environment steps (same as --set hier.eval_every=STEPS)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    fields_group = p.add_argument_group("config fields (same as --set PATH=VALUE)")
    for path, _tp, doc in leaf_fields(RunConfig):
        if path in _NAMED:
            continue
        fields_group.add_argument(
            _flag(path), dest=f"field:{path}", default=None, metavar="V", help=doc or None
        )
    return p


def _fail(parser: argparse.ArgumentParser, message: str) -> NoReturn:
    parser.exit(EXIT_USAGE, f"{parser.prog}: error: {message}\n")


def _check_writable(directory: Path) -> list[Path]:
    """Create ``directory`` and prove a file can be written in it (OSError otherwise);
    returns the directories this created, deepest first."""
    created = [p for p in (directory, *directory.parents) if not p.exists()]
    directory.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".write-test.", dir=directory)
    os.close(fd)
    os.unlink(tmp)
    return created


def _remove_empty(created: list[Path]) -> None:
    """Remove the directories :func:`_check_writable` created, while they are empty."""
    for p in created:
        try:
            p.rmdir()
        except OSError:
            return


def _overrides(args: argparse.Namespace) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    if args.tasks is not None:
        out.append(("task", args.tasks))
    if args.steps is not None:
        out.append(("total_steps", args.steps))
    if args.seed is not None:
        out.append(("seed", args.seed))
    for key, value in vars(args).items():
        if key.startswith("field:") and value is not None:
            out.append((key.removeprefix("field:"), value))
    for item in args.set:
        if "=" not in item:
            raise ConfigError(f"--set {item!r} must look like PATH=VALUE (e.g. ppo.lr=1e-4)")
        path, value = item.split("=", 1)
        out.append((path.strip(), value.strip()))
    if args.eval_every is not None:
        out.append(("agent.hier.eval_every", str(int(float(args.eval_every)))))
    if args.no_progress:
        out.append(("progress", "false"))
    return out


def resolve(
    args: argparse.Namespace, check_dir: bool = True
) -> tuple[RunConfig, tasks.TaskSpec, Path]:
    """The run config, its task and the run directory the arguments describe (ConfigError,
    UnknownTaskError, OSError); the config checked against the task
    (:meth:`tasks.TaskSpec.check_config`). ``check_dir``: refuse a new run in a directory that
    holds a checkpoint (:func:`main` checks this once it holds the directory)."""
    spec: tasks.TaskSpec | None = None
    overrides = _overrides(args)
    if args.resume:
        if args.out is None:
            raise ConfigError("--resume needs --out, the run directory to continue")
        out = Path(args.out)
        cfg_path = out / "config.json"
        if not cfg_path.is_file():
            raise ConfigError(
                f"--resume: {out} holds no config.json (and no checkpoint.pt) to resume"
            )
        saved = load_json(cfg_path.read_text(), str(cfg_path))
        if args.algo is not None and args.algo != saved.agent.algo:
            raise ConfigError(
                f"--resume: the run's algo is {saved.agent.algo!r}, not {args.algo!r}"
            )
        cfg = apply_overrides(saved, overrides)
        # task options from the command line are strings until the task converts them: compare
        # both as the task checks them (--set task.goal_plane=true equals the saved True)
        task = tasks.resolve(saved.task)
        changed = changed_fields(task.check_config(saved), task.check_config(cfg)) - RESUMABLE
        if changed:
            raise ConfigError(
                f"--resume cannot change {', '.join(sorted(changed))} of the saved run "
                f"(only {', '.join(sorted(RESUMABLE))})"
            )
    else:
        if args.config is not None:
            path = Path(args.config)
            try:
                base = load_json(path.read_text(), str(path))
            except OSError as exc:
                raise ConfigError(f"--config {path}: cannot read ({exc.strerror})") from None
            if args.algo is not None:
                base = apply_overrides(base, [("algo", args.algo)])
        else:
            spec = tasks.resolve(args.tasks or "apple_gold")  # UnknownTaskError lists them
            base = default_config_for(spec, args.algo)
        cfg = apply_overrides(base, overrides)
        out = Path(args.out or f"runs/{cfg.task}_{cfg.agent.algo}_s{cfg.seed}")
        if check_dir and (out / "checkpoint.pt").exists():
            raise ConfigError(
                f"{out} already holds a run (checkpoint.pt); pass --resume to continue it or "
                "choose another --out"
            )
    if spec is None or spec.name != cfg.task:  # the task a saved or given config names
        spec = tasks.resolve(cfg.task)
    return spec.check_config(cfg), spec, out


def main(argv: Sequence[str] | None = None) -> int:
    """Parse, validate, train; returns the exit status (2 on a usage error)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        # The directory is held before its contents are read (--resume) or checked.
        if args.resume and args.out is not None:
            out = Path(args.out)
        else:
            out = resolve(args, check_dir=False)[2]
        created = _check_writable(out)
    except (ConfigError, tasks.UnknownTaskError) as exc:
        _fail(parser, str(exc))
    except OSError as exc:
        target = exc.filename or args.out
        _fail(parser, f"run directory {target} is not writable ({exc.strerror or exc})")
    try:
        lock = lock_run_dir(out)  # before anything is written into it
    except (RunDirInUse, OSError) as exc:
        _remove_empty(created)
        if isinstance(exc, RunDirInUse):
            _fail(parser, str(exc))
        _fail(parser, f"run directory {out} cannot be locked ({exc.strerror or exc})")
    with lock:
        return _train(parser, args, created, lock)


def _train(
    parser: argparse.ArgumentParser, args: argparse.Namespace, created: list[Path], lock: RunDirLock
) -> int:
    """:func:`main` once the run directory is held by ``lock``."""

    def fail(message: str) -> NoReturn:
        lock.release()
        _remove_empty(created)  # nothing half-made: no empty run directory is left behind
        _fail(parser, message)

    try:
        cfg, spec, out = resolve(args)
    except (ConfigError, tasks.UnknownTaskError) as exc:
        fail(str(exc))
    cls = agent_class(cfg.agent.algo)
    fresh = args.resume and not (out / CHECKPOINT_FILE).is_file()
    if fresh:  # stopped before its first checkpoint: nothing was lost but the steps
        print(f"{out}: no checkpoint yet, starting again from step 0 with its config.json")
    try:
        if args.resume and not fresh:
            # built with cfg, then the checkpoint's state
            agent = cls.resume(out, config=cfg, task=spec)
            runtime.configure(cfg.torch_threads, cfg.tune_allocator)  # a resume may change it
        else:
            agent = cls(spec, cfg)
    except (
        CheckpointError,
        tasks.UnknownTaskError,
        ConfigError,
        ValueError,
        OSError,
    ) as exc:
        message = str(exc) or type(exc).__name__
        if args.resume:
            path = str(out / CHECKPOINT_FILE)
            fail(message if path in message else f"{path}: cannot resume ({message})")
        fail(f"cannot build the {cfg.agent.algo} agent for {cfg.task}: {message}")
    remaining = max(cfg.total_steps - agent.env_steps, 0)
    print(
        f"{cfg.agent.algo} on {cfg.task}, seed {cfg.seed}: {agent.env_steps} -> "
        f"{cfg.total_steps} steps, run directory {out}",
        file=sys.stderr,
    )
    try:
        agent.train(remaining, run_dir=out)
    except KeyboardInterrupt:
        print(f"interrupted at {agent.env_steps} steps; last checkpoint in {out}", file=sys.stderr)
        return 130
    except (NonFiniteLossError, CheckpointWriteError, CollectorWorkerDied) as exc:
        print(f"python -m hdtsil.train: error: {exc}", file=sys.stderr)
        return 1
    except StateError as exc:  # a component that cannot be checkpointed (found at the start)
        _fail(parser, str(exc))
    return 0


__all__ = ["build_parser", "main", "resolve"]

if __name__ == "__main__":
    sys.exit(main())

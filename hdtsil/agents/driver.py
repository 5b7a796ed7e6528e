"""The run driver: one training loop around any agent (flat, hierarchical, baselines).

An agent keeps the small :class:`Agent` protocol (``iterate()`` runs one collect-then-update
iteration and returns its metrics row, ``save_run(dir)`` writes its checkpoint and buffer);
:func:`train` does everything around that, the same way for every agent: target and horizon,
the run directory (lock, config.json, metrics.csv, checkpoints, snapshots), progress bar,
Ctrl-C and errors. Checkpoints are taken only at iteration boundaries, so a checkpoint is
always a whole iteration's state.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any, Protocol, runtime_checkable

from hdtsil.collect.remote import CollectorWorkerDied
from hdtsil.config import RunConfig, save_json
from hdtsil.learn.guards import NonFiniteLossError
from hdtsil.state.files import atomic_write_text
from hdtsil.state.metrics import Metrics, MetricsLogger, Progress
from hdtsil.state.plain import StateError
from hdtsil.state.rundir import (
    BUFFER_FILE,
    CHECKPOINT_FILE,
    CONFIG_FILE,
    METRICS_FILE,
    lock_run_dir,
    provenance,
    read_provenance,
)


class CheckpointWriteError(OSError):
    """A checkpoint (or the buffer file after it) could not be written; the message says
    why and which checkpoint is on disk."""

    def __init__(self, message: str, checkpoint_written: bool) -> None:
        super().__init__(message)
        self.checkpoint_written = checkpoint_written

    def __str__(self) -> str:
        return str(self.args[0])


@runtime_checkable
class Agent(Protocol):
    """What :func:`train` needs of an agent (FlatDTSIL and the hierarchical agent keep it):
    its ``config``, ``env_steps``, ``updates``, the names of the metric columns it adds
    (``extra_columns``), ``iterate()`` (one collect-then-update iteration, returning its
    :class:`~hdtsil.state.metrics.Metrics` row) and ``save_run(dir)`` (its checkpoint and
    buffer, into a run directory)."""

    config: RunConfig
    env_steps: int
    updates: int

    @property
    def extra_columns(self) -> Sequence[str]: ...
    def iterate(self) -> Metrics: ...
    def save_run(self, run_dir: str | os.PathLike[str]) -> None: ...
    def evaluate(self, *args: Any, **kwargs: Any) -> Any: ...


class StopRequest:
    """Turns Ctrl-C (SIGINT) during :func:`train` into a request to stop at the next
    iteration boundary, so that the checkpoint written then is a whole iteration's state.

    The first SIGINT sets :attr:`requested`; a second one raises KeyboardInterrupt at once (no
    checkpoint: the last good one is kept). The handler is installed only in the main thread
    (the only one Python delivers signals to) and the previous one is restored on exit.
    """

    def __init__(self) -> None:
        self.requested = False
        self._installed = False
        self._previous: Callable[[int, FrameType | None], object] | int | None = None

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
            self._installed = True
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(
            "interrupt: finishing this iteration, then saving and stopping (Ctrl-C again to "
            "abort without saving)",
            file=sys.stderr,
        )

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._installed:
            previous = self._previous if self._previous is not None else signal.SIG_DFL
            signal.signal(signal.SIGINT, previous)
            self._installed = False


def remove_stale_temp_files(run_dir: Path) -> list[Path]:
    """Remove the temporary files that a killed atomic write of a run file left behind (no
    write of this run is in progress when training starts: the caller holds the directory);
    returns them. Only those temporary files: never ``run.lock`` nor any other file."""
    stale = [
        p
        for name in (CONFIG_FILE, CHECKPOINT_FILE, BUFFER_FILE, METRICS_FILE)
        for p in run_dir.glob(f".{name}.*.tmp")
    ]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def train(
    agent: Agent,
    steps: int | None = None,
    run_dir: str | os.PathLike[str] | None = None,
    progress: bool | None = None,
    callback: Callable[[Metrics], None] | None = None,
) -> list[Metrics]:
    """Train ``agent`` for ``steps`` more environment steps (default: up to
    ``config.total_steps``).

    Whole iterations only: training stops at the first iteration boundary at or past the
    target. A target past ``config.total_steps`` raises it first (the exploitation schedule's
    horizon), and config.json records it.

    With ``run_dir``: the directory is held for this process first
    (:func:`~hdtsil.state.rundir.lock_run_dir`; :class:`~hdtsil.state.rundir.RunDirInUse`
    naming the holder when another process has it, before anything is written); temporary
    files left by a write that was killed are removed; it gets ``config.json`` (atomically,
    with the code's provenance), ``metrics.csv`` (core columns plus the agent's; on resume the
    rows after the checkpoint are dropped and the header is checked), a checkpoint every
    ``checkpoint_every`` steps and when training stops, and with ``snapshot_every`` the buffer
    after the first iteration past each multiple of it (``snapshots/buffer_<steps>``,
    :meth:`~hdtsil.agents.base.AgentBase.save_snapshot`).

    Stopping: Ctrl-C (SIGINT, main thread) lets the current iteration finish, writes the
    checkpoint and raises KeyboardInterrupt; a second Ctrl-C aborts at once without saving.
    Any other exception writes nothing, so the last good checkpoint stays, and propagates; a
    non-finite loss (:class:`~hdtsil.learn.guards.NonFiniteLossError`) is re-raised naming the
    loss, the iteration and the checkpoint kept. A checkpoint that cannot be written (disk
    full, directory no longer writable) raises :class:`CheckpointWriteError` saying which
    checkpoint is on disk: the previous one, intact (files are replaced atomically), or the
    new one when only the buffer file failed (it is rewritten from the checkpoint on resume).

    ``progress`` shows a bar (default: the config's ``progress`` when a run directory is
    given, else off); ``callback`` is called with every iteration's metrics. Returns this
    call's metrics rows.
    """
    cfg = agent.config
    target = cfg.total_steps if steps is None else agent.env_steps + int(steps)
    if target > cfg.total_steps:
        agent.config = cfg = replace(cfg, total_steps=target)
    out = Path(run_dir) if run_dir is not None else None
    if out is not None and agent.env_steps == 0 and callable(getattr(agent, "checkpoint", None)):
        # fail now, not at the first checkpoint: every component must give plain state
        try:
            agent.checkpoint()
        except StateError as exc:
            raise StateError(f"{out}: this run cannot be checkpointed: {exc}") from exc
    stop = StopRequest()
    with ExitStack() as held:
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            held.enter_context(lock_run_dir(out))  # before anything is written into it
        rows = _run(agent, target, out, callback, progress, stop)
    if stop.requested:
        raise KeyboardInterrupt(f"training stopped by Ctrl-C at {agent.env_steps} steps")
    return rows


def _run(
    agent: Agent,
    target: int,
    out: Path | None,
    callback: Callable[[Metrics], None] | None,
    progress: bool | None,
    stop: StopRequest,
) -> list[Metrics]:
    """:func:`train`'s loop, once the run directory (if any) is held."""
    cfg = agent.config
    logger = None
    if out is not None:
        remove_stale_temp_files(out)
        resumed = agent.env_steps > 0
        previous = (read_provenance(out / CONFIG_FILE) or {}) if resumed else None
        atomic_write_text(out / CONFIG_FILE, save_json(cfg, provenance(previous)))
        logger = _open_logger(agent, out, resumed)
    show = (cfg.progress and out is not None) if progress is None else progress
    batch = cfg.agent.batch_size
    end = agent.env_steps + max(math.ceil((target - agent.env_steps) / batch), 0) * batch
    bar = Progress(total=end, initial=agent.env_steps, enabled=show)
    rows: list[Metrics] = []
    last_ckpt = agent.env_steps
    last_snapshot = agent.env_steps // cfg.snapshot_every if cfg.snapshot_every else 0
    if cfg.snapshot_every and out is not None and not hasattr(agent, "save_snapshot"):
        raise TypeError(f"snapshot_every is set but {type(agent).__name__} has no save_snapshot")

    def kept() -> str:
        if out is None:
            return "no run directory, nothing was written"
        if not (out / CHECKPOINT_FILE).is_file():
            return f"no checkpoint in {out} yet (--resume starts again from step 0)"
        return f"the last checkpoint in {out} ({last_ckpt} steps) is kept; --resume continues it"

    restarts = 0
    can_restart = out is not None and cfg.collectors > 0 and cfg.collector_restarts > 0

    def save() -> None:
        assert out is not None
        try:
            agent.save_run(out)
        except CheckpointWriteError as exc:
            state = (
                f"the new checkpoint ({agent.env_steps} steps) was written, the buffer file "
                "was not (it is rewritten from the checkpoint on --resume)"
                if exc.checkpoint_written
                else kept()
            )
            raise CheckpointWriteError(f"{exc}; {state}", exc.checkpoint_written) from exc

    try:
        if can_restart and not (out / CHECKPOINT_FILE).is_file():  # type: ignore[operator]
            save()  # a checkpoint to go back to if a collector worker dies before the first
        with stop:
            while agent.env_steps < target and not stop.requested:
                try:
                    try:
                        m = agent.iterate()
                    except NonFiniteLossError as exc:
                        raise NonFiniteLossError(
                            f"{exc} in iteration {agent.updates + 1} (after {agent.env_steps} "
                            f"environment steps); the run stops: {kept()}"
                        ) from exc
                    rows.append(m)
                    if agent.updates % cfg.log_every == 0:
                        if logger is not None:
                            logger.log(m)
                        bar.update(m)
                    if callback is not None:
                        callback(m)
                    every = cfg.snapshot_every
                    if out is not None and every and agent.env_steps // every > last_snapshot:
                        last_snapshot = agent.env_steps // every
                        agent.save_snapshot(out)
                    if out is not None and agent.env_steps - last_ckpt >= cfg.checkpoint_every:
                        save()
                        last_ckpt = agent.env_steps
                except CollectorWorkerDied as exc:  # in the rollout or the checkpoint's state
                    if not can_restart or restarts >= cfg.collector_restarts:
                        why = (
                            f"after {restarts} restart(s) (collector_restarts)"
                            if can_restart
                            else "no restart without a run directory"
                            if out is None
                            else "collector_restarts is 0"
                        )
                        raise CollectorWorkerDied(
                            exc.worker, f"{exc.cause}; {why}, the run stops: {kept()}"
                        ) from None
                    assert out is not None and logger is not None
                    restarts += 1
                    print(
                        f"{exc} at {agent.env_steps} steps: restarting the collector workers "
                        f"from the checkpoint at {last_ckpt} steps (restart {restarts} of "
                        f"{cfg.collector_restarts})",
                        file=sys.stderr,
                    )
                    agent.restart_from_checkpoint(out)  # type: ignore[attr-defined]
                    logger.close()
                    logger = _open_logger(agent, out, resumed=True)
                    rows = [r for r in rows if r.env_steps <= agent.env_steps]
                    if cfg.snapshot_every:
                        last_snapshot = agent.env_steps // cfg.snapshot_every
                    bar.reset(agent.env_steps)
            # Only reached at an iteration boundary (target reached or Ctrl-C requested): an
            # exception skips this, and the last checkpoint on disk is kept.
            if out is not None and agent.env_steps != last_ckpt:
                save()
    finally:
        bar.close()
        if logger is not None:
            logger.close()
    return rows


def _open_logger(agent: Agent, out: Path, resumed: bool) -> MetricsLogger:
    """The run's metrics log; resumed: the rows after the agent's steps dropped first."""
    cfg = agent.config
    return MetricsLogger(
        out,
        tensorboard=cfg.tensorboard,
        resume_steps=agent.env_steps if resumed else None,
        extra_columns=tuple(agent.extra_columns),
    )


__all__ = [
    "BUFFER_FILE",
    "CHECKPOINT_FILE",
    "CONFIG_FILE",
    "Agent",
    "CheckpointWriteError",
    "StopRequest",
    "train",
]

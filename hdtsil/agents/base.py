"""What every agent shares (flat and hierarchical): progress, the driver, files, resuming.

An agent class deriving from :class:`AgentBase` provides ``checkpoint() -> Checkpoint`` (everything
needed to continue it), ``_restore(ckpt)`` (the inverse, on an agent freshly built from the
checkpoint's config), a ``buffer`` with ``save(path)``, the driver's ``iterate()`` and
counters, and a constructor ``cls(task, config)``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any, TypeVar

import tasks
from hdtsil.agents import driver
from hdtsil.config import RESUMABLE, ConfigError, RunConfig, changed_fields, from_dict
from hdtsil.datasets import lerobot
from hdtsil.state.checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from hdtsil.state.files import atomic_write_bytes
from hdtsil.state.metrics import Metrics
from hdtsil.state.rundir import SNAPSHOT_DIR, lock_run_dir
from maze_generator.scoring import score_zero_shot

A = TypeVar("A", bound="AgentBase")

AGENT_FILE_CONTENTS = "networks"
"""``Checkpoint.extra["contents"]`` of a file from :meth:`AgentBase.save_agent`: the networks
and the config, without buffer, optimiser or collector state."""


def eval_envs(num_episodes: int, max_envs: int) -> tuple[int, int]:
    """(envs, episodes per env) of an evaluation: as many envs as the largest divisor of
    ``num_episodes`` not above ``max_envs``, so that every env runs the same number of episodes
    and short episodes are not favoured over long ones."""
    envs = max(k for k in range(1, min(max_envs, num_episodes) + 1) if num_episodes % k == 0)
    return envs, num_episodes // envs


def evaluation_env_options(task: Any) -> dict[str, Any]:
    """Env options of an evaluation on ``task``: a suite's structures in turn
    (``structure_order="cycle"``, docs/interfaces.md), so that with every env running the same
    number of episodes (:func:`eval_envs`), N * M episodes are exactly N per structure."""
    return {"structure_order": "cycle"} if len(task.structures) > 1 else {}


ZERO_SHOT_COLUMNS = ("test_return", "test_norm_return", "test_gold_rate", "test_trap_rate")
"""Metrics columns of the periodic zero-shot evaluation (:class:`PeriodicZeroShot`): mean
return, normalised return, gold rate and apple-trap rate on ``hier.eval_task`` (the names are
older than the validation suite; the run's config says which task they hold)."""

EVAL_SEED = 1_000_003
"""The periodic evaluation of update u is seeded ``EVAL_SEED + u`` (env i: ``+ i``)."""


class PeriodicZeroShot:
    """The periodic zero-shot evaluation of an agent trained on a suite of maze structures,
    every ``every`` environment steps (0: never) on ``task``, ``episodes`` episodes, spread
    evenly over its structures: the hierarchy's (``hier.eval_every``, its own goal) and a flat
    agent's on the same suites, so that their curves compare at equal steps.

    ``evaluate(episodes, task, seed)`` runs the agent's evaluation (the buffer and networks
    untouched) and returns episodes :func:`maze_generator.scoring.score_zero_shot` scores."""

    def __init__(self, every: int, task: Any, episodes: int) -> None:
        self.every = int(every)
        self.task = task
        self.episodes = int(episodes)
        self.next: float = float(every) if every > 0 else math.inf
        self.last: dict[str, float] = {}

    def due(self, env_steps: int) -> bool:
        return env_steps >= self.next

    def run(self, evaluate: Callable[..., Any], env_steps: int, updates: int) -> dict[str, float]:
        """Evaluate now (seed ``EVAL_SEED + updates``); the metrics of :data:`ZERO_SHOT_COLUMNS`."""
        task = tasks.resolve(self.task)
        res = evaluate(self.episodes, task, EVAL_SEED + updates)
        s = score_zero_shot(task.structures, res)
        while self.next <= env_steps:
            self.next += self.every
        self.last = {
            "test_return": float(res.returns.mean()),
            "test_norm_return": float(s.normalized.mean()),
            "test_gold_rate": float(res.gold.mean()),
            "test_trap_rate": float(s.trapped.mean()),
        }
        return dict(self.last)

    def state_dict(self) -> dict[str, Any]:
        return {"next_eval": float(self.next), "last_eval": dict(self.last)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        nxt = float(state["next_eval"])
        self.next = nxt if math.isinf(nxt) else int(nxt)
        self.last = dict(state.get("last_eval", self.last))


def _without_seed(cfg: RunConfig) -> RunConfig:
    buf = cfg.agent.buffer
    if buf.seed_dataset is None:
        return cfg
    return replace(cfg, agent=replace(cfg.agent, buffer=replace(buf, seed_dataset=None)))


class AgentBase:
    """progress, train, save / save_run / load / resume, on top of the agent's iterate(),
    checkpoint() and _restore()."""

    config: RunConfig
    buffer: Any
    env_steps: int

    @property
    def progress(self) -> float:
        """Fraction of ``config.total_steps`` done (drives the exploitation schedule), <= 1."""
        total = self.config.total_steps
        return min(self.env_steps / total, 1.0) if total > 0 else 1.0

    def seed_buffer(self, dataset: str | os.PathLike[str]) -> int:
        """Add the episodes of a LeRobot dataset to the buffer as seed demonstrations
        (:func:`hdtsil.datasets.lerobot.seed_buffer`, the LeRobot environment); returns their
        number.
        Agents call it when built at step 0 with ``buffer.seed_dataset`` set."""
        return lerobot.seed_buffer(self.buffer, dataset, self.task)

    def _seed_from_config(self) -> None:
        path = self.config.agent.buffer.seed_dataset
        if path is not None:
            self.seed_buffer(path)

    def train(
        self,
        steps: int | None = None,
        run_dir: str | os.PathLike[str] | None = None,
        progress: bool | None = None,
        callback: Callable[[Metrics], None] | None = None,
    ) -> list[Metrics]:
        """Train for ``steps`` more environment steps (default: up to ``config.total_steps``)
        through the shared run driver (:func:`hdtsil.agents.driver.train`, which documents targets,
        run directories, checkpoints and Ctrl-C). Returns this call's metrics."""
        return driver.train(self, steps, run_dir=run_dir, progress=progress, callback=callback)  # type: ignore[arg-type]

    def checkpoint(self) -> Any:  # pragma: no cover - provided by the agent
        raise NotImplementedError

    def _restore(self, ckpt: Any) -> None:  # pragma: no cover - provided by the agent
        raise NotImplementedError

    def restart_from_checkpoint(self, run_dir: str | os.PathLike[str]) -> None:
        """After a collector worker died: new workers, and the whole agent back to the state
        of the run directory's checkpoint, so that the run goes on exactly as if nothing had
        happened (the steps since the checkpoint are collected again). The run driver calls
        it (``RunConfig.collector_restarts``)."""
        restart = getattr(self.collector, "restart", None)  # type: ignore[attr-defined]
        if restart is None:
            raise TypeError(f"{type(self).__name__}'s collector has no workers to restart")
        ckpt = load_checkpoint(Path(run_dir) / driver.CHECKPOINT_FILE)
        restart()
        self._restore(ckpt)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write a checkpoint file atomically."""
        save_checkpoint(path, self.checkpoint())

    def save_agent(self, path: str | os.PathLike[str]) -> None:
        """Write the trained agent without its buffer: the networks, the config and the
        counters (atomically; the checkpoint format, ``extra["contents"] = "networks"``).

        Such a file is for acting and evaluating (:meth:`load_agent`), not for resuming: the
        buffer, the optimiser and the collector's state are not in it. What needs the buffer
        (a flat DTSIL or DTRA agent's exploitation demonstrations) cannot run from it."""
        ckpt = self.checkpoint()
        save_checkpoint(
            path,
            Checkpoint(
                config=ckpt.config,
                counters=dict(ckpt.counters),
                policy=ckpt.policy,
                optimizer={},
                extra={"contents": AGENT_FILE_CONTENTS},
            ),
        )

    @classmethod
    def load_agent(cls: type[A], path: str | os.PathLike[str], task: Any = None) -> A:
        """An agent with the networks and counters of ``path`` (a :meth:`save_agent` file, a
        checkpoint file or a run directory) and an empty buffer: built from the file's
        config, every other state fresh. ``task``: as for :meth:`load`."""
        path = Path(path)
        if path.is_dir():
            path = path / driver.CHECKPOINT_FILE
        ckpt = load_checkpoint(path)
        try:
            cfg = from_dict(RunConfig, ckpt.config)
        except ConfigError as exc:
            raise CheckpointError(f"{path}: its config cannot be read ({exc})") from exc
        agent = cls(cfg.task if task is None else task, _without_seed(cfg))  # type: ignore[call-arg]
        agent.config = cfg
        fresh = agent.checkpoint()  # the new agent's own state, with the file's networks
        fresh.policy, fresh.counters = ckpt.policy, dict(ckpt.counters)
        try:
            agent._restore(fresh)
        except Exception as exc:  # networks of another shape, or written by other code
            raise CheckpointError(
                f"{path}: cannot load its networks ({type(exc).__name__}: {exc})"
            ) from exc
        return agent

    def save_run(self, run_dir: str | os.PathLike[str]) -> None:
        """Checkpoint, then buffer file, into a run directory, each written atomically.

        The buffer file holds the very bytes of the checkpoint's buffer state (the store as it
        is, so a checkpoint never changes the run). A crash between the two writes leaves the
        new checkpoint with the previous buffer file; :meth:`sync_run` (called on every
        resume) rewrites the buffer file from the checkpoint, so the two agree again.
        """
        run_dir = Path(run_dir)
        ckpt = self.checkpoint()
        for path, write in (
            (run_dir / driver.CHECKPOINT_FILE, lambda p: save_checkpoint(p, ckpt)),
            (
                run_dir / driver.BUFFER_FILE,
                lambda p: atomic_write_bytes(p, ckpt.state["buffer"]["data"]),
            ),
        ):
            try:
                write(path)
            except OSError as exc:
                raise driver.CheckpointWriteError(
                    f"{path}: cannot write at {self.env_steps} steps ({exc.strerror or exc})",
                    checkpoint_written=path.name != driver.CHECKPOINT_FILE,
                ) from exc

    def snapshot_buffers(self) -> dict[str, Any]:
        """The buffers a snapshot writes, by file-name stem (``buffer``; an agent with more
        buffers adds its own)."""
        return {driver.BUFFER_FILE: self.buffer}

    def save_snapshot(self, run_dir: str | os.PathLike[str]) -> list[Path]:
        """Write every buffer of :meth:`snapshot_buffers` to ``snapshots/<name>_<env_steps>``
        in a run directory (atomically); returns the paths."""
        directory = Path(run_dir) / SNAPSHOT_DIR
        directory.mkdir(exist_ok=True)
        paths = []
        for name, buffer in self.snapshot_buffers().items():
            path = directory / f"{name}_{self.env_steps}"
            buffer.save(path)
            paths.append(path)
        return paths

    def sync_run(self, run_dir: str | os.PathLike[str], data: bytes | None = None) -> None:
        """Make a run directory's buffer file agree with this agent (restored from its
        checkpoint): rewritten unless it already holds the same bytes. ``data``: the buffer
        bytes when the caller has them (the checkpoint's), else the buffer is serialised.
        The directory is held meanwhile (:class:`~hdtsil.state.rundir.RunDirInUse` when
        another process has it)."""
        path = Path(run_dir) / driver.BUFFER_FILE
        data = self.buffer.state_dict()["data"] if data is None else data
        with lock_run_dir(run_dir):
            if not path.is_file() or path.read_bytes() != data:
                atomic_write_bytes(path, data)

    @classmethod
    def load(cls: type[A], path: str | os.PathLike[str], task: Any = None) -> A:
        """Rebuild an agent from a checkpoint file (or a run directory holding one); ``task``
        is the task object (default: the checkpoint's task name, looked up)."""
        return cls._load(path, task)[0]

    @classmethod
    def _load(
        cls: type[A],
        path: str | os.PathLike[str],
        task: Any = None,
        config: RunConfig | None = None,
    ) -> tuple[A, Any]:
        """:meth:`load`, also returning the checkpoint it read. The agent is built with
        ``config`` (a resume's, which may change only how the run runs: device, threads,
        collector backend, ``net.cnn_dtype``, ...) or else the checkpoint's, then takes the
        checkpoint's state."""
        path = Path(path)
        if path.is_dir():
            path = path / driver.CHECKPOINT_FILE
        ckpt = load_checkpoint(path)
        if ckpt.extra.get("contents") == AGENT_FILE_CONTENTS:
            raise CheckpointError(
                f"{path}: an agent file (networks and config, no buffer or optimiser state): "
                f"read it with {cls.__name__}.load_agent; it cannot be resumed"
            )
        try:
            cfg = from_dict(RunConfig, ckpt.config)
        except ConfigError as exc:
            raise CheckpointError(f"{path}: its config cannot be read ({exc})") from exc
        if config is not None:
            changed = changed_fields(cfg, config) - RESUMABLE
            if changed:
                raise CheckpointError(
                    f"{path}: its config differs from the run's in {', '.join(sorted(changed))} "
                    f"(a resume may change only {', '.join(sorted(RESUMABLE))})"
                )
            cfg = config
        # The checkpoint holds the buffer: a seed dataset is not read again.
        agent = cls(cfg.task if task is None else task, _without_seed(cfg))  # type: ignore[call-arg]
        agent.config = cfg
        try:
            agent._restore(ckpt)
        except CheckpointError:
            raise
        except Exception as exc:  # unpickling or loading state written by other code
            raise CheckpointError(
                f"{path}: cannot restore its state ({type(exc).__name__}: {exc}); was it "
                "written by an incompatible version of hdtsil?"
            ) from exc
        return agent, ckpt

    @classmethod
    def resume(
        cls: type[A],
        run_dir: str | os.PathLike[str],
        total_steps: int | None = None,
        config: RunConfig | None = None,
        task: Any = None,
    ) -> A:
        """The agent of a run directory, ready to continue (optionally to a new total); the
        directory's buffer file is made to agree with the checkpoint (:meth:`sync_run`).
        ``config``: the run's config from now on (the caller
        checks that it changes only what a resume may change: ``python -m hdtsil.train
        --resume`` allows the run's length, logging, threads, device, collector backend and
        ``net.cnn_dtype``). ``task``: the task object (default: the config's task name,
        looked up)."""
        agent, ckpt = cls._load(Path(run_dir) / driver.CHECKPOINT_FILE, task, config)
        if total_steps is not None and total_steps != agent.config.total_steps:
            agent.config = replace(agent.config, total_steps=int(total_steps))
        agent.sync_run(run_dir, ckpt.state["buffer"]["data"])
        return agent

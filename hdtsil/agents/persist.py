"""Saving, loading and resuming agents: the part every agent shares (flat and hierarchical).

An agent class using :class:`RunFiles` provides ``checkpoint() -> Checkpoint`` (everything
needed to continue it), ``_restore(ckpt)`` (the inverse, on an agent freshly built from the
checkpoint's config), a ``buffer`` with ``save(path)`` and a constructor ``cls(task, config)``.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Any, TypeVar

from hdtsil import driver
from hdtsil.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from hdtsil.config import ConfigError, RunConfig, from_dict

A = TypeVar("A", bound="RunFiles")


class RunFiles:
    """save / save_run / load / resume on top of an agent's checkpoint() and _restore()."""

    config: RunConfig
    buffer: Any

    def checkpoint(self) -> Any:  # pragma: no cover - provided by the agent
        raise NotImplementedError

    def _restore(self, ckpt: Any) -> None:  # pragma: no cover - provided by the agent
        raise NotImplementedError

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write a checkpoint file atomically."""
        save_checkpoint(path, self.checkpoint())

    def save_run(self, run_dir: str | os.PathLike[str]) -> None:
        """Checkpoint and buffer into a run directory."""
        run_dir = Path(run_dir)
        self.save(run_dir / driver.CHECKPOINT_FILE)
        self.buffer.save(run_dir / driver.BUFFER_FILE)

    @classmethod
    def load(cls: type[A], path: str | os.PathLike[str], task: Any = None) -> A:
        """Rebuild an agent from a checkpoint file (or a run directory holding one); ``task``
        is the task object (default: the checkpoint's task name, looked up)."""
        path = Path(path)
        if path.is_dir():
            path = path / driver.CHECKPOINT_FILE
        ckpt = load_checkpoint(path)
        try:
            cfg = from_dict(RunConfig, ckpt.config)
        except ConfigError as exc:
            raise CheckpointError(f"{path}: its config cannot be read ({exc})") from exc
        agent = cls(cfg.task if task is None else task, cfg)  # type: ignore[call-arg]
        try:
            agent._restore(ckpt)
        except CheckpointError:
            raise
        except Exception as exc:  # unpickling or loading state written by other code
            raise CheckpointError(
                f"{path}: cannot restore its state ({type(exc).__name__}: {exc}); was it "
                "written by an incompatible version of hdtsil?"
            ) from exc
        return agent

    @classmethod
    def resume(cls: type[A], run_dir: str | os.PathLike[str], total_steps: int | None = None) -> A:
        """The agent of a run directory, ready to continue (optionally to a new total)."""
        agent = cls.load(Path(run_dir) / driver.CHECKPOINT_FILE)
        if total_steps is not None and total_steps != agent.config.total_steps:
            agent.config = replace(agent.config, total_steps=int(total_steps))
        return agent

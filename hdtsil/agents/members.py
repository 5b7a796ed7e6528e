"""Per-policy records of an ensemble run (SVPG): each member's episodes, window and buffer."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from hdtsil.agents.learner import EpisodeWindow
from hdtsil.buffer import BufferConfig, TrajectoryBuffer
from hdtsil.collect.collector import FinishedEpisode
from hdtsil.embedding import EmbeddingSpec
from hdtsil.state.plain import StateError

__all__ = ["MemberRecords"]


class MemberRecords:
    """For K policies over N envs (member k acts for envs ``k N/K .. (k+1) N/K - 1``): the
    last ``window`` returns of each member and a trajectory buffer of the episodes it
    collected (its cells reached; pictures coloured by policy)."""

    def __init__(
        self, size: int, num_envs: int, spec: EmbeddingSpec, config: BufferConfig, window: int
    ) -> None:
        if num_envs % size:
            raise ValueError(f"{num_envs} envs cannot be split evenly among {size} policies")
        self.size = int(size)
        self.block = num_envs // size
        self.buffers = [TrajectoryBuffer(spec, config, seed=k) for k in range(size)]
        self.windows = [EpisodeWindow(window) for _ in range(size)]

    def columns(self) -> tuple[str, ...]:
        """The metric columns: average and best return and cells of each member."""
        return tuple(f"p{k}_{name}" for k in range(self.size)
                     for name in ("avg_reward", "best_reward", "cells"))  # fmt: skip

    def add(self, episodes: Sequence[FinishedEpisode]) -> None:
        """Hand each finished episode to the member that collected it (by its env)."""
        parts: list[list[FinishedEpisode]] = [[] for _ in range(self.size)]
        for fe in episodes:
            parts[fe.env_id // self.block].append(fe)
        for k, part in enumerate(parts):
            if part:
                self.buffers[k].add_episodes([fe.episode for fe in part])
                self.windows[k].add(part)

    def metrics(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for k, (w, b) in enumerate(zip(self.windows, self.buffers, strict=True)):
            out[f"p{k}_avg_reward"] = w.avg_return
            out[f"p{k}_best_reward"] = w.best_return
            out[f"p{k}_cells"] = float(b.stats().num_cells)
        return out

    def named_buffers(self) -> dict[str, TrajectoryBuffer]:
        """Each member's buffer by the stem of its snapshot file (``buffer_p<k>``)."""
        return {f"buffer_p{k}": b for k, b in enumerate(self.buffers)}

    def state_dict(self) -> dict[str, Any]:
        return {
            "windows": [w.state_dict() for w in self.windows],
            "buffers": [b.state_dict() for b in self.buffers],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if len(state["windows"]) != self.size or len(state["buffers"]) != self.size:
            raise StateError(f"members: the state holds {len(state['windows'])} policies, "
                             f"this agent {self.size}")  # fmt: skip
        for w, s in zip(self.windows, state["windows"], strict=True):
            w.load_state_dict(s)
        for b, s in zip(self.buffers, state["buffers"], strict=True):
            b.load_state_dict(s)

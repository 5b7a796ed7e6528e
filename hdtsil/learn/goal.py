"""The goal network's supervised learning: the hierarchy's own long-term goal.

:class:`GoalLearner` keeps the last ``memory`` finished episodes of training as (first frame,
end cell, return) and fits :class:`hdtsil.nets.hier.GoalNet` so that its score of the end cell
on the first frame is the episode's return (squared error, Adam). The targets are the agent's
own episodes on the training structures; nothing tells it where the reward is. Design:
docs/hierarchy.md, "The own goal".
"""

from __future__ import annotations

import copy
from typing import Any, NamedTuple

import numpy as np
import torch

from hdtsil.nets.hier import GoalNet
from hdtsil.state.plain import StateError, check_stamp, restore_generator, stamp

__all__ = ["GoalLearner", "GoalStats", "goal_targets"]


class GoalStats(NamedTuple):
    """One iteration of the goal network's learning."""

    loss: float
    """Mean squared error of the last update (NaN: no update)."""
    updates: int
    """Updates taken in the iteration."""
    samples: int
    """Episodes held in the memory."""


def goal_targets(
    first: np.ndarray, last_cells: np.ndarray, returns: np.ndarray, height: int, width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Training rows of episodes: (frames (k, H, W, 3) uint8 one pixel per cell, flat end
    cells (k,) int64 ``row * W + col``, returns (k,) float32) from first frames (k, H*s, W*s,
    3), end cells (k, 2) and returns (k,)."""
    first = np.asarray(first)
    s = first.shape[1] // height
    if first.ndim != 4 or first.shape[1] != height * s or first.shape[2] != width * s:
        raise ValueError(
            f"goal_targets: frames of shape {first.shape} are not {height}x{width} maps"
        )
    frames = first[:, ::s, ::s, :] if s > 1 else first
    cells = np.asarray(last_cells, dtype=np.int64).reshape(-1, 2)
    if ((cells < 0) | (cells >= (height, width))).any():
        raise ValueError("goal_targets: an end cell outside the map")
    flat = cells[:, 0] * width + cells[:, 1]
    return (
        np.ascontiguousarray(frames, dtype=np.uint8),
        flat.astype(np.int64),
        np.asarray(returns, dtype=np.float32).reshape(-1),
    )


class GoalLearner:
    """The goal network, its optimiser and the memory of episodes it learns from.

    Args:
        net: the goal network.
        memory: episodes kept (the oldest make room).
        batch: episodes per update.
        updates: updates per iteration (once the memory holds an episode).
        lr: Adam's step size.
        seed: the minibatch sampler.
    """

    def __init__(
        self, net: GoalNet, memory: int, batch: int, updates: int, lr: float, seed: int
    ) -> None:
        self.net = net
        self.height, self.width = net.height, net.width
        self.capacity = int(memory)
        self.batch = int(batch)
        self.updates_per_iteration = int(updates)
        self.optimizer = torch.optim.Adam(net.parameters(), lr=float(lr))
        self.rng = np.random.default_rng(int(seed))
        self.frames = np.zeros((self.capacity, self.height, self.width, 3), dtype=np.uint8)
        self.ends = np.zeros(self.capacity, dtype=np.int64)
        self.returns = np.zeros(self.capacity, dtype=np.float32)
        self.size = 0
        self.pos = 0
        self.num_updates = 0
        """Updates taken so far (0: the network has never learned)."""

    def add(self, first: np.ndarray, last_cells: np.ndarray, returns: np.ndarray) -> None:
        """Episodes (first frames, end cells (k, 2), returns), oldest first."""
        frames, ends, rets = goal_targets(first, last_cells, returns, self.height, self.width)
        for f, e, r in zip(frames, ends, rets, strict=True):
            self.frames[self.pos], self.ends[self.pos], self.returns[self.pos] = f, e, r
            self.pos = (self.pos + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)

    def update(self) -> GoalStats:
        """``updates`` steps, each on ``batch`` episodes drawn uniformly (with replacement)
        from the memory (none while it is empty)."""
        if self.size == 0 or self.updates_per_iteration == 0:
            return GoalStats(float("nan"), 0, self.size)
        dev = self.net.device
        loss_v = float("nan")
        for _ in range(self.updates_per_iteration):
            idx = self.rng.integers(0, self.size, self.batch)
            frames = torch.as_tensor(self.frames[idx], device=dev)
            ends = torch.as_tensor(self.ends[idx], device=dev)
            target = torch.as_tensor(self.returns[idx], device=dev)
            pred = self.net(frames).flatten(1).gather(1, ends[:, None]).squeeze(1)
            loss = torch.nn.functional.mse_loss(pred, target)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            loss_v = float(loss.detach())
            self.num_updates += 1
        return GoalStats(loss_v, self.updates_per_iteration, self.size)

    @torch.no_grad()
    def scores(self, obs: np.ndarray) -> np.ndarray:
        """(N, H, W) float32 scores of frames (N, H*s, W*s, 3)."""
        x = torch.as_tensor(np.asarray(obs), device=self.net.device)
        return self.net(x).cpu().numpy().astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        """Optimiser, memory, sampler and counters, as copies (the network's weights travel
        with the agent's policy)."""
        n = self.size
        return stamp(
            "GoalLearner", 1, optimizer=copy.deepcopy(self.optimizer.state_dict()),
            rng=self.rng.bit_generator.state, frames=self.frames[:n].copy(),
            ends=self.ends[:n].copy(), returns=self.returns[:n].copy(), size=int(n),
            pos=int(self.pos), num_updates=int(self.num_updates),
        )  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        state = check_stamp(state, "GoalLearner", 1, "goal_learner")
        n, pos = int(state["size"]), int(state["pos"])
        if not 0 <= n <= self.capacity or not 0 <= pos < self.capacity:
            raise StateError(
                f"goal_learner: {n} episodes at position {pos}, the memory holds {self.capacity} "
                "(hier.goal_memory differs?)"
            )
        frames = np.asarray(state["frames"], dtype=np.uint8)
        want = (n, self.height, self.width, 3)
        if frames.shape != want:
            raise StateError(f"goal_learner.frames: shape {frames.shape}, expected {want}")
        self.optimizer.load_state_dict(state["optimizer"])
        restore_generator(self.rng, state["rng"], "goal_learner.rng")
        self.frames[:n] = frames
        self.ends[:n] = np.asarray(state["ends"], dtype=np.int64)
        self.returns[:n] = np.asarray(state["returns"], dtype=np.float32)
        self.frames[n:], self.ends[n:], self.returns[n:] = 0, 0, 0.0
        self.size, self.pos = n, pos
        self.num_updates = int(state["num_updates"])

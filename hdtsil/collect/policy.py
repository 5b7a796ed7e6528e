"""A trained agent acting in a user's own loop over one gymnasium env::

    pi = agent.policy()
    obs, info = env.reset(seed=0)
    pi.reset(obs, info)
    while True:
        obs, reward, terminated, truncated, info = env.step(pi.act(obs, info))
        if terminated or truncated:
            break

:class:`LoopPolicy` drives the very controller and condition source the agent's collector
steps (:mod:`hdtsil.collect.build`), for one world: the flat agent's demonstration parts and
recurrent state, the hierarchy's goals, sub-goal timing and masks. It reads only what the env
gives: the observation and ``info["embedding"]``. docs/interfaces.md, "A policy in your loop".
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from hdtsil.collect.control import NO_CONDITION, EpisodeStarts, StepOutcome

__all__ = ["LoopPolicy"]


class LoopPolicy:
    """One world of a controller and its condition source, stepped by the caller's loop.

    :meth:`reset` at each episode's start (it draws the episode's demonstration or goal);
    :meth:`act` before each step returns the action. Between two calls of :meth:`act` the
    policy accounts for the step that led to the new observation (the demonstration part
    followed, the sub-goal reached or run out) from the embedding of ``info``.

    Args:
        controller: what acts (a flat policy controller, the two-level controller).
        source: the demonstrations or goals (None for a method without them).
        obs_input: the controller acts on observations.
        emb_dim: the width ``info["embedding"]`` must have (None: any).
        progress: the explore/exploit schedule's progress for the demonstrations drawn
            (1.0: exploitation, as the agents' evaluations).
    """

    def __init__(
        self,
        controller: Any,
        source: Any,
        obs_input: bool,
        emb_dim: int | None = None,
        progress: float = 1.0,
    ) -> None:
        self.controller = controller
        self.source = source
        self.obs_input = bool(obs_input)
        self.emb_dim = emb_dim
        self.progress = float(progress)
        controller.start(1)
        self._started = False
        self._stepped = False
        self._reset = np.ones(1, dtype=bool)
        self._t = np.zeros(1, dtype=np.int64)

    def _emb(self, info: Any) -> np.ndarray:
        if not isinstance(info, dict) or "embedding" not in info:
            raise ValueError("LoopPolicy: info must hold the env's 'embedding'")
        emb = np.asarray(info["embedding"], dtype=np.float32).reshape(1, -1)
        if self.emb_dim is not None and emb.shape[1] != self.emb_dim:
            raise ValueError(
                f"LoopPolicy: info['embedding'] has {emb.shape[1]} values, the agent was "
                f"trained on {self.emb_dim} (make the env with the run's task options)"
            )
        return emb

    def reset(self, obs: Any, info: dict[str, Any]) -> None:
        """Start an episode at its first observation and info."""
        emb = self._emb(info)
        batch = np.asarray(obs)[None]
        if self.source is not None:
            ids = np.zeros(1, dtype=np.int64)
            starts = EpisodeStarts(ids, emb, batch, np.full(1, -1, dtype=np.int64))
            demos = self.source.start(starts, self.progress)
            self.controller.on_new_demos(starts, demos)
        self._reset[:] = True
        self._t[:] = 0
        self._started, self._stepped = True, False

    @torch.no_grad()
    def act(self, obs: Any, info: dict[str, Any]) -> Any:
        """The action for the current observation and info (after :meth:`reset`)."""
        if not self._started:
            raise RuntimeError("LoopPolicy.act: call reset(obs, info) at the episode's start")
        emb = self._emb(info)
        batch = np.asarray(obs)[None]
        if self._stepped:  # the step that led here (the reward is not needed to act)
            zero, ended = np.zeros(1, dtype=np.float32), np.zeros(1, dtype=bool)
            scored = self.source.step(emb, zero, ended) if self.source is not None else None
            self.controller.observe(StepOutcome(zero, emb, ended, scored))
            switched = getattr(scored, "reset_hidden", None)
            self._reset = np.zeros(1, dtype=bool) if switched is None else np.array(switched)
            self._t += 1
        cond = self.source.condition() if self.source is not None else NO_CONDITION
        self.controller.on_step(self._t)
        step = self.controller.act(batch if self.obs_input else None, emb, cond, self._reset)
        self._stepped = True
        return np.asarray(step.actions)[0]

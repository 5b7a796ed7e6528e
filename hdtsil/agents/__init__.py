"""Agents: one collect-then-update loop (Alg. 1) and the methods as configurations of it.

- :mod:`hdtsil.config.algos`: :class:`AlgoSpec` per method (dtsil, dtsil_exp, ppo, ppo_exp,
  ppo_sil, dtra, svpg);
- :mod:`hdtsil.agents.learner`: the update half (:class:`Learner`) and episode statistics;
- :mod:`hdtsil.agents.flat`: :class:`FlatDTSIL`, the agent on one task;
- :mod:`hdtsil.agents.hierarchical`: :class:`HierarchicalDTSIL`, the two-level agent on
  suites of mazes (``algo = "hdtsil"``).

Every agent is trained by the shared run driver (:mod:`hdtsil.agents.driver`); :data:`AGENTS` says
which agent class trains each method (the CLI's ``--algo``).
"""

from hdtsil.agents.flat import EvalResult, FlatDTSIL
from hdtsil.agents.hierarchical import HierarchicalDTSIL, ZeroShotResult
from hdtsil.agents.learner import EpisodeWindow, Learner, LearnStats
from hdtsil.config.algos import ALGO_SPECS, AlgoSpec, algo_spec

AGENTS: dict[str, type] = {
    name: HierarchicalDTSIL if spec.agent == "hierarchical" else FlatDTSIL
    for name, spec in ALGO_SPECS.items()
}
"""The agent class of each method (``--algo``), from :data:`hdtsil.config.ALGO_SPECS`."""


def agent_class(algo: str) -> type:
    """The agent class that trains ``algo``; ValueError listing the known methods."""
    try:
        return AGENTS[algo]
    except KeyError:
        raise ValueError(f"unknown algo {algo!r}; known: {', '.join(sorted(AGENTS))}") from None


__all__ = [
    "AGENTS",
    "ALGO_SPECS",
    "AlgoSpec",
    "EpisodeWindow",
    "EvalResult",
    "FlatDTSIL",
    "HierarchicalDTSIL",
    "LearnStats",
    "ZeroShotResult",
    "Learner",
    "agent_class",
    "algo_spec",
]

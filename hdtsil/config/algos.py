"""The one list of methods: each a configuration of one collect-then-update loop.

DTSIL and its baselines (Sec. 5 of the paper) differ in a few switches (the table is in
docs/training.md); ``hdtsil`` is the hierarchical agent on suites of mazes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class AlgoSpec:
    """What distinguishes one method from another inside the shared loop."""

    name: str
    """The ``algo`` name."""
    uses_demo: bool
    """Sample a demonstration per episode and track it with the DemoFollower."""
    reward: Literal["imitation", "env", "env_count", "imitation_count"]
    """Reward PPO learns from: Eq. 1, the env's, the env's plus the count bonus
    lambda / sqrt(N(cell)) on every step (PPO+EXP), or Eq. 1's plus the count bonus in the
    part of an exploration episode after its demonstration ends (DTSIL+EXP;
    ``exploration.region``)."""
    actor: Literal["policy", "replay_random"]
    """Who picks actions: the policy, or DTRA's replay-then-random rule."""
    sl: bool
    """Supervised imitation of buffer trajectories after each PPO update (Eq. 3)."""
    sil: bool
    """Self-imitation updates from a replay of past transitions (Oh et al. 2018)."""
    label: str
    """Its name in figures and tables (the paper's)."""
    agent: Literal["flat", "hierarchical"] = "flat"
    """The agent that trains it: :class:`FlatDTSIL` or :class:`HierarchicalDTSIL`."""
    update: Literal["ppo", "svpg"] = "ppo"
    """The policy update: PPO of one policy, or K policies' PPO gradients combined by SVGD
    (:func:`hdtsil.learn.svgd.svpg_update`)."""

    @property
    def learns(self) -> bool:
        """Whether the policy is trained at all (False for DTRA)."""
        return self.actor == "policy"

    @property
    def count_bonus(self) -> bool:
        """Whether the learning reward holds the count bonus (its visit counts N(cell) are
        checkpointed and, with collector workers, summed by the learner)."""
        return self.reward in ("env_count", "imitation_count")

    @property
    def policy_sees_demo(self) -> bool:
        """Whether the policy network is conditioned on the demonstration part."""
        return self.uses_demo and self.actor == "policy"


ALGO_SPECS: dict[str, AlgoSpec] = {
    spec.name: spec
    for spec in (
        AlgoSpec("dtsil", True, "imitation", "policy", sl=True, sil=False, label="DTSIL"),
        # DTSIL with PPO+EXP's count bonus where it explores on its own (docs/training.md)
        AlgoSpec(
            "dtsil_exp", True, "imitation_count", "policy", sl=True, sil=False, label="DTSIL+EXP"
        ),  # fmt: skip
        AlgoSpec("ppo", False, "env", "policy", sl=False, sil=False, label="PPO"),
        AlgoSpec("ppo_exp", False, "env_count", "policy", sl=False, sil=False, label="PPO+EXP"),
        AlgoSpec("ppo_sil", False, "env", "policy", sl=False, sil=True, label="PPO+SIL"),
        AlgoSpec("dtra", True, "env", "replay_random", sl=False, sil=False, label="DTRA"),
        AlgoSpec(
            "svpg", False, "env", "policy", sl=False, sil=False, label="SVPG", update="svpg"
        ),  # fmt: skip
        # the two-level agent: long-term goals from the buffer, not demonstrations to follow
        AlgoSpec(
            "hdtsil",
            False,
            "env",
            "policy",
            sl=True,
            sil=False,
            label="hierarchical DTSIL",
            agent="hierarchical",
        ),  # fmt: skip
    )
}
"""Every method, by its ``algo`` name (the CLI's ``--algo``)."""

ALGOS: tuple[str, ...] = tuple(ALGO_SPECS)
Algo = Literal[ALGOS]  # type: ignore[valid-type]
"""The annotation of ``AgentConfig.algo``: one of :data:`ALGOS`."""
FLAT_ALGOS: tuple[str, ...] = tuple(n for n, s in ALGO_SPECS.items() if s.agent == "flat")
"""The methods of the flat agent (FlatDTSIL)."""


def algo_spec(name: str) -> AlgoSpec:
    """The spec of ``name``; a clear error for an unknown one."""
    try:
        return ALGO_SPECS[name]
    except KeyError:
        raise ValueError(f"unknown algo {name!r}; known: {', '.join(ALGOS)}") from None


def uses_demo(algo: str) -> bool:
    """Whether ``algo`` is demo-conditioned (its network takes the demonstration part)."""
    return algo_spec(algo).uses_demo

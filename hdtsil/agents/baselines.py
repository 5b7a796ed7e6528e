"""The paper's methods as configurations of one collect-then-update loop.

DTSIL and its baselines (Sec. 5 of the paper) differ only in a few switches, so they are one
loop (:class:`hdtsil.agents.FlatDTSIL`) driven by an :class:`AlgoSpec`, not a tower of
subclasses:

========  ===========  ================================  ======  ====  ====
algo      demo-        reward of the learning signal     acts    SL    SIL
          conditioned                                    by
========  ===========  ================================  ======  ====  ====
dtsil     yes          imitation reward, Eq. 1           policy  yes   no
ppo       no           environment reward                policy  no    no
ppo_exp   no           env + coef / sqrt(N(cell))        policy  no    no
ppo_sil   no           environment reward                policy  no    yes
dtra      yes          (none: no learning)               replay  no    no
========  ===========  ================================  ======  ====  ====

Every method updates the trajectory buffer with every finished episode, so the number of
cells and the best return are measured the same way for all of them. DTRA (Sec. 5.1) replays
the stored action sequence of the sampled demonstration and then acts uniformly at random.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from hdtsil.config import ALGOS


@dataclass(frozen=True)
class AlgoSpec:
    """What distinguishes one method from another inside the shared loop."""

    name: str
    """The ``algo`` name."""
    uses_demo: bool
    """Sample a demonstration per episode and track it with the DemoFollower."""
    reward: Literal["imitation", "env", "env_count"]
    """Reward PPO learns from: Eq. 1, the env's, or the env's plus the count bonus."""
    actor: Literal["policy", "replay_random"]
    """Who picks actions: the policy, or DTRA's replay-then-random rule."""
    sl: bool
    """Supervised imitation of buffer trajectories after each PPO update (Eq. 3)."""
    sil: bool
    """Self-imitation updates from a replay of past transitions (Oh et al. 2018)."""

    @property
    def learns(self) -> bool:
        """Whether the policy is trained at all (False for DTRA)."""
        return self.actor == "policy"

    @property
    def policy_sees_demo(self) -> bool:
        """Whether the policy network is conditioned on the demonstration part."""
        return self.uses_demo and self.actor == "policy"


ALGO_SPECS: dict[str, AlgoSpec] = {
    "dtsil": AlgoSpec("dtsil", True, "imitation", "policy", sl=True, sil=False),
    "ppo": AlgoSpec("ppo", False, "env", "policy", sl=False, sil=False),
    "ppo_exp": AlgoSpec("ppo_exp", False, "env_count", "policy", sl=False, sil=False),
    "ppo_sil": AlgoSpec("ppo_sil", False, "env", "policy", sl=False, sil=True),
    "dtra": AlgoSpec("dtra", True, "env", "replay_random", sl=False, sil=False),
    # The hierarchical agent (hdtsil.agents.hierarchical) has its own two-level loop; its
    # spec only says that it learns with SL (the flat loop refuses it).
    "hdtsil": AlgoSpec("hdtsil", False, "env", "policy", sl=True, sil=False),
}
assert set(ALGO_SPECS) == set(ALGOS)


def algo_spec(name: str) -> AlgoSpec:
    """The spec of ``name``; a clear error for an unknown one."""
    try:
        return ALGO_SPECS[name]
    except KeyError:
        raise ValueError(f"unknown algo {name!r}; known: {', '.join(ALGOS)}") from None

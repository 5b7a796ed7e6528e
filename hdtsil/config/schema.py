"""The configuration schema: frozen dataclasses of a run and its agent, and the run's seeds.

One :class:`RunConfig` describes a run completely (``config.json`` in the run directory); it
nests an :class:`AgentConfig`, which nests the configs of the parts the agent is built from
(``ppo``, ``net``, ``sl``, ``sil``, ``buffer``, ``imitation``, ``exploration``, ``hier``).
Design and defaults: docs/training.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import numpy as np

from hdtsil.buffer import BufferConfig
from hdtsil.config.algos import ALGOS, Algo
from hdtsil.learn.ppo import PPOConfig
from hdtsil.learn.sil import SILConfig
from hdtsil.learn.sl import SLConfig
from hdtsil.nets import NetConfig

"""The methods of the flat agent (FlatDTSIL); ``hdtsil`` is the hierarchical agent's."""


class ConfigError(ValueError):
    """A configuration value that is unknown, of the wrong type, or out of range."""


def _require(ok: bool, cls: type, name: str, message: str, value: Any) -> None:
    if not ok:
        raise ConfigError(f"{cls.__name__}.{name} {message}, got {value!r}")


@dataclass(frozen=True)
class ImitationConfig:
    """The DemoFollower's parameters: imitation reward (Eq. 1) and demo parts (B.2)."""

    part_len: int = 10
    """m: the policy sees m + 1 demonstration states at a time (Table 1; SL segment length)."""
    lookahead: int = 10
    """Δt: demo states past the last visited one that a state is compared with (Table 1)."""
    r_im: float = 0.1
    """Imitation bonus r_im added to f(r) when the agent reaches a demo state (Eq. 1)."""
    reward_fn: str = "identity"
    """f of Eq. 1 by name: ``identity`` (f(r) = r, on every task) or one the task offers
    (``TaskSpec.imitation_rewards``; Atari's ``atari``, 2 * clip(r, 0, 1))."""
    switch_margin: int = 0
    """The demo part switches once u >= p + m - switch_margin (0: the official release)."""
    after_demo: Literal["policy", "random"] = "policy"
    """What acts once nothing is left to follow (the demonstration completed, or empty):
    ``policy``, the policy shown no demo part (the official release); ``random``, uniform
    random actions, left out of the PPO policy loss (the point mazes; docs/tasks.md)."""
    random_hold: int = 1
    """With ``after_demo = "random"``: each random draw is repeated for this many steps (a
    fresh draw when the random phase starts; 1: a new draw every step)."""

    def __post_init__(self) -> None:
        c = type(self)
        _require(self.part_len >= 1, c, "part_len", "must be >= 1", self.part_len)
        _require(
            isinstance(self.reward_fn, str) and self.reward_fn.isidentifier(),
            c,
            "reward_fn",
            "must name a reward transform (identity, or one the task offers)",
            self.reward_fn,
        )
        _require(
            self.after_demo in ("policy", "random"),
            c,
            "after_demo",
            "must be 'policy' or 'random'",
            self.after_demo,
        )
        _require(self.lookahead >= 1, c, "lookahead", "must be >= 1", self.lookahead)
        _require(self.random_hold >= 1, c, "random_hold", "must be >= 1", self.random_hold)
        _require(self.r_im >= 0, c, "r_im", "must be >= 0", self.r_im)
        _require(
            0 <= self.switch_margin < self.part_len,
            c,
            "switch_margin",
            f"must be in [0, part_len={self.part_len})",
            self.switch_margin,
        )


@dataclass(frozen=True)
class ExplorationConfig:
    """Count-based exploration bonus coef / sqrt(N(cell)) of PPO+EXP and DTSIL+EXP."""

    coef: float = 0.1
    """λ: bonus for arriving in a cell visited N times (N counted after the visit, over every
    step of every episode)."""
    region: Literal["after_demo", "episode"] = "after_demo"
    """DTSIL+EXP: where the bonus is paid, always in exploration episodes only:
    ``after_demo``, on the steps taken once nothing is left of the demonstration to follow
    (the demo completed, or empty); ``episode``, on every step (docs/training.md,
    departures). PPO+EXP follows no demonstration: every step, either way."""

    def __post_init__(self) -> None:
        _require(self.coef >= 0, type(self), "coef", "must be >= 0", self.coef)
        _require(
            self.region in ("after_demo", "episode"), type(self), "region",
            "must be 'after_demo' or 'episode'", self.region,
        )  # fmt: skip


@dataclass(frozen=True)
class SVPGConfig:
    """Diverse policies by Stein variational policy gradient (``algo = "svpg"``, Appendix D)."""

    policies: int = 8
    """K: policies trained together, each on N/K of the envs (Appendix D: 8)."""
    temperature: float = 1.0
    """alpha: the objective's weight against the kernel's repulsion is 1 / alpha (searched
    over 0.1, 1, 10, 100 on Apple-Gold: bench/results/svpg/README.md)."""

    def __post_init__(self) -> None:
        c = type(self)
        _require(self.policies >= 1, c, "policies", "must be >= 1", self.policies)
        _require(self.temperature > 0, c, "temperature", "must be > 0", self.temperature)


@dataclass(frozen=True)
class HierConfig:
    """The hierarchical agent (``algo = "hdtsil"``, Appendix C.9; hdtsil.agents.hierarchical)."""

    horizon: int = 3
    """c: steps a sub-goal lasts at most; sub-goals are cells 1 to c steps from the agent. 3,
    chosen on val6 (bench/results/hierarchy/README.md, "Choices re-made on val6"): at 2.5M
    steps the own-goal agent reaches a val6 normalised return of 0.865 with c = 3, 0.478 with
    c = 5 (the first ablation, over {3, 5, 10}, had read test6)."""
    iterations: int = 45
    """K: value-propagation rounds of the high-level network (>= the longest path planned)."""
    channels: int = 16
    """Per-cell feature channels of the high-level network."""
    reward_floor: float = -40.0
    """Initial log-reward of a cell that is not the goal in the high-level network's reward
    map (the bias of its reward head; the goal's cell starts at about +5 above 0). Propagated
    values below it are invisible (``u = max(u0, ...)``): it must lie below the cost of any
    path within the time limit. -15 (before 2026-12-21) hid the gold behind long rock paths
    (maze-1007: 30+ rock steps at a learned 0.4 nats each); bench/results/hierarchy/README.md."""
    low_units: int = 128
    """Units of the low-level network's two fully-connected layers."""
    high_net: str = "propagation"
    """The high level's network: ``propagation`` (:class:`hdtsil.nets.hier.SubgoalNet`, value
    propagation over the map) or ``cnn`` (:class:`hdtsil.nets.hier.CnnSubgoalNet`, the paper's
    CNN of Fig. 13a, as the ablation of the propagation)."""
    goal_bonus: float = 1.0
    """High-level reward on the step the agent reaches its long-term goal."""
    reach_reward: float = 1.0
    """Low-level reward on the step the agent reaches its sub-goal."""
    env_reward_scale: float = 0.1
    """Factor on the environment reward in the high level's reward."""
    exploit_goal: str = "buffer"
    """The long-term goal of a training episode drawn for exploitation: ``buffer`` (the end
    cell of the structure's best buffer entry, Alg. 2, as the paper's) or ``gold`` (the
    former rule, runs before the own-goal agent: a trajectory that found the gold, total >=
    ``gold_reward``, aims at the gold the observation shows, by its colour)."""
    gold_reward: float = 10.0
    """With ``exploit_goal = gold``: a stored trajectory whose total reaches this found the
    gold."""
    goal: str = "own"
    """The long-term goal of an evaluation (periodic and ``HierarchicalDTSIL.evaluate``'s
    default): ``own`` (the goal network's best-scored reachable cell of the episode's first
    frame) or ``given`` (the gold's cell read off the observation by its colour: navigation
    with a given goal, the protocol before the own-goal agent)."""
    goal_channels: int = 16
    """Feature channels of the goal network (the own goal's cell scorer)."""
    goal_memory: int = 4096
    """Finished training episodes the goal network learns from (the most recent)."""
    goal_batch: int = 256
    """Episodes per update of the goal network."""
    goal_updates: int = 4
    """Updates of the goal network per iteration."""
    goal_lr: float = 1e-3
    """Adam's step size for the goal network."""
    sl_samples: int = 256
    """States per supervised update of each level (from buffer trajectories, C.9)."""
    eval_every: int = 0
    """Environment steps between zero-shot evaluations on ``eval_task`` (0: never). A flat
    agent on a suite of mazes follows the same schedule, task and episodes (its evaluation:
    exploitation demonstrations from a copy of its buffer, actions greedy only with
    ``eval_greedy = both``), so that baselines and the hierarchy compare at equal steps."""
    eval_task: str = "val6"
    """Task of the periodic zero-shot evaluation (its structures never enter the buffer):
    the validation suite, so that test6 is evaluated only once per final run (``python -m
    evaluation generalization``); runs before 2026-12-22 evaluated test6."""
    eval_episodes: int = 60
    """Episodes of each periodic evaluation, spread evenly over the task's structures (60 on
    val6: 10 per structure)."""
    eval_greedy: str = "high"
    """Actions of the periodic evaluation: ``high`` (the high level's most probable proposal,
    the low level sampling: the protocol of the results), ``none`` (both sampled), ``low``,
    ``both``; as ``python -m evaluation generalization --greedy``."""

    def __post_init__(self) -> None:
        c = type(self)
        for name in ("horizon", "iterations", "channels", "low_units", "sl_samples",
                     "goal_channels", "goal_memory", "goal_batch"):  # fmt: skip
            _require(getattr(self, name) >= 1, c, name, "must be >= 1", getattr(self, name))
        _require(self.eval_every >= 0, c, "eval_every", "must be >= 0", self.eval_every)
        _require(self.eval_episodes >= 1, c, "eval_episodes", "must be >= 1", self.eval_episodes)
        _require(self.reward_floor < 0, c, "reward_floor", "must be < 0", self.reward_floor)
        _require(
            self.eval_greedy in ("none", "high", "low", "both"), c, "eval_greedy",
            "must be one of none, high, low, both", self.eval_greedy,
        )  # fmt: skip
        for name in ("goal_bonus", "reach_reward", "env_reward_scale", "goal_updates"):
            _require(getattr(self, name) >= 0, c, name, "must be >= 0", getattr(self, name))
        _require(
            self.exploit_goal in ("buffer", "gold"), c, "exploit_goal", "must be buffer or gold",
            self.exploit_goal,
        )  # fmt: skip
        _require(self.goal in ("own", "given"), c, "goal", "must be own or given", self.goal)
        _require(
            self.high_net in ("propagation", "cnn"),
            c,
            "high_net",
            "must be propagation or cnn",
            self.high_net,
        )
        _require(self.goal_lr > 0, c, "goal_lr", "must be > 0", self.goal_lr)
        _require(
            self.goal_batch <= self.goal_memory, c, "goal_batch", "must be <= goal_memory",
            self.goal_batch,
        )  # fmt: skip

    @classmethod
    def upgrade_dict(cls, data: Mapping[str, Any]) -> dict[str, Any]:
        """A ``hier`` section as this version reads it (called by ``from_dict`` before the
        fields are read). A section with every field of the version before the own-goal agent
        (2026-12-22) and none of its new ones was written by that version: it keeps that
        version's rules (``exploit_goal = gold``, ``goal = given``), so that such a run resumes
        and evaluates as it was trained."""
        out = dict(data)
        if _BEFORE_OWN_GOAL <= set(out) and not set(out) & _OWN_GOAL_FIELDS:
            out["exploit_goal"], out["goal"] = "gold", "given"
        return out


_BEFORE_OWN_GOAL = frozenset(
    {"horizon", "iterations", "channels", "reward_floor", "low_units", "goal_bonus",
     "reach_reward", "env_reward_scale", "gold_reward", "sl_samples", "eval_every",
     "eval_task", "eval_episodes", "eval_greedy"}
)  # fmt: skip
_OWN_GOAL_FIELDS = frozenset(
    {"exploit_goal", "goal", "goal_channels", "goal_memory", "goal_batch", "goal_updates",
     "goal_lr"}
)  # fmt: skip


@dataclass(frozen=True)
class AgentConfig:
    """Everything that defines an agent and how it learns (but not the run around it)."""

    algo: Algo = "dtsil"
    """Method: dtsil, dtsil_exp, ppo, ppo_exp, ppo_sil, dtra, svpg or hdtsil (config/algos.py)."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO and rollout: envs, steps per rollout, GAE, clipping, optimiser."""
    net: NetConfig = field(default_factory=NetConfig)
    """The trajectory-conditioned policy network (B.2)."""
    sl: SLConfig = field(default_factory=SLConfig)
    """Supervised imitation of buffer trajectories (Eq. 3) with adaptive J (Table 1)."""
    sil: SILConfig = field(default_factory=SILConfig)
    """Self-imitation learning replay and loss (PPO+SIL only)."""
    buffer: BufferConfig = field(default_factory=BufferConfig)
    """Trajectory buffer: cells, selection of demonstrations, exploitation schedule."""
    imitation: ImitationConfig = field(default_factory=ImitationConfig)
    """Imitation reward and demonstration parts."""
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    """Count-based bonus (PPO+EXP and DTSIL+EXP only)."""
    hier: HierConfig = field(default_factory=HierConfig)
    """The hierarchy: sub-goal horizon, networks, rewards, periodic evaluation (hdtsil only)."""
    svpg: SVPGConfig = field(default_factory=SVPGConfig)
    """K diverse policies and the SVGD temperature (svpg only)."""

    def __post_init__(self) -> None:
        _require(self.algo in ALGOS, type(self), "algo", f"must be one of {ALGOS}", self.algo)

    @property
    def num_envs(self) -> int:
        """Environments stepped together (``ppo.num_envs``)."""
        return self.ppo.num_envs

    @property
    def rollout_steps(self) -> int:
        """Steps per environment per rollout (``ppo.num_steps``)."""
        return self.ppo.num_steps

    @property
    def batch_size(self) -> int:
        """Environment steps per collect-then-update iteration."""
        return self.ppo.num_envs * self.ppo.num_steps


@dataclass(frozen=True)
class RunConfig:
    """A whole training run: task, seed, length, bookkeeping, and the agent."""

    task: str = "apple_gold"
    """Task or suite name from the task registry (``tasks.registry``)."""
    seed: int = 0
    """Seed of every random generator of the run (split per component)."""
    total_steps: int = 10_000_000
    """Environment steps to train for (whole iterations); the exploitation schedule's horizon."""
    checkpoint_every: int = 500_000
    """Environment steps between checkpoints (one is also written at exit)."""
    log_every: int = 1
    """Iterations between rows of metrics.csv."""
    snapshot_every: int = 0
    """Environment steps between snapshots of the buffer (``snapshots/buffer_<steps>`` in the
    run directory: pictures of the buffer over training); 0: none."""
    window: int = 40
    """Episodes averaged by the reward and success-ratio metrics."""
    task_options: dict[str, Any] = field(default_factory=dict)
    """Options of the task's environments (``--set task.obs_type=rgb``), checked against
    those the task declares (``tasks.TaskSpec.options``); unset ones take their defaults."""
    device: str = "cpu"
    """Torch device of the policy and the learner (``cuda``, ``cuda:1``); the collector
    exchanges numpy arrays with the environments."""
    torch_threads: int = 1
    """torch.set_num_threads for the run (1 or 2 on a small machine)."""
    tune_allocator: bool = True
    """Keep freed memory in the process (glibc ``mallopt``, ``hdtsil.runtime``): page faults
    on the policy's large temporaries otherwise cost a large share of each update."""
    tensorboard: bool = True
    """Also write TensorBoard scalars when tensorboard is installed."""
    progress: bool = True
    """Show a progress bar."""
    collectors: int = 0
    """Collector workers stepping the envs (both agents; :mod:`hdtsil.collect.remote`): 0
    collects in the learner's process; K >= 1 splits ``agent.num_envs`` over K workers, each
    with its own copy of the networks and a replica of the buffer, feeding this one learner."""
    collector_backend: str = "ray"
    """Where the workers run: ``ray`` (Ray actors, one CPU each; the ``dist`` extra) or
    ``inline`` (the same workers called in turn in this process, for tests and debugging:
    the same run as with Ray)."""
    collector_overlap: bool = False
    """With collectors: the workers collect the next rollout while the learner updates on
    this one, with the weights from before that update (one update of policy lag; a
    departure from the paper, docs/training.md). Off: collect, then update, as in one process."""
    collector_restarts: int = 3
    """With collectors: how many times a run whose collector worker dies (killed, out of
    memory, node lost) restarts every worker and goes back to its last checkpoint, so that
    it continues exactly as without the fault (the steps since that checkpoint are redone);
    past that, or without a checkpoint to go back to, the run stops naming the worker."""
    ray_address: str | None = None
    """Ray cluster to join (``auto``, ``ray://host:10001``); None starts a local Ray."""
    agent: AgentConfig = field(default_factory=AgentConfig)
    """The agent."""

    def __post_init__(self) -> None:
        c = type(self)
        _require(bool(self.task), c, "task", "must be a task name", self.task)
        _require(self.seed >= 0, c, "seed", "must be >= 0", self.seed)
        _require(self.total_steps >= 0, c, "total_steps", "must be >= 0", self.total_steps)
        _require(
            self.checkpoint_every > 0, c, "checkpoint_every", "must be > 0", self.checkpoint_every
        )
        _require(self.log_every >= 1, c, "log_every", "must be >= 1", self.log_every)
        _require(self.snapshot_every >= 0, c, "snapshot_every", "must be >= 0", self.snapshot_every)
        _require(self.window >= 1, c, "window", "must be >= 1", self.window)
        _require(self.torch_threads >= 1, c, "torch_threads", "must be >= 1", self.torch_threads)
        _require(
            isinstance(self.task_options, Mapping)
            and all(isinstance(k, str) and k.isidentifier() for k in self.task_options),
            c,
            "task_options",
            "must map option names to values",
            self.task_options,
        )
        _require(_valid_device(self.device), c, "device", "must be a torch device", self.device)
        _require(self.collectors >= 0, c, "collectors", "must be >= 0", self.collectors)
        _require(
            self.collector_restarts >= 0,
            c,
            "collector_restarts",
            "must be >= 0",
            self.collector_restarts,
        )
        _require(
            self.collector_backend in ("ray", "inline"),
            c,
            "collector_backend",
            "must be 'ray' or 'inline'",
            self.collector_backend,
        )
        _require(
            self.collectors > 0 or not self.collector_overlap,
            c,
            "collector_overlap",
            "needs collectors >= 1 (it overlaps the workers' collection with the update)",
            self.collector_overlap,
        )
        if self.collectors:
            _require(
                self.agent.num_envs % self.collectors == 0,
                c,
                "collectors",
                f"must divide agent.num_envs ({self.agent.num_envs})",
                self.collectors,
            )

    @property
    def total_updates(self) -> int:
        """Collect-then-update iterations needed for ``total_steps``."""
        return math.ceil(self.total_steps / self.agent.batch_size)


def _valid_device(name: Any) -> bool:
    if not isinstance(name, str):
        return False
    import torch

    try:
        torch.device(name)
    except (RuntimeError, ValueError):
        return False
    return True


# ----------------------------------------------------------------------------- seeds


class Seeds(NamedTuple):
    """Independent seeds for each random component of a run, all derived from the run seed."""

    env: int
    """Vector environment (env i gets env + i)."""
    buffer: int
    """Trajectory buffer's sampling."""
    policy_init: int
    """Network initialisation."""
    action: int
    """torch.Generator for sampling actions."""
    ppo: int
    """Minibatch shuffling of PPO."""
    sl: int
    """Segment sampling of supervised imitation."""
    sil: int
    """SIL replay sampling."""
    explore: int
    """Random actions of DTRA."""


def component_seeds(seed: int) -> Seeds:
    """Split a run seed into :class:`Seeds` with numpy's SeedSequence (stable across versions)."""
    children = np.random.SeedSequence(seed).generate_state(len(Seeds._fields), dtype=np.uint32)
    env = int(children[0]) % (2**31 - 1024)  # env i is seeded env + i
    return Seeds(env, *(int(c) for c in children[1:]))

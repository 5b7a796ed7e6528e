"""Configuration of a training run: frozen dataclasses, Table-1 defaults, command-line overrides.

One :class:`RunConfig` describes a run completely (it is written to ``config.json`` in the run
directory and read back on resume). It nests an :class:`AgentConfig`, which nests the configs of
the parts the agent is built from: ``ppo`` (:class:`hdtsil.ppo.PPOConfig`, which also holds the
number of environments and rollout length), ``net`` (:class:`hdtsil.nets.NetConfig`), ``sl``
(:class:`hdtsil.sl.SLConfig`), ``sil`` (:class:`hdtsil.sil.SILConfig`), ``buffer``
(:class:`hdtsil.buffer.BufferConfig`), and this module's :class:`ImitationConfig` and
:class:`ExplorationConfig`.

``algo`` picks one of the paper's methods, all configurations of one loop
(:mod:`hdtsil.agents.baselines`): ``dtsil``, ``ppo``, ``ppo_exp`` (count-based bonus),
``ppo_sil`` (self-imitation learning, Oh et al. 2018), ``dtra`` (replay a stored action
sequence, then act at random); or ``hdtsil``, the hierarchical agent on suites of mazes
(:mod:`hdtsil.agents.hierarchical`, settings in :class:`HierConfig`).

Overrides are ``path=value`` strings (``ppo.lr=1e-4``, ``seed=3``, ``agent.sl.updates_below=0``):
the path is resolved in :class:`RunConfig` first and in :class:`AgentConfig` otherwise, the value
is converted by the field's annotation (int, float, bool, str, Literal, tuple, optional), and the
dataclass' own checks run on the result. Any problem raises :class:`ConfigError` naming the
field.

Defaults per task family (:func:`default_config`) follow the paper's Table 1 and the official
release: Apple-Gold uses m = 10 (demo part length), Δt = 10 (look-ahead), K = 1 (exploitation
from the single best trajectory), J = 10 SL updates while accuracy < 0.75, 32 envs x 128 steps,
lr 2.5e-4, clip 0.1, 4 epochs, 4 minibatches, entropy 0.01.
"""

from __future__ import annotations

import ast
import inspect
import json
import math
import textwrap
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, fields, is_dataclass, replace
from functools import cache
from typing import Any, Literal, NamedTuple, get_args, get_origin

import numpy as np

from hdtsil.buffer import BufferConfig
from hdtsil.nets import NetConfig
from hdtsil.ppo import PPOConfig
from hdtsil.schedules import (
    OFFICIAL_RELEASE_SCHEDULE,
    ConstantSchedule,
    ExploitSchedule,
    LinearSchedule,
    StepSchedule,
    schedule_from_dict,
)
from hdtsil.sil import SILConfig
from hdtsil.sl import SLConfig
from hdtsil.state.rundir import PROVENANCE_KEY
from hdtsil.values import parse_scalar

Algo = Literal["dtsil", "ppo", "ppo_exp", "ppo_sil", "dtra", "hdtsil"]
ALGOS: tuple[str, ...] = get_args(Algo)
FLAT_ALGOS: tuple[str, ...] = tuple(a for a in ALGOS if a != "hdtsil")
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
    reward_fn: Literal["identity", "atari"] = "identity"
    """f of Eq. 1: identity (Apple-Gold) or atari (2 * clip(r, 0, 1))."""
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
    """Count-based exploration bonus of the PPO+EXP baseline: coef / sqrt(N(cell))."""

    coef: float = 0.1
    """λ: bonus for arriving in a cell visited N times (N counted after the visit)."""

    def __post_init__(self) -> None:
        _require(self.coef >= 0, type(self), "coef", "must be >= 0", self.coef)


@dataclass(frozen=True)
class HierConfig:
    """The hierarchical agent (``algo = "hdtsil"``, Appendix C.9; hdtsil.agents.hierarchical)."""

    horizon: int = 3
    """c: steps a sub-goal lasts at most; sub-goals are cells 1 to c steps from the agent. 3
    from the ablation over c in {3, 5, 10} (bench/results/hierarchy/README.md): at 2.5M
    steps, three seeds of c = 3 reach test6 normalised returns 0.54-0.63, c = 5 0.12-0.25."""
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
    goal_bonus: float = 1.0
    """High-level reward on the step the agent reaches its long-term goal."""
    reach_reward: float = 1.0
    """Low-level reward on the step the agent reaches its sub-goal."""
    env_reward_scale: float = 0.1
    """Factor on the environment reward in the high level's reward."""
    gold_reward: float = 10.0
    """A stored trajectory whose total reaches this found the gold: exploitation then aims at
    the gold the observation shows (its cell varies per episode)."""
    sl_samples: int = 256
    """States per supervised update of each level (from buffer trajectories, C.9)."""
    eval_every: int = 0
    """Environment steps between zero-shot evaluations on ``eval_task`` (0: never)."""
    eval_task: str = "test6"
    """Task of the periodic zero-shot evaluation (its structures never enter the buffer)."""
    eval_episodes: int = 60
    """Episodes of each periodic evaluation."""
    eval_greedy: str = "high"
    """Actions of the periodic evaluation: ``high`` (the high level's most probable proposal,
    the low level sampling: the protocol of the results), ``none`` (both sampled), ``low``,
    ``both``; as ``python -m evaluation generalization --greedy``."""

    def __post_init__(self) -> None:
        c = type(self)
        for name in ("horizon", "iterations", "channels", "low_units", "sl_samples"):
            _require(getattr(self, name) >= 1, c, name, "must be >= 1", getattr(self, name))
        _require(self.eval_every >= 0, c, "eval_every", "must be >= 0", self.eval_every)
        _require(self.eval_episodes >= 1, c, "eval_episodes", "must be >= 1", self.eval_episodes)
        _require(self.reward_floor < 0, c, "reward_floor", "must be < 0", self.reward_floor)
        _require(
            self.eval_greedy in ("none", "high", "low", "both"), c, "eval_greedy",
            "must be one of none, high, low, both", self.eval_greedy,
        )  # fmt: skip
        for name in ("goal_bonus", "reach_reward", "env_reward_scale"):
            _require(getattr(self, name) >= 0, c, name, "must be >= 0", getattr(self, name))


@dataclass(frozen=True)
class AgentConfig:
    """Everything that defines an agent and how it learns (but not the run around it)."""

    algo: Algo = "dtsil"
    """Method: dtsil, ppo, ppo_exp, ppo_sil or dtra (all one loop, see agents/baselines.py)."""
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
    """Count-based bonus (PPO+EXP only)."""
    hier: HierConfig = field(default_factory=HierConfig)
    """The hierarchy: sub-goal horizon, networks, rewards, periodic evaluation (hdtsil only)."""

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
    """Collector workers stepping the envs (the flat agent; :mod:`hdtsil.remote`): 0 collects
    in the learner's process; K >= 1 splits ``agent.num_envs`` over K workers, each with its
    own copy of the policy and a replica of the buffer, feeding this one learner."""
    collector_backend: str = "ray"
    """Where the workers run: ``ray`` (Ray actors, one CPU each; the ``dist`` extra) or
    ``inline`` (the same workers called in turn in this process, for tests and debugging:
    the same run as with Ray)."""
    collector_overlap: bool = False
    """With collectors: the workers collect the next rollout while the learner updates on
    this one, with the weights from before that update (one update of policy lag; a
    departure from the paper, docs/training.md). Off: collect, then update, as in one process."""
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


# ----------------------------------------------------------------------------- task families


def _apple_gold(algo: str) -> AgentConfig:
    """Table 1 / official Apple-Gold release values (``run_ppo_diverse.py``, ``ppo_diverse.py``).

    Beyond the PPO numbers: PPO+EXP λ = 10, m = Δt = 10, K = 1, J = 10 while SL accuracy < 0.75
    (else 1), SL with the PPO learning rate (the release passes ``lr`` to its SL step) in 4
    minibatches of 8 segments, SL only once the buffer holds more than 32 trajectories, p
    reaching 1 at 87.5 % of training, and the buffer's prefixes starting at t = 1.
    """
    if algo == "hdtsil":
        return _apple_gold_hierarchical()
    uses_demo = algo in ("dtsil", "dtra")
    return AgentConfig(
        algo=algo,  # type: ignore[arg-type]
        ppo=PPOConfig(
            gamma=0.99,
            lam=0.95,
            clip=0.1,
            epochs=4,
            minibatches=4,
            ent_coef=0.01,
            vf_coef=0.5,
            max_grad_norm=0.5,
            adam_eps=1e-5,
            lr=2.5e-4,
            num_envs=32,
            num_steps=128,
            # The release treats the 45-step time limit as the end of the task.
            bootstrap_truncated=False,
        ),
        net=replace(NetConfig(), encoder="none", use_demo=uses_demo),
        sl=replace(
            SLConfig(),
            num_segments=32,
            num_minibatches=4,
            updates_below=10,
            updates_above=1,
            accuracy_threshold=0.75,
            lr=2.5e-4,
            min_demos=33,
        ),
        imitation=ImitationConfig(part_len=10, lookahead=10, r_im=0.1, reward_fn="identity"),
        buffer=replace(
            BufferConfig(), top_k=1, schedule=OFFICIAL_RELEASE_SCHEDULE, include_start=False
        ),
        # PPO+EXP: the paper's λ (its pick from {5, 10, 20, 50}); this project's search of the
        # same values is bench/results/studies/exp_coef (10 ties 20 for the best final average)
        exploration=ExplorationConfig(coef=10.0),
    )


def _apple_gold_hierarchical() -> AgentConfig:
    """The hierarchical agent on the Apple-Gold suites (C.9); the paper gives no numbers.

    The PPO numbers of :func:`_apple_gold` for both levels (32 envs x 128 steps, lr 2.5e-4,
    4 epochs x 4 minibatches, clip 0.1, entropy 0.01); the buffer grouped by structure id
    (embedding dimension 3 of the suites), top-1 exploitation with the release's schedule
    (p = 1 at 87.5 % of training), observations kept for the supervised objective; SL with
    J = 10 while accuracy < 0.75 else 1, once a structure holds a trajectory.
    """
    base = _apple_gold("dtsil")
    return replace(
        base,
        algo="hdtsil",
        net=replace(base.net, use_demo=False),
        sl=replace(base.sl, min_demos=1),
        buffer=replace(base.buffer, group_dims=(3,), store_obs=True),
    )


def _deep_sea(algo: str) -> AgentConfig:
    """Deep Sea (Appendix C.6, Table 1): m = Δt = 10, top-1, lr 2.5e-4, PPO+EXP λ = 0.2.

    The paper's values: m = Δt = 10 (``imitation.part_len``, ``lookahead``), K = 1
    (``buffer.top_k``), lr 2.5e-4 for PPO and SL, and the count bonus λ = 0.2 of PPO+EXP (the
    paper's pick from {0.1, 0.2, 0.5, 1}). The rest is this project's choice for episodes of
    exactly N = 10 or 30 steps that always end by termination:

    - ``ppo.num_steps = 30``, a multiple of both suites' episode length: every env starts a
      rollout at an episode start and it holds whole episodes only (3 on deepsea10, 1 on
      deepsea30), so the recurrent policy is always unrolled from a fresh state and no
      rollout ends mid-episode; with 32 envs an iteration is 960 steps (about 2,100 PPO
      updates in 2M steps, where 128 steps would give about 490).
    - ``bootstrap_truncated = False``: nothing is ever truncated (the task declares
      ``time_limit_terminal``), so it changes nothing; set for clarity.
    - ``net.encoder = "mlp"``: the policy also sees the one-hot observation, so the random
      per-cell action mapping is a lookup of the cell; from the embedding (row/N, column/N)
      alone the network would have to fit up to 900 random bits as a smooth function of two
      numbers. The paper's network read "the observation itself" as its embedding.
    - Everything else is Apple-Gold's (:func:`_apple_gold`): 32 envs, the same PPO numbers,
      SL's adaptive J = 10 / 1 around 0.75 accuracy in 4 minibatches of 32 segments, SL only
      once the buffer holds more than 32 trajectories (deepsea10 has 66 reachable cells),
      r_im 0.1, the release's exploitation schedule reaching p = 1 at 87.5 % of training,
      prefixes from t = 1. Untuned on Deep Sea so far.
    """
    uses_demo = algo in ("dtsil", "dtra")
    base = _apple_gold(algo)
    return replace(
        base,
        ppo=replace(base.ppo, lr=2.5e-4, num_steps=30, bootstrap_truncated=False),
        net=replace(base.net, encoder="mlp", use_demo=uses_demo),
        sl=replace(base.sl, lr=2.5e-4),
        imitation=replace(base.imitation, part_len=10, lookahead=10),
        buffer=replace(base.buffer, top_k=1),
        exploration=replace(base.exploration, coef=0.2),
    )


def _point_maze(algo: str, two_keys: bool = False) -> AgentConfig:
    """MuJoCo key/door mazes (Appendix C.7, Table 1): lr 1e-4, m = Δt = 10, J = 0, top-10,
    PPO+EXP λ = 1.

    The paper's values: lr 1e-4 (``ppo.lr``), m = Δt = 10, no supervised updates (J = 0:
    ``sl.updates_below = sl.updates_above = 0``), K = 10 (``buffer.top_k``) and the count
    bonus λ = 1. The policy's action head is a diagonal Gaussian (the action space is a
    ``Box``). This project's choices: the policy sees the 62-value observation through the MLP
    encoder (position, velocity, keys held, the range sensor); truncation at the 1,000-step
    limit is bootstrapped (``ppo.bootstrap_truncated``, the task is not time-limit terminal);
    no entropy bonus (``ppo.ent_coef = 0``, PPO's own setting for MuJoCo: with 0.01 the
    Gaussian's standard deviation grew from 1.0 to 1.2 in 3.4M steps, actions clipped to the
    box, and the exploitation return fell back from 7.5 to 3.0, docs/tasks.md);
    32 envs x 128 steps and the other PPO numbers as Apple-Gold's; the release's exploitation
    schedule; once a demonstration is completed the agent acts uniformly at random
    (``imitation.after_demo = "random"``, the paper's "random exploration" after the
    demonstration: the policy's own noise there kept the trap's drift, docs/tasks.md); the
    top-10 exploitation candidates are only trajectories with the buffer's best total
    (``buffer.exploit_gap = 0``, Alg. 2's "reaching the near-optimal score": without it the
    ten best hold trajectories that end in the trap, whatever the agent has found); the demo
    states enter the network as offsets from the agent's own embedding, times 10 (a cell of
    the 0.1 grid is then 1 unit of input), attended directly (``net.demo_offset_scale = 10``,
    ``net.demo_encoder = "fc"``): with the absolute states and J = 0 a seed's success ratio
    averaged 0.13 over 1.8M steps, its policy ignoring which demonstration it was shown
    (bench/results/point_maze/README.md).

    ``two_keys`` (pointmaze2, the family ``point_maze2``): each random action after the
    demonstration is held for 10 steps (``imitation.random_hold = 10``: a 10-step push crosses
    about a cell, where a new draw every step mostly jitters in place), and the
    demo-conditioned algorithms' advantages are not normalised (``ppo.norm_adv = False``):
    while the policy follows little of its demonstrations most minibatches hold no imitation
    reward, their advantages are only the value function's errors (value loss near 1e-6), and
    normalised to unit scale they drove one seed's policy away from every demonstration.
    pointmaze1 keeps a draw every step and the normalisation: with both changes its three
    seeds ended at 8.78 / 7.8 / 8.35 after 3M steps against 9.0 in all three without them
    (docs/tasks.md, bench/results/point_maze/README.md).
    """
    uses_demo = algo in ("dtsil", "dtra")
    held_raw = two_keys and uses_demo  # held random actions, unnormalised advantages
    base = _apple_gold(algo)
    return replace(
        base,
        ppo=replace(
            base.ppo,
            lr=1e-4,
            bootstrap_truncated=True,
            ent_coef=0.0,
            norm_adv=not held_raw,
        ),
        net=replace(
            base.net,
            encoder="mlp",
            use_demo=uses_demo,
            demo_encoder="fc",
            demo_offset_scale=10.0 if uses_demo else 0.0,
        ),
        sl=replace(base.sl, updates_below=0, updates_above=0, lr=1e-4),
        imitation=replace(
            base.imitation,
            part_len=10,
            lookahead=10,
            after_demo="random",
            random_hold=10 if held_raw else 1,
        ),
        buffer=replace(base.buffer, top_k=10, exploit_gap=0.0),
        exploration=replace(base.exploration, coef=1.0),
    )


def _atari(algo: str, sticky: bool = False) -> AgentConfig:
    """Atari hard-exploration games (Appendix C.2, C.3, Table 1): the CNN encoder,
    f(r) = 2 clip(r, 0, 1), m = Δt = 20, top-10, lr 2.5e-4, PPO+EXP λ = 1; with sticky actions
    exploration only for the first 7/8 of training, then exploitation (``StepSchedule``).

    This project's choices: 32 envs x 128 steps and the other PPO numbers as Apple-Gold's,
    bootstrapped truncation at the 4,500-step limit, SL as Apple-Gold's. Observations (B.3:
    kept only for rarely visited cells) are kept while an entry's visit count n is below 100,
    where its exploration weight 1 / sqrt(n) has fallen to a tenth of a new cell's
    (``bench/bench_atari_memory.py`` measures the memory this takes). The CNN computes in
    bfloat16 (``net.cnn_dtype``; parameters and features float32): 1.6x the training
    throughput on the 2-core machine (docs/tasks.md, departures).
    """
    uses_demo = algo in ("dtsil", "dtra")
    base = _apple_gold(algo)
    schedule = StepSchedule(0.875) if sticky else OFFICIAL_RELEASE_SCHEDULE
    return replace(
        base,
        ppo=replace(base.ppo, lr=2.5e-4, bootstrap_truncated=True),
        net=replace(base.net, encoder="cnn", use_demo=uses_demo, cnn_dtype="bfloat16"),
        imitation=replace(base.imitation, part_len=20, lookahead=20, reward_fn="atari"),
        buffer=replace(base.buffer, top_k=10, schedule=schedule, obs_max_visits=100),
        exploration=replace(base.exploration, coef=1.0),
    )


TASK_FAMILY_DEFAULTS: dict[str, Callable[[str], AgentConfig]] = {
    "atari": _atari,
    "atari_sticky": lambda algo: _atari(algo, sticky=True),
    "apple_gold": _apple_gold,
    "deep_sea": _deep_sea,
    "point_maze": _point_maze,
    "point_maze2": lambda algo: _point_maze(algo, two_keys=True),
}
"""Agent defaults per task family, as functions of the algorithm."""


def default_agent_config(family: str, algo: str = "dtsil") -> AgentConfig:
    """Table-1 defaults of a task family for one algorithm (generic defaults if unknown)."""
    if algo not in ALGOS:
        raise ConfigError(f"AgentConfig.algo must be one of {ALGOS}, got {algo!r}")
    make = TASK_FAMILY_DEFAULTS.get(family)
    if make is None:
        cfg = AgentConfig(algo=algo)  # type: ignore[arg-type]
        return replace(cfg, net=replace(cfg.net, use_demo=algo in ("dtsil", "dtra")))
    return make(algo)


def default_config(
    task: str,
    algo: str = "dtsil",
    family: str | None = None,
    time_limit_terminal: bool | None = None,
) -> RunConfig:
    """A run config for ``task`` with the defaults of its family (the task name if not given).

    ``time_limit_terminal`` (the task's declaration, when given) sets
    ``ppo.bootstrap_truncated`` to its negation."""
    agent = default_agent_config(family or task, algo)
    if time_limit_terminal is not None:
        ppo = replace(agent.ppo, bootstrap_truncated=not time_limit_terminal)
        agent = replace(agent, ppo=ppo)
    return RunConfig(task=task, agent=agent)


def default_config_for(task: Any, algo: str | None = None) -> RunConfig:
    """:func:`default_config` of a task object (a :class:`tasks.TaskSpec`): its family, its
    time-limit declaration, its default method when ``algo`` is None, and its default training
    horizon (``default_steps``) when it declares one."""
    cfg = default_config(
        task.name,
        algo or task.default_algo,
        family=task.family,
        time_limit_terminal=getattr(task, "time_limit_terminal", None),
    )
    steps = getattr(task, "default_steps", None)
    return replace(cfg, total_steps=int(steps)) if steps else cfg


# ----------------------------------------------------------------------------- overrides


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_union(tp: Any) -> bool:
    return get_origin(tp) in (typing.Union, types.UnionType)


def convert(raw: Any, tp: Any, name: str) -> Any:
    """Convert ``raw`` (a string from the command line, or JSON data) to annotation ``tp``."""
    if tp is Any:
        return raw
    if tp is ExploitSchedule:
        return parse_schedule(raw, name)
    origin = get_origin(tp)
    if _is_union(tp):
        args = get_args(tp)
        if type(None) in args and (
            raw is None or (isinstance(raw, str) and raw.lower() in ("none", "null"))
        ):
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return convert(raw, arg, name)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{name}: {raw!r} fits none of {tp}")
    if origin is Literal:
        options = get_args(tp)
        for opt in options:
            if raw == opt or (isinstance(raw, str) and str(opt) == raw):
                return opt
        raise ConfigError(f"{name} must be one of {list(options)}, got {raw!r}")
    if origin is dict:
        if not isinstance(raw, Mapping):
            raise ConfigError(f"{name} must be a mapping, got {raw!r}")
        return dict(raw)
    if origin in (tuple, list):
        args = get_args(tp)
        items = raw
        if isinstance(raw, str):
            text = raw.strip().strip("()[]")
            items = [s.strip() for s in text.split(",") if s.strip()] if text else []
        if not isinstance(items, list | tuple):
            raise ConfigError(f"{name} must be a sequence, got {raw!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            values = [convert(v, args[0], f"{name}[{i}]") for i, v in enumerate(items)]
        elif args:
            if len(items) != len(args):
                raise ConfigError(f"{name} needs {len(args)} values, got {raw!r}")
            values = [
                convert(v, a, f"{name}[{i}]")
                for i, (v, a) in enumerate(zip(items, args, strict=True))
            ]
        else:
            values = list(items)
        return tuple(values) if origin is tuple else values
    if tp in (bool, int, float, str):
        return parse_scalar(raw, tp, name, ConfigError)
    if is_dataclass(tp):
        if not isinstance(raw, Mapping):
            raise ConfigError(f"{name} is a section ({tp.__name__}); set one of its fields")
        return from_dict(tp, raw, prefix=name)
    raise ConfigError(f"{name}: unsupported field type {tp}")


def parse_schedule(raw: Any, name: str = "schedule") -> ExploitSchedule:
    """An exploitation schedule from ``linear:END``, ``constant:P`` or their JSON dicts."""
    if isinstance(raw, LinearSchedule | ConstantSchedule):
        return raw
    try:
        if isinstance(raw, Mapping):
            return schedule_from_dict(dict(raw))
        if isinstance(raw, str):
            kind, _, arg = raw.partition(":")
            kind = kind.strip().lower()
            if kind == "linear":
                return LinearSchedule(float(arg)) if arg else LinearSchedule()
            if kind == "constant":
                return ConstantSchedule(float(arg)) if arg else ConstantSchedule()
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name}: {exc}") from None
    raise ConfigError(
        f"{name} must be linear:END (p reaches 1 at progress END) or constant:P, got {raw!r}"
    )


def _construct(cls: type, values: Mapping[str, Any], prefix: str) -> Any:
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        where = f" ({prefix})" if prefix else ""
        raise ConfigError(f"{cls.__name__}{where}: {exc}") from exc


def from_dict(cls: type, data: Mapping[str, Any], prefix: str = "") -> Any:
    """Build dataclass ``cls`` from nested JSON-like data; unknown keys are errors."""
    custom = getattr(cls, "from_dict", None)
    if callable(custom):  # e.g. BufferConfig, which knows how to read its schedule
        try:
            return custom(dict(data))
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{prefix or cls.__name__}: {exc}") from None
    hints = _hints(cls)
    names = {f.name for f in fields(cls) if f.init}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(
            f"{prefix or cls.__name__}: unknown field(s) {sorted(unknown)}; known: {sorted(names)}"
        )
    values = {k: convert(v, hints[k], f"{prefix}.{k}" if prefix else k) for k, v in data.items()}
    return _construct(cls, values, prefix)


def to_dict(cfg: Any) -> dict[str, Any]:
    """JSON-ready nested dict of a dataclass config (tuples become lists)."""
    return json.loads(json.dumps(_plain(cfg)))


RESUMABLE = frozenset(
    {
        "total_steps",
        "checkpoint_every",
        "log_every",
        "tensorboard",
        "progress",
        "torch_threads",
        "tune_allocator",
        "device",
        "collector_backend",
        "ray_address",
        "agent.net.cnn_dtype",
    }
)
"""Dotted :class:`RunConfig` fields a resume may change: how the run runs, not what it learns."""


def changed_fields(a: Any, b: Any) -> set[str]:
    """Dotted names of the leaf fields where two configs of the same type differ."""
    da, db = to_dict(a), to_dict(b)

    def walk(x: object, y: object, prefix: str) -> set[str]:
        if isinstance(x, dict) and isinstance(y, dict):
            out: set[str] = set()
            for k in x.keys() | y.keys():
                out |= walk(x.get(k), y.get(k), f"{prefix}{k}.")
            return out
        return set() if x == y else {prefix.rstrip(".")}

    return walk(da, db, "")


def _plain(value: Any) -> Any:
    if is_dataclass(value) and not isinstance(value, type):
        custom = getattr(value, "to_dict", None)
        if callable(custom):
            return custom()
        return {f.name: _plain(getattr(value, f.name)) for f in fields(value) if f.init}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


def save_json(cfg: RunConfig, provenance: Mapping[str, Any] | None = None) -> str:
    """The text of ``config.json``; ``provenance`` (which code wrote it,
    :func:`hdtsil.state.rundir.provenance`) is added as a last top-level key."""
    data = to_dict(cfg)
    if provenance is not None:
        data[PROVENANCE_KEY] = dict(provenance)
    return json.dumps(data, indent=2, sort_keys=False) + "\n"


def load_json(text: str, source: str = "config.json") -> RunConfig:
    """Parse ``config.json`` text into a RunConfig, naming ``source`` in errors; its
    provenance, if any, is not part of the config and is ignored."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{source}, line {exc.lineno}: not valid JSON ({exc.msg})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a JSON object")
    data.pop(PROVENANCE_KEY, None)
    try:
        return from_dict(RunConfig, data)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def _resolve(cfg: RunConfig, path: list[str]) -> list[str]:
    """The full path from RunConfig: a first component not in RunConfig is looked up in agent;
    ``task.NAME`` is the task option NAME (``task_options``)."""
    if path[0] == "task" and len(path) > 1:
        return ["task_options", *path[1:]]
    run_fields = {f.name for f in fields(RunConfig)}
    if path[0] in run_fields:
        return path
    return ["agent", *path]


def _set(obj: Any, path: list[str], raw: str, full: str) -> Any:
    if isinstance(obj, RunConfig) and path[0] == "task_options" and len(path) > 1:
        if len(path) != 2:
            raise ConfigError(f"{full}: a task option is one name (task.NAME=VALUE)")
        # Checked and converted by the task itself (tasks.TaskSpec.check_options), which
        # knows its options; the raw text is kept until then.
        return replace(obj, task_options={**obj.task_options, path[1]: raw})
    if not is_dataclass(obj):
        raise ConfigError(f"{full}: {'.'.join(path)} is not a section")
    names = {f.name for f in fields(obj) if f.init}
    head = path[0]
    if head not in names:
        raise ConfigError(
            f"{full}: {type(obj).__name__} has no field {head!r}; known: {sorted(names)}"
        )
    if len(path) == 1:
        value = convert(raw, _hints(type(obj))[head], full)
    else:
        value = _set(getattr(obj, head), path[1:], raw, full)
    try:
        return replace(obj, **{head: value})
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{full}: {exc}") from exc


def parse_override(text: str) -> tuple[str, str]:
    """Split ``path=value``; the path is dotted field names."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like path=value (e.g. ppo.lr=1e-4)")
    path, value = text.split("=", 1)
    path = path.strip().removeprefix("--")
    if not path or any(not part.isidentifier() for part in path.split(".")):
        raise ConfigError(f"override {text!r}: {path!r} is not a dotted field path")
    return path, value.strip()


def apply_overrides(cfg: RunConfig, overrides: Iterable[str | tuple[str, str]]) -> RunConfig:
    """Apply ``path=value`` overrides in order (see the module docstring)."""
    for item in overrides:
        path, raw = parse_override(item) if isinstance(item, str) else item
        parts = _resolve(cfg, path.split("."))
        cfg = _set(cfg, parts, raw, ".".join(parts))
    return cfg


def leaf_fields(cls: type = RunConfig, prefix: str = "") -> list[tuple[str, Any, str]]:
    """Every settable leaf as (dotted path, annotation, one-line docstring), for CLIs and docs."""
    out: list[tuple[str, Any, str]] = []
    hints = _hints(cls)
    docs = field_docs(cls)
    for f in fields(cls):
        if not f.init:
            continue
        path = f"{prefix}{f.name}"
        tp = hints[f.name]
        if is_dataclass(tp):
            out.extend(leaf_fields(tp, path + "."))
        else:
            out.append((path, tp, docs.get(f.name, "")))
    return out


@cache
def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass (the string literal after each field)."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    tree = ast.parse(source)
    docs: dict[str, str] = {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    for node, nxt in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs

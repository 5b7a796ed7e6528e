"""Table-1 defaults of every task family, as functions of the method (``algo``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

from hdtsil.buffer import BufferConfig
from hdtsil.buffer.schedules import (
    OFFICIAL_RELEASE_SCHEDULE,
    StepSchedule,
)
from hdtsil.config.algos import ALGOS, uses_demo
from hdtsil.config.schema import (
    AgentConfig,
    ConfigError,
    ExplorationConfig,
    ImitationConfig,
    RunConfig,
)
from hdtsil.learn.ppo import PPOConfig
from hdtsil.learn.sl import SLConfig
from hdtsil.nets import NetConfig


def _apple_gold(algo: str) -> AgentConfig:
    """Table 1 / official Apple-Gold release values (``run_ppo_diverse.py``, ``ppo_diverse.py``).

    Beyond the PPO numbers: PPO+EXP λ = 10, m = Δt = 10, K = 1, J = 10 while SL accuracy < 0.75
    (else 1), SL with the PPO learning rate (the release passes ``lr`` to its SL step) in 4
    minibatches of 8 segments, SL only once the buffer holds more than 32 trajectories, p
    reaching 1 at 87.5 % of training, and the buffer's prefixes starting at t = 1.
    """
    if algo == "hdtsil":
        return _apple_gold_hierarchical()
    demo = uses_demo(algo)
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
        net=replace(NetConfig(), encoder="none", use_demo=demo),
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
    demo = uses_demo(algo)
    base = _apple_gold(algo)
    return replace(
        base,
        ppo=replace(base.ppo, lr=2.5e-4, num_steps=30, bootstrap_truncated=False),
        net=replace(base.net, encoder="mlp", use_demo=demo),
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
    demo = uses_demo(algo)
    held_raw = two_keys and demo  # held random actions, unnormalised advantages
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
            use_demo=demo,
            demo_encoder="fc",
            demo_offset_scale=10.0 if demo else 0.0,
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
    demo = uses_demo(algo)
    base = _apple_gold(algo)
    schedule = StepSchedule(0.875) if sticky else OFFICIAL_RELEASE_SCHEDULE
    return replace(
        base,
        ppo=replace(base.ppo, lr=2.5e-4, bootstrap_truncated=True),
        net=replace(base.net, encoder="cnn", use_demo=demo, cnn_dtype="bfloat16"),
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
        return replace(cfg, net=replace(cfg.net, use_demo=uses_demo(algo)))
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

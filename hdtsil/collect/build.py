"""Builders of a run's collection pieces, shared by the agents and the collector workers: the
flat agent's policy, demo follower, learning reward and collector; the hierarchical agent's
levels, goal network and collector.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import torch
from torch import nn

from hdtsil.buffer import TrajectoryBuffer
from hdtsil.collect.collector import Collector
from hdtsil.collect.control import (
    BonusRegion,
    CountBonusReward,
    DemoSource,
    EnvReward,
    ImitationReward,
    LearningReward,
    PolicyController,
    RandomAfterDemoController,
    ReplayRandomController,
)
from hdtsil.collect.hierarchy import GoalSource, SubgoalReward, TwoLevelController
from hdtsil.collect.imitation import DemoFollower, identity
from hdtsil.collect.subgoals import SubgoalGeometry, SubgoalMechanics
from hdtsil.config import AgentConfig, HierConfig
from hdtsil.config.algos import AlgoSpec
from hdtsil.embedding import EmbeddingSpec
from hdtsil.learn.goal import GoalLearner
from hdtsil.nets import TrajectoryPolicy
from hdtsil.nets.ensemble import PolicyEnsemble
from hdtsil.nets.hier import CnnSubgoalNet, GoalNet, Level, ReachNet, SubgoalNet


def learning_reward(
    algo: AlgoSpec,
    spec: EmbeddingSpec,
    count_coef: float,
    count_region: BonusRegion = "after_demo",
) -> LearningReward:
    """The learning-reward component of a method (``count_region``: where DTSIL+EXP's bonus
    is paid, ``exploration.region``)."""
    if algo.reward == "imitation":
        return ImitationReward()
    if algo.reward == "env_count":
        return CountBonusReward(spec, count_coef)
    if algo.reward == "imitation_count":
        return CountBonusReward(spec, count_coef, ImitationReward(), count_region)
    return EnvReward()


def build_collector(
    env: Any,
    spec: EmbeddingSpec,
    algo: AlgoSpec,
    buffer: TrajectoryBuffer,
    policy: TrajectoryPolicy | None,
    follower: DemoFollower | None,
    num_steps: int,
    count_coef: float = 0.0,
    count_region: BonusRegion = "after_demo",
    obs_input: bool = False,
    bootstrap_truncated: bool = False,
    env_seed: int = 0,
    action_seed: int = 0,
    random_seed: int = 0,
    record_obs: bool | None = None,
    deterministic: bool = False,
    frame_stack: int = 0,
    random_after_demo: bool = False,
    random_hold: int = 1,
) -> Collector:
    """The collector of a flat method: its controller, demo source and learning reward
    (:func:`build_flat_parts`; the count bonus, ``count_coef`` and ``count_region`` for
    DTSIL+EXP, in the learning reward of the methods that have one). Every method hands its
    finished episodes to the buffer."""
    controller, demos = build_flat_parts(
        env.single_action_space, algo, buffer, policy, follower, obs_input, action_seed,
        random_seed, deterministic, random_after_demo, random_hold,
    )  # fmt: skip
    col = Collector(
        env,
        spec,
        controller,
        learning_reward(algo, spec, count_coef, count_region),
        demos,
        sinks=[buffer],
        num_steps=num_steps,
        obs_input=obs_input,
        bootstrap_truncated=bootstrap_truncated,
        env_seed=env_seed,
        record_obs=record_obs,
        frame_stack=frame_stack,
    )
    if algo.sil:
        col.record_hidden()
    return col


def build_flat_parts(
    action_space: Any,
    algo: AlgoSpec,
    buffer: TrajectoryBuffer,
    policy: TrajectoryPolicy | None,
    follower: DemoFollower | None,
    obs_input: bool = False,
    action_seed: int = 0,
    random_seed: int = 0,
    deterministic: bool = False,
    random_after_demo: bool = False,
    random_hold: int = 1,
) -> tuple[Any, DemoSource | None]:
    """The controller and demo source of a flat method (the collector's, and a user's
    loop's: :class:`hdtsil.collect.policy.LoopPolicy`).

    The policy acts for every method that learns (conditioned on the demo part when the method
    is demo-conditioned; with ``random_after_demo``, uniform random actions once the
    demonstration is completed, each draw held for ``random_hold`` steps); DTRA replays the
    demo's actions, then acts at random.
    """
    if algo.uses_demo and follower is None:
        raise ValueError(f"algo {algo.name} follows demonstrations: a DemoFollower is needed")
    if algo.actor == "policy":
        if policy is None:
            raise ValueError(f"algo {algo.name} acts with a policy: none given")
        kw = {
            "use_obs": obs_input,
            "sees_condition": algo.policy_sees_demo,
            "deterministic": deterministic,
        }
        if random_after_demo and algo.uses_demo:
            controller: Any = RandomAfterDemoController(
                policy, action_seed, action_space=action_space,
                random_seed=random_seed, hold=random_hold, **kw,
            )  # fmt: skip
        else:
            controller = PolicyController(policy, action_seed, **kw)
    else:
        controller = ReplayRandomController(action_space, random_seed)
    demos = DemoSource(buffer, follower) if algo.uses_demo and follower is not None else None
    return controller, demos


def collector_options(task: Any, agent: AgentConfig, algo: AlgoSpec) -> dict[str, Any]:
    """The :func:`build_collector` arguments a run's task and agent config decide (the same
    in the learner's process and in every collector worker): rollout length, count bonus,
    truncation bootstrap, what the policy sees and what finished episodes keep."""
    obs_input = agent.net.encoder != "none"
    return {
        "num_steps": agent.rollout_steps,
        "count_coef": agent.exploration.coef,
        "count_region": agent.exploration.region,
        "obs_input": obs_input,
        "bootstrap_truncated": agent.ppo.bootstrap_truncated,
        # observations kept in finished episodes only where they are used: by the buffer
        # (store_obs) for supervised imitation, or by the SIL replay
        "record_obs": obs_input and (agent.buffer.store_obs or algo.sil),
        "frame_stack": int(getattr(task, "frame_stack", 0) or 0),
        "random_after_demo": agent.imitation.after_demo == "random",
        "random_hold": agent.imitation.random_hold,
    }


def build_policy(
    spec: EmbeddingSpec,
    env: Any,
    agent: AgentConfig,
    algo: AlgoSpec,
    seed: int,
    device: torch.device | str = "cpu",
) -> TrajectoryPolicy | PolicyEnsemble:
    """The trajectory-conditioned policy of a flat method for ``env``'s spaces (the encoder
    sees observations unless ``net.encoder`` is ``none``); SVPG's K of them together."""
    obs_space = env.single_observation_space
    obs_shape = None if agent.net.encoder == "none" else tuple(obs_space.shape)

    def one(seed: int) -> TrajectoryPolicy:
        return TrajectoryPolicy(
            spec.dim,
            env.single_action_space,
            obs_shape=obs_shape,
            config=replace(agent.net, use_demo=algo.policy_sees_demo),
            seed=seed,
            input_dims=spec.net_dims,
            input_scale=spec.net_scale,
        ).to(device)

    if algo.update == "svpg":  # K members, member k initialised from seed + k
        return PolicyEnsemble([one(seed + k) for k in range(agent.svpg.policies)])
    return one(seed)


def make_follower(
    task: Any, spec: EmbeddingSpec, agent: AgentConfig, num_envs: int
) -> DemoFollower:
    """The DemoFollower of ``num_envs`` envs of ``task`` (a ``tasks.TaskSpec``) with the agent's
    imitation settings; f of Eq. 1 is the task's transform named by ``imitation.reward_fn``
    (``TaskSpec.imitation_reward``)."""
    im = agent.imitation
    return DemoFollower(
        spec,
        num_envs,
        part_len=im.part_len,
        lookahead=im.lookahead,
        r_im=im.r_im,
        reward_fn=task.imitation_reward(im.reward_fn) or identity,
        switch_margin=im.switch_margin,
    )


# ----------------------------------------------------------------------------- the hierarchy


def build_levels(
    env: Any,
    geometry: SubgoalGeometry,
    hier: HierConfig,
    seed: int,
    colors: Mapping[str, Sequence[int]],
    device: torch.device | str = "cpu",
) -> tuple[SubgoalNet | CnnSubgoalNet, ReachNet]:
    """The hierarchical agent's high level (``hier.high_net``) and low level for ``env``'s
    spaces (seeds ``seed`` and ``seed + 1``; ``colors``: the task's ``map_colors``, of which
    the wall's is read)."""
    obs_shape = tuple(env.single_observation_space.shape)
    h, w = geometry.height, geometry.width
    high: SubgoalNet | CnnSubgoalNet
    if hier.high_net == "cnn":  # the paper's CNN (Fig. 13a), the propagation's ablation
        high = CnnSubgoalNet(h, w, hier.horizon, obs_shape, seed=seed).to(device)
    else:
        high = SubgoalNet(
            h, w, hier.horizon, hier.iterations, hier.channels, obs_shape, seed=seed,
            reward_floor=hier.reward_floor,
        ).to(device)  # fmt: skip
    low = ReachNet(
        h, w, hier.horizon, int(env.single_action_space.n), hier.low_units, obs_shape,
        seed=seed + 1, border_rgb=colors["wall"],
    ).to(device)  # fmt: skip
    return high, low


def build_goal_learner(
    geometry: SubgoalGeometry, hier: HierConfig, seed: int, device: torch.device | str = "cpu"
) -> GoalLearner:
    """The goal network (initialised from ``seed``) and its learner (sampling from
    ``seed + 1``), with the hierarchy's settings (``hier.goal_*``)."""
    net = GoalNet(geometry.height, geometry.width, hier.goal_channels, seed=seed).to(device)
    return GoalLearner(
        net, hier.goal_memory, hier.goal_batch, hier.goal_updates, hier.goal_lr, seed + 1
    )


def level_modules(high: Level, low: Level) -> nn.ModuleDict:
    """The two levels as one module (``high.*``, ``low.*``): the weights the learner sends to
    collector workers."""
    return nn.ModuleDict({"high": high, "low": low})  # type: ignore[dict-item]


def build_hierarchy_parts(
    num_envs: int,
    obs_space: Any,
    geometry: SubgoalGeometry,
    high: Level,
    low: Level,
    buffer: TrajectoryBuffer | None,
    hier: HierConfig,
    learn: bool,
    seed: int,
    colors: Mapping[str, Sequence[int]],
    deterministic: bool | str = False,
    torch_seed: int | None = None,
    random_seed: int | None = None,
    goal: str = "own",
    picker: Any = None,
    exploit_prob: float | None = None,
) -> tuple[TwoLevelController, GoalSource]:
    """The hierarchical agent's controller and goal source for ``num_envs`` worlds (the
    collector's, and a user's loop's: :class:`hdtsil.collect.policy.LoopPolicy`).

    With a ``buffer`` the goals come from it: in training by ``hier.exploit_goal`` (``buffer``,
    Alg. 2, or the former ``gold`` relabel); with ``goal="memory"`` (a test-time memory) by
    Alg. 2 (``exploit_prob`` in place of the schedule when given) and ``picker``'s own goal
    where the buffer holds nothing yet. Without one, by ``goal``: ``own`` (``picker``, the goal
    network's :class:`~hdtsil.collect.hierarchy.OwnGoal`) or ``given`` (the gold the
    observation shows). ``colors``: the task's ``map_colors``; the gold's is read only by the
    ``gold`` relabel and the ``given`` goal. The levels sample with ``torch_seed`` (default
    ``seed + 1``), the uniform sub-goals use ``random_seed`` (default ``seed + 2``)."""
    mech = SubgoalMechanics(
        geometry, num_envs, hier.goal_bonus, hier.reach_reward, hier.env_reward_scale
    )
    if buffer is not None and goal == "memory":
        mode = "memory"
    elif buffer is not None:
        mode = "buffer_gold" if hier.exploit_goal == "gold" else "buffer"
    elif goal in ("own", "given"):
        mode = goal
    else:
        raise ValueError(f"the evaluation's goal must be 'own' or 'given', got {goal!r}")
    gold = colors.get("gold") if mode in ("buffer_gold", "given") else None
    if mode in ("buffer_gold", "given") and gold is None:
        raise ValueError(f"goals {mode!r} read the gold's colour: the task declares none")
    goals = GoalSource(
        buffer, mech, mode, gold_color=gold, gold_reward=hier.gold_reward, picker=picker,
        exploit_prob=exploit_prob,
    )  # fmt: skip
    controller = TwoLevelController(
        high, low, geometry, mech, obs_space,
        seed + 1 if torch_seed is None else torch_seed,
        seed + 2 if random_seed is None else random_seed,
        learns=learn, deterministic=deterministic,
    )  # fmt: skip
    return controller, goals


def build_hierarchy_collector(
    env: Any,
    spec: EmbeddingSpec,
    geometry: SubgoalGeometry,
    high: Level,
    low: Level,
    buffer: TrajectoryBuffer | None,
    hier: HierConfig,
    num_steps: int,
    record_obs: bool,
    learn: bool,
    seed: int,
    colors: Mapping[str, Sequence[int]],
    deterministic: bool | str = False,
    torch_seed: int | None = None,
    random_seed: int | None = None,
    goal: str = "own",
    picker: Any = None,
    exploit_prob: float | None = None,
    keep_episodes: bool = True,
) -> Collector:
    """The collector of the hierarchical agent: the two-level controller, the long-term goal
    source and the sub-goal reward (:func:`build_hierarchy_parts`). Env i is reset with
    ``seed + i``. Finished episodes go to the buffer (none without one, or with
    ``keep_episodes`` false: the buffer is only read)."""
    controller, goals = build_hierarchy_parts(
        env.num_envs, env.single_observation_space, geometry, high, low, buffer, hier, learn,
        seed, colors, deterministic, torch_seed, random_seed, goal, picker, exploit_prob,
    )  # fmt: skip
    return Collector(
        env,
        spec,
        controller,
        SubgoalReward(),
        goals,
        sinks=[buffer] if buffer is not None and keep_episodes else [],
        num_steps=num_steps,
        obs_input=True,
        bootstrap_truncated=False,
        env_seed=seed,
        record_obs=record_obs,
    )

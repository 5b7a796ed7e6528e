"""FlatDTSIL: the flat agent of the paper (Alg. 1), and every baseline as a configuration of it.

The agent is wiring (which controller, demo source and learning reward the method uses,
:mod:`hdtsil.collect.control`), one iteration (the :class:`~hdtsil.collect.collector.Collector`
steps all envs for ``ppo.num_steps`` steps, then the :class:`~hdtsil.agents.learner.Learner`
updates the policy: PPO, then SL or SIL as the method asks), evaluation and persistence;
:meth:`FlatDTSIL.train` is the shared run driver (:func:`hdtsil.agents.driver.train`). Usage
and the schedule's horizon (``total_steps``): docs/training.md, "From Python".
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from functools import partial
from typing import Any, NamedTuple

import numpy as np
import torch

import tasks
from hdtsil import runtime
from hdtsil.agents import driver
from hdtsil.agents.base import (
    ZERO_SHOT_COLUMNS,
    AgentBase,
    PeriodicZeroShot,
    eval_envs,
    evaluation_env_options,
)
from hdtsil.agents.learner import (
    CONCAT_COLUMNS,
    EpisodeWindow,
    Learner,
    LearnStats,
    PPOLevel,
    SegmentImitation,
    concat_metrics,
)
from hdtsil.agents.members import MemberRecords
from hdtsil.buffer import TrajectoryBuffer
from hdtsil.collect.build import (
    build_collector,
    build_flat_parts,
    build_policy,
    collector_options,
    make_follower,
)
from hdtsil.collect.collector import Collector
from hdtsil.collect.imitation import DemoFollower
from hdtsil.collect.policy import LoopPolicy
from hdtsil.collect.remote import RemoteCollector
from hdtsil.collect.subgoals import cells_from_embedding
from hdtsil.config import (
    AgentConfig,
    ConfigError,
    RunConfig,
    component_seeds,
    default_config_for,
    to_dict,
)
from hdtsil.config.algos import AlgoSpec, algo_spec
from hdtsil.learn.ppo import make_optimizer, ppo_update
from hdtsil.learn.sil import SILBuffer
from hdtsil.learn.svgd import svpg_update
from hdtsil.nets import TrajectoryPolicy
from hdtsil.nets.ensemble import PolicyEnsemble
from hdtsil.state.checkpoint import Checkpoint
from hdtsil.state.metrics import Metrics

CHECKPOINT_FILE = driver.CHECKPOINT_FILE
CONFIG_FILE = driver.CONFIG_FILE
BUFFER_FILE = driver.BUFFER_FILE


class EvalResult(NamedTuple):
    """Episodes run by :meth:`FlatDTSIL.evaluate`, in env order (env 0's episodes first)."""

    returns: np.ndarray
    """(k,) environment returns."""
    success_ratio: np.ndarray
    """(k,) fraction of the demonstration followed (NaN where it was empty)."""
    structure: np.ndarray
    """(k,) global structure id of each episode's maze (-1 for tasks without structures)."""
    lengths: np.ndarray
    """(k,) episode lengths."""
    start_cells: np.ndarray | None = None
    """(k, 2) (row, col) where each episode started (location embeddings only, else None)."""
    gold_cells: np.ndarray | None = None
    """(k, 2) the episode's gold (envs reporting ``info["gold_cell"]``, else None)."""
    gold: np.ndarray | None = None
    """(k,) bool the episode ended on its gold (None where gold cells are not reported)."""
    local_structure: np.ndarray | None = None
    """(k,) index of each episode's structure in the evaluated task's list (-1 if none)."""

    def per_structure(self) -> dict[int, np.ndarray]:
        """Returns grouped by structure id (for suites of mazes)."""
        return {int(s): self.returns[self.structure == s] for s in np.unique(self.structure)}


class _GoldAtStart:
    """An evaluation vector env, remembering the gold cell each episode started with.

    Delegates everything to ``env``; ``golds[i]`` lists, in order, the ``info["gold_cell"]``
    of each episode of sub-env i that has ended (empty when the env does not report it)."""

    def __init__(self, env: Any) -> None:
        self.env = env
        self.golds: list[list[np.ndarray]] = [[] for _ in range(env.num_envs)]
        self._now: np.ndarray | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def reset(self, **kw: Any) -> Any:
        obs, info = self.env.reset(**kw)
        self._now = np.asarray(info["gold_cell"]).copy() if "gold_cell" in info else None
        return obs, info

    def step(self, actions: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(actions)
        if self._now is not None and "gold_cell" in info:
            for i in np.flatnonzero(np.logical_or(terminated, truncated)).tolist():
                self.golds[i].append(self._now[i].copy())
            self._now = np.asarray(info["gold_cell"]).copy()
        return obs, reward, terminated, truncated, info


def _resolve_config(
    task: tasks.TaskSpec,
    config: RunConfig | AgentConfig | None,
    algo: str | None,
    seed: int | None,
    total_steps: int | None = None,
) -> RunConfig:
    name = task.name
    if config is None:
        cfg = default_config_for(task, algo)
    elif isinstance(config, AgentConfig):
        cfg = RunConfig(task=name, agent=config)
    elif isinstance(config, RunConfig):
        if config.task != name:
            raise ConfigError(f"RunConfig.task is {config.task!r} but the agent's task is {name!r}")
        cfg = config
    else:
        raise TypeError(f"config must be a RunConfig or AgentConfig, got {type(config).__name__}")
    if algo is not None and algo != cfg.agent.algo:
        if config is not None:
            raise ConfigError(
                f"algo={algo!r} contradicts the config's algo {cfg.agent.algo!r}; set one"
            )
    if seed is not None:
        cfg = replace(cfg, seed=int(seed))
    if total_steps is not None:
        cfg = replace(cfg, total_steps=int(total_steps))  # ConfigError when negative
    return task.check_config(cfg)


class FlatDTSIL(AgentBase):
    """DTSIL (or a baseline, by ``config.agent.algo``) on one task, with its own components.

    Args:
        task: the task, a :class:`tasks.TaskSpec` (or a registered name: :func:`tasks.resolve`).
        config: a :class:`RunConfig` or :class:`AgentConfig`; default: the Table-1 defaults of
            the task's family (``TaskSpec.presets``, :func:`hdtsil.config.default_config_for`)
            for ``algo``.
        algo: method when ``config`` is not given (dtsil, dtsil_exp, ppo, ppo_exp, ppo_sil, dtra,
            svpg).
        seed: overrides ``config.seed``.
        total_steps: overrides ``config.total_steps``, the length of the run and the horizon
            of the explore/exploit schedule (p reaches 1 at 87.5 % of it with the Apple-Gold
            defaults); the default config's 10M suits a full run, not a short one.
    """

    extra_columns: tuple[str, ...] = ()
    """Metric columns beyond the core ones: ``rooms_visited`` and ``cells_per_room`` on tasks
    with a room dimension (Atari), ``concat_share``, ``concat_success`` and ``end_cells``
    where the buffer is in random-initial mode (Alg. 4-5), else none (the core columns are
    DTSIL's)."""

    def __init__(
        self,
        task: tasks.TaskSpec | str = "apple_gold",
        config: RunConfig | AgentConfig | None = None,
        algo: str | None = None,
        seed: int | None = None,
        total_steps: int | None = None,
    ) -> None:
        self.task = tasks.resolve(task)
        self.config = cfg = _resolve_config(self.task, config, algo, seed, total_steps)
        if cfg.agent.algo == "hdtsil":
            raise ConfigError(
                "algo 'hdtsil' is the hierarchical agent: use HierarchicalDTSIL "
                "(hdtsil.agents.AGENTS maps each algo to its agent)"
            )
        self.algo: AlgoSpec = algo_spec(cfg.agent.algo)
        a = cfg.agent
        runtime.configure(cfg.torch_threads, cfg.tune_allocator)
        self.device = torch.device(cfg.device)
        self.seeds = seeds = component_seeds(cfg.seed)
        spec = self.task.embedding_for(cfg.task_options)
        self.spec = spec
        # With collector workers the learner's process steps no env: one env gives the spaces.
        env = self._make_env(self.task, 1 if cfg.collectors else a.num_envs)

        self.buffer = TrajectoryBuffer(spec, a.buffer, seed=seeds.buffer)
        self._seed_from_config()
        self.room_dim: int | None = getattr(self.task, "room_dim", None)
        if self.room_dim is not None:
            self.extra_columns = ("rooms_visited", "cells_per_room")
        self.concat_metrics: bool = a.buffer.random_initial and self.algo.uses_demo
        """The buffer is keyed by (start, end) cells and concatenates (Alg. 4-5): the columns
        ``concat_share``, ``concat_success`` and ``end_cells``."""
        if self.concat_metrics:
            self.extra_columns = (*self.extra_columns, *CONCAT_COLUMNS, "end_cells")
        self.members: MemberRecords | None = None
        """Per-policy records of an ensemble method (SVPG), else None."""
        if self.algo.update == "svpg":
            if cfg.collectors:
                raise ConfigError(
                    f"RunConfig.collectors is {cfg.collectors}: SVPG's policies each act for "
                    "a block of the learner's envs, so it collects in one process "
                    "(collectors=0)"
                )
            k = a.svpg.policies
            if a.num_envs % k:
                raise ConfigError(
                    f"agent.ppo.num_envs ({a.num_envs}) must be a multiple of "
                    f"agent.svpg.policies ({k}): each policy acts for N/K envs"
                )
            self.members = MemberRecords(k, a.num_envs, spec, a.buffer, cfg.window)
            self.extra_columns = (*self.extra_columns, *self.members.columns())
        self.zero_shot: PeriodicZeroShot | None = None
        """The periodic zero-shot evaluation on a suite of mazes (``hier.eval_every`` > 0: the
        same schedule, task and episodes as the hierarchy's, so that the curves compare)."""
        if a.hier.eval_every > 0:
            if not getattr(self.task, "structure_ids", ()):
                raise ConfigError(
                    f"hier.eval_every = {a.hier.eval_every}: the periodic zero-shot evaluation "
                    f"is for tasks of maze structures (train12); task {self.task.name!r} has none"
                )
            h = a.hier
            self.zero_shot = PeriodicZeroShot(h.eval_every, h.eval_task, h.eval_episodes)
            self.extra_columns = (*self.extra_columns, *ZERO_SHOT_COLUMNS)
        follower = (
            self._make_follower(a.num_envs) if self.algo.uses_demo and not cfg.collectors else None
        )
        self.net: TrajectoryPolicy | PolicyEnsemble | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        sil_buffer = None
        if self.algo.learns:
            self.net = build_policy(spec, env, a, self.algo, seeds.policy_init, self.device)
            self.optimizer = make_optimizer(self.net, a.ppo)
            if self.algo.sil:
                sil_buffer = SILBuffer(
                    a.sil,
                    spec.dim,
                    action_shape=self.net.action_shape,
                    obs_shape=self.net.obs_shape,
                    hidden_size=self.net.hidden_size,
                    seed=seeds.sil,
                    obs_dtype=env.single_observation_space.dtype,
                )
        opts = collector_options(self.task, a, self.algo)
        self.obs_input: bool = opts["obs_input"]
        """Observations go to the policy (an observation encoder)."""
        self.record_obs: bool = opts["record_obs"]
        """Finished episodes keep observations (for the buffer's SL or the SIL replay)."""
        self.frame_stack: int = opts["frame_stack"]
        """K > 1: finished episodes (and the buffer) keep newest frames (hdtsil.nets.framestack)."""
        self.random_after_demo: bool = opts["random_after_demo"]
        """Uniform random actions once a demonstration is completed (imitation.after_demo)."""
        self.random_hold: int = opts["random_hold"]
        """Steps each such random action is held (imitation.random_hold)."""
        self.collector: Collector | RemoteCollector
        if cfg.collectors:
            close = getattr(env, "close", None)
            if callable(close):
                close()
            self.collector = RemoteCollector(self.task, cfg, self.buffer, self.net)
        else:
            self.collector = build_collector(
                env,
                spec,
                self.algo,
                self.buffer,
                self.net,
                follower,
                env_seed=seeds.env,
                action_seed=seeds.action,
                random_seed=seeds.explore,
                **opts,
            )
        levels = []
        if self.net is not None and self.optimizer is not None:
            update = ppo_update
            if self.algo.update == "svpg":
                update = partial(svpg_update, temperature=a.svpg.temperature)
            levels.append(PPOLevel("policy", self.net, self.optimizer, update=update))
        self.learner = Learner(
            levels,
            a,
            self.algo,
            self.buffer,
            seeds.ppo,
            seeds.sl,
            SegmentImitation(self.frame_stack),
            sil_buffer,
            frame_stack=self.frame_stack,
        )
        self.window = EpisodeWindow(cfg.window)
        self.env_steps = 0
        """Environment steps trained so far."""
        self.updates = 0
        """Collect-then-update iterations so far."""
        self.elapsed = 0.0
        """Seconds spent in :meth:`train` so far (over resumes)."""
        self.history: list[Metrics] = []
        """Metrics of every iteration trained by this object (not restored by load)."""

    def _make_env(self, task: Any, num_envs: int, **extra: Any) -> Any:
        """A vector env of ``task`` with the run's task options (and ``extra`` env options)."""
        options = task.env_options(self.config.task_options)
        return task.make_vector_env(num_envs, **options, **extra)

    def _make_follower(self, num_envs: int) -> DemoFollower:
        return make_follower(self.task, self.spec, self.config.agent, num_envs)

    # ------------------------------------------------------------------ training

    def iterate(self) -> Metrics:
        """One collect-then-update iteration; returns its metrics row."""
        t0 = time.perf_counter()
        result = self.collector.collect(self.progress)
        stats = self.learner.update(result)  # NO_LEARNING for an agent that does not learn
        self.window.add(result.episodes)
        if self.members is not None:
            self.members.add(result.episodes)
        self.env_steps += result.steps
        self.updates += 1
        zero_shot = {}
        if self.zero_shot is not None and self.zero_shot.due(self.env_steps):
            zero_shot = self._periodic_eval()
        dt = time.perf_counter() - t0
        self.elapsed += dt
        m = self._metrics(stats, result.steps / dt if dt > 0 else math.nan, zero_shot)
        self.history.append(m)
        return m

    def _periodic_eval(self) -> dict[str, float]:
        """The periodic zero-shot evaluation, now (its metrics columns): exploitation
        demonstrations from a copy of the buffer (none for an unseen structure), actions
        sampled, or the most probable with ``hier.eval_greedy = "both"`` (one level)."""
        assert self.zero_shot is not None
        greedy = self.config.agent.hier.eval_greedy == "both"

        def episodes(n: int, task: Any, seed: int) -> EvalResult:
            return self.evaluate(n, exploit=True, seed=seed, task=task, greedy=greedy)

        return self.zero_shot.run(episodes, self.env_steps, self.updates)

    def snapshot_buffers(self) -> dict[str, Any]:
        """The buffer, and each SVPG policy's (``buffer_p<k>``)."""
        extra = self.members.named_buffers() if self.members is not None else {}
        return {**super().snapshot_buffers(), **extra}

    def _exploit_prob(self) -> float:
        """p = schedule(progress) of the buffer config (Alg. 2)."""
        return float(self.config.agent.buffer.schedule(self.progress))

    def _metrics(self, s: LearnStats, sps: float, more: dict[str, float] | None = None) -> Metrics:
        w = self.window
        stats = self.buffer.stats()
        return Metrics(
            env_steps=self.env_steps,
            updates=self.updates,
            episodes=w.episodes,
            time_s=self.elapsed,
            steps_per_s=sps,
            avg_reward=w.avg_return,
            avg_exploit_reward=w.avg_exploit_return,
            best_reward=w.best_return,
            num_cells=int(stats.num_cells),
            success_ratio=w.avg_success,
            exploit_prob=self._exploit_prob() if self.algo.uses_demo else math.nan,
            sl_accuracy=s.sl_accuracy,
            sl_loss=s.sl_loss,
            sl_updates=s.sl_updates,
            policy_loss=s.policy_loss,
            value_loss=s.value_loss,
            entropy=s.entropy,
            approx_kl=s.approx_kl,
            clip_frac=s.clip_frac,
            sil_loss=s.sil_loss,
            buffer_bytes=int(self.buffer.nbytes),
            extra={
                **self._room_metrics(),
                **(self._random_initial_metrics() if self.concat_metrics else {}),
                **(self.members.metrics() if self.members is not None else {}),
                **(more or {}),
            },
        )

    def _random_initial_metrics(self) -> dict[str, float]:
        """The window's concatenation metrics, and ``end_cells``: the distinct end cells of
        the buffer's entries (its ``num_cells`` counts (start, end) pairs), comparable with
        ``num_cells`` of a method whose buffer is keyed by end cell alone."""
        keys = self.buffer.end_keys()
        ends = len(np.unique(keys, axis=0)) if len(keys) else 0
        return {**concat_metrics(self.window), "end_cells": float(ends)}

    def _room_metrics(self) -> dict[str, float]:
        """Rooms among the buffer's cells and cells per room (tasks with a room dimension)."""
        if self.room_dim is None:
            return {}
        keys = self.buffer.end_keys()
        rooms = len(np.unique(keys[:, self.room_dim])) if len(keys) else 0
        return {
            "rooms_visited": float(rooms),
            "cells_per_room": len(keys) / rooms if rooms else math.nan,
        }

    # ------------------------------------------------------------------ acting

    def act(
        self,
        obs: np.ndarray | None,
        embedding: np.ndarray,
        state: torch.Tensor | None = None,
        demo: np.ndarray | None = None,
        demo_mask: np.ndarray | None = None,
        reset: np.ndarray | None = None,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[np.ndarray, torch.Tensor]:
        """Actions for a batch of B states; returns (actions, new recurrent state).

        ``embedding`` (B, D) are the agents' own state embeddings, ``state`` the recurrent
        state (B, H) from the previous call (zeros when None), ``demo`` (B, m+1, D) and
        ``demo_mask`` (B, m+1) the demonstration parts (the empty demo when None), ``reset``
        (B,) zeroes the state first (episode start, demo-part switch).
        """
        if self.net is None:
            raise RuntimeError(f"algo {self.algo.name} has no policy to act with")
        emb = np.asarray(embedding, dtype=np.float32)
        if emb.ndim == 1:
            emb = emb[None]
        b = emb.shape[0]
        h = self.net.initial_state(b) if state is None else state
        if self.algo.policy_sees_demo and demo is None:
            m1 = self.config.agent.imitation.part_len + 1
            demo = np.zeros((b, m1, self.spec.dim), dtype=np.float32)
            demo_mask = np.zeros((b, m1), dtype=bool)
        if not self.algo.policy_sees_demo:
            demo = demo_mask = None
        reset = np.zeros(b, dtype=bool) if reset is None else np.asarray(reset, dtype=bool)
        use_obs = None if self.config.agent.net.encoder == "none" else obs
        out = self.net.act(
            use_obs,
            emb,
            demo,
            demo_mask,
            reset,
            h,
            generator=generator,
            deterministic=deterministic,
        )
        return out.action.cpu().numpy(), out.h

    def policy(self, exploit: bool = True, greedy: bool = False, seed: int = 0) -> LoopPolicy:
        """The agent acting in a user's own loop over one env of its task (made with the run's
        task options, e.g. ``agent.task.make_env(**agent.task.env_options(agent.config.
        task_options))``): ``pi.reset(obs, info)`` at an episode's start draws its
        demonstration from a copy of the buffer (an exploitation one with ``exploit``, else
        by the schedule at the current progress), ``pi.act(obs, info)`` before every step
        follows it part by part and keeps the recurrent state, from the observation and
        ``info["embedding"]`` alone. ``greedy``: the most probable action; ``seed``: its
        samplers (actions ``seed + 1``, random ones ``seed + 2``)."""
        if isinstance(self.net, PolicyEnsemble):
            raise ValueError(
                "policy(): SVPG's policies each act for N/K envs of a vector env; a one-env "
                "loop is not offered"
            )
        follower = self._make_follower(1) if self.algo.uses_demo else None
        controller, demos = build_flat_parts(
            self.collector.action_space, self.algo, self.buffer.copy(), self.net, follower,
            self.obs_input, int(seed) + 1, int(seed) + 2, bool(greedy),
            self.random_after_demo, self.random_hold,
        )  # fmt: skip
        return LoopPolicy(
            controller, demos, self.obs_input, emb_dim=self.spec.dim,
            progress=1.0 if exploit else self.progress,
        )  # fmt: skip

    def evaluate(
        self,
        num_episodes: int = 32,
        exploit: bool = True,
        seed: int = 1_000_003,
        task: Any = None,
        greedy: bool = False,
    ) -> EvalResult:
        """Run ``num_episodes`` episodes in a fresh vector env, on copies of the buffer and the
        demo follower; training state is left untouched.

        Every env runs the same number of episodes (the envs are as many as the largest
        divisor of ``num_episodes`` not above ``ppo.num_envs``), so short episodes are not
        favoured over long ones, and a suite's structures come in turn
        (:func:`~hdtsil.agents.base.evaluation_env_options`): N * M episodes on M structures
        are N per structure. With ``exploit``, every episode follows an exploitation
        demonstration (the buffer's schedule at progress 1); otherwise demonstrations are
        sampled at the current progress. ``task``: another task with the same embedding
        width and action space (e.g. ``test6`` for an agent trained on ``train12``), run with
        this run's task options; default the training task. ``greedy``: the policy takes its
        most probable action instead of sampling (training samples). Results come in env order,
        with each episode's structure id (:meth:`EvalResult.per_structure`).
        """
        if num_episodes < 1:
            raise ValueError(f"evaluate: num_episodes must be >= 1, got {num_episodes}")
        a = self.config.agent
        task = self.task if task is None else tasks.resolve(task)
        if task.embedding_spec.dim != self.spec.dim:
            raise ValueError(
                f"evaluate: task {task.name!r} has {task.embedding_spec.dim}-dim embeddings, "
                f"the agent was built for {self.spec.dim} ({self.task.name!r})"
            )
        num_envs, per_env = eval_envs(num_episodes, a.num_envs)
        if self.net is not None:
            self.net.clear_demo_cache()
        env = _GoldAtStart(self._make_env(task, num_envs, **evaluation_env_options(task)))
        if env.single_action_space != self.collector.action_space:
            raise ValueError(
                f"evaluate: task {task.name!r} acts in {env.single_action_space}, the agent in "
                f"{self.collector.action_space}"
            )
        follower = self._make_follower(num_envs) if self.algo.uses_demo else None
        buffer = self.buffer.copy()
        col = build_collector(
            env,
            self.spec,
            self.algo,
            buffer,
            self.net,
            follower,
            num_steps=a.rollout_steps,
            count_coef=0.0,
            obs_input=self.obs_input,
            record_obs=False,
            env_seed=seed,
            action_seed=seed + 1,
            random_seed=seed + 2,
            deterministic=greedy,
            random_after_demo=self.random_after_demo,
            random_hold=self.random_hold,
        )
        col.sinks = []  # evaluation episodes do not enter even the copied buffer
        ids = tuple(getattr(task, "structure_ids", ()) or ())
        loc = list(self.spec.location_dims)
        structures = tuple(getattr(task, "structures", ()) or ())
        hw = structures[0].shape if structures else None
        per: list[list[tuple[Any, ...]]] = [[] for _ in range(num_envs)]
        done_per_env = [0] * num_envs
        prog = 1.0 if exploit else self.progress
        col.resample_demos(prog)
        while any(len(p) < per_env for p in per):
            res = col.collect(prog)
            for fe in res.episodes:
                i = fe.env_id
                k = done_per_env[i]
                done_per_env[i] += 1
                if len(per[i]) < per_env:
                    sid = ids[fe.structure] if ids and fe.structure >= 0 else fe.structure
                    start = end = None
                    if hw is not None and len(loc) == 2:  # (x / W, y / H) as in Apple-Gold
                        ends = cells_from_embedding(fe.episode.embeddings[[0, -1]][:, loc], *hw)
                        start, end = tuple(ends[0].tolist()), tuple(ends[1].tolist())
                    gold = env.golds[i][k] if k < len(env.golds[i]) else None
                    per[i].append(
                        (fe.env_return, fe.success_ratio, int(sid), len(fe.episode.actions),
                         start, gold, None if gold is None or end is None
                         else bool(tuple(gold) == end), fe.structure)
                    )  # fmt: skip
        if self.net is not None:
            self.net.clear_demo_cache()
        rows = [r for p in per for r in p]
        cols = list(zip(*rows, strict=True))
        known = all(r[4] is not None and r[5] is not None for r in rows)
        return EvalResult(
            returns=np.asarray(cols[0], dtype=np.float64),
            success_ratio=np.asarray(cols[1], dtype=np.float64),
            structure=np.asarray(cols[2], dtype=np.int64),
            lengths=np.asarray(cols[3], dtype=np.int64),
            start_cells=np.asarray(cols[4], dtype=np.int64).reshape(-1, 2) if known else None,
            gold_cells=np.asarray(cols[5], dtype=np.int64).reshape(-1, 2) if known else None,
            gold=np.asarray(cols[6], dtype=bool) if known else None,
            local_structure=np.asarray(cols[7], dtype=np.int64),
        )

    # ------------------------------------------------------------------ persistence

    def checkpoint(self) -> Checkpoint:
        """Everything needed to continue this agent exactly (see hdtsil.state.checkpoint)."""
        state = {
            "collector": self.collector.state_dict(),
            "buffer": self.buffer.state_dict(),
            "learner": self.learner.state_dict(),
            "window": self.window.state_dict(),
        }
        if self.members is not None:
            state["members"] = self.members.state_dict()
        if self.zero_shot is not None:
            state["zero_shot"] = self.zero_shot.state_dict()
        return Checkpoint(
            config=to_dict(self.config),
            counters={"env_steps": self.env_steps, "updates": self.updates},
            policy=self.net.state_dict() if self.net is not None else {},
            optimizer=self.optimizer.state_dict() if self.optimizer is not None else {},
            state=state,
            extra={"elapsed": self.elapsed},
        )

    def _restore(self, ckpt: Checkpoint) -> None:
        state = ckpt.state
        if self.net is not None:
            self.net.load_state_dict(ckpt.policy)
        if self.optimizer is not None:
            self.optimizer.load_state_dict(ckpt.optimizer)
        self.buffer.load_state_dict(state["buffer"])  # the collector and learner hold it
        self.collector.load_state_dict(state["collector"])
        self.learner.load_state_dict(state["learner"])
        self.window.load_state_dict(state["window"])
        if self.members is not None:
            self.members.load_state_dict(state["members"])
        if self.zero_shot is not None and "zero_shot" in state:
            self.zero_shot.load_state_dict(state["zero_shot"])
        self.env_steps = int(ckpt.counters["env_steps"])
        self.updates = int(ckpt.counters["updates"])
        self.elapsed = float(ckpt.extra.get("elapsed", 0.0))

    def __repr__(self) -> str:
        return (
            f"FlatDTSIL(task={self.config.task!r}, algo={self.algo.name!r}, "
            f"seed={self.config.seed}, env_steps={self.env_steps})"
        )

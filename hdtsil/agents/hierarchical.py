"""HierarchicalDTSIL: DTSIL's hierarchical multi-task agent on suites of mazes (Appendix C.9), a
configuration of the shared collector (two-level controller, goal source, sub-goal reward) and
learner (two PPO levels, the relabelled supervised objective); docs/hierarchy.md::

    from hdtsil import HierarchicalDTSIL
    agent = HierarchicalDTSIL("train12", seed=0, total_steps=3_000_000)
    agent.train(run_dir="runs/h")                 # the shared run driver: metrics, checkpoints
    result = agent.evaluate(100, task="test6")     # zero-shot on the 6 unseen structures
    agent.save("agent.pt"); agent = HierarchicalDTSIL.load("agent.pt")
    pi = agent.policy(); pi.reset(obs, info); action = pi.act(obs, info)  # your own loop
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Sequence
from dataclasses import replace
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
from hdtsil.agents.flat import _GoldAtStart, _resolve_config
from hdtsil.agents.learner import HIGH, LOW, EpisodeWindow, Learner, PPOLevel, SubgoalImitation
from hdtsil.buffer import TrajectoryBuffer
from hdtsil.collect.build import (
    build_goal_learner,
    build_hierarchy_collector,
    build_hierarchy_parts,
    build_levels,
    level_modules,
)
from hdtsil.collect.collector import Collector
from hdtsil.collect.hierarchy import OwnGoal, from_two_level_state
from hdtsil.collect.policy import LoopPolicy
from hdtsil.collect.remote import RemoteCollector
from hdtsil.collect.subgoals import SubgoalGeometry, cells_from_embedding
from hdtsil.config import ConfigError, RunConfig, component_seeds, to_dict
from hdtsil.config.algos import algo_spec
from hdtsil.learn.ppo import make_optimizer
from hdtsil.nets.hier import COND_DIM, Level
from hdtsil.state.checkpoint import Checkpoint
from hdtsil.state.metrics import Metrics
from tasks.apple_gold import maze_suite

NAN = float("nan")

CHECKPOINT_FILE = driver.CHECKPOINT_FILE
BUFFER_FILE = driver.BUFFER_FILE


class ZeroShotResult(NamedTuple):
    """Episodes of :meth:`HierarchicalDTSIL.evaluate`, in env order."""

    returns: np.ndarray
    """(k,) environment returns."""
    structure: np.ndarray
    """(k,) global structure id of each episode."""
    lengths: np.ndarray
    """(k,) episode lengths."""
    gold: np.ndarray
    """(k,) bool the episode ended on the gold."""
    start_cells: np.ndarray
    """(k, 2) start (row, col)."""
    gold_cells: np.ndarray
    """(k, 2) the episode's gold (row, col), as the env reports it (``info["gold_cell"]``,
    read by the evaluation for scoring, never by the agent)."""
    local_structure: np.ndarray
    """(k,) index of the structure in the evaluated task's list."""
    goal_cells: np.ndarray | None = None
    """(k, 2) the long-term goal the agent pursued (own: its goal network's choice)."""
    goal_reached: np.ndarray | None = None
    """(k,) bool the episode reached that goal."""

    def per_structure(self) -> dict[int, np.ndarray]:
        """Returns grouped by structure id."""
        return {int(s): self.returns[self.structure == s] for s in np.unique(self.structure)}


MEMORY_POINTS = (0, 10, 30, 100)
"""Memory episodes before which :meth:`HierarchicalDTSIL.evaluate_memory` measures, by default
(those up to its ``memory``, and ``memory``)."""


def memory_points(memory: int) -> list[int]:
    """The default points of a memory of ``memory`` episodes: :data:`MEMORY_POINTS` up to it,
    and ``memory`` itself."""
    return sorted({p for p in MEMORY_POINTS if p <= memory} | {int(memory)})


class MemoryResult(NamedTuple):
    """:meth:`HierarchicalDTSIL.evaluate_memory`'s measurements."""

    points: tuple[int, ...]
    """Memory episodes on each structure before each measurement."""
    reports: tuple[ZeroShotResult, ...]
    """Per point, its exploitation episodes on every structure (``local_structure``: the
    structure's index in the task)."""
    cells: np.ndarray
    """(points, structures) cells in each structure's buffer at each point."""
    memory_gold: np.ndarray
    """(structures,) fraction of the memory episodes on each structure that ended on the gold
    (as the env reports it, read for the record, never by the agent); NaN without any."""
    buffers: tuple[Any, ...]
    """Each structure's buffer after its memory episodes (never shared between structures)."""


class _ShapeChecked:
    """A :class:`LoopPolicy` that refuses frames of another shape than the agent's."""

    def __init__(self, pi: LoopPolicy, shape: tuple[int, ...]) -> None:
        self.pi = pi
        self.shape = shape

    def _check(self, obs: Any) -> None:
        got = tuple(np.shape(obs))
        if got != self.shape:
            raise ValueError(
                f"policy: observations of shape {got}, the agent sees {self.shape} (make the env "
                "with obs_type='rgb' and the run's rgb_scale)"
            )

    def reset(self, obs: Any, info: dict[str, Any]) -> None:
        self._check(obs)
        self.pi.reset(obs, info)

    def act(self, obs: Any, info: dict[str, Any]) -> Any:
        self._check(obs)
        return self.pi.act(obs, info)


class _Level(NamedTuple):
    name: str
    net: Level
    opt: torch.optim.Optimizer


class HierarchicalDTSIL(AgentBase):
    """The two-level DTSIL agent on a suite of maze structures (module docstring).

    Args:
        task: a task with structures (``train12``), a :class:`tasks.TaskSpec` or its name.
        config: a :class:`RunConfig` (its ``agent.algo`` must be ``hdtsil``); default: the
            family defaults for ``hdtsil`` (:func:`tasks.default_config`).
        algo: ``"hdtsil"`` or None.
        seed, total_steps: override the config's.
    """

    def __init__(
        self,
        task: Any = "train12",
        config: RunConfig | None = None,
        algo: str | None = None,
        seed: int | None = None,
        total_steps: int | None = None,
    ) -> None:
        self.task = tasks.resolve(task)
        if algo not in (None, "hdtsil"):
            raise ConfigError(f"HierarchicalDTSIL trains algo 'hdtsil', not {algo!r}")
        cfg = _resolve_config(
            self.task, config, "hdtsil" if config is None else None, seed, total_steps
        )
        if "obs_type" not in cfg.task_options:  # recorded: the agent observes the map image
            cfg = replace(cfg, task_options={**cfg.task_options, "obs_type": "rgb"})
        self.config = cfg
        a = cfg.agent
        if a.algo != "hdtsil":
            raise ConfigError(f"HierarchicalDTSIL needs agent.algo 'hdtsil', got {a.algo!r}")
        self.structures = tuple(self.task.structures)
        self.structure_ids = tuple(getattr(self.task, "structure_ids", ()) or ())
        if not self.structures or len(self.structure_ids) != len(self.structures):
            raise ConfigError(
                f"HierarchicalDTSIL needs a task of maze structures with ids (train12), "
                f"task {self.task.name!r} has none"
            )
        spec = self.task.embedding_for(cfg.task_options)
        self.spec = spec
        if not a.buffer.group_dims or max(a.buffer.group_dims) >= spec.dim:
            raise ConfigError(
                f"HierarchicalDTSIL groups the buffer by structure: agent.buffer.group_dims "
                f"must name the structure id's dimension of the {spec.dim}-dim embedding, got "
                f"{a.buffer.group_dims}"
            )
        runtime.configure(cfg.torch_threads, cfg.tune_allocator)
        self.device = torch.device(cfg.device)
        self.seeds = seeds = component_seeds(cfg.seed)
        h = a.hier
        colors = dict(self.task.map_colors)
        if "wall" not in colors:
            raise ConfigError(
                f"HierarchicalDTSIL reads the walls off the map: task {self.task.name!r} "
                "declares no wall colour (TaskSpec.map_colors)"
            )
        if not a.buffer.store_obs:
            raise ConfigError(
                "HierarchicalDTSIL learns from the frames of its episodes: agent.buffer.store_obs "
                "must be true"
            )
        self.height, self.width = self.structures[0].shape
        self.geometry = SubgoalGeometry.for_structures(self.structures, h.horizon, colors["wall"])
        # With collector workers the learner's process steps no env: one env gives the spaces.
        env = self._make_env(self.task, 1 if cfg.collectors else a.num_envs)
        self.obs_shape = tuple(env.single_observation_space.shape)
        high, low = build_levels(
            env, self.geometry, h, seeds.policy_init, dict(self.task.map_colors), self.device
        )
        self.high = _Level(HIGH, high, make_optimizer(high, a.ppo))
        self.low = _Level(LOW, low, make_optimizer(low, a.ppo))
        self.goal_learner = build_goal_learner(self.geometry, h, seeds.policy_init + 2, self.device)
        """The goal network and what it learns from: the own long-term goal (evaluation)."""
        self.goal_never_trained = False
        """Restored from a checkpoint written before the goal network existed."""
        self.buffer = TrajectoryBuffer(spec, a.buffer, seed=seeds.buffer)
        self._seed_from_config()
        self.collector: Collector | RemoteCollector
        if cfg.collectors:
            close = getattr(env, "close", None)
            if callable(close):
                close()
            self.collector = RemoteCollector(self.task, cfg, self.buffer, level_modules(high, low))
        else:
            self.collector = self._make_collector(env, self.buffer, seeds.env, learn=True)
        self.imitation = SubgoalImitation(self.geometry, h.sl_samples)
        self.learner = Learner(
            [
                PPOLevel(LOW, low, self.low.opt, "rollout", f"{LOW} PPO loss"),
                PPOLevel(HIGH, high, self.high.opt, "decisions", f"{HIGH} PPO loss"),
            ],
            a,
            algo_spec("hdtsil"),
            self.buffer,
            seeds.ppo,
            seeds.sl,
            self.imitation,
        )
        self.window = EpisodeWindow(cfg.window)
        self.structure_windows = {sid: deque(maxlen=cfg.window) for sid in self.structure_ids}
        self.env_steps = 0
        self.updates = 0
        self.elapsed = 0.0
        self.zero_shot = PeriodicZeroShot(h.eval_every, h.eval_task, h.eval_episodes)
        """The periodic evaluation on ``hier.eval_task`` (val6), with the run's own goal."""
        self.history: list[Metrics] = []
        self.extra_columns: tuple[str, ...] = (
            "subgoal_success", "goal_success", "high_decisions", "high_policy_loss",
            "high_value_loss", "high_entropy", "high_sl_accuracy", "high_sl_loss",
            "goal_net_loss", "goal_net_episodes",
            *(f"return_s{sid:02d}" for sid in self.structure_ids), *ZERO_SHOT_COLUMNS,
        )  # fmt: skip
        """Metric columns beyond the core ones (sl_accuracy etc. are the low level's)."""

    # ------------------------------------------------------------------ wiring

    def _options(self, task: Any) -> dict[str, Any]:
        opts = dict(task.env_options(self.config.task_options))
        if opts.setdefault("obs_type", "rgb") != "rgb":
            raise ConfigError(
                "HierarchicalDTSIL observes the map image: task.obs_type must be 'rgb', got "
                f"{opts['obs_type']!r}"
            )
        return opts

    def _make_env(self, task: Any, num_envs: int, **extra: Any) -> Any:
        """A vector env of ``task`` with the run's options (and ``extra`` env options)."""
        return task.make_vector_env(num_envs, **self._options(task), **extra)

    def _make_collector(
        self,
        env: Any,
        buffer: TrajectoryBuffer | None,
        seed: int,
        learn: bool,
        deterministic: bool | str = False,
        goal: str | None = None,
    ) -> Collector:
        a = self.config.agent
        goal = self._goal_mode(goal) if buffer is None else "own"
        return build_hierarchy_collector(
            env,
            self.spec,
            self.geometry,
            self.high.net,
            self.low.net,
            buffer,
            a.hier,
            num_steps=a.rollout_steps,
            record_obs=learn and a.buffer.store_obs,
            learn=learn,
            seed=seed,
            colors=dict(self.task.map_colors),
            deterministic=deterministic,
            goal=goal,
            picker=self.own_goal() if buffer is None and goal == "own" else None,
        )

    def _goal_mode(self, goal: str | None) -> str:
        goal = self.config.agent.hier.goal if goal is None else goal
        if goal not in ("own", "given"):
            raise ValueError(f"goal must be 'own' or 'given', got {goal!r}")
        if goal == "own" and self.goal_never_trained:
            raise ValueError(
                f"goal='own': this agent, trained {self.env_steps} steps, has no goal network (a "
                "checkpoint written before the own-goal agent); evaluate it with goal='given' "
                "(navigation with a given goal)"
            )
        return goal

    def own_goal(self) -> OwnGoal:
        """The own long-term goal: the goal network's best-scored reachable cell."""
        return OwnGoal(self.goal_learner.scores, self.geometry)

    def _learn_goals(self, episodes: Sequence[Any]) -> tuple[float, int]:
        """The goal network learns from the finished episodes (first frame, end cell,
        return); returns its loss and the episodes it holds."""
        eps = [fe for fe in episodes if fe.episode.obs is not None and len(fe.episode.actions)]
        if eps:
            first = np.stack([fe.episode.obs[0] for fe in eps])
            last = np.stack([fe.episode.embeddings[-1] for fe in eps])
            ends = cells_from_embedding(last, self.height, self.width)
            self.goal_learner.add(first, ends, np.array([fe.env_return for fe in eps]))
        st = self.goal_learner.update()
        return st.loss, st.samples

    # ------------------------------------------------------------------ training

    def iterate(self) -> Metrics:
        """One collect-then-update iteration; returns its metrics row."""
        t0 = time.perf_counter()
        res = self.collector.collect(self.progress)
        stats = self.learner.update(res)
        goal_loss, goal_eps = self._learn_goals(res.episodes)
        low, high = stats.levels[LOW], stats.levels[HIGH]
        for fe in res.episodes:
            sid = self.structure_ids[fe.structure]
            self.structure_windows[sid].append(fe.env_return)
        self.window.add(res.episodes)
        self.env_steps += res.steps
        self.updates += 1
        dec = res.decisions
        extra: dict[str, float] = {
            "subgoal_success": dec.subgoals_reached / dec.subgoals if dec.subgoals else NAN,
            "goal_success": self.window.avg_success,
            "high_decisions": len(dec.actions),
            "high_policy_loss": high.policy_loss,
            "high_value_loss": high.value_loss,
            "high_entropy": high.entropy,
            "high_sl_accuracy": high.sl_accuracy,
            "high_sl_loss": high.sl_loss,
            "goal_net_loss": goal_loss,
            "goal_net_episodes": goal_eps,
        }
        for sid, w in self.structure_windows.items():
            extra[f"return_s{sid:02d}"] = float(np.mean(w)) if w else NAN
        if self.zero_shot.due(self.env_steps):
            extra.update(self._periodic_eval())
        dt = time.perf_counter() - t0
        self.elapsed += dt
        buf = self.buffer.stats()
        w = self.window
        m = Metrics(
            env_steps=self.env_steps,
            updates=self.updates,
            episodes=w.episodes,
            time_s=self.elapsed,
            steps_per_s=res.steps / dt if dt > 0 else NAN,
            avg_reward=w.avg_return,
            avg_exploit_reward=w.avg_exploit_return,
            best_reward=w.best_return,
            num_cells=int(buf.num_cells),
            success_ratio=w.avg_success,
            exploit_prob=float(self.config.agent.buffer.schedule(self.progress)),
            sl_accuracy=low.sl_accuracy,
            sl_loss=low.sl_loss,
            sl_updates=int(low.sl_updates + high.sl_updates),
            policy_loss=low.policy_loss,
            value_loss=low.value_loss,
            entropy=low.entropy,
            approx_kl=low.approx_kl,
            clip_frac=low.clip_frac,
            sil_loss=NAN,
            buffer_bytes=int(self.buffer.nbytes),
            extra=extra,
        )
        self.history.append(m)
        return m

    def sl_samples(self, demos: Sequence[Any]) -> dict[str, np.ndarray]:
        """The supervised targets of C.9 from stored trajectories
        (:meth:`hdtsil.agents.learner.SubgoalImitation.samples`)."""
        return self.imitation.samples(demos)

    # ------------------------------------------------------------------ acting, evaluation

    def act(
        self,
        obs: np.ndarray,
        cells: np.ndarray,
        targets: np.ndarray,
        level: str = "low",
        mask: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> np.ndarray:
        """Actions of one level for B worlds: ``obs`` (B, H*s, W*s, 3) map images, ``cells``
        (B, 2) the agents' cells, ``targets`` (B, 2) the sub-goals (``level="low"``: moves) or
        the long-term goals (``level="high"``: window actions; ``mask`` (B, W2), the valid
        window cells, default ``agent.geometry.window_mask(obs, cells)``, read off the maps).
        One decision of one level; :meth:`policy` runs both in a loop.
        """
        b = len(cells)
        cond = np.empty((b, COND_DIM), dtype=np.float32)
        cond[:, 0:2], cond[:, 2:4], cond[:, 4] = cells, targets, 1.0
        if level == "low":
            return self.low.net.act(obs, cond, None, deterministic=deterministic).action.numpy()
        if level == "high":
            if mask is None:
                mask = self.geometry.window_mask(np.asarray(obs), np.asarray(cells))
            return self.high.net.act(obs, cond, mask, deterministic=deterministic).action.numpy()
        raise ValueError(f"act: level must be 'low' or 'high', got {level!r}")

    def evaluate(
        self,
        num_episodes: int = 60,
        task: Any = None,
        seed: int = 1_000_003,
        greedy: bool | str = False,
        structures: Sequence[Any] | None = None,
        goal: str | None = None,
    ) -> ZeroShotResult:
        """Zero-shot episodes: the buffer is neither read nor written, the networks are not
        updated.

        ``goal``: the long-term goal of every episode, default ``hier.goal``: ``"own"`` (the
        goal network's best-scored reachable cell of the episode's first frame) or
        ``"given"`` (the gold's cell the observation shows: navigation with a given goal).
        ``task``: default ``hier.eval_task`` (val6); any maze task with the same map size and
        actions (``train12`` too). Every env runs the same number of episodes. ``greedy``:
        ``True`` / ``"both"``: both levels take their most probable action (training samples);
        ``"low"`` / ``"high"``: only that level does. The gold's cell of each episode, for
        scoring, is the env's ``info["gold_cell"]``, recorded beside the agent's loop.
        """
        if num_episodes < 1:
            raise ValueError(f"evaluate: num_episodes must be >= 1, got {num_episodes}")
        goal = self._goal_mode(goal)
        task = tasks.resolve(self.config.agent.hier.eval_task if task is None else task)
        structs = tuple(task.structures)
        if not structs or structs[0].shape != (self.height, self.width):
            raise ValueError(
                f"evaluate: task {task.name!r} is not a suite of {self.height}x{self.width} mazes"
            )
        num_envs, per_env = eval_envs(num_episodes, self.config.agent.num_envs)
        # the structures in turn: N * M episodes are N per structure (evaluation_env_options)
        env = _GoldAtStart(self._make_env(task, num_envs, **evaluation_env_options(task)))
        col = self._make_collector(env, None, seed, learn=False, deterministic=greedy,
                                   goal=goal)  # fmt: skip
        ids = tuple(getattr(task, "structure_ids", ()) or range(len(structs)))
        return self._run_episodes(env, col, per_env, ids)

    def _run_episodes(
        self, env: _GoldAtStart, col: Collector, per_env: int, ids: Sequence[int]
    ) -> ZeroShotResult:
        """``per_env`` episodes of every env of ``env`` by the collector ``col`` (the first
        ones each env finishes); ``ids``: the global ids of the task's structures."""
        num_envs = env.num_envs
        per: list[list[tuple[Any, ...]]] = [[] for _ in range(num_envs)]
        done_per_env = [0] * num_envs
        while any(len(p) < per_env for p in per):
            res = col.collect(1.0)
            for fe in res.episodes:
                i = fe.env_id
                k = done_per_env[i]
                done_per_env[i] += 1
                if len(per[i]) < per_env:
                    ep = fe.episode
                    ends = cells_from_embedding(ep.embeddings[[0, -1]], self.height, self.width)
                    gold = np.asarray(env.golds[i][k], dtype=np.int64)
                    per[i].append((
                        fe.env_return, ids[fe.structure], len(ep.actions),
                        bool((ends[1] == gold).all()), ends[0], gold, fe.structure, fe.goal,
                        bool(fe.success_ratio == 1.0),
                    ))  # fmt: skip
        rows = [r for p in per for r in p]
        c = list(zip(*rows, strict=True))
        return ZeroShotResult(
            returns=np.asarray(c[0], dtype=np.float64),
            structure=np.asarray(c[1], dtype=np.int64),
            lengths=np.asarray(c[2], dtype=np.int64),
            gold=np.asarray(c[3], dtype=bool),
            start_cells=np.asarray(c[4], dtype=np.int64).reshape(-1, 2),
            gold_cells=np.asarray(c[5], dtype=np.int64).reshape(-1, 2),
            local_structure=np.asarray(c[6], dtype=np.int64),
            goal_cells=np.asarray(c[7], dtype=np.int64).reshape(-1, 2),
            goal_reached=np.asarray(c[8], dtype=bool),
        )

    def evaluate_memory(
        self,
        memory: int = 100,
        episodes: int = 10,
        points: Sequence[int] | None = None,
        task: Any = None,
        seed: int = 1_000_003,
        greedy: bool | str = False,
    ) -> MemoryResult:
        """Zero-shot with a test-time memory (DTSIL's way to meet a new maze; beyond the
        paper): the networks frozen, a fresh buffer for every structure of ``task``, and
        ``memory`` episodes on it, one after another, each with a long-term goal drawn from
        that buffer by Alg. 2 (the exploitation schedule at progress i / ``memory`` for the
        i-th episode; while the buffer holds nothing, the own goal) and stored in it by Alg. 3.

        Before episode ``p`` of every point ``p`` of ``points`` (default 0, 10, 30, 100 up to
        ``memory``, and ``memory``) it runs ``episodes`` exploitation episodes per structure
        (the goal the end cell of the buffer's best entry, Alg. 2 with p = 1; at point 0 the
        own goal), which the buffer does not keep, acting by ``greedy`` as :meth:`evaluate`'s.
        The memory episodes sample both levels. No structure's buffer sees another's episodes,
        and the training buffer is neither read nor written.

        Seeds: the exploitation envs of every point are seeded ``seed + i`` (the same starts
        and golds at each point); structure k's memory env ``seed + num_envs + k``.
        """
        if memory < 0 or episodes < 1:
            raise ValueError(
                f"evaluate_memory: memory must be >= 0 and episodes >= 1, got {memory}, {episodes}"
            )
        self._goal_mode("own")  # the goal while the memory is empty: the goal network's
        pts = memory_points(memory) if points is None else sorted({int(p) for p in points})
        if not pts or pts[0] < 0 or pts[-1] > memory:
            raise ValueError(f"evaluate_memory: points must lie in 0..{memory}, got {points}")
        task = tasks.resolve(self.config.agent.hier.eval_task if task is None else task)
        structs = tuple(task.structures)
        if not structs or structs[0].shape != (self.height, self.width):
            raise ValueError(
                f"evaluate_memory: task {task.name!r} is not a suite of {self.height}x"
                f"{self.width} mazes"
            )
        a = self.config.agent
        ids = tuple(getattr(task, "structure_ids", ()) or range(len(structs)))
        num_envs, per_env = eval_envs(episodes, a.num_envs)
        buf_cfg = replace(a.buffer, store_obs=False)  # goals need end cells and returns only
        reports: list[list[ZeroShotResult]] = [[] for _ in pts]
        cells = np.zeros((len(pts), len(structs)), dtype=np.int64)
        gold = np.zeros(len(structs))
        buffers = []
        for k, (st, sid) in enumerate(zip(structs, ids, strict=True)):
            sub = maze_suite(f"{task.name}:{st.name}", (st,), first_id=int(sid))
            buffer = TrajectoryBuffer(self.spec, buf_cfg, seed=seed + num_envs + k)
            mem_env = _GoldAtStart(self._make_env(sub, 1))
            mem = self._memory_collector(buffer, seed + a.num_envs + k, True, False, None, mem_env)
            done = found = 0
            for j, p in enumerate(pts):
                while done < p:
                    res = mem.collect(done / memory)  # one step: episodes end one at a time
                    for fe in res.episodes:
                        end = cells_from_embedding(
                            fe.episode.embeddings[-1], self.height, self.width
                        )
                        found += int((end == mem_env.golds[0][done]).all())
                        done += 1
                cells[j, k] = len(buffer)
                rng = buffer.rng_state()
                env = _GoldAtStart(self._make_env(sub, num_envs))
                col = self._memory_collector(buffer, seed, False, greedy, 1.0, env)
                part = self._run_episodes(env, col, per_env, (int(sid),))
                buffer.reseed(rng)  # the exploitation episodes leave the memory as it was
                reports[j].append(part._replace(local_structure=np.full(episodes, k)))
            gold[k] = found / memory if memory else float("nan")
            buffers.append(buffer)
        fields = ZeroShotResult._fields
        joined = tuple(
            ZeroShotResult(*(np.concatenate([getattr(r, f) for r in rs]) for f in fields))
            for rs in reports
        )
        return MemoryResult(tuple(pts), joined, cells, gold, tuple(buffers))

    def _memory_collector(
        self,
        buffer: TrajectoryBuffer,
        seed: int,
        keep: bool,
        greedy: bool | str,
        exploit_prob: float | None,
        env: Any,
    ) -> Collector:
        """A collector of ``evaluate_memory``: goals from ``buffer`` (mode ``memory``), its
        episodes kept in it (``keep``, one step per collect) or not (the exploitation)."""
        a = self.config.agent
        return build_hierarchy_collector(
            env, self.spec, self.geometry, self.high.net, self.low.net, buffer, a.hier,
            num_steps=1 if keep else a.rollout_steps, record_obs=False, learn=False, seed=seed,
            colors=dict(self.task.map_colors), deterministic=greedy, goal="memory",
            picker=self.own_goal(), exploit_prob=exploit_prob, keep_episodes=keep,
        )  # fmt: skip

    def policy(
        self, goal: str | None = None, greedy: bool | str = "high", seed: int = 0
    ) -> LoopPolicy:
        """The agent acting in a user's own loop over one env of an Apple-Gold maze
        (``gymnasium.make("hdtsil/AppleGold-v0", structures=..., obs_type="rgb")``, the
        run's ``rgb_scale``): ``pi.reset(obs, info)`` at an episode's start, ``pi.act(obs,
        info)`` before every step. It keeps the sub-goal timing, the long-term goal
        (``goal``, as :meth:`evaluate`'s) and the masks itself, from the observation and
        ``info["embedding"]`` alone. ``greedy``: as :meth:`evaluate`'s (default: the high
        level's most probable sub-goal, the low level sampling); ``seed``: its samplers."""
        goal = self._goal_mode(goal)
        space = self._make_env(self.task, 1).single_observation_space
        controller, source = build_hierarchy_parts(
            1, space, self.geometry, self.high.net, self.low.net, None, self.config.agent.hier,
            learn=False, seed=int(seed), colors=dict(self.task.map_colors),
            deterministic=greedy, goal=goal,
            picker=self.own_goal() if goal == "own" else None,
        )  # fmt: skip
        return _ShapeChecked(LoopPolicy(controller, source, obs_input=True), tuple(space.shape))

    def _periodic_eval(self) -> dict[str, float]:
        """The periodic zero-shot evaluation, now (its metrics columns)."""
        return self.zero_shot.run(self._zero_shot_episodes, self.env_steps, self.updates)

    def _zero_shot_episodes(self, episodes: int, task: Any, seed: int) -> ZeroShotResult:
        h = self.config.agent.hier
        return self.evaluate(episodes, task=task, seed=seed, greedy=h.eval_greedy, goal=h.goal)

    # ------------------------------------------------------------------ persistence

    def checkpoint(self) -> Checkpoint:
        """Everything needed to continue this agent exactly."""
        state = {
            "collector": self.collector.state_dict(),
            "buffer": self.buffer.state_dict(),
            "learner": self.learner.state_dict(),
            "window": self.window.state_dict(),
            "structure_windows": {int(k): list(v) for k, v in self.structure_windows.items()},
            **self.zero_shot.state_dict(),  # next_eval: inf without periodic evaluation
        }
        state["goal_learner"] = self.goal_learner.state_dict()
        policy = {f"high.{k}": v for k, v in self.high.net.state_dict().items()}
        policy.update({f"low.{k}": v for k, v in self.low.net.state_dict().items()})
        policy.update({f"goal.{k}": v for k, v in self.goal_learner.net.state_dict().items()})
        return Checkpoint(
            config=to_dict(self.config),
            counters={"env_steps": self.env_steps, "updates": self.updates},
            policy=policy,
            optimizer={"high": self.high.opt.state_dict(), "low": self.low.opt.state_dict()},
            state=state,
            extra={"elapsed": self.elapsed},
        )

    def _restore(self, ckpt: Checkpoint) -> None:
        state = ckpt.state
        for name, level in (("high", self.high), ("low", self.low)):
            pre = f"{name}."
            level.net.load_state_dict(
                {k[len(pre) :]: v for k, v in ckpt.policy.items() if k.startswith(pre)}
            )
            level.opt.load_state_dict(ckpt.optimizer[name])
        if "goal_learner" in state:  # else written before the goal network: it never learned
            pre = "goal."
            self.goal_learner.net.load_state_dict(
                {k[len(pre) :]: v for k, v in ckpt.policy.items() if k.startswith(pre)}
            )
            self.goal_learner.load_state_dict(state["goal_learner"])
        else:
            self.goal_never_trained = int(ckpt.counters["env_steps"]) > 0
        self.buffer.load_state_dict(state["buffer"])  # the collector and goal source hold it
        collector = state["collector"]
        if "cells" in collector:  # written by the former two-level collector (in process)
            collector = from_two_level_state(collector, self.geometry.num_actions)
        self.collector.load_state_dict(collector)
        learner = state.get("learner")
        if learner is None:  # written before the one learner: the agent held its streams
            acc = state["sl_accuracy"]
            learner = {
                "ppo_rng": state["ppo_rng"], "sl_rng": state["sl_rng"],
                "sl_accuracy": {HIGH: acc["high"], LOW: acc["low"]}, "sil_buffer": None,
            }  # fmt: skip
        self.learner.load_state_dict(learner)
        self.window.load_state_dict(state["window"])
        for k, v in state["structure_windows"].items():
            self.structure_windows[int(k)] = deque((float(x) for x in v), maxlen=self.config.window)
        self.zero_shot.load_state_dict(state)
        self.env_steps = int(ckpt.counters["env_steps"])
        self.updates = int(ckpt.counters["updates"])
        self.elapsed = float(ckpt.extra.get("elapsed", 0.0))

    def __repr__(self) -> str:
        return (
            f"HierarchicalDTSIL(task={self.config.task!r}, seed={self.config.seed}, "
            f"env_steps={self.env_steps})"
        )

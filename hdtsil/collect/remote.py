"""Collector workers feeding one learner (``RunConfig.collectors = K``), for both agents: Ray
actors (the ``dist`` extra) or the same workers in this process (``collector_backend =
"inline"``). A :class:`CollectorWorker` owns its share of the envs, copies of the networks, a
replica of the buffer and a collector over them; :class:`RemoteCollector` stands where the
agent's collector stands. The design, its guarantees (Ray == inline, exact resume) and the
policy lag are in docs/training.md ("Collector workers").
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from hdtsil.buffer import Episode, TrajectoryBuffer
from hdtsil.collect.build import (
    build_collector,
    build_hierarchy_collector,
    build_levels,
    build_policy,
    collector_options,
    level_modules,
    make_follower,
)
from hdtsil.collect.collector import CollectResult, FinishedEpisode, Rollout
from hdtsil.collect.control import CellCounter, CountBonusReward
from hdtsil.collect.hierarchy import Decisions
from hdtsil.collect.subgoals import SubgoalGeometry
from hdtsil.config import ConfigError, RunConfig, component_seeds
from hdtsil.config.algos import algo_spec
from hdtsil.runtime import configure, init_ray


class CollectorWorkerDied(RuntimeError):
    """A collector worker's process ended (killed, out of memory, its node lost) while the
    learner waited on it. ``worker`` is its index; the run driver restarts the workers from
    the run's last checkpoint (``RunConfig.collector_restarts``) or stops naming it."""

    def __init__(self, worker: int, cause: str) -> None:
        super().__init__(f"collector worker {worker} died ({cause})")
        self.worker = int(worker)
        self.cause = cause


_ENV_AXIS = {"h0": 0, "last_values": 0}
"""Rollout fields whose env axis is 0 (every other field is time-major, env axis 1)."""


def merge_rollouts(rollouts: Sequence[Rollout]) -> Rollout:
    """One rollout of the envs of several, concatenated along the env axis in the given order."""
    out: dict[str, Any] = {}
    for name in Rollout._fields:
        parts = [getattr(r, name) for r in rollouts]
        missing = [p is None for p in parts]
        if any(missing) and not all(missing):
            raise ValueError(f"merge_rollouts: field {name} is None in some rollouts only")
        if all(missing):
            out[name] = None
        elif isinstance(parts[0], torch.Tensor):
            out[name] = torch.cat(parts, dim=_ENV_AXIS.get(name, 1))
        else:
            out[name] = np.concatenate(parts, axis=_ENV_AXIS.get(name, 1))
    return Rollout(**out)


def merge_decisions(parts: Sequence[Decisions], envs_per_worker: int) -> Decisions:
    """The high level's decisions of several workers, in worker order, their worlds numbered
    as in the learner's env axis (worker w's world i is ``w * envs_per_worker + i``)."""
    out: dict[str, Any] = {}
    for name in Decisions._fields:
        values = [getattr(d, name) for d in parts]
        if name in ("subgoals", "subgoals_reached"):
            out[name] = int(sum(values))
        elif name == "env":
            out[name] = np.concatenate([v + w * envs_per_worker for w, v in enumerate(values)])
        else:
            out[name] = np.concatenate(values)
    return Decisions(**out)


def worker_seeds(seed: int, index: int) -> tuple[int, int, int]:
    """(action, explore, demo sampling) seeds of worker ``index`` of a run seeded ``seed``."""
    s = np.random.SeedSequence([int(seed), int(index), 0xC011EC7]).generate_state(3)
    return int(s[0]), int(s[1]), int(s[2])


def replica_state(buffer: TrajectoryBuffer) -> dict[str, Any]:
    """The state a worker's replica starts from: ``buffer`` without its observations."""
    rep = buffer.copy()
    rep.drop_observations()
    return rep.state_dict()


class CollectorWorker:
    """One worker's envs, network copies, buffer replica and collector (docs/training.md):
    the flat agent's policy and demo follower, or the hierarchy's two levels and goal source.

    Args:
        task: the run's task (a :class:`tasks.TaskSpec`).
        config: the run's config.
        index: this worker's index w in 0 .. ``config.collectors`` - 1.
        buffer_state: :func:`replica_state` of the learner's buffer.
    """

    def __init__(
        self, task: Any, config: RunConfig, index: int, buffer_state: dict[str, Any]
    ) -> None:
        configure(1, config.tune_allocator)  # one CPU per worker
        a = config.agent
        self.index = int(index)
        self.num_envs = n = a.num_envs // config.collectors
        self.algo = algo = algo_spec(a.algo)
        seeds = component_seeds(config.seed)
        action_seed, explore_seed, self.buffer_seed = worker_seeds(config.seed, index)
        spec = task.embedding_for(config.task_options)
        env = task.make_vector_env(n, **task.env_options(config.task_options))
        self.buffer = TrajectoryBuffer(spec, a.buffer, seed=self.buffer_seed)
        self._load_replica(buffer_state, None)
        env_seed = seeds.env + self.index * n  # env i of the run gets seeds.env + i
        self.policy: torch.nn.Module | None = None
        if algo.agent == "hierarchical":
            geometry = SubgoalGeometry.for_structures(
                tuple(task.structures), a.hier.horizon, dict(task.map_colors)["wall"]
            )
            high, low = build_levels(
                env, geometry, a.hier, seeds.policy_init, dict(task.map_colors)
            )
            self.policy = level_modules(high, low)
            self.policy.requires_grad_(False)
            self.collector = build_hierarchy_collector(
                env, spec, geometry, high, low, self.buffer, a.hier, num_steps=a.rollout_steps,
                record_obs=a.buffer.store_obs, learn=True, seed=env_seed,
                colors=dict(task.map_colors), torch_seed=action_seed, random_seed=explore_seed,
            )  # fmt: skip
        else:
            if algo.learns:
                self.policy = build_policy(spec, env, a, algo, seeds.policy_init)
                self.policy.requires_grad_(False)
            follower = make_follower(task, spec, a, n) if algo.uses_demo else None
            self.collector = build_collector(
                env,
                spec,
                algo,
                self.buffer,
                self.policy,
                follower,
                env_seed=env_seed,
                action_seed=action_seed,
                random_seed=explore_seed,
                **collector_options(task, a, algo),
            )
        self.collector.sinks = []  # finished episodes go to the learner
        reward = self.collector.reward
        self.counts = isinstance(reward, CountBonusReward)
        if self.counts:
            reward.track_fresh()

    def _load_replica(self, buffer_state: dict[str, Any], rng_state: Any) -> None:
        self.buffer.load_state_dict(buffer_state)
        self.buffer.reseed(self.buffer_seed if rng_state is None else rng_state)

    def spaces(self) -> tuple[Any, Any]:
        """(single observation space, single action space) of the worker's envs."""
        env = self.collector.env
        return env.single_observation_space, env.single_action_space

    def collect(
        self,
        weights: dict[str, torch.Tensor] | None,
        episodes: Sequence[Episode],
        progress: float,
        counts: dict[str, Any] | None,
    ) -> tuple[CollectResult, dict[str, Any] | None]:
        """Apply the learner's last episodes to the replica, take its weights (and visit
        counts), collect one rollout; returns it with the visits made in it (the methods with
        a count bonus: PPO+EXP, DTSIL+EXP)."""
        self.apply(episodes)
        if weights is not None and self.policy is not None:
            self.policy.load_state_dict(weights)
        reward = self.collector.reward
        if counts is not None and self.counts:
            reward.load_state_dict(counts)
        result = self.collector.collect(progress)
        fresh = reward.take_fresh() if self.counts else None
        return result, fresh

    def apply(self, episodes: Sequence[Episode]) -> None:
        """Apply the learner's last episodes to the replica now (before inspecting it)."""
        self.buffer.add_episodes(episodes)

    def replica_entries(self) -> list[Any]:
        """The replica's entries in stored order (for tests)."""
        return list(self.buffer.entries("stored"))

    def state_dict(self) -> dict[str, Any]:
        """The collector's state and the replica's sampling generator (plain data)."""
        return {
            "collector": self.collector.state_dict(),
            "buffer_rng": self.buffer.rng_state(),
        }

    def load_state_dict(self, state: dict[str, Any], buffer_state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`, the replica rebuilt from ``buffer_state``."""
        self._load_replica(buffer_state, state["buffer_rng"])
        self.collector.load_state_dict(state["collector"])


class _InlineWorkers:
    """The workers as objects of this process, called in turn."""

    def __init__(self) -> None:
        self.workers: list[CollectorWorker] = []

    def start(self, args: Sequence[tuple[Any, ...]]) -> None:
        self.workers = [CollectorWorker(*a) for a in args]

    def shared(self, obj: Any) -> Any:
        return obj

    def call(self, method: str, args: Sequence[tuple[Any, ...]]) -> list[Any]:
        return [getattr(w, method)(*a) for w, a in zip(self.workers, args, strict=True)]

    def submit(self, method: str, args: Sequence[tuple[Any, ...]]) -> Any:
        """Start a call on every worker; :meth:`wait` returns its results (inline: it runs
        now, with the arguments as they are now, which is what a remote call sees too)."""
        return self.call(method, args)

    def wait(self, handle: Any) -> list[Any]:
        return handle

    def close(self) -> None:
        self.workers = []


class _RayWorkers:
    """The workers as Ray actors of one CPU each (a local Ray unless an address is given)."""

    def __init__(self, num_workers: int, address: str | None) -> None:
        try:
            self.ray = init_ray(address, max(num_workers, os.cpu_count() or 1))
        except ImportError:
            raise ConfigError(
                "collectors with collector_backend='ray' need Ray: pip install -e '.[dist]' "
                "(or set collector_backend=inline)"
            ) from None
        self.workers: list[Any] = []

    def start(self, args: Sequence[tuple[Any, ...]]) -> None:
        actor = self.ray.remote(num_cpus=1, max_restarts=0)(CollectorWorker)
        self.workers = [actor.remote(*a) for a in args]

    def shared(self, obj: Any) -> Any:
        return self.ray.put(obj)

    def call(self, method: str, args: Sequence[tuple[Any, ...]]) -> list[Any]:
        return self.wait(self.submit(method, args))

    def submit(self, method: str, args: Sequence[tuple[Any, ...]]) -> Any:
        return [getattr(w, method).remote(*a) for w, a in zip(self.workers, args, strict=True)]

    def wait(self, handle: Any) -> list[Any]:
        """Every worker's result, in worker order; a dead worker raises
        :class:`CollectorWorkerDied` naming it (an exception raised inside a worker's method
        propagates as itself)."""
        actor_error = self.ray.exceptions.RayActorError  # ActorDiedError and its kin
        out = []
        for w, ref in enumerate(handle):
            try:
                out.append(self.ray.get(ref))
            except actor_error as exc:
                first = str(exc).strip().splitlines()
                raise CollectorWorkerDied(
                    w, f"{type(exc).__name__}: {first[0] if first else ''}"
                ) from None
        return out

    def close(self) -> None:
        for w in self.workers:
            with contextlib.suppress(Exception):  # a dead actor is killed already
                self.ray.kill(w)
        self.workers = []


class RemoteCollector:
    """Stands where a :class:`hdtsil.collect.collector.Collector` stands in an agent:
    :meth:`collect`, ``action_space``, :meth:`state_dict` / :meth:`load_state_dict`, with the
    envs stepped by ``config.collectors`` workers (docs/training.md).

    Args:
        task: the run's task.
        config: the run's config (``collectors`` >= 1).
        buffer: the learner's trajectory buffer; finished episodes are added to it.
        policy: the learner's networks (the flat agent's policy; the hierarchy's
            :func:`~hdtsil.collect.build.level_modules`; None for a method that does not
            learn): their weights go to the workers with every rollout request.
    """

    def __init__(
        self,
        task: Any,
        config: RunConfig,
        buffer: TrajectoryBuffer,
        policy: torch.nn.Module | None,
    ) -> None:
        if config.collectors < 1:
            raise ValueError(f"RemoteCollector: config.collectors is {config.collectors}")
        self.config = config
        self.buffer = buffer
        self.policy = policy
        self.num_workers = k = config.collectors
        self.num_envs = config.agent.num_envs
        self.envs_per_worker = self.num_envs // k
        if config.collector_backend == "inline":
            self.workers: _InlineWorkers | _RayWorkers = _InlineWorkers()
        else:
            self.workers = _RayWorkers(k, config.ray_address)
        # task, config and the replica's first state are sent once for all workers
        self.task = task
        self._start()
        self.observation_space, self.action_space = self.workers.call("spaces", [()] * k)[0]
        self.counter: CellCounter | None = None
        """The learner's visit counts (methods with a count bonus): every worker's summed."""
        if algo_spec(config.agent.algo).count_bonus:
            self.counter = CellCounter(buffer.spec.dim)
        self.overlap = bool(config.collector_overlap)
        self._pending: list[Episode] = []
        """Episodes the learner's buffer has and the replicas do not yet."""
        self._inflight: Any = None
        """The backend's handle of the rollout requested and not yet received."""
        self._ready: list[Any] | None = None
        """Every worker's (CollectResult, visits) received and not yet returned (overlap)."""

    def _start(self) -> None:
        """Start the K workers: task and config sent once for all, the replica of the buffer
        as it is now."""
        k = self.num_workers
        shared = (self.task, self.config, replica_state(self.buffer))
        t, c, state = (self.workers.shared(x) for x in shared)
        self.workers.start([(t, c, w, state) for w in range(k)])

    def restart(self) -> None:
        """Replace every worker by a new one (after one died): the old ones are stopped, a
        rollout in flight is dropped. The new workers hold the start state of a run; the
        caller restores them from a checkpoint (:meth:`load_state_dict`) before collecting."""
        self.close()
        self._pending = []
        self._ready = None
        self._start()

    def collect(self, progress: float = 0.0) -> CollectResult:
        """One rollout of every worker, merged; its finished episodes into the buffer. With
        overlap: the rollout collected ahead (the first call collects one), and the request
        for the next is sent before returning."""
        if self._ready is None:
            if self._inflight is None:
                self._submit(progress)
            self._drain()
        outs, self._ready = self._ready, None
        episodes: list[FinishedEpisode] = []
        for w, (res, fresh) in enumerate(outs):
            off = w * self.envs_per_worker
            episodes.extend(fe._replace(env_id=fe.env_id + off) for fe in res.episodes)
            if self.counter is not None and fresh is not None:
                self.counter.add(fresh)
        self.buffer.add_episodes(fe.episode for fe in episodes)
        self._pending = [
            Episode(fe.episode.embeddings, fe.episode.actions, fe.episode.rewards)
            for fe in episodes
        ]
        rollouts = [res.rollout for res, _ in outs]
        rollout = None if rollouts[0] is None else merge_rollouts(rollouts)
        parts = [res.decisions for res, _ in outs]
        decisions = None if parts[0] is None else merge_decisions(parts, self.envs_per_worker)
        steps = sum(res.steps for res, _ in outs)
        if self.overlap:  # the progress this rollout ahead will be learned at
            total = self.config.total_steps
            self._submit(min(progress + steps / total, 1.0) if total > 0 else 1.0)
        return CollectResult(rollout, episodes, steps, decisions)

    def _submit(self, progress: float) -> None:
        """Send every worker the request for its next rollout: the learner's weights now, the
        episodes the replicas lack, the visit counts."""
        weights = None
        if self.policy is not None:
            weights = self.workers.shared(
                {name: t.detach().cpu() for name, t in self.policy.state_dict().items()}
            )
        pending = self.workers.shared(self._pending)
        self._pending = []
        counts = None if self.counter is None else self.workers.shared(self.counter.state_dict())
        args = [(weights, pending, float(progress), counts)] * self.num_workers
        self._inflight = self.workers.submit("collect", args)

    def _drain(self) -> None:
        """Wait for the rollout in flight, keeping it for the next :meth:`collect`."""
        if self._inflight is not None:
            self._ready = self.workers.wait(self._inflight)
            self._inflight = None

    def replica_entries(self) -> list[list[Any]]:
        """Every worker's replica entries in stored order (for tests); the pending episodes
        are applied to the replicas first (with overlap, after the rollout in flight)."""
        self._drain()
        if self._pending:
            self.workers.call("apply", [(self._pending,)] * self.num_workers)
            self._pending = []
        return self.workers.call("replica_entries", [()] * self.num_workers)

    def state_dict(self) -> dict[str, Any]:
        """Every worker's state, the learner-side visit counts and (overlap) the rollout
        collected ahead, waited for first (plain data)."""
        self._drain()
        ready = None
        if self._ready is not None:
            ready = [{"result": _result_state(res), "visits": v} for res, v in self._ready]
        return {
            "workers": self.workers.call("state_dict", [()] * self.num_workers),
            "counter": None if self.counter is None else self.counter.state_dict(),
            "ready": ready,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`; the replicas are rebuilt from the learner's buffer,
        which must be restored first."""
        workers = state["workers"]
        if len(workers) != self.num_workers:
            raise ValueError(
                f"RemoteCollector: the state holds {len(workers)} workers, this run has "
                f"{self.num_workers}"
            )
        buf = self.workers.shared(replica_state(self.buffer))
        self.workers.call("load_state_dict", [(w, buf) for w in workers])
        if self.counter is not None:
            self.counter.load_state_dict(state["counter"])
        self._pending = []
        self._inflight = None
        ready = state.get("ready")
        if ready is not None and len(ready) != self.num_workers:
            raise ValueError(
                f"RemoteCollector: the state's rollout ahead has {len(ready)} workers, this "
                f"run has {self.num_workers}"
            )
        self._ready = None
        if ready is not None:
            self._ready = [(_result_from_state(r["result"]), r["visits"]) for r in ready]

    def close(self) -> None:
        """Stop the workers (a rollout in flight is dropped)."""
        self._inflight = None
        self.workers.close()


def _result_state(res: CollectResult) -> dict[str, Any]:
    """A worker's :class:`CollectResult` as plain data (a checkpoint's rollout ahead)."""
    episodes = []
    for fe in res.episodes:
        ep = fe.episode
        d = fe._asdict()
        d["episode"] = {
            "embeddings": ep.embeddings, "actions": ep.actions, "rewards": ep.rewards,
            "obs": ep.obs,
        }  # fmt: skip
        episodes.append(d)
    rollout = None if res.rollout is None else res.rollout._asdict()
    decisions = None if res.decisions is None else res.decisions._asdict()
    return {
        "rollout": rollout, "episodes": episodes, "steps": int(res.steps),
        "decisions": decisions,
    }  # fmt: skip


def _result_from_state(state: dict[str, Any]) -> CollectResult:
    """Inverse of :func:`_result_state`."""
    episodes = []
    for d in state["episodes"]:
        d = dict(d)
        d["episode"] = Episode(**d["episode"])
        episodes.append(FinishedEpisode(**d))
    rollout = None if state["rollout"] is None else Rollout(**state["rollout"])
    decisions = state.get("decisions")
    decisions = None if decisions is None else Decisions(**decisions)
    return CollectResult(rollout, episodes, int(state["steps"]), decisions)

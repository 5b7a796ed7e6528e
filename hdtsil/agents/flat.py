"""FlatDTSIL: the flat agent of the paper (Alg. 1), and every baseline as a configuration of it.

::

    from hdtsil import FlatDTSIL
    agent = FlatDTSIL("apple_gold", seed=0, total_steps=200_000)  # Table-1 defaults, 200k horizon
    history = agent.train()                            # to total_steps; hdtsil.log.Metrics rows
    agent.save("agent.pt"); agent = FlatDTSIL.load("agent.pt")
    ppo = FlatDTSIL("apple_gold", algo="ppo")         # a baseline: same loop, other switches

One iteration: the :class:`~hdtsil.collector.Collector` steps all environments for
``ppo.num_steps`` steps (demonstrations from the buffer, imitation reward, every finished
episode into the buffer), then the :class:`~hdtsil.agents.loop.Learner` updates the policy
(PPO, then SL or SIL as the method asks).

The horizon of the explore/exploit schedule (Alg. 2: p rises with training progress
``env_steps / total_steps``) is ``config.total_steps``: set it with ``total_steps=`` (or in the
config) to the length of the run; the default config's 10M steps are the paper's. A
``train(steps)`` whose target passes it extends it to the target, as ``--resume --steps``
does; a shorter ``train(steps)`` is a chunk of the planned run.

Given a run directory, :meth:`FlatDTSIL.train` writes ``config.json``, appends to
``metrics.csv`` every ``log_every`` iterations and writes ``checkpoint.pt`` (and the buffer)
every ``checkpoint_every`` steps and when it stops, so a run continues exactly where it stopped
(:meth:`FlatDTSIL.resume`). Checkpoints are taken only at iteration boundaries: Ctrl-C
finishes the current iteration, saves, then raises KeyboardInterrupt; any other exception saves
nothing (the last good checkpoint stays).
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from types import FrameType, TracebackType
from typing import NamedTuple

import numpy as np
import torch

import tasks.registry as registry
from hdtsil import runtime
from hdtsil.agents.baselines import AlgoSpec, algo_spec
from hdtsil.agents.loop import EpisodeWindow, Learner, LearnStats
from hdtsil.buffer import TrajectoryBuffer
from hdtsil.checkpoint import (
    Checkpoint,
    CheckpointError,
    clone_state,
    dumps_state,
    load_checkpoint,
    loads_state,
    save_checkpoint,
)
from hdtsil.collector import Collector
from hdtsil.config import (
    AgentConfig,
    ConfigError,
    RunConfig,
    component_seeds,
    default_config,
    from_dict,
    save_json,
    to_dict,
)
from hdtsil.fileio import atomic_write_text
from hdtsil.imitation import DemoFollower, atari_reward, identity
from hdtsil.log import Metrics, MetricsLogger, Progress
from hdtsil.nets import TrajectoryPolicy
from hdtsil.ppo import make_optimizer
from hdtsil.sil import SILBuffer

CHECKPOINT_FILE = "checkpoint.pt"
CONFIG_FILE = "config.json"
BUFFER_FILE = "buffer"

_REWARD_FNS = {"identity": identity, "atari": atari_reward}


class EvalResult(NamedTuple):
    """Episodes run by :meth:`FlatDTSIL.evaluate`."""

    returns: np.ndarray
    """(k,) environment returns."""
    success_ratio: np.ndarray
    """(k,) fraction of the demonstration followed (NaN where it was empty)."""


class _StopRequest:
    """Turns Ctrl-C (SIGINT) during :meth:`FlatDTSIL.train` into a request to stop at the next
    iteration boundary, so that the checkpoint written then is a whole iteration's state.

    The first SIGINT sets :attr:`requested`; a second one raises KeyboardInterrupt at once (no
    checkpoint: the last good one is kept). The handler is installed only in the main thread
    (the only one Python delivers signals to) and the previous one is restored on exit.
    """

    def __init__(self) -> None:
        self.requested = False
        self._installed = False
        self._previous: Callable[[int, FrameType | None], object] | int | None = None

    def __enter__(self) -> _StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
            self._installed = True
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(
            "interrupt: finishing this iteration, then saving and stopping (Ctrl-C again to "
            "abort without saving)",
            file=sys.stderr,
        )

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._installed:
            previous = self._previous if self._previous is not None else signal.SIG_DFL
            signal.signal(signal.SIGINT, previous)
            self._installed = False


def _resolve_config(
    task: str,
    config: RunConfig | AgentConfig | None,
    algo: str | None,
    seed: int | None,
    total_steps: int | None = None,
) -> RunConfig:
    spec = registry.get(task)
    if config is None:
        cfg = default_config(task, algo or "dtsil", family=spec.family)
    elif isinstance(config, AgentConfig):
        cfg = RunConfig(task=task, agent=config)
    elif isinstance(config, RunConfig):
        if config.task != task:
            raise ConfigError(f"RunConfig.task is {config.task!r} but the agent's task is {task!r}")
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
    return cfg


class FlatDTSIL:
    """DTSIL (or a baseline, by ``config.agent.algo``) on one task, with its own components.

    Args:
        task: a task name from the registry (``tasks.registry.names()``).
        config: a :class:`RunConfig` or :class:`AgentConfig`; default: the Table-1 defaults of
            the task's family (:func:`hdtsil.config.default_config`) for ``algo``.
        algo: method when ``config`` is not given (dtsil, ppo, ppo_exp, ppo_sil, dtra).
        seed: overrides ``config.seed``.
        total_steps: overrides ``config.total_steps``, the length of the run and the horizon
            of the explore/exploit schedule (p reaches 1 at 87.5 % of it with the Apple-Gold
            defaults); the default config's 10M suits the paper's runs, not a short one.
    """

    def __init__(
        self,
        task: str = "apple_gold",
        config: RunConfig | AgentConfig | None = None,
        algo: str | None = None,
        seed: int | None = None,
        total_steps: int | None = None,
    ) -> None:
        self.config = cfg = _resolve_config(task, config, algo, seed, total_steps)
        self.task = registry.get(cfg.task)
        self.algo: AlgoSpec = algo_spec(cfg.agent.algo)
        a = cfg.agent
        runtime.configure(cfg.torch_threads, cfg.tune_allocator)
        self.seeds = seeds = component_seeds(cfg.seed)
        spec = self.task.embedding_spec
        self.spec = spec
        env = self.task.make_vector_env(a.num_envs)
        obs_space = env.single_observation_space
        obs_shape = None if a.net.encoder == "none" else tuple(obs_space.shape)

        self.buffer = TrajectoryBuffer(spec, a.buffer, seed=seeds.buffer)
        follower = None
        if self.algo.uses_demo:
            im = a.imitation
            follower = DemoFollower(
                spec,
                a.num_envs,
                part_len=im.part_len,
                lookahead=im.lookahead,
                r_im=im.r_im,
                reward_fn=_REWARD_FNS[im.reward_fn],
                switch_margin=im.switch_margin,
            )
        self.policy: TrajectoryPolicy | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        sil_buffer = None
        if self.algo.learns:
            net = replace(a.net, use_demo=self.algo.policy_sees_demo)
            self.policy = TrajectoryPolicy(
                spec.dim,
                env.single_action_space,
                obs_shape=obs_shape,
                config=net,
                seed=seeds.policy_init,
            )
            self.optimizer = make_optimizer(self.policy, a.ppo)
            if self.algo.sil:
                sil_buffer = SILBuffer(
                    a.sil,
                    spec.dim,
                    action_shape=self.policy.action_shape,
                    obs_shape=obs_shape,
                    hidden_size=self.policy.hidden_size,
                    seed=seeds.sil,
                    obs_dtype=obs_space.dtype,
                )
        self.collector = Collector(
            env,
            spec,
            self.algo,
            self.buffer,
            self.policy,
            follower,
            num_steps=a.rollout_steps,
            count_coef=a.exploration.coef,
            record_obs=obs_shape is not None,
            env_seed=seeds.env,
            action_seed=seeds.action,
            random_seed=seeds.explore,
        )
        self.learner = Learner(
            self.policy,
            self.optimizer,
            a,
            self.algo,
            self.buffer,
            seeds.ppo,
            seeds.sl,
            sil_buffer,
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

    # ------------------------------------------------------------------ training

    @property
    def progress(self) -> float:
        """Fraction of ``config.total_steps`` done (drives the exploitation schedule), <= 1."""
        total = self.config.total_steps
        return min(self.env_steps / total, 1.0) if total > 0 else 1.0

    def iterate(self) -> Metrics:
        """One collect-then-update iteration; returns its metrics row."""
        t0 = time.perf_counter()
        result = self.collector.collect(self.progress)
        stats = self.learner.update(result)  # NO_LEARNING for an agent that does not learn
        self.window.add(result.episodes)
        self.env_steps += result.steps
        self.updates += 1
        dt = time.perf_counter() - t0
        self.elapsed += dt
        m = self._metrics(stats, result.steps / dt if dt > 0 else math.nan)
        self.history.append(m)
        return m

    def _exploit_prob(self) -> float:
        """p = schedule(progress) of the buffer config (Alg. 2)."""
        return float(self.config.agent.buffer.schedule(self.progress))

    def _metrics(self, s: LearnStats, sps: float) -> Metrics:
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
        )

    def train(
        self,
        steps: int | None = None,
        run_dir: str | os.PathLike[str] | None = None,
        progress: bool | None = None,
        callback: Callable[[Metrics], None] | None = None,
    ) -> list[Metrics]:
        """Train for ``steps`` more environment steps (default: up to ``config.total_steps``).

        The exploitation schedule's horizon is ``config.total_steps`` (set it when building
        the agent, ``total_steps=``). When ``env_steps + steps`` passes it, it is first raised
        to that target, as ``--resume --steps`` does, and the run's config.json records it; a
        smaller ``steps`` trains a chunk of the planned run and leaves the horizon alone.

        Whole iterations only: training stops at the first iteration boundary at or past the
        target. With ``run_dir``, writes config, metrics, checkpoints and buffer there (see
        the module docstring); checkpoints are written at iteration boundaries only: every
        ``checkpoint_every`` steps and when training stops. Ctrl-C (SIGINT, main thread) lets
        the current iteration finish, writes the checkpoint and then raises
        KeyboardInterrupt (a second Ctrl-C aborts at once without saving). Any other
        exception, raised mid-iteration or not, writes nothing, so the last good checkpoint
        stays, and propagates. ``progress`` shows a bar (default: the config's ``progress``
        when a run directory is given, else off). Returns this call's metrics.
        """
        cfg = self.config
        target = cfg.total_steps if steps is None else self.env_steps + int(steps)
        if target > cfg.total_steps:
            self.config = cfg = replace(cfg, total_steps=target)
        out = Path(run_dir) if run_dir is not None else None
        logger = None
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            atomic_write_text(out / CONFIG_FILE, save_json(cfg))
            logger = MetricsLogger(
                out,
                tensorboard=cfg.tensorboard,
                resume_steps=self.env_steps if self.env_steps > 0 else None,
            )
        show = (cfg.progress and out is not None) if progress is None else progress
        batch = self.config.agent.batch_size
        end = self.env_steps + max(math.ceil((target - self.env_steps) / batch), 0) * batch
        bar = Progress(total=end, initial=self.env_steps, enabled=show)
        rows: list[Metrics] = []
        last_ckpt = self.env_steps
        stop = _StopRequest()
        try:
            with stop:
                while self.env_steps < target and not stop.requested:
                    m = self.iterate()
                    rows.append(m)
                    if self.updates % cfg.log_every == 0:
                        if logger is not None:
                            logger.log(m)
                        bar.update(m)
                    if callback is not None:
                        callback(m)
                    if out is not None and self.env_steps - last_ckpt >= cfg.checkpoint_every:
                        self.save_run(out)
                        last_ckpt = self.env_steps
                # Only reached at an iteration boundary (target reached or Ctrl-C requested):
                # an exception skips this, and the last checkpoint on disk is kept.
                if out is not None and self.env_steps != last_ckpt:
                    self.save_run(out)
        finally:
            bar.close()
            if logger is not None:
                logger.close()
        if stop.requested:
            raise KeyboardInterrupt(f"training stopped by Ctrl-C at {self.env_steps} steps")
        return rows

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
        if self.policy is None:
            raise RuntimeError(f"algo {self.algo.name} has no policy to act with")
        emb = np.asarray(embedding, dtype=np.float32)
        if emb.ndim == 1:
            emb = emb[None]
        b = emb.shape[0]
        h = self.policy.initial_state(b) if state is None else state
        if self.algo.policy_sees_demo and demo is None:
            m1 = self.config.agent.imitation.part_len + 1
            demo = np.zeros((b, m1, self.spec.dim), dtype=np.float32)
            demo_mask = np.zeros((b, m1), dtype=bool)
        if not self.algo.policy_sees_demo:
            demo = demo_mask = None
        reset = np.zeros(b, dtype=bool) if reset is None else np.asarray(reset, dtype=bool)
        use_obs = None if self.config.agent.net.encoder == "none" else obs
        out = self.policy.act(
            use_obs,
            emb,
            demo,
            demo_mask,
            reset,
            h,
            generator=generator,
            deterministic=deterministic,
        )
        return out.action.numpy(), out.h

    def evaluate(
        self, num_episodes: int = 32, exploit: bool = True, seed: int = 1_000_003
    ) -> EvalResult:
        """Run episodes in a fresh vector env on copies of the buffer and generators.

        With ``exploit``, every episode follows an exploitation demonstration (the buffer's
        schedule at progress 1); otherwise demonstrations are sampled at the current
        progress. Training state is left untouched.
        """
        a = self.config.agent
        if self.policy is not None:
            self.policy.clear_demo_cache()
        env = self.task.make_vector_env(a.num_envs)
        follower = clone_state(self.collector.follower)
        buffer = clone_state(self.buffer)
        col = Collector(
            env,
            self.spec,
            self.algo,
            buffer,
            self.policy,
            follower,
            num_steps=a.rollout_steps,
            count_coef=0.0,
            record_obs=self.collector.record_obs,
            env_seed=seed,
            action_seed=seed + 1,
            random_seed=seed + 2,
        )
        returns: list[float] = []
        success: list[float] = []
        prog = 1.0 if exploit else self.progress
        col.resample_demos(prog)
        while len(returns) < num_episodes:
            res = col.collect(prog)
            returns.extend(fe.env_return for fe in res.episodes)
            success.extend(fe.success_ratio for fe in res.episodes)
        if self.policy is not None:
            self.policy.clear_demo_cache()
        return EvalResult(np.asarray(returns[:num_episodes]), np.asarray(success[:num_episodes]))

    # ------------------------------------------------------------------ persistence

    def checkpoint(self) -> Checkpoint:
        """Everything needed to continue this agent exactly (see hdtsil.checkpoint)."""
        state = {
            "collector": self.collector.state_dict(),
            "buffer": self.buffer,
            "learner": self.learner.state_dict(),
            "window": self.window,
        }
        return Checkpoint(
            config=to_dict(self.config),
            counters={"env_steps": self.env_steps, "updates": self.updates},
            policy=self.policy.state_dict() if self.policy is not None else {},
            optimizer=self.optimizer.state_dict() if self.optimizer is not None else {},
            state=dumps_state(state),
            extra={"elapsed": self.elapsed},
        )

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write a checkpoint file atomically."""
        save_checkpoint(path, self.checkpoint())

    def save_run(self, run_dir: str | os.PathLike[str]) -> None:
        """Checkpoint and buffer into a run directory."""
        run_dir = Path(run_dir)
        self.save(run_dir / CHECKPOINT_FILE)
        self.buffer.save(run_dir / BUFFER_FILE)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> FlatDTSIL:
        """Rebuild an agent from a checkpoint file (or a run directory holding one)."""
        path = Path(path)
        if path.is_dir():
            path = path / CHECKPOINT_FILE
        ckpt = load_checkpoint(path)
        cfg = from_dict(RunConfig, ckpt.config)
        agent = cls(cfg.task, cfg)
        try:
            agent._restore(ckpt)
        except CheckpointError:
            raise
        except Exception as exc:  # unpickling or loading state written by other code
            raise CheckpointError(
                f"{path}: cannot restore its state ({type(exc).__name__}: {exc}); was it "
                "written by an incompatible version of hdtsil?"
            ) from exc
        return agent

    def _restore(self, ckpt: Checkpoint) -> None:
        state = loads_state(ckpt.state)
        if self.policy is not None:
            self.policy.load_state_dict(ckpt.policy)
        if self.optimizer is not None:
            self.optimizer.load_state_dict(ckpt.optimizer)
        self.buffer = state["buffer"]
        self.collector.load_state_dict(state["collector"])
        self.collector.buffer = self.buffer
        self.learner.buffer = self.buffer
        self.learner.load_state_dict(state["learner"])
        self.window = state["window"]
        self.env_steps = int(ckpt.counters["env_steps"])
        self.updates = int(ckpt.counters["updates"])
        self.elapsed = float(ckpt.extra.get("elapsed", 0.0))

    @classmethod
    def resume(cls, run_dir: str | os.PathLike[str], total_steps: int | None = None) -> FlatDTSIL:
        """The agent of a run directory, ready to continue (optionally to a new total)."""
        agent = cls.load(Path(run_dir) / CHECKPOINT_FILE)
        if total_steps is not None and total_steps != agent.config.total_steps:
            agent.config = replace(agent.config, total_steps=int(total_steps))
        return agent

    def __repr__(self) -> str:
        return (
            f"FlatDTSIL(task={self.config.task!r}, algo={self.algo.name!r}, "
            f"seed={self.config.seed}, env_steps={self.env_steps})"
        )

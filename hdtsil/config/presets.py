"""A task's default run config: the presets its family registered with it, or generic ones.

The presets themselves live with their family (``tasks/apple_gold.py``, ...: the
``TaskSpec.presets`` field); docs/tasks.md lists them.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from hdtsil.config.algos import ALGOS, uses_demo
from hdtsil.config.schema import AgentConfig, ConfigError, RunConfig


def generic_agent_config(algo: str) -> AgentConfig:
    """The agent of a task whose family gives no presets: the schema's defaults, the network
    conditioned on the demonstration when ``algo`` is demo-conditioned."""
    cfg = AgentConfig(algo=algo)  # type: ignore[arg-type]
    return replace(cfg, net=replace(cfg.net, use_demo=uses_demo(algo)))


def default_config_for(task: Any, algo: str | None = None) -> RunConfig:
    """The default run config of a task object (a ``tasks.TaskSpec``) for ``algo`` (None:
    the task's ``default_algo``): its family's presets (``task.presets``; the generic agent
    when it has none), ``ppo.bootstrap_truncated`` the negation of its
    ``time_limit_terminal``, and its training horizon when it declares one
    (``default_steps``). A name is resolved by ``tasks.default_config``."""
    algo = algo or task.default_algo
    if algo not in ALGOS:
        raise ConfigError(f"AgentConfig.algo must be one of {ALGOS}, got {algo!r}")
    presets = task.presets
    agent = generic_agent_config(algo) if presets is None else presets(algo)
    ppo = replace(agent.ppo, bootstrap_truncated=not task.time_limit_terminal)
    cfg = RunConfig(task=task.name, agent=replace(agent, ppo=ppo))
    steps = task.default_steps
    return replace(cfg, total_steps=int(steps)) if steps else cfg

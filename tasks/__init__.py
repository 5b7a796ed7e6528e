"""Environments and named task suites: what an agent trains on.

``tasks.get("train12").make_vector_env(32)`` builds a task's vector env; ``tasks.names()`` lists
the registered tasks; ``tasks.register(TaskSpec(...))`` adds one. Importing this package also
registers the gymnasium ids ``hdtsil/AppleGold-v0`` and ``hdtsil/DeepSea-v0``.

Multi-agent views (PettingZoo ``ParallelEnv``): ``tasks.make_multiagent("hdtsil_hierarchy_v0",
task="train12")`` is the hierarchy's manager/worker process (:mod:`tasks.hierarchy_env`,
needs the ``pettingzoo`` package); ``tasks.MULTIAGENT_ENVS`` lists them.
"""

from collections.abc import Callable
from typing import Any

from tasks.apple_gold import AppleGoldEnv, AppleGoldVectorEnv
from tasks.deep_sea import DeepSeaEnv, DeepSeaVectorEnv
from tasks.registry import (
    REGISTRY,
    Registry,
    TaskOption,
    TaskOptionError,
    TaskSpec,
    UnknownTaskError,
    get,
    names,
    register,
)

MULTIAGENT_ENVS: dict[str, str] = {"hdtsil_hierarchy_v0": "tasks.hierarchy_env:make"}
"""Registered multi-agent environments: name -> ``module:constructor``."""


def make_multiagent(name: str, **kwargs: Any) -> Any:
    """Build the registered multi-agent env ``name`` (its module is imported only then)."""
    try:
        target = MULTIAGENT_ENVS[name]
    except KeyError:
        known = ", ".join(sorted(MULTIAGENT_ENVS))
        raise UnknownTaskError(f"unknown multi-agent env {name!r}; known: {known}") from None
    import importlib

    module, attr = target.split(":")
    ctor: Callable[..., Any] = getattr(importlib.import_module(module), attr)
    return ctor(**kwargs)


__all__ = [
    "MULTIAGENT_ENVS",
    "REGISTRY",
    "AppleGoldEnv",
    "AppleGoldVectorEnv",
    "DeepSeaEnv",
    "DeepSeaVectorEnv",
    "Registry",
    "TaskOption",
    "TaskOptionError",
    "TaskSpec",
    "UnknownTaskError",
    "get",
    "make_multiagent",
    "names",
    "register",
]

"""Environments and named task suites: what an agent trains on.

``tasks.resolve("train12").make_vector_env(32)`` builds a task's vector env,
``tasks.default_config("train12")`` its default run config, ``tasks.names()`` lists the
tasks. Each module of :data:`FAMILIES` registers its tasks (and gymnasium ids) on import;
``tasks.make_multiagent`` builds the PettingZoo views. Adding a family: docs/tasks.md.
"""

import importlib
from collections.abc import Callable
from typing import Any

from tasks.registry import (
    REGISTRY,
    Presets,
    Registry,
    RewardFn,
    TaskOption,
    TaskOptionError,
    TaskSpec,
    UnknownTaskError,
    default_config,
    get,
    names,
    register,
    resolve,
)

FAMILIES: tuple[str, ...] = (
    "tasks.apple_gold",  # apple_gold, apple_gold_fixed, train12, test6, val6
    "tasks.deep_sea",  # deepsea10, deepsea30
    "tasks.point_maze",  # pointmaze1, pointmaze2 (their envs need the mujoco extra)
    "tasks.atari",  # montezuma, pitfall, venture and their -sticky variants (the atari extra)
    "tasks.navigation",  # navigation (its envs need the navigation extra: MiniWorld, EGL)
    "tasks.bin_picking",  # bin_picking (its envs need the robots extra: robosuite)
)
"""The task family modules, imported here: each registers its tasks, presets included (a new
family adds its line; docs/tasks.md)."""
for _family in FAMILIES:
    importlib.import_module(_family)

from tasks.apple_gold import AppleGoldEnv, AppleGoldVectorEnv  # noqa: E402
from tasks.deep_sea import DeepSeaEnv, DeepSeaVectorEnv  # noqa: E402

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
    "FAMILIES",
    "MULTIAGENT_ENVS",
    "REGISTRY",
    "AppleGoldEnv",
    "AppleGoldVectorEnv",
    "DeepSeaEnv",
    "DeepSeaVectorEnv",
    "Presets",
    "Registry",
    "RewardFn",
    "TaskOption",
    "TaskOptionError",
    "TaskSpec",
    "UnknownTaskError",
    "default_config",
    "get",
    "make_multiagent",
    "names",
    "register",
    "resolve",
]

"""Environments and named task suites: what an agent trains on.

``tasks.get("train12").make_vector_env(32)`` builds a task's vector env; ``tasks.names()`` lists
the registered tasks; ``tasks.register(TaskSpec(...))`` adds one. Importing this package also
registers the gymnasium ids ``hdtsil/AppleGold-v0`` and ``hdtsil/DeepSea-v0``.
"""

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

__all__ = [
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
    "names",
    "register",
]

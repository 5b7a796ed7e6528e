"""Pieces shared by the native numpy vector envs (Apple-Gold, Deep Sea)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding

from hdtsil.state.check import check_stamp, checked_arrays, new_generator, stamp


def reseed_sub_envs(
    rngs: list[np.random.Generator] | None,
    seed: int | Sequence[int | None] | None,
    num_envs: int,
) -> tuple[list[np.random.Generator], Sequence[int]]:
    """The sub-envs' generators after ``reset(seed=...)``, and which of them are new.

    An int seeds sub-env i with ``seed + i``; a sequence gives one seed per sub-env; ``None``
    (or a None entry) continues the sub-env's generator (a fresh random one on the first
    reset, when ``rngs`` is None).
    """
    n = num_envs
    if seed is None:
        seeds: list[int | None] = [None] * n
    elif isinstance(seed, int | np.integer):
        seeds = [int(seed) + i for i in range(n)]
    else:
        seeds = list(seed)
        if len(seeds) != n:
            raise ValueError(f"reset: got {len(seeds)} seeds for {n} envs")
    if rngs is None:
        return [seeding.np_random(s)[0] for s in seeds], range(n)
    fresh = [i for i, s in enumerate(seeds) if s is not None]
    for i in fresh:
        rngs[i] = seeding.np_random(seeds[i])[0]
    return rngs, fresh


def vector_env_state(
    env: object, kind: str, version: int, config: dict[str, Any], arrays: Sequence[str]
) -> dict[str, Any]:
    """A native vector env's checkpoint state as plain data: its kind and layout version, the
    constructor arguments that fix its layout (``config``), each sub-env generator's state and
    copies of the named array attributes."""
    rngs = env._rngs
    return stamp(
        kind,
        version,
        config=dict(config),
        rngs=None if rngs is None else [r.bit_generator.state for r in rngs],
        arrays={name: np.array(getattr(env, name), copy=True) for name in arrays},
        started=bool(env._started),
    )


def load_vector_env_state(
    env: object,
    state: Any,
    kind: str,
    version: int,
    config: dict[str, Any],
    arrays: Sequence[str],
) -> None:
    """Restore :func:`vector_env_state` into ``env``, built with the same ``config``; every
    check is made before anything is changed (a ValueError names the field)."""
    check_stamp(state, kind, version, "env state")
    theirs = state.get("config")
    if theirs != config:
        raise ValueError(f"env state: built with {theirs}, this env with {config}")
    mine = {name: getattr(env, name) for name in arrays}
    new = checked_arrays(
        state["arrays"], {k: (v.shape, v.dtype) for k, v in mine.items()}, "env state"
    )
    rngs = None
    if state["rngs"] is not None:
        n = env.num_envs
        if len(state["rngs"]) != n:
            raise ValueError(f"env state: {len(state['rngs'])} generator states for {n} envs")
        rngs = [new_generator(g, f"env state: generator {i}") for i, g in enumerate(state["rngs"])]
    for name, value in new.items():
        getattr(env, name)[...] = value  # in place: views of these arrays stay bound
    env._rngs = rngs
    env._started = bool(state["started"])


class NativeVectorState:
    """``state_dict`` / ``load_state_dict`` of a native vector env, from what it declares: its
    kind (``_STATE_KIND``), layout version, the arrays that change as it steps
    (``_STATE_ARRAYS``) and the constructor arguments that fix them (``_layout()``); hooks
    ``_before_state`` / ``_after_state`` sync anything kept outside those arrays, and may add
    further plain fields (e.g. an emulator's serialised state)."""

    _STATE_KIND: str
    _STATE_VERSION: int = 1
    _STATE_ARRAYS: tuple[str, ...]

    def _layout(self) -> dict[str, Any]:  # pragma: no cover - provided by the env
        raise NotImplementedError

    def _before_state(self) -> dict[str, Any]:
        """Sync what lives outside ``_STATE_ARRAYS`` into them; returns any further plain
        fields of the state (stored under ``"extra"``)."""
        return {}

    def _after_state(self, extra: dict[str, Any]) -> None:
        """Rebuild what lives outside ``_STATE_ARRAYS`` from them and from ``extra``."""

    def state_dict(self) -> dict[str, Any]:
        """Everything that changes as the env steps, as plain data."""
        extra = self._before_state()
        state = vector_env_state(
            self, self._STATE_KIND, self._STATE_VERSION, self._layout(), self._STATE_ARRAYS
        )
        state["extra"] = extra
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` into an env built with the same arguments."""
        load_vector_env_state(
            self, state, self._STATE_KIND, self._STATE_VERSION, self._layout(),
            self._STATE_ARRAYS,
        )  # fmt: skip
        self._after_state(state.get("extra", {}))


def step_info(
    embedding: np.ndarray,
    final_embedding: np.ndarray,
    final_obs: np.ndarray,
    episode_return: np.ndarray,
    episode_length: np.ndarray,
    **extra: np.ndarray,
) -> dict[str, Any]:
    """The info dict every native vector env's ``step`` returns (docs/interfaces.md, "Vector
    environments"), plus the env's own keys."""
    return {
        "embedding": embedding,
        "final_embedding": final_embedding,
        "final_obs": final_obs,
        **extra,
        "episode_return": episode_return,
        "episode_length": episode_length,
    }

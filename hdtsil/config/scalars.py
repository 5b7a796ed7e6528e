"""Scalar values from the command line or JSON: one parser for config fields and task options.

:func:`parse_scalar` turns ``raw`` (a string as typed, or a JSON value) into a bool, int,
float or str: ``true/false/yes/no/on/off/1/0`` for booleans, ``5e6`` for integers, no NaN for
numbers. It imports nothing heavy, so ``tasks`` can use it without pulling in the learner.
"""

from __future__ import annotations

import math
from typing import Any

TRUE_WORDS = frozenset({"1", "true", "yes", "on"})
FALSE_WORDS = frozenset({"0", "false", "no", "off"})


def parse_scalar(raw: Any, tp: type, name: str, error: type[Exception] = ValueError) -> Any:
    """``raw`` as a value of ``tp`` (bool, int, float or str); ``error`` (a ValueError
    subclass) naming ``name`` when it is not one."""
    if tp is bool:
        if isinstance(raw, bool):
            return raw
        if isinstance(raw, str) and raw.lower() in TRUE_WORDS | FALSE_WORDS:
            return raw.lower() in TRUE_WORDS
        raise error(f"{name} must be true or false, got {raw!r}")
    if tp is int:
        if isinstance(raw, bool):
            raise error(f"{name} must be an integer, got {raw!r}")
        if isinstance(raw, int):
            return raw
        try:
            value = float(raw)
        except (TypeError, ValueError):
            raise error(f"{name} must be an integer, got {raw!r}") from None
        if not value.is_integer():
            raise error(f"{name} must be an integer, got {raw!r}")
        return int(value)
    if tp is float:
        if isinstance(raw, bool):
            raise error(f"{name} must be a number, got {raw!r}")
        try:
            value = float(raw)
        except (TypeError, ValueError):
            raise error(f"{name} must be a number, got {raw!r}") from None
        if math.isnan(value):
            raise error(f"{name} must be a number, got {raw!r}")
        return value
    if tp is str:
        if not isinstance(raw, str):
            raise error(f"{name} must be a string, got {raw!r}")
        return raw
    raise TypeError(f"parse_scalar: unsupported type {tp}")

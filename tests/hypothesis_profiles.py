"""Example counts that follow the Hypothesis profile chosen in tests/conftest.py."""

from __future__ import annotations

import os

PROFILE = "ci"
"""The profile loaded when ``HYPOTHESIS_PROFILE`` is not set."""

EXAMPLE_SCALE = {"ci": 1, "dev": 10}
"""How many times a test's base example count each profile runs."""


def examples(n: int) -> int:
    """``n`` examples under ``ci``, ``EXAMPLE_SCALE["dev"] * n`` under ``dev``."""
    return n * EXAMPLE_SCALE.get(os.environ.get("HYPOTHESIS_PROFILE", PROFILE), 1)

"""A short learning check, outside the default suite: ``pytest -m slow``.

DTSIL with the Apple-Gold defaults on the fixed-start maze must find the gold within a small
budget: a return above 5 needs it (the apples give 2 at most, the gold +10 less 0.05 per rock
step, and the episode lasts 45 steps at most). The committed learning
curves (bench/results/apple_gold/) are the learning claim; this check only guards against a
change that breaks exploration outright. About 10 minutes on one core.
"""

from __future__ import annotations

import math

import pytest

from hdtsil import FlatDTSIL
from hdtsil.config import apply_overrides
from tasks import default_config

BUDGET = 2_500_000
"""Steps within which the gold must have been reached (the committed Apple-Gold runs first
reach it after 0.9-1.7M steps)."""
GOLD_RETURN = 5.0
"""Returns above this reach the gold."""


@pytest.mark.slow
def test_dtsil_finds_the_gold_on_apple_gold_fixed():
    cfg = apply_overrides(
        default_config("apple_gold_fixed", "dtsil"),
        [f"total_steps={BUDGET}", "tensorboard=false", "progress=false"],
    )
    agent = FlatDTSIL("apple_gold_fixed", cfg)
    found_at = None

    def watch(m):
        nonlocal found_at
        if found_at is None and m.best_reward > GOLD_RETURN:
            found_at = m.env_steps

    rows = agent.train(callback=watch)
    assert math.isfinite(rows[-1].best_reward)
    assert found_at is not None, f"no episode reached the gold in {BUDGET} steps"
    print(f"gold first reached after {found_at} steps; best return {rows[-1].best_reward}")

"""Hypothesis profiles: the suite is seeded by default, and can search wider on demand.

``ci`` (the default): derandomized, so every run of the suite draws the same examples and a
failure reproduces on any machine (``print_blob`` prints the failing example's blob).
``dev`` (``HYPOTHESIS_PROFILE=dev``): random examples, :data:`EXAMPLE_SCALE` times as many per
test, for a longer local search. Tests size their example counts with :func:`examples`, since
an explicit ``max_examples`` in ``@settings`` overrides any profile.
"""

from __future__ import annotations

import os

from hypothesis import settings

from tests.hypothesis_profiles import PROFILE

settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile(
    "dev", derandomize=False, deadline=None, print_blob=True, max_examples=1000
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", PROFILE))

"""Percentile-bootstrap confidence intervals of a mean, optionally stratified.

:func:`bootstrap_ci`: resample the values with replacement ``samples`` times (within each
group, keeping its size, when ``groups`` is given: a balanced evaluation resamples the
episodes of each structure among themselves), take the mean of each resample and report the
``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of those means (numpy's linear
interpolation). One generator seeded with ``seed`` draws every index, group by group in
ascending group order, each resample's indices in turn, so an interval is a pure function of
its arguments. Fewer than two values (in any group) give no interval (None): one value has no
spread to resample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "BOOTSTRAP_SAMPLES",
    "BOOTSTRAP_SEED",
    "CONFIDENCE",
    "Bootstrap",
    "bootstrap_ci",
]

CONFIDENCE = 0.95
"""Coverage of the reported intervals."""
BOOTSTRAP_SAMPLES = 10_000
"""Resamples per interval."""
BOOTSTRAP_SEED = 0
"""Seed of the resampling generator (recorded in every result)."""

_CHUNK = 1 << 21
"""Indices drawn per call, at most (memory; the draws are the same as one call's)."""


@dataclass(frozen=True)
class Bootstrap:
    """How the intervals of a result were computed (recorded beside them)."""

    samples: int = BOOTSTRAP_SAMPLES
    seed: int = BOOTSTRAP_SEED
    confidence: float = CONFIDENCE

    def __post_init__(self) -> None:
        if self.samples < 1:
            raise ValueError(f"bootstrap samples must be >= 1, got {self.samples}")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence must lie in (0, 1), got {self.confidence}")

    def ci(self, values: np.ndarray, groups: np.ndarray | None = None) -> list[float] | None:
        """:func:`bootstrap_ci` with these settings, as a ``[low, high]`` list (JSON)."""
        out = bootstrap_ci(values, groups, self.samples, self.seed, self.confidence)
        return None if out is None else [out[0], out[1]]

    def to_dict(self) -> dict[str, object]:
        return {
            "method": "percentile bootstrap of the mean",
            "samples": self.samples,
            "seed": self.seed,
            "confidence": self.confidence,
        }


def resample_means(
    values: np.ndarray,
    groups: np.ndarray | None = None,
    samples: int = BOOTSTRAP_SAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> np.ndarray:
    """(samples,) means of bootstrap resamples of ``values`` (stratified by ``groups``)."""
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    g = np.zeros(x.size, dtype=np.int64) if groups is None else np.asarray(groups).reshape(-1)
    if g.shape != x.shape:
        raise ValueError(f"groups has {g.size} entries for {x.size} values")
    rng = np.random.default_rng(seed)
    sums = np.zeros(samples, dtype=np.float64)
    for key in np.unique(g):
        xs = x[g == key]
        n = xs.size
        rows = max(1, _CHUNK // n)
        for lo in range(0, samples, rows):
            hi = min(samples, lo + rows)
            idx = rng.integers(0, n, size=(hi - lo, n))
            sums[lo:hi] += xs[idx].sum(axis=1)
    return sums / x.size


def bootstrap_ci(
    values: np.ndarray,
    groups: np.ndarray | None = None,
    samples: int = BOOTSTRAP_SAMPLES,
    seed: int = BOOTSTRAP_SEED,
    confidence: float = CONFIDENCE,
) -> tuple[float, float] | None:
    """The percentile-bootstrap interval of the mean of ``values`` (module docstring); None
    when there are fewer than two values, or a group of ``groups`` has fewer than two."""
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    if x.size < 2:
        return None
    if groups is not None:
        _, counts = np.unique(np.asarray(groups).reshape(-1), return_counts=True)
        if counts.min() < 2:
            return None
    if not np.isfinite(x).all():
        raise ValueError("bootstrap_ci: values must be finite")
    means = resample_means(x, groups, samples, seed)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    # a constant sample resamples to itself: no rounding of its mean widens the interval
    if x.min() == x.max():
        lo = hi = float(x[0])
    return float(lo), float(hi)

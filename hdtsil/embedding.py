"""High-level state embeddings and their cells: the one definition of "similar" in hdtsil.

An environment reports an embedding e_t per step (``info["embedding"]``). Some dimensions are
locations, normalised to [0, 1] from known ranges; the rest are exact (room, maze id, cumulative
positive reward, ...). Two embeddings are similar when they fall in the same cell: location
dimensions floored on a grid of side delta (l-infinity, Appendix E.2 of the DTSIL paper uses
delta = 0.1), exact dimensions equal. The trajectory buffer and the imitation reward both use
:meth:`EmbeddingSpec.cell_keys`, so they can never disagree.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

# Slack added before flooring so that e.g. col / W divided by 1 / W lands on col, not col - 1.
_FLOOR_EPS = 1e-6
# Exact dimensions are compared after rounding to this many units per 1.0 (float32 noise).
_EXACT_SCALE = 1e6


@dataclass(frozen=True)
class EmbeddingSpec:
    """Which embedding dimensions are locations, their ranges, and the cell size."""

    dim: int
    """Number of embedding dimensions D."""
    location_dims: tuple[int, ...] = ()
    """Indices of location dimensions; every other dimension is exact."""
    low: tuple[float, ...] | None = None
    """Lower bound per location dimension (default 0.0)."""
    high: tuple[float, ...] | None = None
    """Upper bound per location dimension (default 1.0)."""
    delta: float | tuple[float, ...] = 0.1
    """Cell side on normalised location dimensions, one value or one per location dim."""
    net_dims: tuple[int, ...] | None = field(default=None, compare=False)
    """Dimensions a policy network is given (None: all), in this order. Identifiers such as a
    structure id are left out: a raw id fed as a number would make neighbouring ids look
    alike. Not part of the cell definition (ignored by equality and by the buffer's file)."""
    net_scale: float | tuple[float, ...] = field(default=1.0, compare=False)
    """Factor applied to each of ``net_dims`` before the network (one value or one per dim),
    e.g. to bring a cumulative reward of 0-12 near the range of the [0, 1] locations."""

    def __post_init__(self) -> None:
        n = len(self.location_dims)
        if self.dim <= 0:
            raise ValueError(f"EmbeddingSpec.dim must be positive, got {self.dim}")
        if len(set(self.location_dims)) != n or any(
            not 0 <= d < self.dim for d in self.location_dims
        ):
            raise ValueError(
                f"EmbeddingSpec.location_dims {self.location_dims} must be distinct indices "
                f"in [0, {self.dim})"
            )
        low = (0.0,) * n if self.low is None else tuple(float(v) for v in self.low)
        high = (1.0,) * n if self.high is None else tuple(float(v) for v in self.high)
        delta = self.delta
        delta = (float(delta),) * n if np.isscalar(delta) else tuple(float(v) for v in delta)
        for field_name, values in (("low", low), ("high", high), ("delta", delta)):
            if len(values) != n:
                raise ValueError(
                    f"EmbeddingSpec.{field_name} has {len(values)} values for {n} location dims"
                )
        if any(h <= lo for lo, h in zip(low, high, strict=True)):
            raise ValueError(f"EmbeddingSpec.high {high} must exceed low {low}")
        if any(d <= 0 for d in delta):
            raise ValueError(f"EmbeddingSpec.delta {delta} must be positive")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        object.__setattr__(self, "delta", delta)
        net_dims = tuple(range(self.dim)) if self.net_dims is None else tuple(self.net_dims)
        if not net_dims or len(set(net_dims)) != len(net_dims):
            raise ValueError(f"EmbeddingSpec.net_dims {self.net_dims} must be distinct indices")
        if any(not 0 <= d < self.dim for d in net_dims):
            raise ValueError(
                f"EmbeddingSpec.net_dims {self.net_dims} must be indices in [0, {self.dim})"
            )
        scale = self.net_scale
        k = len(net_dims)
        scale = (float(scale),) * k if np.isscalar(scale) else tuple(float(v) for v in scale)
        if len(scale) != k:
            raise ValueError(f"EmbeddingSpec.net_scale has {len(scale)} values for {k} net dims")
        if not all(np.isfinite(v) and v != 0 for v in scale):
            raise ValueError(f"EmbeddingSpec.net_scale {scale} must be finite and non-zero")
        object.__setattr__(self, "net_dims", net_dims)
        object.__setattr__(self, "net_scale", scale)
        # Cached arrays for the hot path (not dataclass fields: equality and hashing use the
        # fields above only).
        loc = np.asarray(self.location_dims, dtype=np.intp)
        exact = np.asarray([d for d in range(self.dim) if d not in set(self.location_dims)])
        object.__setattr__(self, "_loc_idx", loc)
        object.__setattr__(self, "_exact_idx", exact.astype(np.intp))
        object.__setattr__(self, "_low_arr", np.asarray(low, dtype=np.float64))
        object.__setattr__(self, "_span_arr", np.asarray(high, dtype=np.float64) - np.asarray(low))
        object.__setattr__(self, "_delta_arr", np.asarray(delta, dtype=np.float64))

    @property
    def net_input_dim(self) -> int:
        """Width of the embedding as a policy network sees it (``len(net_dims)``)."""
        return len(self.net_dims)  # type: ignore[arg-type]

    def net_input(self, e: np.ndarray) -> np.ndarray:
        """``e[..., net_dims] * net_scale`` as float32: the network's view of embeddings."""
        e = np.asarray(e, dtype=np.float32)
        return e[..., list(self.net_dims)] * np.asarray(self.net_scale, dtype=np.float32)  # type: ignore[arg-type]

    @property
    def exact_dims(self) -> tuple[int, ...]:
        loc = set(self.location_dims)
        return tuple(d for d in range(self.dim) if d not in loc)

    def _check(self, e: np.ndarray) -> np.ndarray:
        e = np.asarray(e, dtype=np.float64)
        if e.shape[-1:] != (self.dim,):
            raise ValueError(f"embedding has shape {e.shape}, expected (..., {self.dim})")
        return e

    def normalise(self, e: np.ndarray | Sequence[float]) -> np.ndarray:
        """Location dimensions mapped to [0, 1] by (e - low) / (high - low); exact ones kept."""
        out = self._check(e).copy()
        if self.location_dims:
            idx = self._loc_idx
            out[..., idx] = (out[..., idx] - self._low_arr) / self._span_arr
        return out

    def cell_keys(self, e: np.ndarray | Sequence[float]) -> np.ndarray:
        """Integer cell coordinates (..., D): floored locations, exact dims in 1e-6 units.

        Location dims: ``floor((e - low) / (high - low) / delta + 1e-6)``; exact dims:
        ``round(e * 1e6)``. Computed in float64 whatever the input dtype.
        """
        e = self._check(e)
        keys = np.empty(e.shape, dtype=np.int64)
        if self.location_dims:
            idx = self._loc_idx
            norm = e[..., idx]
            norm -= self._low_arr
            norm /= self._span_arr
            norm /= self._delta_arr
            norm += _FLOOR_EPS
            keys[..., idx] = np.floor(norm, out=norm)
        if self._exact_idx.size:
            idx = self._exact_idx
            keys[..., idx] = np.round(e[..., idx] * _EXACT_SCALE)
        return keys

    def cell_ids(self, e: np.ndarray | Sequence[float]) -> list[bytes]:
        """One hashable key per embedding row of e (N, D): the bytes of its cell key row.

        Two rows get equal ids exactly when :meth:`same_cell` holds for them, so the ids serve
        as dictionary keys (the trajectory buffer's cell table).
        """
        keys = self.cell_keys(e)
        if keys.ndim != 2:
            raise ValueError(f"cell_ids expects embeddings (N, {self.dim}), got {keys.shape}")
        return key_rows_to_bytes(keys)

    def same_cell(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether a and b (broadcastable, (..., D)) lie in the same cell."""
        return np.all(self.cell_keys(a) == self.cell_keys(b), axis=-1)


def key_rows_to_bytes(keys: np.ndarray) -> list[bytes]:
    """The rows of an integer key array (N, W) as N hashable ``bytes`` (8 W bytes each).

    Equal rows give equal bytes and different rows different bytes, so the result can key a
    dict; this is the fast exact per-row key (no per-row Python tuple building).
    """
    keys = np.ascontiguousarray(keys, dtype=np.int64)
    if keys.ndim != 2:
        raise ValueError(f"key rows must be (N, W), got shape {keys.shape}")
    if keys.shape[1] == 0:
        return [b""] * keys.shape[0]
    return keys.view(np.dtype((np.void, 8 * keys.shape[1]))).ravel().tolist()

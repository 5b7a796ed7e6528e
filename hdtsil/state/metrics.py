"""Training metrics: one row per logged update, to CSV always and TensorBoard when installed.

The CSV (``metrics.csv`` in the run directory) is the record the ``evaluation`` package reads;
its columns are the fields of :class:`Metrics`, in order. Values that do not apply to an
algorithm (SL accuracy for PPO, say) are written as ``nan``. On resume the file is cut back to
the rows at or before the checkpoint's step count, so a resumed run's CSV equals an
uninterrupted one's (timing columns aside).
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from hdtsil.state.files import atomic_write_text
from hdtsil.state.rundir import METRICS_FILE

TIMING_COLUMNS = ("time_s", "steps_per_s")
"""Columns that depend on the machine, not on the run; everything else is reproducible."""


@dataclass(frozen=True)
class Metrics:
    """One row of ``metrics.csv``: the state of a run after an update."""

    env_steps: int
    """Environment steps so far, over all environments."""
    updates: int
    """Collect-then-update iterations so far."""
    episodes: int
    """Finished episodes so far."""
    time_s: float
    """Wall-clock seconds of training so far (this process and those before a resume)."""
    steps_per_s: float
    """Environment steps per second over the last iteration, learning included."""
    avg_reward: float
    """Mean environment return of the last ``window`` (40) finished episodes."""
    avg_exploit_reward: float
    """Mean environment return of the last ``window`` exploitation episodes."""
    best_reward: float
    """Highest environment return of any finished episode so far."""
    num_cells: int
    """Cells in the trajectory buffer (distinct high-level states reached)."""
    success_ratio: float
    """Mean fraction of the demonstration followed, last ``window`` episodes (Sec. 3.2)."""
    exploit_prob: float
    """Probability that a new episode is an exploitation episode (the buffer's schedule)."""
    sl_accuracy: float
    """Action accuracy of the last supervised-imitation updates (Eq. 3)."""
    sl_loss: float
    """Cross-entropy of the last supervised-imitation updates."""
    sl_updates: int
    """Supervised updates done in this iteration (J of Table 1)."""
    policy_loss: float
    """Clipped PPO surrogate loss, mean over minibatches."""
    value_loss: float
    """Value loss, mean over minibatches."""
    entropy: float
    """Policy entropy, mean over minibatches."""
    approx_kl: float
    """Approximate KL divergence between the rollout policy and the updated one."""
    clip_frac: float
    """Fraction of samples whose probability ratio was clipped."""
    sil_loss: float
    """Self-imitation loss (PPO+SIL), mean over the SIL updates."""
    buffer_bytes: int
    """Memory held by the trajectory buffer."""
    extra: Mapping[str, float] = field(default_factory=dict)
    """Columns the agent declares beyond these (``Agent.extra_columns``), by name."""

    def values(self, extra_columns: Sequence[str] = ()) -> list[Any]:
        """The row in column order: the core columns, then ``extra_columns`` (NaN if unset)."""
        core = [getattr(self, name) for name in METRIC_NAMES]
        return core + [self.extra.get(name, math.nan) for name in extra_columns]

    def get(self, name: str) -> Any:
        """A column by name, core or extra."""
        if name in METRIC_NAMES:
            return getattr(self, name)
        return self.extra[name]


METRIC_NAMES: tuple[str, ...] = tuple(f.name for f in fields(Metrics) if f.name != "extra")
"""The core columns every agent writes, in order (NaN where one does not apply)."""
_INT_COLUMNS = frozenset(f.name for f in fields(Metrics) if f.type in ("int", int))


def _format(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    return str(value)


def read_metrics(path: str | os.PathLike[str]) -> dict[str, list[float]]:
    """Columns of a metrics CSV as lists of floats (``nan`` kept), by column name."""
    path = Path(path)
    with path.open(newline="") as f:
        reader = csv.reader(f)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"{path}: empty metrics file (no header)") from None
        columns: dict[str, list[float]] = {name: [] for name in header}
        for lineno, row in enumerate(reader, start=2):
            if len(row) != len(header):
                raise ValueError(
                    f"{path}, line {lineno}: {len(row)} values for {len(header)} columns"
                )
            for name, value in zip(header, row, strict=True):
                try:
                    columns[name].append(float(value))
                except ValueError:
                    raise ValueError(
                        f"{path}, line {lineno}: column {name!r} holds {value!r}, not a number"
                    ) from None
    return columns


class MetricsLogger:
    """Appends :class:`Metrics` rows to ``run_dir/metrics.csv`` (and TensorBoard if available).

    ``resume_steps``: when resuming, rows with ``env_steps`` above it are dropped first (they
    were logged after the checkpoint the run continues from). ``extra_columns``: the agent's
    own columns after the core ones; on resume the file's header must be exactly the header
    this logger would write, else ValueError naming the file.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike[str],
        tensorboard: bool = True,
        resume_steps: int | None = None,
        extra_columns: Sequence[str] = (),
    ) -> None:
        self.path = Path(run_dir) / METRICS_FILE
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.extra_columns = tuple(extra_columns)
        clash = set(self.extra_columns) & set(METRIC_NAMES)
        if clash or len(set(self.extra_columns)) != len(self.extra_columns):
            raise ValueError(f"extra metric columns {self.extra_columns} repeat a column")
        self.columns = METRIC_NAMES + self.extra_columns
        if resume_steps is not None and self.path.exists():
            self._truncate(resume_steps)
        else:
            atomic_write_text(self.path, ",".join(self.columns) + "\n")
        self._file = self.path.open("a", newline="")
        self._writer = csv.writer(self._file)
        self._tb = _tensorboard_writer(Path(run_dir) / "tb") if tensorboard else None

    def _truncate(self, steps: int) -> None:
        with self.path.open(newline="") as f:
            rows = list(csv.reader(f))
        if not rows or tuple(rows[0]) != self.columns:
            raise ValueError(
                f"{self.path}: header does not match the metrics this run writes "
                f"(expected {','.join(self.columns)})"
            )
        col = self.columns.index("env_steps")

        def logged_by_then(r: list[str]) -> bool:
            # a row cut short by a kill mid-write is dropped with the rows after the checkpoint
            if len(r) != len(self.columns):
                return False
            try:
                return int(float(r[col])) <= steps
            except ValueError:
                return False

        kept = [rows[0]] + [r for r in rows[1:] if logged_by_then(r)]
        buf = io.StringIO()
        csv.writer(buf).writerows(kept)
        atomic_write_text(self.path, buf.getvalue())

    def log(self, m: Metrics) -> None:
        """Append one row and flush it to disk."""
        values = m.values(self.extra_columns)
        self._writer.writerow([_format(v) for v in values])
        self._file.flush()
        if self._tb is not None:
            for name, value in zip(self.columns, values, strict=True):
                if name != "env_steps" and not (isinstance(value, float) and math.isnan(value)):
                    self._tb.add_scalar(name, value, m.env_steps)

    def close(self) -> None:
        """Flush and close the files."""
        if not self._file.closed:
            self._file.close()
        if self._tb is not None:
            self._tb.close()
            self._tb = None


def _tensorboard_writer(log_dir: Path) -> Any | None:
    """A TensorBoard SummaryWriter, or None when tensorboard is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(log_dir=str(log_dir))


class Progress:
    """A tqdm progress bar over environment steps showing the key figures of a run."""

    def __init__(self, total: int, initial: int = 0, enabled: bool = True) -> None:
        self._bar = None
        if enabled:
            from tqdm import tqdm

            self._bar = tqdm(
                total=total, initial=initial, unit="step", unit_scale=True, dynamic_ncols=True
            )
        self._last = initial

    def update(self, m: Metrics) -> None:
        """Advance to ``m.env_steps`` and show reward, best, cells, success and speed."""
        if self._bar is None:
            return
        self._bar.update(m.env_steps - self._last)
        self._last = m.env_steps
        self._bar.set_postfix(
            R=f"{m.avg_reward:.2f}",
            Rx=f"{m.avg_exploit_reward:.2f}",
            best=f"{m.best_reward:.2f}",
            cells=m.num_cells,
            succ=f"{m.success_ratio:.2f}",
            sps=f"{m.steps_per_s:.0f}",
            refresh=False,
        )

    def reset(self, steps: int) -> None:
        """Go back to ``steps`` (a run that went back to a checkpoint)."""
        if self._bar is not None:
            self._bar.n = steps
            self._bar.refresh()
        self._last = steps

    def close(self) -> None:
        """Close the bar."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None

"""Benchmark of TrajectoryBuffer updates: throughput (steps/s) and bytes, against prefix copying.

Streams are synthetic walks with many distinct cells: location (x, y) on a 200 x 200 grid
(delta 0.005), one cell per step with a slowly drifting heading, plus the cumulative positive
reward as an exact dimension (a reward with probability ``--reward-p`` per step), starting
anywhere. For each stream the script measures

- ``TrajectoryBuffer.add_episode`` one episode at a time and ``add_episodes`` in batches (how
  a trainer hands over the episodes finished in one rollout);
- the random-initial mode (Alg. 5 grafts included) on 45-step episodes from 8 start cells;
- ``copy``: a dict-keyed buffer that stores a copied prefix per cell (the official release's
  layout) on the same episodes: the same Alg. 3 result, memory quadratic in episode length;
- ``reference``: the tests' oracle (tests/hdtsil/reference_buffer.py: linear scans, copied
  prefixes) on a few episodes, for scale;
- growth with episode length: for several T, the bytes of both layouts and their throughput.

Steps are environment steps (T per episode; an episode offers T + 1 prefixes). Results go to
bench/results/buffer.json with the command line and machine. One thread; ~1-3 minutes.

    python bench/bench_buffer.py            # full run
    python bench/bench_buffer.py --quick    # seconds, for a smoke check
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _common import command_line, machine_info, write_json  # noqa: E402

from hdtsil.buffer import BufferConfig, Episode, TrajectoryBuffer  # noqa: E402
from hdtsil.embedding import EmbeddingSpec  # noqa: E402
from tests.hdtsil.reference_buffer import ReferenceBuffer  # noqa: E402

SPEC = EmbeddingSpec(dim=3, location_dims=(0, 1), delta=0.005)  # 200 x 200 location grid
STEP = 0.005  # one cell per step
RES = 1e-6


def stream(n: int, length: int, seed: int, reward_p: float, starts: int = 0) -> list[Episode]:
    """n persistent random walks (heading drifts, one cell per step, reflecting walls).

    ``starts`` > 0: every episode begins at one of that many start points, else anywhere.
    """
    rng = np.random.default_rng(seed)
    start_pts = rng.random((starts, 2)) if starts else None
    eps = []
    for _ in range(n):
        s = start_pts[rng.integers(starts)] if starts else rng.random(2)
        heading = rng.uniform(0, 2 * np.pi) + np.cumsum(rng.normal(0.0, 0.3, length))
        pos = s + np.cumsum(STEP * np.stack([np.cos(heading), np.sin(heading)], 1), axis=0)
        pos = np.abs(pos) % 2.0  # reflect into [0, 1]
        pos = np.minimum(np.where(pos > 1.0, 2.0 - pos, pos), 0.9999)
        rew = (rng.random(length) < reward_p).astype(np.float32)
        emb = np.empty((length + 1, 3), dtype=np.float32)
        emb[0, :2] = s
        emb[1:, :2] = pos
        emb[0, 2] = 0.0
        emb[1:, 2] = np.cumsum(rew)
        eps.append(Episode(emb, rng.integers(0, 5, length), rew))
    return eps


class CopyBuffer:
    """Alg. 3 with a copied prefix per cell in a dict (the official release's layout)."""

    def __init__(self, spec: EmbeddingSpec) -> None:
        self.spec = spec
        self.table: dict[bytes, list] = {}  # key -> [emb, act, rew, total, count]

    def add_episode(self, ep: Episode) -> None:
        keys = self.spec.cell_ids(ep.embeddings)
        q = np.concatenate([[0], np.cumsum(np.rint(ep.rewards / RES).astype(np.int64))])
        emb = ep.embeddings.astype(np.float32)
        act = np.asarray(ep.actions)
        rew = ep.rewards.astype(np.float32)
        table = self.table
        for t, k in enumerate(keys):
            total = int(q[t])
            e = table.get(k)
            if e is None:
                table[k] = [emb[: t + 1].copy(), act[:t].copy(), rew[:t].copy(), total, 1]
            else:
                e[4] += 1
                if total > e[3] or (total == e[3] and t < len(e[1])):
                    e[0], e[1], e[2], e[3] = (
                        emb[: t + 1].copy(),
                        act[:t].copy(),
                        rew[:t].copy(),
                        total,
                    )

    @property
    def nbytes(self) -> int:
        arrays = sum(e[0].nbytes + e[1].nbytes + e[2].nbytes for e in self.table.values())
        return arrays + sys.getsizeof(self.table) + len(self.table) * (33 + 24 + 3 * 112 + 120)

    @property
    def stored_steps(self) -> int:
        return sum(len(e[0]) for e in self.table.values())


@dataclass
class Row:
    """One measurement."""

    name: str
    layout: str  # "pointer" (TrajectoryBuffer), "copy" or "reference"
    episode_length: int
    episodes: int
    batch: int
    steps: int
    seconds: float
    steps_per_s: float
    cells: int
    stored_steps: int
    nbytes: int
    bytes_per_cell: float
    compacted_steps: int  # pointer layout: stored steps after compact(); else = stored_steps
    compacted_nbytes: int


def run_pointer(name, eps, batch, cfg=None, repeats=3) -> Row:  # type: ignore[no-untyped-def]
    """Best of ``repeats`` fresh runs (the machine is shared); sizes after the last run."""
    best = math.inf
    for _ in range(repeats):
        buf = TrajectoryBuffer(SPEC, cfg or BufferConfig(), seed=0)
        t0 = time.perf_counter()
        if batch == 1:
            for e in eps:
                buf.add_episode(e)
        else:
            for i in range(0, len(eps), batch):
                buf.add_episodes(eps[i : i + batch])
        best = min(best, time.perf_counter() - t0)
    s = buf.stats()
    buf.compact()
    c = buf.stats()
    steps = sum(e.length for e in eps)
    return Row(name, "pointer", eps[0].length, len(eps), batch, steps, best, steps / best,
               s.num_cells, s.num_stored_steps, s.nbytes, s.nbytes / max(s.num_cells, 1),
               c.num_stored_steps, c.nbytes)  # fmt: skip


def run_copy(name, eps) -> Row:  # type: ignore[no-untyped-def]
    buf = CopyBuffer(SPEC)
    t0 = time.perf_counter()
    for e in eps:
        buf.add_episode(e)
    dt = time.perf_counter() - t0
    steps = sum(e.length for e in eps)
    nb = buf.nbytes
    return Row(name, "copy", eps[0].length, len(eps), 1, steps, dt, steps / dt, len(buf.table),
               buf.stored_steps, nb, nb / max(len(buf.table), 1), buf.stored_steps, nb)  # fmt: skip


def run_reference(name, eps) -> Row:  # type: ignore[no-untyped-def]
    ref = ReferenceBuffer(SPEC)
    t0 = time.perf_counter()
    for e in eps:
        ref.add_episode(e.embeddings, e.actions, e.rewards)
    dt = time.perf_counter() - t0
    steps = sum(e.length for e in eps)
    stored = sum(len(x.embeddings) for x in ref.entries)
    return Row(name, "reference", eps[0].length, len(eps), 1, steps, dt, steps / dt,
               len(ref.entries), stored, -1, float("nan"), stored, -1)  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes-45", type=int, default=20000, help="45-step episodes")
    p.add_argument("--episodes-4500", type=int, default=200, help="4,500-step episodes")
    p.add_argument("--copy-episodes-45", type=int, default=2000, help="for the copy layout")
    p.add_argument("--copy-episodes-4500", type=int, default=2, help="for the copy layout")
    p.add_argument("--reference-episodes", type=int, default=100, help="45-step, for the oracle")
    p.add_argument("--lengths", default="45,150,450,1500,4500", help="growth series")
    p.add_argument("--growth-steps", type=int, default=180_000, help="steps per growth point")
    p.add_argument("--copy-growth-steps", type=int, default=4500, help="copy layout, per point")
    p.add_argument("--batch", type=int, default=64, help="episodes per add_episodes call")
    p.add_argument("--reward-p", type=float, default=0.01, help="reward probability per step")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="tiny sizes, for a smoke check")
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "buffer.json"))
    args = p.parse_args()
    if args.quick:
        args.episodes_45, args.episodes_4500 = 500, 4
        args.copy_episodes_45, args.copy_episodes_4500, args.reference_episodes = 100, 1, 10
        args.growth_steps, args.copy_growth_steps = 9000, 4500
    load_before = os.getloadavg()
    torch.set_num_threads(1)
    rows: list[Row] = []

    def report(row: Row) -> None:
        rows.append(row)
        print(
            f"{row.name:<28} {row.layout:<9} T={row.episode_length:<5} eps={row.episodes:<6} "
            f"batch={row.batch:<3} {row.steps_per_s:>12,.0f} steps/s  cells={row.cells:<7} "
            f"stored={row.stored_steps:<9} bytes={row.nbytes:,} "
            f"(compacted {row.compacted_steps} steps, {row.compacted_nbytes:,} B)",
            flush=True,
        )

    e45 = stream(args.episodes_45, 45, args.seed, args.reward_p)
    report(run_pointer("45-step, one by one", e45, 1))
    report(run_pointer(f"45-step, batches of {args.batch}", e45, args.batch))
    report(run_copy("45-step, copy", e45[: args.copy_episodes_45]))
    report(run_pointer("45-step, same episodes", e45[: args.copy_episodes_45], args.batch))
    report(run_reference("45-step, reference", e45[: args.reference_episodes]))
    ri = stream(args.episodes_45 // 4, 45, args.seed + 1, args.reward_p * 4, starts=8)
    report(run_pointer("45-step, random-initial", ri, 1, BufferConfig(random_initial=True)))
    report(
        run_pointer(
            f"45-step, random-initial, b{args.batch}",
            ri,
            args.batch,
            BufferConfig(random_initial=True),
        )
    )
    del e45, ri
    e4500 = stream(args.episodes_4500, 4500, args.seed + 2, args.reward_p / 10)
    report(run_pointer("4500-step, one by one", e4500, 1))
    report(run_pointer("4500-step, batches of 8", e4500, 8))
    report(run_copy("4500-step, copy", e4500[: args.copy_episodes_4500]))
    report(run_pointer("4500-step, same episodes", e4500[: args.copy_episodes_4500], 1))
    del e4500
    for length in (int(v) for v in args.lengths.split(",")):
        n = max(1, args.growth_steps // length)
        eps = stream(n, length, args.seed + 3 + length, args.reward_p)
        report(run_pointer(f"growth T={length}", eps, max(1, 2880 // length)))
        k = max(1, args.copy_growth_steps // length)
        report(run_copy(f"growth T={length}, copy", eps[:k]))
        report(run_pointer(f"growth T={length}, same eps", eps[:k], 1))
        del eps
    out = Path(args.out)
    result = {
        "command": command_line(),
        "machine": machine_info(load_average_before=[round(x, 2) for x in load_before]),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "args": vars(args),
        "notes": (
            "steps = environment steps (T per episode); 'pointer' is TrajectoryBuffer, 'copy' a "
            "dict with a copied prefix per cell, 'reference' the tests' linear-scan oracle. "
            "nbytes: TrajectoryBuffer.nbytes (allocated arrays + dict estimate); for copy, the "
            "copied arrays + a dict estimate. Rows named 'same episodes' run the pointer buffer "
            "on exactly the copy layout's episodes."
        ),
        "rows": [asdict(r) for r in rows],
    }
    write_json(out, result)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

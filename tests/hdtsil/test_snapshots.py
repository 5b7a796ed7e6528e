"""Buffer snapshots over a run (``RunConfig.snapshot_every``)."""

from __future__ import annotations

from dataclasses import replace

from hdtsil.agents.flat import FlatDTSIL
from hdtsil.buffer import TrajectoryBuffer
from hdtsil.config import apply_overrides
from tasks import default_config

SMALL = ["ppo.num_envs=8", "ppo.num_steps=32", "sl.min_demos=1", "progress=false",
         "tensorboard=false", "total_steps=1024", "snapshot_every=512"]  # fmt: skip


def test_a_snapshot_after_each_multiple_and_on_resume(tmp_path):
    cfg = apply_overrides(default_config("apple_gold", "dtsil"), SMALL)
    agent = FlatDTSIL("apple_gold", cfg)
    run = tmp_path / "run"
    agent.train(run_dir=run)  # 4 iterations of 256 steps: snapshots at 512 and 1024
    snaps = sorted(p.name for p in (run / "snapshots").iterdir())
    assert snaps == ["buffer_1024", "buffer_512"]
    last = TrajectoryBuffer.load(run / "snapshots" / "buffer_1024")
    assert len(last) == len(agent.buffer)
    # the snapshot is compacted: equal but for its bytes
    assert replace(last.stats(), nbytes=0) == replace(agent.buffer.stats(), nbytes=0)
    assert len(TrajectoryBuffer.load(run / "snapshots" / "buffer_512")) <= len(last)

    resumed = FlatDTSIL.resume(run)
    resumed.train(512, run_dir=run)  # on to 1536: one more, none written again
    snaps = sorted(p.name for p in (run / "snapshots").iterdir())
    assert snaps == ["buffer_1024", "buffer_1536", "buffer_512"]


def test_no_snapshots_by_default(tmp_path):
    cfg = apply_overrides(default_config("apple_gold", "ppo"), [*SMALL[:-1], "total_steps=512"])
    FlatDTSIL("apple_gold", cfg).train(run_dir=tmp_path / "run")
    assert not (tmp_path / "run" / "snapshots").exists()

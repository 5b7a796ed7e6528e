"""A collector worker that dies mid-run: the run restarts every worker from its last checkpoint
and continues exactly as the uninterrupted run (``RunConfig.collector_restarts``), or stops with
one line naming the worker and the checkpoint kept. Inline workers with an injected death test
the driver's mechanism; real Ray actors, killed by ``ray.kill`` and by SIGKILL to the worker's
process, test that a death is seen as one."""

from __future__ import annotations

import os
import signal

import pytest
import torch

from hdtsil import FlatDTSIL, HierarchicalDTSIL
from hdtsil.collect import remote
from hdtsil.collect.remote import CollectorWorkerDied
from hdtsil.state.metrics import read_metrics
from tests.hdtsil.test_agents import _same, _strip, small_config
from tests.hdtsil.test_hierarchical import tiny_config
from tests.hdtsil.test_remote import _same_nets

STEPS = 640  # 10 iterations of 4 envs x 16 steps
EVERY = 192  # a checkpoint every 3 iterations


def _cfg(backend: str, *extra: str):
    return small_config(
        "dtsil",
        f"total_steps={STEPS}",
        f"checkpoint_every={EVERY}",
        "collectors=2",
        f"collector_backend={backend}",
        *extra,
    )


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run (inline workers give the Ray run: tests/hdtsil/test_remote.py)."""
    out = tmp_path_factory.mktemp("ref")
    agent = FlatDTSIL("apple_gold", _cfg("inline"))
    rows = _strip(agent.train(run_dir=out))
    agent.collector.close()
    return (
        rows,
        [p.detach().clone() for p in agent.net.parameters()],
        read_metrics(out / "metrics.csv"),
    )


def _metrics_equal(a, b) -> bool:
    keep = [k for k in a if k not in ("time_s", "steps_per_s")]
    return keep == [k for k in b if k not in ("time_s", "steps_per_s")] and all(
        [x for x in a[k]] == [y for y in b[k]] or str(a[k]) == str(b[k]) for k in keep
    )


def _check_same_run(agent, rows, out, reference):
    want_rows, want_params, want_metrics = reference
    assert agent.env_steps == STEPS
    assert _same(_strip(rows), want_rows)
    for p, q in zip(agent.net.parameters(), want_params, strict=True):
        assert torch.equal(p, q)
    assert _metrics_equal(read_metrics(out / "metrics.csv"), want_metrics)


def _die_once(monkeypatch, at_call: int, worker: int = 1, method: str = "collect"):
    """Make the inline backend raise a death of ``worker`` at the ``at_call``-th call of the
    workers' ``method`` (``collect``: one per iteration; ``state_dict``: one per checkpoint,
    the first two at the start: the check that the run can be checkpointed, and step 0)."""
    calls = {"n": 0}
    real = remote._InlineWorkers.call

    def call(self, name, args):
        if name == method:
            calls["n"] += 1
            if calls["n"] == at_call:
                raise CollectorWorkerDied(worker, "injected")
        return real(self, name, args)

    monkeypatch.setattr(remote._InlineWorkers, "call", call)
    return calls


@pytest.mark.parametrize(
    ("method", "at_call", "died", "back"),
    [("collect", 2, 64, 0), ("collect", 5, 256, EVERY), ("state_dict", 4, 2 * EVERY, EVERY)],
)
def test_a_dead_worker_is_replaced_and_the_run_stays_exact(
    tmp_path, monkeypatch, capsys, reference, method, at_call, died, back
):
    """Death in a rollout before the first periodic checkpoint (back to the step-0 one
    written at the start), after it (back to 192 steps, the rows logged since then dropped),
    and while a checkpoint takes the workers' state (that checkpoint is not written)."""
    _die_once(monkeypatch, at_call, method=method)
    agent = FlatDTSIL("apple_gold", _cfg("inline"))
    rows = agent.train(run_dir=tmp_path)
    err = capsys.readouterr().err
    assert f"collector worker 1 died (injected) at {died} steps: restarting" in err
    assert f"from the checkpoint at {back} steps (restart 1 of 3)" in err
    _check_same_run(agent, rows, tmp_path, reference)


def test_without_restarts_the_run_stops_naming_the_worker_and_the_checkpoint(tmp_path, monkeypatch):
    _die_once(monkeypatch, 5, worker=0)
    agent = FlatDTSIL("apple_gold", _cfg("inline", "collector_restarts=0"))
    with pytest.raises(CollectorWorkerDied) as info:
        agent.train(run_dir=tmp_path)
    msg = str(info.value)
    assert info.value.worker == 0
    assert msg.startswith("collector worker 0 died (injected; collector_restarts is 0")
    assert f"the last checkpoint in {tmp_path} ({EVERY} steps) is kept" in msg
    # the checkpoint named continues the run exactly (resume is exact: test_agents.py)
    assert FlatDTSIL.load(tmp_path).env_steps == EVERY


def test_restarts_are_counted(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = remote._InlineWorkers.call

    def call(self, name, args):  # a death at every 4th rollout
        if name == "collect":
            calls["n"] += 1
            if calls["n"] % 4 == 0:
                raise CollectorWorkerDied(1, "injected")
        return real(self, name, args)

    monkeypatch.setattr(remote._InlineWorkers, "call", call)
    agent = FlatDTSIL("apple_gold", _cfg("inline", "collector_restarts=2"))
    with pytest.raises(CollectorWorkerDied, match=r"after 2 restart\(s\) \(collector_restarts\)"):
        agent.train(run_dir=tmp_path)


def test_without_a_run_directory_a_death_stops_the_run(monkeypatch):
    _die_once(monkeypatch, 2)
    agent = FlatDTSIL("apple_gold", _cfg("inline"))
    with pytest.raises(CollectorWorkerDied, match="no restart without a run directory"):
        agent.train()


@pytest.mark.parametrize("overlap", [False, True])
def test_the_hierarchy_restarts_its_workers_exactly(tmp_path, monkeypatch, overlap):
    """The same for the hierarchical agent, with and without the overlapped rollout (the
    rollout collected ahead is in the checkpoint; the one in flight at the death is dropped)."""

    def cfg():
        return tiny_config(
            collectors="2",
            collector_backend="inline",
            collector_overlap=str(overlap),
            checkpoint_every="192",
        )

    want = HierarchicalDTSIL("train12", cfg())
    want_rows = _strip(want.train(run_dir=tmp_path / "ref"))
    _die_once(monkeypatch, 6)
    got = HierarchicalDTSIL("train12", cfg())
    rows = _strip(got.train(run_dir=tmp_path / "run"))
    assert got.env_steps == want.env_steps == 640

    def values(rs, agent):
        return [tuple("nan" if v != v else v for v in r.values(agent.extra_columns)) for r in rs]

    assert values(rows, got) == values(want_rows, want)
    assert _same_nets(got, want)
    assert got.buffer.to_bytes() == want.buffer.to_bytes()


@pytest.mark.parametrize("how", [pytest.param("ray.kill", marks=pytest.mark.slow), "SIGKILL"])
def test_a_ray_worker_killed_mid_run_is_replaced_and_the_run_stays_exact(
    tmp_path, capsys, reference, how
):
    ray = pytest.importorskip("ray")
    agent = FlatDTSIL("apple_gold", _cfg("ray"))
    killed = []

    def kill(m):
        if m.updates == 5 and not killed:  # after the checkpoint at 192 steps
            actor = agent.collector.workers.workers[1]
            if how == "ray.kill":
                ray.kill(actor)
            else:
                os.kill(ray.get(actor.__ray_call__.remote(lambda self: os.getpid())),
                        signal.SIGKILL)  # fmt: skip
            killed.append(m.env_steps)

    try:
        rows = agent.train(run_dir=tmp_path, callback=kill)
        agent.collector.close()
    finally:
        ray.shutdown()
    err = capsys.readouterr().err
    assert killed == [320]
    assert "collector worker 1 died (" in err and f"from the checkpoint at {EVERY} steps" in err
    _check_same_run(agent, rows, tmp_path, reference)

"""Collector workers (hdtsil.collect.remote), for the flat and the hierarchical agent: merged
rollouts (and decisions), replicas equal to the learner's buffer, exact resume, the overlap's
fixed policy lag, summed PPO+EXP counts, and the Ray backend giving the inline backend's run."""

from __future__ import annotations

import copy
from collections import defaultdict
from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import tasks
from hdtsil import FlatDTSIL, HierarchicalDTSIL
from hdtsil.buffer import Episode, TrajectoryBuffer
from hdtsil.collect.collector import Rollout
from hdtsil.collect.control import CellCounter
from hdtsil.collect.remote import RemoteCollector, merge_rollouts, replica_state, worker_seeds
from hdtsil.config import ConfigError
from tests.hdtsil.test_agents import _same, _strip, save_load_continues_exactly, small_config
from tests.hdtsil.test_hierarchical import tiny_config
from tests.hypothesis_profiles import examples


def _rollout(n: int, base: float, with_obs: bool) -> Rollout:
    t, d, h = 3, 2, 4
    v = np.arange(t * n, dtype=np.float32).reshape(t, n) + base
    return Rollout(
        obs=np.broadcast_to(v[..., None], (t, n, 5)).copy() if with_obs else None,
        emb=np.broadcast_to(v[..., None], (t, n, d)).copy(),
        demo=None,
        demo_mask=None,
        reset=v > base + 2,
        h0=torch.full((n, h), base),
        actions=v.astype(np.int64),
        log_probs=v,
        values=v,
        rewards=v,
        env_rewards=v,
        terminated=v > base + 3,
        truncated=v > base + 4,
        last_values=np.full(n, base, dtype=np.float32),
        final_values=v,
    )


def test_merge_rollouts_concatenates_envs_in_worker_order():
    a, b = _rollout(2, 0.0, True), _rollout(3, 100.0, True)
    m = merge_rollouts([a, b])
    assert m.emb.shape == (3, 5, 2) and m.obs.shape == (3, 5, 5) and m.h0.shape == (5, 4)
    np.testing.assert_array_equal(m.values[:, :2], a.values)
    np.testing.assert_array_equal(m.values[:, 2:], b.values)
    np.testing.assert_array_equal(m.last_values, [0, 0, 100, 100, 100])
    assert torch.equal(m.h0[2:], b.h0) and m.demo is None
    with pytest.raises(ValueError, match="obs is None in some rollouts only"):
        merge_rollouts([a, _rollout(3, 1.0, False)])


@settings(max_examples=examples(40), deadline=None)
@given(st.lists(st.lists(st.integers(0, 4), min_size=0, max_size=10), min_size=1, max_size=4))
def test_cell_counter_add_sums_counts(parts):
    total = CellCounter(1)
    ref: dict[int, int] = defaultdict(int)
    for part in parts:
        c = CellCounter(1)
        if part:
            c.visit(np.array(part, dtype=np.int64)[:, None])
        total.add(c.state_dict())
        for k in part:
            ref[k] += 1
    probe = np.arange(6, dtype=np.int64)[:, None]
    np.testing.assert_array_equal(total.count(probe), [ref.get(k, 0) for k in range(6)])
    assert len(total) == len(ref)


def test_worker_seeds_differ_per_worker_and_are_stable():
    assert worker_seeds(0, 0) == worker_seeds(0, 0)
    assert len({worker_seeds(0, w) for w in range(4)} | {worker_seeds(1, 0)}) == 5


def _cfg(algo: str, workers: int = 2, backend: str = "inline", *extra: str):
    return small_config(
        algo, "total_steps=2048", f"collectors={workers}", f"collector_backend={backend}", *extra
    )


def _entries(entries):
    return [
        (
            e.key,
            e.start_key,
            e.visits,
            e.demo.embeddings.tobytes(),
            e.demo.actions.tobytes(),
            e.demo.rewards.tobytes(),
        )
        for e in entries
    ]


def test_collectors_must_divide_the_envs():
    with pytest.raises(ConfigError, match="collectors must divide agent.num_envs"):
        _cfg("dtsil", 3)


@pytest.mark.parametrize(("algo", "overlap"), [("dtsil", False), ("dtra", False), ("dtsil", True)])
def test_every_replica_holds_the_learners_buffer(algo, overlap):
    agent = FlatDTSIL("apple_gold", _cfg(algo, 2, "inline", f"collector_overlap={overlap}"))
    rows = [agent.iterate() for _ in range(6)]
    assert rows[-1].env_steps == 6 * 64 and rows[-1].num_cells > 1
    want = _entries(agent.buffer.entries("stored"))
    replicas = agent.collector.replica_entries()
    assert len(replicas) == 2
    for got in replicas:
        assert _entries(got) == want
    # the workers' envs are those of one process, split: env ids cover 0 .. 3
    assert {fe.env_id for fe in agent.collector.collect(agent.progress).episodes} <= set(range(4))


def test_replicas_keep_no_observations():
    spec = tasks.get("apple_gold").embedding_spec
    buf = TrajectoryBuffer(spec)
    emb = np.array([[0.1, 0.1, 0.0], [0.2, 0.1, 0.0], [0.3, 0.1, 1.0]], dtype=np.float32)
    buf.add_episode(Episode(emb, np.array([1, 2]), np.array([0.0, 1.0]), obs=np.ones((3, 4, 4))))
    assert buf.stats().num_cells == 3 and any(e.demo.obs is not None for e in buf.entries())
    rep = TrajectoryBuffer(spec)
    rep.load_state_dict(replica_state(buf))
    assert all(e.demo.obs is None for e in rep.entries())
    assert _entries(rep.entries("stored")) == _entries(buf.entries("stored"))
    assert any(e.demo.obs is not None for e in buf.entries())  # the learner's is untouched


@pytest.mark.parametrize("overlap", [False, True])
def test_workers_resume_exactly(tmp_path, overlap):
    cfg = _cfg("dtsil", 2, "inline", f"collector_overlap={overlap}")
    a, b, _ = save_load_continues_exactly(cfg, tmp_path, 256)
    assert _entries(b.buffer.entries("stored")) == _entries(a.buffer.entries("stored"))


def test_overlap_needs_collectors():
    with pytest.raises(ConfigError, match="collector_overlap needs collectors >= 1"):
        small_config("dtsil", "collector_overlap=true")


def test_overlap_collects_each_rollout_with_the_weights_from_before_the_last_update():
    """Rollout k + 1 is requested when rollout k is returned, before the update on k: its
    log-probabilities are those of the weights learned up to update k - 1 (rollouts 1 and 2
    both of the initial weights), and not those of the weights that learn from it."""
    agent = FlatDTSIL("apple_gold", _cfg("dtsil", 2, "inline", "collector_overlap=true"))
    policy = agent.net
    snapshots, batches = [], []
    update = agent.learner.update

    def recording_update(result):
        snapshots.append(copy.deepcopy(policy.state_dict()))  # the weights before this update
        batches.append(result.rollout)
        return update(result)

    agent.learner.update = recording_update
    for _ in range(4):
        agent.iterate()

    def log_probs(weights, r):
        ref = copy.deepcopy(policy)
        ref.load_state_dict(weights)
        with torch.no_grad():
            ev = ref.evaluate_actions(None, r.emb, r.demo, r.demo_mask, r.reset, r.h0, r.actions)
        return ev.log_prob.numpy()

    for k in range(1, 4):  # batches[k] was collected with the weights before update k - 1
        r = batches[k]
        np.testing.assert_allclose(log_probs(snapshots[k - 1], r), r.log_probs, atol=1e-5)
        assert not np.allclose(log_probs(snapshots[k], r), r.log_probs, atol=1e-5)
    np.testing.assert_allclose(log_probs(snapshots[0], batches[0]), batches[0].log_probs, atol=1e-5)


def test_ppo_exp_counts_every_workers_visits():
    agent = FlatDTSIL("apple_gold", _cfg("ppo_exp"))
    for _ in range(3):
        agent.iterate()
    counter = agent.collector.counter
    assert int(counter.state_dict()["counts"].sum()) == agent.env_steps


def test_ppo_sil_learns_from_the_workers_episodes():
    agent = FlatDTSIL("apple_gold", _cfg("ppo_sil"))
    rows = [agent.iterate() for _ in range(6)]
    assert len(agent.learner.sil_buffer) > 0
    assert any(np.isfinite(r.sil_loss) for r in rows)


@pytest.mark.parametrize("overlap", [False, True])
def test_ray_actors_give_the_inline_run(overlap):
    pytest.importorskip("ray")
    import ray

    extra = f"collector_overlap={overlap}"
    inline = FlatDTSIL("apple_gold", _cfg("dtsil", 2, "inline", extra))
    want = _strip([inline.iterate() for _ in range(3)])
    try:
        remote = FlatDTSIL("apple_gold", _cfg("dtsil", 2, "ray", extra))
        got = _strip([remote.iterate() for _ in range(3)])
        remote.collector.close()
    finally:
        ray.shutdown()
    assert _same(got, want)
    for p, q in zip(inline.net.parameters(), remote.net.parameters(), strict=True):
        assert torch.equal(p, q)


def test_atari_workers_send_observations_only_to_the_learner():
    pytest.importorskip("ale_py")
    from hdtsil.config import apply_overrides, default_config_for

    cfg = apply_overrides(
        default_config_for(tasks.get("montezuma"), "dtsil"),
        ["ppo.num_envs=4", "ppo.num_steps=128", "sl.min_demos=1", "sl.num_segments=4",
         "sl.updates_below=1", "net.hidden_size=16", "net.attention_units=16",
         "net.embed_units=8", "total_steps=64", "collectors=2", "collector_backend=inline"],
    )  # fmt: skip
    agent = FlatDTSIL("montezuma", cfg)
    while len(agent.buffer) == 0 and agent.updates < 20:  # until a game is over
        agent.iterate()
    held = [e for e in agent.buffer.entries() if e.demo.obs is not None]
    assert held and held[0].demo.obs.shape[1:] == (1, 84, 84)  # newest frames (framestack)
    for entries in agent.collector.replica_entries():
        assert _entries(entries) == _entries(agent.buffer.entries("stored"))
        assert all(e.demo.obs is None for e in entries)


# ----------------------------------------------------------------------------- the hierarchy


def _hier_cfg(backend: str = "inline", overlap: bool = False):
    return tiny_config(collectors="2", collector_backend=backend, collector_overlap=str(overlap))


def _hier_rows(agent, k: int) -> list[tuple]:
    """k iterations' metrics rows without the timing columns (NaN as a string)."""
    out = []
    for _ in range(k):
        m = replace(agent.iterate(), time_s=0.0, steps_per_s=0.0)
        out.append(tuple("nan" if v != v else v for v in m.values(agent.extra_columns)))
    return out


def _same_nets(a, b) -> bool:
    pairs = zip(
        [*a.high.net.parameters(), *a.low.net.parameters()],
        [*b.high.net.parameters(), *b.low.net.parameters()],
        strict=True,
    )
    return all(torch.equal(p, q) for p, q in pairs)


def test_hierarchy_replicas_hold_the_learners_buffer_and_decisions_name_their_worlds():
    agent = HierarchicalDTSIL("train12", _hier_cfg())
    rows = [agent.iterate() for _ in range(4)]
    assert rows[-1].env_steps == 4 * 64 and rows[-1].num_cells > 1
    want = _entries(agent.buffer.entries("stored"))
    for got in agent.collector.replica_entries():
        assert _entries(got) == want
    res = agent.collector.collect(agent.progress)
    assert {fe.env_id for fe in res.episodes} <= set(range(4))
    assert res.rollout.subgoal.shape == (16, 4, 5) and res.rollout.subgoal_done.shape == (16, 4)
    d = res.decisions
    assert set(d.env.tolist()) <= set(range(4)) and d.subgoals >= len(d.actions)


@pytest.mark.parametrize("overlap", [False, True])
def test_hierarchy_workers_resume_exactly(tmp_path, overlap):
    a = HierarchicalDTSIL("train12", _hier_cfg(overlap=overlap))
    _hier_rows(a, 2)
    a.save(tmp_path / "a.pt")
    rest_a = _hier_rows(a, 2)
    b = HierarchicalDTSIL.load(tmp_path / "a.pt")
    assert isinstance(b.collector, RemoteCollector)
    assert _hier_rows(b, 2) == rest_a
    assert _same_nets(a, b) and a.buffer.to_bytes() == b.buffer.to_bytes()


def test_hierarchy_overlap_collects_with_the_weights_from_before_the_last_update():
    """As the flat agent's: rollout k + 1 (the low level's log-probabilities) comes from the
    weights learned up to update k - 1, not from those that learn from it."""
    agent = HierarchicalDTSIL("train12", _hier_cfg(overlap=True))
    low = agent.low.net
    snapshots, batches = [], []
    update = agent.learner.update

    def recording_update(result):
        snapshots.append(copy.deepcopy(low.state_dict()))
        batches.append(result.rollout)
        return update(result)

    agent.learner.update = recording_update
    for _ in range(4):
        agent.iterate()

    def log_probs(weights, r):
        ref = copy.deepcopy(low)
        ref.load_state_dict(weights)
        with torch.no_grad():
            return (
                ref.dist_value(r.obs, r.subgoal, None)[0]
                .log_prob(torch.as_tensor(r.actions))
                .numpy()
            )

    for k in range(1, 4):
        r = batches[k]
        np.testing.assert_allclose(log_probs(snapshots[k - 1], r), r.log_probs, atol=1e-5)
        assert not np.allclose(log_probs(snapshots[k], r), r.log_probs, atol=1e-5)


@pytest.mark.parametrize("overlap", [False, True])
def test_hierarchy_ray_actors_give_the_inline_run(overlap):
    pytest.importorskip("ray")
    import ray

    inline = HierarchicalDTSIL("train12", _hier_cfg("inline", overlap))
    want = _hier_rows(inline, 3)
    try:
        remote = HierarchicalDTSIL("train12", _hier_cfg("ray", overlap))
        got = _hier_rows(remote, 3)
        remote.collector.close()
    finally:
        ray.shutdown()
    assert got == want
    assert _same_nets(inline, remote) and inline.buffer.to_bytes() == remote.buffer.to_bytes()

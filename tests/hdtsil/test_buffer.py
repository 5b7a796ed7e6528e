"""TrajectoryBuffer: Alg. 3 update and Alg. 5 grafts against a slow reference, Alg. 2 / 4
sampling, observation retention (B.3), memory, persistence."""

from __future__ import annotations

import io
import math
import os
import struct

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import hdtsil.buffer.fileformat as fileformat_mod
import hdtsil.buffer.index as index_mod
import hdtsil.buffer.store as store_mod
from hdtsil.buffer import (
    FORMAT_VERSION,
    BufferConfig,
    BufferFormatError,
    Episode,
    TrajectoryBuffer,
)
from hdtsil.buffer.schedules import (
    OFFICIAL_RELEASE_SCHEDULE,
    ConstantSchedule,
    LinearSchedule,
    schedule_from_dict,
    schedule_to_dict,
)
from hdtsil.embedding import EmbeddingSpec
from tests.hdtsil.reference_buffer import ReferenceBuffer
from tests.hypothesis_profiles import examples

# Grid positions 0..4 are cells 0..4; the third dimension (cumulative positive reward) is exact.
SPEC3 = EmbeddingSpec(dim=3, location_dims=(0, 1), low=(0.0, 0.0), high=(5.0, 5.0), delta=0.2)
# Locations only: hand-made episodes are lists of (x, y) cells.
SPEC2 = EmbeddingSpec(dim=2, location_dims=(0, 1), low=(0.0, 0.0), high=(10.0, 10.0), delta=0.1)
EXPLORE = ConstantSchedule(0.0)
EXPLOIT = ConstantSchedule(1.0)


def ep2(cells, rewards=None, actions=None, obs: bool = False) -> Episode:
    """An episode through the given (x, y) cells of SPEC2."""
    e = np.asarray(cells, dtype=np.float32).reshape(-1, 2)
    t = len(e) - 1
    r = np.zeros(t, np.float32) if rewards is None else np.asarray(rewards, np.float32)
    a = np.arange(t, dtype=np.int64) if actions is None else np.asarray(actions, np.int64)
    o = (
        (np.arange(t + 1, dtype=np.uint8)[:, None] + 10 * e[:, :1].astype(np.uint8))
        if obs
        else None
    )
    return Episode(e, a, r, o)


def cells_of(demo) -> list[tuple[int, int]]:
    return [tuple(int(v) for v in row) for row in demo.embeddings]


def entry_map(buf: TrajectoryBuffer) -> dict:
    return {(e.start_key, e.key): e for e in buf.entries()}


# ----------------------------------------------------------------------------------------------
# Reference comparison
# ----------------------------------------------------------------------------------------------


def assert_same_as_reference(buf: TrajectoryBuffer, ref: ReferenceBuffer) -> None:
    got = list(buf.entries())
    assert [(e.start_key, e.key) for e in got] == [(r.start, r.end) for r in ref.entries]
    d = buf.spec.dim
    for g, r in zip(got, ref.entries, strict=True):
        assert g.visits == r.count, (g.key, g.visits, r.count)
        assert g.demo.concatenated == r.concatenated, g.key
        np.testing.assert_array_equal(
            g.demo.embeddings, np.asarray(r.embeddings, np.float32).reshape(-1, d)
        )
        np.testing.assert_array_equal(g.demo.actions, np.asarray(r.actions, np.int64).reshape(-1))
        np.testing.assert_array_equal(g.demo.rewards, np.asarray(r.rewards, np.float32))
        assert g.demo.total_reward == pytest.approx(r.total * buf.config.reward_resolution)
        if r.holds_obs:
            assert g.demo.obs is not None
            np.testing.assert_array_equal(g.demo.obs, np.asarray(r.obs))
        else:
            assert g.demo.obs is None


@st.composite
def episode_streams(draw, max_episodes: int = 12, max_len: int = 10, graft_friendly=False):
    """Random walks on a 5x5 grid from a few starts, sparse rewards, cumulative reward dim.

    ``graft_friendly``: nearby starts, no reward dimension and frequent rewards, so that
    episodes from different starts share cells and Alg. 5 grafts happen often.
    """
    n = draw(st.integers(1, max_episodes))
    if graft_friendly:
        starts = [(0, 0), (1, 1), (2, 0)]
        use_reward_dim = False
        reward_values = [0.0, 0.0, 1.0, -0.05, 0.5]
    else:
        starts = [(0, 0), (4, 4), (0, 4)][: draw(st.integers(1, 3))]
        use_reward_dim = draw(st.booleans())
        reward_values = [0.0, 0.0, 0.0, 1.0, -0.05, 0.5]
    moves = [(0, -1), (0, 1), (-1, 0), (1, 0), (0, 0)]
    eps = []
    for _ in range(n):
        x, y = draw(st.sampled_from(starts))
        t = draw(st.integers(0, max_len))
        acts = draw(st.lists(st.integers(0, 4), min_size=t, max_size=t))
        rews = draw(st.lists(st.sampled_from(reward_values), min_size=t, max_size=t))
        cum = 0.0
        states = [(x, y, cum)]
        for a, r in zip(acts, rews, strict=True):
            dx, dy = moves[a]
            x, y = min(max(x + dx, 0), 4), min(max(y + dy, 0), 4)
            cum += max(r, 0.0)
            states.append((x, y, cum if use_reward_dim else 0.0))
        emb = np.asarray(states, dtype=np.float32)
        obs = np.arange(t + 1, dtype=np.uint8)[:, None] * np.uint8(3) + np.uint8(len(eps))
        with_obs = draw(st.booleans())
        eps.append(
            Episode(emb, np.asarray(acts, np.int64), np.asarray(rews, np.float32),
                    np.repeat(obs, 2, axis=1) if with_obs else None)
        )  # fmt: skip
    splits = sorted(set(draw(st.lists(st.integers(1, n), max_size=4))) | {n})
    return eps, splits


def run_both(eps, splits, cfg: BufferConfig, compact_between: bool = False):
    buf = TrajectoryBuffer(SPEC3, cfg, seed=0)
    ref = ReferenceBuffer(
        SPEC3,
        random_initial=cfg.random_initial,
        include_start=cfg.include_start,
        store_obs=cfg.store_obs,
        obs_max_visits=cfg.obs_max_visits,
        graft_ends=cfg.graft_ends,
    )
    lo = 0
    for hi in splits:
        buf.add_episodes(eps[lo:hi])
        for e in eps[lo:hi]:
            ref.add_episode(e.embeddings, e.actions, e.rewards, e.obs)
        if compact_between:
            buf.compact()
        lo = hi
    return buf, ref


configs = st.builds(
    BufferConfig,
    random_initial=st.booleans(),
    include_start=st.booleans(),
    store_obs=st.booleans(),
    obs_max_visits=st.sampled_from([None, 1, 2, 3]),
    graft_ends=st.sampled_from(["final", "every"]),
)


@settings(max_examples=examples(80), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(stream=episode_streams(), cfg=configs, compact_between=st.booleans())
def test_update_matches_reference(stream, cfg, compact_between):
    """Same cells, same stored trajectories (and obs), same counts as offering every prefix in
    turn; whatever the batching of the stream and whenever the store is compacted."""
    eps, splits = stream
    buf, ref = run_both(eps, splits, cfg, compact_between)
    assert_same_as_reference(buf, ref)
    # top-K ordering agrees with the reference's sort
    if not cfg.random_initial and len(ref.entries):
        want = ref.top(3)
        got = buf.top(3)
        assert [cells_of(g) for g in got] == [
            [tuple(int(v) for v in row) for row in np.asarray(w.embeddings)] for w in want
        ]


@settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    stream=episode_streams(max_episodes=14, graft_friendly=True),
    include_start=st.booleans(),
    obs_max_visits=st.sampled_from([None, 2, 4]),
    compact_between=st.booleans(),
    graft_ends=st.sampled_from(["final", "every"]),
)
def test_grafts_match_reference(stream, include_start, obs_max_visits, compact_between, graft_ends):
    """Alg. 5 on streams where episodes from different starts share cells: same entries,
    trajectories, counts, observations and concatenation flags as the brute-force search over
    all grafts, with the concatenations ending at e_T (Alg. 5) or at every state."""
    eps, splits = stream
    cfg = BufferConfig(
        random_initial=True, include_start=include_start, obs_max_visits=obs_max_visits,
        graft_ends=graft_ends,
    )  # fmt: skip
    buf, ref = run_both(eps, splits, cfg, compact_between)
    assert_same_as_reference(buf, ref)


@settings(max_examples=examples(80), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(stream=episode_streams(max_episodes=8, graft_friendly=True), cfg=configs)
def test_update_with_hash_collisions_matches_reference(stream, cfg):
    """Every row hashing alike forces the exact regrouping path: results unchanged."""
    eps, splits = stream
    original = index_mod._row_hash
    index_mod._row_hash = lambda keys: np.zeros(len(keys), dtype=np.uint64)
    try:
        buf, ref = run_both(eps, splits, cfg)
    finally:
        index_mod._row_hash = original
    assert_same_as_reference(buf, ref)


@settings(max_examples=examples(40), deadline=None)
@given(
    batches=st.lists(
        st.lists(st.tuples(st.integers(-3, 3), st.integers(-3, 3)), max_size=30), max_size=8
    ),
    degenerate=st.booleans(),
)
def test_key_index_matches_a_dict(batches, degenerate):
    """The vectorised hash table finds exactly what a dict of key tuples finds, including
    when every hash collides (all keys then live in the exact overflow dict)."""
    original = index_mod._row_hash
    if degenerate:
        index_mod._row_hash = lambda keys: np.full(len(keys), 7, dtype=np.uint64)
    try:
        index = index_mod._KeyIndex()
        keys = np.zeros((0, 2), dtype=np.int64)
        want: dict[tuple[int, int], int] = {}
        for batch in batches:
            rows = np.array(sorted(set(batch)), dtype=np.int64).reshape(-1, 2)
            ids, h, taken = index.find(rows, keys)
            assert ids.tolist() == [want.get(tuple(r), -1) for r in rows.tolist()]
            new = np.flatnonzero(ids < 0)
            new_ids = np.arange(len(keys), len(keys) + len(new))
            index.insert(rows[new], h[new], new_ids, taken[new])
            keys = np.concatenate([keys, rows[new]])
            want.update({tuple(r): i for r, i in zip(rows[new].tolist(), new_ids, strict=True)})
        probe = np.array([[a, b] for a in range(-4, 5) for b in range(-4, 5)], dtype=np.int64)
        assert index.find(probe, keys)[0].tolist() == [
            want.get(tuple(r), -1) for r in probe.tolist()
        ]
    finally:
        index_mod._row_hash = original


def test_key_index_grows():
    rng = np.random.default_rng(0)
    rows = np.unique(rng.integers(-1000, 1000, (6000, 3)), axis=0)
    index = index_mod._KeyIndex()
    for lo in range(0, len(rows), 700):
        part = rows[lo : lo + 700]
        ids, h, taken = index.find(part, rows[:lo])
        assert (ids == -1).all()
        index.insert(part, h, np.arange(lo, lo + len(part)), taken)
    assert len(index.t_id) >= 2 * len(rows) and not index.overflow
    np.testing.assert_array_equal(index.find(rows, rows)[0], np.arange(len(rows)))


def test_automatic_compaction_keeps_results(monkeypatch):
    """With a tiny compaction threshold the store is compacted during updates, unchanged."""
    monkeypatch.setattr(store_mod, "_MIN_CHECK", 8)
    rng = np.random.default_rng(3)
    cfg = BufferConfig(random_initial=True, obs_max_visits=2)
    buf = TrajectoryBuffer(SPEC3, cfg)
    ref = ReferenceBuffer(SPEC3, random_initial=True, obs_max_visits=2)
    stored = []
    for i in range(60):
        t = int(rng.integers(1, 12))
        start = [(0, 0), (4, 4)][i % 2]
        xy = np.clip(np.array(start) + np.cumsum(rng.integers(-1, 2, (t, 2)), 0), 0, 4)
        emb = np.concatenate([[start], xy]).astype(np.float32)
        emb = np.concatenate([emb, np.zeros((t + 1, 1), np.float32)], 1)
        rew = rng.choice([0.0, 0.0, 1.0], t).astype(np.float32)
        obs = np.arange(t + 1, dtype=np.uint8)[:, None]
        e = Episode(emb, rng.integers(0, 5, t), rew, obs)
        buf.add_episode(e)
        ref.add_episode(e.embeddings, e.actions, e.rewards, e.obs)
        stored.append(buf.stats().num_stored_steps)
    assert_same_as_reference(buf, ref)
    assert min(np.diff(stored)) < 0  # compaction happened during the stream


def test_dead_observations_are_freed(monkeypatch):
    """Observations of entries past obs_max_visits are freed once more than a fifth of the
    held ones are dead: after every update the store holds at most 1.25 x the live ones
    (above the 16-row floor set here), results unchanged."""
    monkeypatch.setattr(store_mod, "_MIN_OBS_CHECK_BYTES", 64 * 16)  # 16 rows of 64 bytes
    rng = np.random.default_rng(5)
    cfg = BufferConfig(obs_max_visits=3)
    buf = TrajectoryBuffer(SPEC3, cfg)
    ref = ReferenceBuffer(SPEC3, obs_max_visits=3)
    held = []
    for _ in range(300):
        t = int(rng.integers(1, 10))
        xy = np.clip(np.cumsum(rng.integers(-1, 2, (t + 1, 2)), 0), 0, 24)
        emb = np.concatenate([xy, np.zeros((t + 1, 1))], 1).astype(np.float32)
        obs = np.repeat(np.arange(t + 1, dtype=np.uint8)[:, None], 64, 1)
        e = Episode(emb, rng.integers(0, 5, t), np.zeros(t, np.float32), obs)
        buf.add_episode(e)
        ref.add_episode(e.embeddings, e.actions, e.rewards, e.obs)
        live = int(buf._needed_obs().sum())
        stored = buf.stats().num_obs_steps
        assert stored <= max(16, store_mod._OBS_SLACK * live), (stored, live)
        held.append(stored)
    assert_same_as_reference(buf, ref)
    assert min(np.diff(held)) < 0  # observations were freed during the stream


# ----------------------------------------------------------------------------------------------
# Alg. 3 on hand-made episodes
# ----------------------------------------------------------------------------------------------


def test_update_rules_by_hand():
    buf = TrajectoryBuffer(SPEC2, BufferConfig())
    # (1,0) visited twice in one episode: both visits count, the higher-reward prefix is kept
    buf.add_episode(ep2([(0, 0), (1, 0), (2, 0), (1, 0)], [0, 1, 0]))
    m = entry_map(buf)
    assert m[(None, (1, 0))].visits == 2
    assert cells_of(m[(None, (1, 0))].demo) == [(0, 0), (1, 0), (2, 0), (1, 0)]
    assert m[(None, (0, 0))].visits == 1 and m[(None, (0, 0))].demo.length == 0
    # lower total: counted, not replaced
    buf.add_episode(ep2([(0, 0), (1, 0)], [0]))
    m = entry_map(buf)
    assert m[(None, (1, 0))].visits == 3
    assert m[(None, (1, 0))].demo.length == 3
    # same total with fewer steps: replaced
    buf.add_episode(ep2([(0, 0), (1, 0)], [1], actions=[7]))
    m = entry_map(buf)
    assert m[(None, (1, 0))].visits == 4
    assert m[(None, (1, 0))].demo.actions.tolist() == [7]
    # same total, same length: the stored one stays
    buf.add_episode(ep2([(0, 0), (1, 0)], [1], actions=[9]))
    assert entry_map(buf)[(None, (1, 0))].demo.actions.tolist() == [7]
    # higher total, longer: replaced
    buf.add_episode(ep2([(0, 0), (3, 3), (1, 0)], [1, 0.5], actions=[4, 5]))
    e = entry_map(buf)[(None, (1, 0))]
    assert e.demo.actions.tolist() == [4, 5] and e.demo.total_reward == pytest.approx(1.5)
    assert e.visits == 6
    assert entry_map(buf)[(None, (0, 0))].visits == 5  # one per episode


def test_include_start_off_skips_the_initial_state():
    buf = TrajectoryBuffer(SPEC2, BufferConfig(include_start=False))
    buf.add_episode(ep2([(0, 0), (1, 0)]))
    assert set(entry_map(buf)) == {(None, (1, 0))}
    buf.add_episode(ep2([(0, 0), (1, 0), (0, 0)]))  # a return to the start cell counts
    m = entry_map(buf)
    assert m[(None, (0, 0))].visits == 1 and m[(None, (0, 0))].demo.length == 2


def test_equal_totals_compare_exactly():
    """0.1 + 0.2 and 0.3 are the same total: the shorter prefix wins."""
    buf = TrajectoryBuffer(SPEC2, BufferConfig())
    buf.add_episode(ep2([(0, 0), (5, 5), (1, 1), (2, 2)], [0.1, 0.2, 0.0]))
    buf.add_episode(ep2([(0, 0), (9, 9), (2, 2)], [0.3, 0.0]))
    assert entry_map(buf)[(None, (2, 2))].demo.length == 2


def test_batch_equals_one_by_one():
    rng = np.random.default_rng(0)
    eps = []
    for _ in range(40):
        t = int(rng.integers(0, 20))
        cells = np.concatenate([[[0, 0]], rng.integers(0, 6, (t, 2))])
        eps.append(ep2(cells, rng.choice([0.0, 1.0, 0.5], t)))
    a = TrajectoryBuffer(SPEC2, BufferConfig(), seed=1)
    b = TrajectoryBuffer(SPEC2, BufferConfig(), seed=1)
    a.add_episodes(eps)
    for e in eps:
        b.add_episode(e)
    ea, eb = list(a.entries()), list(b.entries())
    assert [(x.key, x.visits, cells_of(x.demo)) for x in ea] == [
        (x.key, x.visits, cells_of(x.demo)) for x in eb
    ]


# ----------------------------------------------------------------------------------------------
# Sampling (Alg. 2, Alg. 4)
# ----------------------------------------------------------------------------------------------


def test_empty_buffer_gives_the_zero_demo():
    for cfg in (BufferConfig(), BufferConfig(random_initial=True)):
        buf = TrajectoryBuffer(SPEC2, cfg)
        starts = np.zeros((3, 2)) if cfg.random_initial else None
        demos = buf.sample(3, 0.9, starts)
        assert len(demos) == 3
        for d in demos:
            assert d.is_zero and not d.exploit and d.length == 0
            assert d.embeddings.shape == (1, 2) and not d.embeddings.any()
            assert d.actions.shape == (0,) and d.rewards.shape == (0,) and d.obs is None
    s = TrajectoryBuffer(SPEC2).stats()
    assert s.num_cells == 0 and math.isnan(s.best_total_reward) and math.isnan(s.mean_visit_count)


def _chi_square_critical(df: int, alpha_z: float = 3.09) -> float:
    """Upper 0.1 % point of chi-square(df) by the Wilson-Hilferty approximation."""
    return df * (1 - 2 / (9 * df) + alpha_z * math.sqrt(2 / (9 * df))) ** 3


def test_exploration_frequencies_follow_inverse_sqrt_visits():
    buf = TrajectoryBuffer(SPEC2, BufferConfig(schedule=EXPLORE), seed=5)
    # cell (i, 1) visited i**2 times (i = 1..5): weights 1, 1/2, ..., 1/5
    for i in range(1, 6):
        for _ in range(i * i):
            buf.add_episode(ep2([(0, 0), (i, 1)]))
    n = 20000
    demos = buf.sample(n, 0.3)
    assert not any(d.exploit for d in demos)
    entries = list(buf.entries())
    counts = {e.key: 0 for e in entries}
    for d in demos:
        counts[cells_of(d)[-1]] += 1
    visits = np.array([e.visits for e in entries], dtype=float)
    observed = np.array([counts[e.key] for e in entries], dtype=float)
    crit = _chi_square_critical(len(entries) - 1)

    def chi2(weights):
        expected = n * weights / weights.sum()
        return float(((observed - expected) ** 2 / expected).sum())

    assert chi2(1 / np.sqrt(visits)) < crit
    # the test has power: uniform and 1/n weights are rejected
    assert chi2(np.ones_like(visits)) > crit
    assert chi2(1 / visits) > crit


def test_exploitation_draws_uniformly_among_top_k():
    buf = TrajectoryBuffer(SPEC2, BufferConfig(top_k=3, schedule=EXPLOIT), seed=2)
    buf.add_episode(ep2([(0, 0), (1, 0)], [2.0]))  # total 2, length 1
    buf.add_episode(ep2([(0, 0), (5, 5), (2, 0)], [0, 2.0]))  # total 2, length 2
    buf.add_episode(ep2([(0, 0), (3, 0)], [3.0]))  # total 3: the best
    buf.add_episode(ep2([(0, 0), (4, 0)], [2.0]))  # total 2, length 1, younger than (1, 0)
    buf.add_episode(ep2([(0, 0), (6, 0)], [1.0]))
    top = buf.top()
    assert [cells_of(d)[-1] for d in top] == [(3, 0), (1, 0), (4, 0)]
    n = 30_000
    demos = buf.sample(n, 0.0)
    assert all(d.exploit for d in demos)
    ends = [cells_of(d)[-1] for d in demos]
    assert set(ends) == {(3, 0), (1, 0), (4, 0)}
    for cell in set(ends):  # each a third, within 4 sigma (+-1.1 points)
        assert abs(ends.count(cell) / n - 1 / 3) < 4 * math.sqrt(2 / 9 / n)
    assert [cells_of(d)[-1] for d in TrajectoryBuffer(SPEC2).top()] == []


def test_exploit_gap_keeps_only_the_near_best_among_the_top_k():
    """exploit_gap g: candidates are the top-K of the trajectories within g of the best total
    (fewer than K when fewer reach it); the buffer file keeps the setting."""

    def filled(gap):
        buf = TrajectoryBuffer(SPEC2, BufferConfig(top_k=3, schedule=EXPLOIT, exploit_gap=gap))
        buf.add_episode(ep2([(0, 0), (1, 0)], [2.0]))
        buf.add_episode(ep2([(0, 0), (3, 0)], [3.0]))  # the best
        buf.add_episode(ep2([(0, 0), (5, 5), (2, 0)], [1.0, 2.0]))  # total 3, longer
        buf.add_episode(ep2([(0, 0), (6, 0)], [2.5]))
        return buf

    buf = filled(0.0)
    assert [cells_of(d)[-1] for d in buf.top()] == [(3, 0), (2, 0)]
    assert {cells_of(d)[-1] for d in buf.sample(400, 0.0)} == {(3, 0), (2, 0)}
    assert [cells_of(d)[-1] for d in filled(0.5).top()] == [(3, 0), (2, 0), (6, 0)]
    assert [cells_of(d)[-1] for d in filled(None).top()] == [(3, 0), (2, 0), (6, 0)]
    cfg = buf.config
    assert "exploit_gap" not in BufferConfig().to_dict()  # files as before when unset
    assert BufferConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="exploit_gap must be None or a finite number >= 0"):
        BufferConfig(exploit_gap=-1.0)


def test_exploitation_probability_follows_the_schedule():
    buf = TrajectoryBuffer(SPEC2, BufferConfig(schedule=LinearSchedule()), seed=4)
    buf.add_episode(ep2([(0, 0), (1, 0)]))
    for progress, p in ((0.0, 0.0), (0.3, 0.3), (1.0, 1.0)):
        k = sum(d.exploit for d in buf.sample(4000, progress))
        assert abs(k / 4000 - p) < 4 * math.sqrt(max(p * (1 - p), 1e-9) / 4000) + 1e-9


def test_schedules():
    lin = LinearSchedule()
    assert lin(0.0) == 0.0 and lin(0.25) == 0.25 and lin(1.0) == 1.0 and lin(2.0) == 1.0
    assert OFFICIAL_RELEASE_SCHEDULE(0.875) == 1.0
    assert OFFICIAL_RELEASE_SCHEDULE(0.4375) == pytest.approx(0.5)
    assert OFFICIAL_RELEASE_SCHEDULE(0.95) == 1.0
    assert ConstantSchedule(0.3)(0.9) == 0.3
    for bad in (lambda: LinearSchedule(0.0), lambda: ConstantSchedule(1.5)):
        with pytest.raises(ValueError):
            bad()
    with pytest.raises(ValueError, match="finite"):
        lin(float("nan"))
    for s in (lin, OFFICIAL_RELEASE_SCHEDULE, ConstantSchedule(0.2)):
        assert schedule_from_dict(schedule_to_dict(s)) == s
    with pytest.raises(ValueError, match="unknown schedule"):
        schedule_from_dict({"type": "cosine"})


def test_random_initial_sampling_is_restricted_to_the_start_cell():
    cfg = BufferConfig(random_initial=True, schedule=ConstantSchedule(0.5))
    buf = TrajectoryBuffer(SPEC2, cfg, seed=0)
    buf.add_episode(ep2([(0, 0), (1, 0), (2, 0)], [0, 1]))
    buf.add_episode(ep2([(9, 9), (8, 9)], [0]))
    starts = np.array([[0.02, 0.03], [9.5, 9.1], [5.0, 5.0]] * 50)
    demos = buf.sample(150, 0.0, starts)
    for i, d in enumerate(demos):
        if i % 3 == 2:
            assert d.is_zero  # nothing stored from (5, 5)
        else:
            assert not d.is_zero
            assert cells_of(d)[0] == [(0, 0), (9, 9)][i % 3]
    assert {cells_of(d)[-1] for d in demos[0::3]} == {(0, 0), (1, 0), (2, 0)}
    # exploitation from (0, 0) picks its best trajectory only
    ex = [d for d in demos[0::3] if d.exploit]
    assert ex and all(cells_of(d)[-1] == (2, 0) for d in ex)
    with pytest.raises(ValueError, match="start_embeddings"):
        buf.sample(2, 0.0)
    with pytest.raises(ValueError, match="shape"):
        buf.sample(2, 0.0, np.zeros((3, 2)))


def test_sampling_is_deterministic_per_seed():
    def draws(seed):
        buf = TrajectoryBuffer(SPEC2, BufferConfig(top_k=2), seed=seed)
        for i in range(10):
            buf.add_episode(ep2([(0, 0), (i, 1), (i, 2)], [0, i % 3]))
        return [cells_of(d) for d in buf.sample(50, 0.5)]

    assert draws(1) == draws(1)
    assert draws(1) != draws(2)


def test_sample_uniform():
    buf = TrajectoryBuffer(SPEC2, BufferConfig(obs_max_visits=2), seed=0)
    assert buf.sample_uniform(3) == []
    buf.add_episode(ep2([(0, 0), (1, 0)], obs=True))
    buf.add_episode(ep2([(0, 0), (2, 0)], obs=True))  # (0, 0) now visited twice: no obs
    assert len(buf.sample_uniform(10)) == 10
    with_obs = buf.sample_uniform(50, with_obs=True)
    assert {cells_of(d)[-1] for d in with_obs} == {(1, 0), (2, 0)}
    assert all(d.obs is not None for d in with_obs)


# ----------------------------------------------------------------------------------------------
# Alg. 5: grafting a rewarding episode onto other starts' trajectories
# ----------------------------------------------------------------------------------------------

A = (0, 0)  # start cell A
B = (9, 9)  # start cell B


def ri_buffer(**kw) -> TrajectoryBuffer:
    return TrajectoryBuffer(SPEC2, BufferConfig(random_initial=True, **kw))


def test_graft_creates_new_entries_for_other_starts():
    buf = ri_buffer()
    buf.add_episode(ep2([A, (1, 0), (2, 0)], [0, 0.5], actions=[1, 2]))
    buf.add_episode(ep2([B, (2, 0), (3, 0), (4, 0)], [0, 0, 1], actions=[5, 6, 7]))
    m = entry_map(buf)
    g = m[(A, (4, 0))]
    assert cells_of(g.demo) == [A, (1, 0), (2, 0), (3, 0), (4, 0)]
    assert g.demo.actions.tolist() == [1, 2, 6, 7]
    assert g.demo.rewards.tolist() == [0, 0.5, 0, 1]
    assert g.demo.total_reward == pytest.approx(1.5) and g.visits == 1
    assert g.demo.concatenated
    # Alg. 5: the concatenation ends at the episode's final state only
    assert (A, (3, 0)) not in m
    # the junction entry itself is unchanged, and B's own entries are ordinary
    assert m[(A, (2, 0))].demo.length == 2 and m[(A, (2, 0))].visits == 1
    assert cells_of(m[(B, (4, 0))].demo) == [B, (2, 0), (3, 0), (4, 0)]
    assert not m[(A, (2, 0))].demo.concatenated and not m[(B, (4, 0))].demo.concatenated
    # no graft onto B from A's earlier episode (it had no junction with a later A episode)
    assert (B, (1, 0)) not in m
    # graft_ends="every": a concatenation ends at each state from the junction on
    every = ri_buffer(graft_ends="every")
    every.add_episode(ep2([A, (1, 0), (2, 0)], [0, 0.5], actions=[1, 2]))
    every.add_episode(ep2([B, (2, 0), (3, 0), (4, 0)], [0, 0, 1], actions=[5, 6, 7]))
    m = entry_map(every)
    assert m[(A, (3, 0))].demo.length == 3 and m[(A, (3, 0))].visits == 1
    assert m[(A, (3, 0))].demo.concatenated
    assert cells_of(m[(A, (4, 0))].demo) == [A, (1, 0), (2, 0), (3, 0), (4, 0)]


def test_graft_replaces_a_worse_entry_and_keeps_its_count():
    buf = ri_buffer()
    buf.add_episode(ep2([A, (2, 0), (5, 0), (4, 0)]))  # (A, (4, 0)) total 0
    buf.add_episode(ep2([A, (4, 0)]))  # visited again: count 2
    buf.add_episode(ep2([B, (2, 0), (4, 0)], [0, 1]))
    e = entry_map(buf)[(A, (4, 0))]
    assert cells_of(e.demo) == [A, (2, 0), (4, 0)] and e.demo.total_reward == 1.0
    assert e.visits == 2


def test_graft_keeps_a_better_entry():
    buf = ri_buffer()
    buf.add_episode(ep2([A, (2, 0), (5, 0), (4, 0)], [0, 0, 3]))  # (A, (4, 0)) total 3
    buf.add_episode(ep2([B, (2, 0), (4, 0)], [0, 1]))
    e = entry_map(buf)[(A, (4, 0))]
    assert cells_of(e.demo) == [A, (2, 0), (5, 0), (4, 0)] and e.visits == 1


def test_graft_ties_go_to_the_shorter_trajectory():
    buf = ri_buffer()
    buf.add_episode(ep2([A, (2, 0), (5, 0), (4, 0)], [0, 0, 1]))  # total 1, length 3
    buf.add_episode(ep2([A, (3, 3), (3, 4)], [0, 0]))
    buf.add_episode(ep2([A, (3, 3), (3, 4)], [0, 0]))  # (A, (3, 4)) length 2
    buf.add_episode(ep2([B, (2, 0), (4, 0)], [0, 1]))
    m = entry_map(buf)
    assert cells_of(m[(A, (4, 0))].demo) == [A, (2, 0), (4, 0)]  # total 1, length 2 < 3
    # (A, (3, 4)) has total 0 and length 2; the graft via (3, 3) has total 0, length 3: kept
    buf.add_episode(ep2([B, (3, 3), (7, 7), (3, 4), (5, 5)], [0, 0, 0, 1]))
    m = entry_map(buf)
    assert cells_of(m[(A, (3, 4))].demo) == [A, (3, 3), (3, 4)]
    assert m[(A, (3, 4))].visits == 2
    assert cells_of(m[(A, (5, 5))].demo) == [A, (3, 3), (3, 4), (5, 5)]  # via (A, (3, 4))
    # equal total and equal length: the stored trajectory stays
    buf2 = ri_buffer()
    buf2.add_episode(ep2([A, (6, 0), (4, 0)], [0, 1], actions=[1, 1]))
    buf2.add_episode(ep2([A, (2, 0)], [0]))
    buf2.add_episode(ep2([B, (2, 0), (4, 0)], [0, 1], actions=[3, 3]))
    assert entry_map(buf2)[(A, (4, 0))].demo.actions.tolist() == [1, 1]


def test_no_graft_without_positive_total_reward():
    for rewards in ([0, 0], [1, -2]):  # total 0; a positive step but negative total
        buf = ri_buffer()
        buf.add_episode(ep2([A, (2, 0)]))
        buf.add_episode(ep2([B, (2, 0), (4, 0)], rewards))
        assert (A, (4, 0)) not in entry_map(buf)


def test_no_graft_from_the_same_start_or_without_junction():
    buf = ri_buffer()
    buf.add_episode(ep2([A, (2, 0)]))
    buf.add_episode(ep2([A, (3, 0), (4, 0)], [0, 1]))  # same start: ordinary update only
    assert set(entry_map(buf)) == {(A, A), (A, (2, 0)), (A, (3, 0)), (A, (4, 0))}
    buf.add_episode(ep2([B, (7, 7), (8, 8)], [0, 1]))  # other start, no shared cell
    assert {k for k in entry_map(buf) if k[0] == A} == {(A, A), (A, (2, 0)), (A, (3, 0)),
                                                          (A, (4, 0))}  # fmt: skip


def test_graft_picks_the_best_junction():
    buf = ri_buffer()
    buf.add_episode(ep2([A, (2, 0)], [0]))  # (A, (2, 0)) total 0, length 1
    buf.add_episode(ep2([A, (5, 5), (6, 6), (3, 0)], [2, 0, 0]))  # (A, (3, 0)) total 2, length 3
    # the episode passes (2, 0) at t=1 and (3, 0) at t=2, then reaches (4, 0) with reward 1
    buf.add_episode(ep2([B, (2, 0), (3, 0), (4, 0)], [0, 0, 1]))
    e = entry_map(buf)[(A, (4, 0))]
    assert cells_of(e.demo) == [A, (5, 5), (6, 6), (3, 0), (4, 0)]  # via the total-2 junction
    assert e.demo.total_reward == 3.0


def test_graft_ties_between_end_steps_go_to_the_earlier_one():
    """Two grafts to (A, (4, 0)), equal total and length, ending at t' = 3 and t' = 6
    (graft_ends="every": Alg. 5 itself ends every graft at e_T)."""
    buf = ri_buffer(graft_ends="every")
    buf.add_episode(ep2([A, (2, 0)]))  # junction (A, (2, 0)), length 1
    buf.add_episode(ep2([A, (9, 0), (6, 0)]))  # junction (A, (6, 0)), length 2
    cells = [B, (2, 0), (3, 0), (4, 0), (5, 0), (6, 0), (4, 0), (7, 0)]
    buf.add_episode(ep2(cells, [0, 0, 0, 0, 0, 0, 1]))
    assert cells_of(entry_map(buf)[(A, (4, 0))].demo) == [A, (2, 0), (3, 0), (4, 0)]


def test_graft_uses_the_last_visit_of_a_looping_junction():
    buf = ri_buffer()
    buf.add_episode(ep2([A, (2, 0)]))
    # the episode loops: (2, 0) at t=1, (6, 6) at t=2, (2, 0) again at t=3, then (4, 0)
    buf.add_episode(ep2([B, (2, 0), (6, 6), (2, 0), (4, 0)], [0, 0, 0, 1]))
    e = entry_map(buf)[(A, (4, 0))]
    assert cells_of(e.demo) == [A, (2, 0), (4, 0)]  # junction at t=3 skips the loop
    assert (A, (6, 6)) not in entry_map(buf)  # Alg. 5: nothing ends inside the loop
    # graft_ends="every": the loop itself is grafted too, from the first visit
    every = ri_buffer(graft_ends="every")
    every.add_episode(ep2([A, (2, 0)]))
    every.add_episode(ep2([B, (2, 0), (6, 6), (2, 0), (4, 0)], [0, 0, 0, 1]))
    assert cells_of(entry_map(every)[(A, (6, 6))].demo) == [A, (2, 0), (6, 6)]
    assert cells_of(entry_map(every)[(A, (4, 0))].demo) == [A, (2, 0), (4, 0)]


def test_alg5_concatenates_at_the_final_state_only():
    """Alg. 5 on hand-made trajectories from three starts: a rewarding episode from B offers
    each other start one concatenation, stored prefix + the episode from the junction to e_T,
    to the entry (that start, cell of e_T); nothing to the cells it passes on the way."""
    C = (0, 9)
    buf = ri_buffer()
    buf.add_episode(ep2([A, (1, 0), (2, 0)], actions=[1, 2]))  # A reaches the junction (2, 0)
    buf.add_episode(ep2([C, (0, 8), (3, 0)], actions=[3, 4]))  # C reaches the junction (3, 0)
    before = set(entry_map(buf))
    # from B: (2, 0) at t=1, (3, 0) at t=2, the reward on the step to (4, 0), e_T = (5, 0)
    buf.add_episode(ep2([B, (2, 0), (3, 0), (4, 0), (5, 0)], [0, 0, 1, 0], actions=[5, 6, 7, 8]))
    m = entry_map(buf)
    added = set(m) - before
    assert added == {(B, B), (B, (2, 0)), (B, (3, 0)), (B, (4, 0)), (B, (5, 0)), (A, (5, 0)),
                     (C, (5, 0))}  # fmt: skip
    a, c = m[(A, (5, 0))].demo, m[(C, (5, 0))].demo
    assert cells_of(a) == [A, (1, 0), (2, 0), (3, 0), (4, 0), (5, 0)]
    assert a.actions.tolist() == [1, 2, 6, 7, 8] and a.rewards.tolist() == [0, 0, 0, 1, 0]
    assert cells_of(c) == [C, (0, 8), (3, 0), (4, 0), (5, 0)]
    assert c.actions.tolist() == [3, 4, 7, 8] and c.total_reward == 1.0
    assert a.concatenated and c.concatenated and m[(A, (5, 0))].visits == 1
    assert not any(m[k].demo.concatenated for k in m if k[0] == B)
    # Alg. 4 then hands A's start the concatenation (its only rewarding trajectory)
    top = buf.top(1, np.array([*A], np.float32))
    assert len(top) == 1 and top[0].concatenated and cells_of(top[0]) == cells_of(a)
    # an ordinary episode from A that does better replaces it: no longer a concatenation
    buf.add_episode(ep2([A, (4, 4), (5, 0)], [1, 0]))
    e = entry_map(buf)[(A, (5, 0))]
    assert cells_of(e.demo) == [A, (4, 4), (5, 0)] and not e.demo.concatenated
    assert e.visits == 2
    flags = buf.entry_arrays()["concatenated"]
    assert flags.tolist() == [entry.demo.concatenated for entry in buf.entries()]
    assert flags.sum() == 1  # (C, (5, 0))


def test_concatenation_flags_survive_files_and_stay_out_of_files_without_them():
    buf = ri_buffer()
    buf.add_episode(ep2([A, (2, 0)]))
    plain = buf.to_bytes()
    assert b"entry_graft" not in plain  # no concatenation: the column is left out
    buf.add_episode(ep2([B, (2, 0), (4, 0)], [0, 1]))
    data = buf.to_bytes()
    assert b"entry_graft" in data
    back = TrajectoryBuffer.from_bytes(data)
    assert [e.demo.concatenated for e in back.entries()] == [
        e.demo.concatenated for e in buf.entries()
    ]
    assert entry_map(back)[(A, (4, 0))].demo.concatenated
    assert back.to_bytes() == data
    assert not any(e.demo.concatenated for e in TrajectoryBuffer.from_bytes(plain).entries())


def test_graft_ends_setting():
    with pytest.raises(ValueError, match="graft_ends"):
        BufferConfig(random_initial=True, graft_ends="all")
    final = BufferConfig(random_initial=True)
    assert final.graft_ends == "final" and final.to_dict()["graft_ends"] == "final"
    assert BufferConfig.from_dict(final.to_dict()) == final
    # a file written before the field: its random-initial buffer grafted at every state
    legacy = final.to_dict()
    del legacy["graft_ends"]
    assert BufferConfig.from_dict(legacy).graft_ends == "every"
    every = BufferConfig(random_initial=True, graft_ends="every")
    assert "graft_ends" not in every.to_dict()
    assert BufferConfig.from_dict(every.to_dict()) == every
    assert "graft_ends" not in BufferConfig().to_dict()  # outside random-initial mode


def test_graft_carries_observations_when_the_junction_holds_them():
    buf = ri_buffer()
    buf.add_episode(ep2([A, (2, 0)], obs=True))
    buf.add_episode(ep2([B, (2, 0), (4, 0)], [0, 1], obs=True))
    e = entry_map(buf)[(A, (4, 0))]
    a_obs = ep2([A, (2, 0)], obs=True).obs
    b_obs = ep2([B, (2, 0), (4, 0)], obs=True).obs
    np.testing.assert_array_equal(e.demo.obs, np.concatenate([a_obs, b_obs[2:]]))
    buf2 = ri_buffer()
    buf2.add_episode(ep2([A, (2, 0)]))  # junction without obs: the graft has none
    buf2.add_episode(ep2([B, (2, 0), (4, 0)], [0, 1], obs=True))
    assert entry_map(buf2)[(A, (4, 0))].demo.obs is None


# ----------------------------------------------------------------------------------------------
# Observations (B.3) and memory
# ----------------------------------------------------------------------------------------------


def test_observations_kept_only_for_rarely_visited_cells():
    buf = TrajectoryBuffer(SPEC2, BufferConfig(obs_max_visits=3))
    buf.add_episode(ep2([(0, 0), (1, 0)], obs=True))
    assert entry_map(buf)[(None, (1, 0))].demo.obs is not None
    buf.add_episode(ep2([(0, 0), (1, 0)], obs=True))  # n = 2 < 3: still kept
    np.testing.assert_array_equal(entry_map(buf)[(None, (1, 0))].demo.obs, [[0], [11]])
    before = buf.stats().num_obs_steps
    buf.add_episode(ep2([(0, 0), (1, 0)], obs=True))  # n = 3: dropped
    m = entry_map(buf)
    assert m[(None, (1, 0))].demo.obs is None and m[(None, (0, 0))].demo.obs is None
    buf.add_episode(ep2([(0, 0), (2, 0), (3, 0)], obs=True))
    assert entry_map(buf)[(None, (3, 0))].demo.obs is not None
    buf.compact()
    assert buf.stats().num_obs_steps == 3 < before + 3  # only the (3, 0) episode's obs remain
    off = TrajectoryBuffer(SPEC2, BufferConfig(store_obs=False))
    off.add_episode(ep2([(0, 0), (1, 0)], obs=True))
    assert all(e.demo.obs is None for e in off.entries()) and off.stats().num_obs_steps == 0


def test_memory_grows_with_stored_steps_not_their_squares():
    buf = TrajectoryBuffer(SPEC2, BufferConfig())
    cells = [(i % 10, i // 10) for i in range(100)]
    buf.add_episode(ep2(cells))
    s = buf.stats()
    assert s.num_cells == 100 and s.num_stored_steps == 100  # one copy, not 100 * 101 / 2
    # later episodes that improve every cell free the earlier one
    for k in range(1, 5):
        buf.add_episode(ep2(cells, np.full(99, float(k))))
    buf.compact()
    # the last episode, plus the first one cut to e_0 (the start cell's 0-step entry)
    assert buf.stats().num_stored_steps == 100 + 1 and buf.stats().num_episodes == 2
    buf.add_episode(ep2([(0, 0), (20, 20), (21, 21), (1, 0)], [100, 0, 0]))
    buf.compact()
    assert buf.stats().num_stored_steps == 100 + 1 + 4


def test_automatic_compaction_bounds_the_store(monkeypatch):
    monkeypatch.setattr(store_mod, "_MIN_CHECK", 64)
    buf = TrajectoryBuffer(SPEC2, BufferConfig())
    cells = [(i % 10, i // 10) for i in range(50)]
    for k in range(200):
        buf.add_episode(ep2(cells, np.full(49, float(k))))  # each replaces all 50 entries
        assert buf.stats().num_stored_steps <= 4 * 50 + 64


def test_nbytes_counts_the_store():
    buf = TrajectoryBuffer(SPEC2, BufferConfig())
    empty = buf.nbytes
    cells = [(i % 10, i // 10) for i in range(100)]
    buf.add_episode(ep2(cells, obs=True))
    assert buf.nbytes >= empty + 100 * (2 * 4 + 8 + 4 + 1) and buf.stats().nbytes == buf.nbytes


# ----------------------------------------------------------------------------------------------
# Bad input
# ----------------------------------------------------------------------------------------------


def test_bad_episodes_are_refused_clearly():
    with pytest.raises(ValueError, match="rewards"):
        Episode(np.zeros((3, 2)), np.zeros(2, np.int64), np.zeros(3))
    with pytest.raises(ValueError, match="actions"):
        Episode(np.zeros((3, 2)), np.zeros(1, np.int64), np.zeros(2))
    with pytest.raises(ValueError, match="obs"):
        Episode(np.zeros((3, 2)), np.zeros(2, np.int64), np.zeros(2), np.zeros((2, 4)))
    buf = TrajectoryBuffer(SPEC2)
    with pytest.raises(ValueError, match="dims"):
        buf.add_episode(Episode(np.zeros((2, 3)), np.zeros(1, np.int64), np.zeros(1)))
    with pytest.raises(ValueError, match="non-finite"):
        buf.add_episode(Episode(np.array([[0, 0], [np.nan, 0]]), np.zeros(1, np.int64), [0.0]))
    with pytest.raises(ValueError, match="finite"):
        buf.add_episode(Episode(np.zeros((2, 2)), np.zeros(1, np.int64), [np.inf]))
    buf.add_episode(ep2([(0, 0), (1, 0)]))
    with pytest.raises(ValueError, match="dtype"):
        buf.add_episode(Episode(np.zeros((2, 2)), np.array([0.5]), [0.0]))
    with pytest.raises(TypeError, match="Episode"):
        buf.add_episodes([{"embeddings": 1}])
    with pytest.raises(ValueError, match="top_k"):
        BufferConfig(top_k=0)
    with pytest.raises(ValueError, match="obs_max_visits"):
        BufferConfig(obs_max_visits=0)


# ----------------------------------------------------------------------------------------------
# Persistence
# ----------------------------------------------------------------------------------------------


def filled_buffer(random_initial: bool = False) -> TrajectoryBuffer:
    cfg = BufferConfig(
        top_k=2, random_initial=random_initial, obs_max_visits=3, schedule=LinearSchedule(0.875)
    )
    buf = TrajectoryBuffer(SPEC3, cfg, seed=11)
    rng = np.random.default_rng(0)
    for i in range(30):
        t = int(rng.integers(1, 10))
        start = [(0, 0), (4, 4)][i % 2]
        xy = np.clip(np.array(start) + np.cumsum(rng.integers(-1, 2, (t, 2)), 0), 0, 4)
        emb = np.concatenate([[start], xy]).astype(np.float32)
        emb = np.concatenate([emb, np.zeros((t + 1, 1), np.float32)], 1)
        rew = rng.choice([0.0, 0.0, 1.0], t).astype(np.float32)
        obs = rng.integers(0, 255, (t + 1, 2, 2)).astype(np.uint8)
        buf.add_episode(Episode(emb, rng.integers(0, 5, t), rew, obs))
    buf.sample(5, 0.3, np.zeros((5, 3)) if random_initial else None)  # advance the generator
    return buf


def same_entries(a: TrajectoryBuffer, b: TrajectoryBuffer) -> None:
    ea, eb = list(a.entries()), list(b.entries())
    assert len(ea) == len(eb)
    for x, y in zip(ea, eb, strict=True):
        assert (x.key, x.start_key, x.visits) == (y.key, y.start_key, y.visits)
        for f in ("embeddings", "actions", "rewards"):
            np.testing.assert_array_equal(getattr(x.demo, f), getattr(y.demo, f))
        assert (x.demo.obs is None) == (y.demo.obs is None)
        if x.demo.obs is not None:
            np.testing.assert_array_equal(x.demo.obs, y.demo.obs)


def continue_equal(a: TrajectoryBuffer, b: TrajectoryBuffer) -> None:
    starts = np.array([[0, 0, 0], [4, 4, 0]] * 10, dtype=np.float32)
    s = starts if a.config.random_initial else None
    da, db = a.sample(20, 0.5, s), b.sample(20, 0.5, s)
    assert [(cells_of(x), x.exploit) for x in da] == [(cells_of(y), y.exploit) for y in db]
    e = Episode(np.array([[0, 0, 0], [1, 1, 0], [2, 1, 0]], np.float32), np.zeros(2, int), [0, 1])
    a.add_episode(e)
    b.add_episode(e)
    same_entries(a, b)
    assert a.stats().num_cells == b.stats().num_cells


@pytest.mark.parametrize("random_initial", [False, True])
def test_save_load_round_trip_and_continued_sampling(tmp_path, random_initial):
    buf = filled_buffer(random_initial)
    path = tmp_path / "buffer.bin"
    buf.save(path)
    loaded = TrajectoryBuffer.load(path, spec=SPEC3, config=buf.config)
    assert loaded.config == buf.config and loaded.spec == buf.spec
    same_entries(buf, loaded)
    s1, s2 = buf.stats(), loaded.stats()
    assert (s1.num_cells, s1.best_total_reward, s1.mean_visit_count, s1.num_stored_steps) == (
        s2.num_cells, s2.best_total_reward, s2.mean_visit_count, s2.num_stored_steps
    )  # fmt: skip
    continue_equal(buf, loaded)
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


def test_state_dict_round_trip_through_torch_save():
    buf = filled_buffer(True)
    stream = io.BytesIO()
    torch.save({"buffer": buf.state_dict()}, stream)
    stream.seek(0)
    state = torch.load(stream)["buffer"]  # weights_only loading accepts it
    other = TrajectoryBuffer(SPEC3, buf.config, seed=123)
    other.load_state_dict(state)
    same_entries(buf, other)
    continue_equal(buf, other)
    wrong = TrajectoryBuffer(SPEC2, BufferConfig(random_initial=True))
    with pytest.raises(BufferFormatError, match="spec"):
        wrong.load_state_dict(buf.state_dict())
    assert len(wrong) == 0  # untouched
    with pytest.raises(BufferFormatError, match="config differs in \\['top_k'\\]"):
        TrajectoryBuffer(SPEC3, BufferConfig(random_initial=True, obs_max_visits=3,
                                             schedule=LinearSchedule(0.875))).load_state_dict(
            buf.state_dict()
        )  # fmt: skip
    with pytest.raises(BufferFormatError, match="version"):
        other.load_state_dict({**buf.state_dict(), "version": 99})


def test_copy_and_checkpoint_state_round_trip():
    """Checkpoints hold the buffer's state_dict (plain data): a buffer restored from it, or a
    copy(), continues identically (sampling tables built before the copy)."""
    from hdtsil.state.plain import from_bytes, to_bytes

    buf = filled_buffer(True)
    buf.sample(3, 0.2, np.zeros((3, 3)))
    data = to_bytes(buf.state_dict())

    def restored() -> TrajectoryBuffer:
        out = TrajectoryBuffer(buf.spec, buf.config)
        out.load_state_dict(from_bytes(data, "buffer"))
        return out

    other, twin = restored(), buf.copy()
    same_entries(buf, other)
    same_entries(buf, twin)
    continue_equal(buf, other)
    continue_equal(twin, restored())


def test_restored_buffer_allocates_what_the_running_one_did():
    """Grown step by step past 1,100 cells (hash table, store columns doubling), a buffer
    restored from its state holds the same capacities, so nbytes (the buffer_bytes metric)
    agrees and keeps agreeing as both grow."""
    from hdtsil.state.plain import from_bytes, to_bytes

    buf = TrajectoryBuffer(SPEC3, BufferConfig(), seed=3)
    rng = np.random.default_rng(5)

    def walk(n: int) -> Episode:
        xy = rng.integers(0, 5, size=(n, 2)) + 0.5  # one of SPEC3's 5 x 5 location cells
        emb = np.concatenate([xy, rng.integers(0, 100, size=(n, 1))], axis=1).astype(np.float32)
        return Episode(emb, np.zeros(n - 1, int), np.zeros(n - 1))

    for _ in range(60):
        buf.add_episode(walk(40))
    assert len(buf) > 1100
    other = TrajectoryBuffer(SPEC3, BufferConfig())
    other.load_state_dict(from_bytes(to_bytes(buf.state_dict()), "buffer"))
    assert len(other._index.t_id) == len(buf._index.t_id)
    assert other.nbytes == buf.nbytes
    for _ in range(20):
        e = walk(40)
        buf.add_episode(e)
        other.add_episode(e)
        assert other.nbytes == buf.nbytes
    same_entries(buf, other)


def test_empty_buffer_round_trip(tmp_path):
    buf = TrajectoryBuffer(SPEC2, BufferConfig(random_initial=True))
    buf.save(tmp_path / "b")
    loaded = TrajectoryBuffer.load(tmp_path / "b")
    assert len(loaded) == 0 and loaded.sample(1, 0.0, np.zeros((1, 2)))[0].is_zero


def _rewrite(data: bytes, new_body: bytes) -> bytes:
    import hashlib

    return new_body + hashlib.sha256(new_body).digest()


def test_corrupt_truncated_or_foreign_files_are_refused(tmp_path):
    buf = filled_buffer()
    data = buf.to_bytes()
    path = tmp_path / "b.bin"

    def refused(blob: bytes, match: str) -> None:
        path.write_bytes(blob)
        with pytest.raises(BufferFormatError, match=match) as info:
            TrajectoryBuffer.load(path)
        assert str(path) in str(info.value)

    refused(data[: len(data) // 2], "checksum")
    refused(data[:10], "too short")
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    refused(bytes(flipped), "checksum")
    refused(b"NOTABUFF" + data[8:], "magic")
    body = bytearray(data[:-32])
    struct.pack_into("<I", body, 8, FORMAT_VERSION + 1)
    refused(_rewrite(data, bytes(body)), f"version {FORMAT_VERSION + 1}")
    # a well-formed file whose content is inconsistent: an entry points past its episode
    magic, version, _, hlen = fileformat_mod._PREAMBLE.unpack_from(data, 0)
    import json

    start = fileformat_mod._PREAMBLE.size
    header = json.loads(data[start : start + hlen])
    payload = bytearray(data[start + hlen : -32])
    item = next(a for a in header["arrays"] if a["name"] == "entry_step")
    steps = np.frombuffer(payload, np.int64, count=1, offset=item["offset"]).copy()
    payload[item["offset"] : item["offset"] + 8] = (steps + 10_000).tobytes()
    body = data[: start + hlen] + bytes(payload)
    refused(_rewrite(data, body), "past the end of its episode")
    with pytest.raises(BufferFormatError, match="cannot read"):
        TrajectoryBuffer.load(tmp_path / "missing.bin")


def test_a_crash_mid_write_leaves_the_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "buffer.bin"
    first = filled_buffer()
    first.save(path)
    good = path.read_bytes()
    second = filled_buffer()
    second.add_episode(ep3_long())
    real_write = os.write
    calls = {"n": 0}

    def crashing_write(fd, chunk):
        calls["n"] += 1
        if calls["n"] > 1:
            raise OSError("simulated crash during write")
        return real_write(fd, bytes(chunk)[: len(chunk) // 2])

    monkeypatch.setattr(os, "write", crashing_write)
    with pytest.raises(OSError, match="simulated crash"):
        second.save(path)
    monkeypatch.setattr(os, "write", real_write)
    assert path.read_bytes() == good
    same_entries(first, TrajectoryBuffer.load(path))
    assert list(tmp_path.iterdir()) == [path]
    # a failing fsync (data not durable) does not replace the file either
    monkeypatch.setattr(os, "fsync", lambda fd: (_ for _ in ()).throw(OSError("fsync failed")))
    with pytest.raises(OSError, match="fsync"):
        second.save(path)
    assert path.read_bytes() == good


def ep3_long() -> Episode:
    xy = [(i % 5, (i // 5) % 5, i // 25) for i in range(60)]
    return Episode(np.asarray(xy, np.float32), np.zeros(59, np.int64), np.ones(59, np.float32))


@settings(max_examples=examples(80), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(stream=episode_streams(), cfg=configs)
def test_stored_order_rebuilds_the_same_entries(stream, cfg):
    """Offered to an empty buffer in ``entries("stored")`` order (without grafting again: they
    include their grafts), the stored trajectories rebuild the same cells with the same
    trajectories, ties included (what a LeRobot export and re-import relies on)."""
    eps, _ = stream
    buf = TrajectoryBuffer(SPEC3, cfg, seed=0)
    buf.add_episodes(eps)
    order = list(buf.entries("stored"))
    assert sorted(map(tuple, (e.key for e in order))) == sorted(e.key for e in buf.entries())
    again = TrajectoryBuffer(SPEC3, cfg, seed=0)
    again.add_episodes(
        [Episode(e.demo.embeddings, e.demo.actions, e.demo.rewards) for e in order], graft=False
    )
    a, b = entry_map(buf), entry_map(again)
    assert a.keys() == b.keys()
    for k, e in a.items():
        assert b[k].demo.total_reward == e.demo.total_reward, k
        assert b[k].demo.length == e.demo.length, k
        np.testing.assert_array_equal(b[k].demo.embeddings, e.demo.embeddings)
        np.testing.assert_array_equal(b[k].demo.actions, e.demo.actions)
        np.testing.assert_array_equal(b[k].demo.rewards, e.demo.rewards)


def test_entries_order_is_checked():
    buf = TrajectoryBuffer(SPEC2, BufferConfig(), seed=0)
    with pytest.raises(ValueError, match="order must be 'created' or 'stored'"):
        list(buf.entries("newest"))


def test_entry_arrays_agree_with_the_entries():
    rng = np.random.default_rng(2)
    buf = TrajectoryBuffer(SPEC3, BufferConfig(obs_max_visits=2))
    for _ in range(20):
        t = int(rng.integers(1, 8))
        xy = np.clip(np.cumsum(rng.integers(-1, 2, (t + 1, 2)), 0), 0, 4)
        emb = np.concatenate([xy, np.zeros((t + 1, 1))], 1).astype(np.float32)
        rew = rng.choice([0.0, 0.1, 1.0], t).astype(np.float32)
        buf.add_episode(Episode(emb, rng.integers(0, 5, t), rew, np.zeros((t + 1, 2), np.uint8)))
    arr = buf.entry_arrays()
    entries = list(buf.entries())
    assert list(arr["length"]) == [e.demo.length for e in entries]
    assert list(arr["visits"]) == [e.visits for e in entries]
    assert list(arr["holds_obs"]) == [e.demo.obs is not None for e in entries]
    assert list(arr["total_reward"]) == [e.demo.total_reward for e in entries]


def test_a_restored_buffer_grows_its_observations_as_the_original():
    """The observation store grows by 1.25 (table.obs_table); a buffer restored from a state
    or a file keeps that factor, so its allocation (``nbytes``) follows the original's."""
    a = TrajectoryBuffer(SPEC2, BufferConfig(), seed=0)
    for k in range(1, 40):
        a.add_episode(ep2([(0, 0), *[(i, k % 7) for i in range(1, 4)]], obs=True))
    b = TrajectoryBuffer(SPEC2, BufferConfig(), seed=0)
    b.load_state_dict(a.state_dict())
    c = TrajectoryBuffer.from_bytes(a.to_bytes(compact=False))
    for buf in (b, c):
        assert buf._obs.grow("obs").growth == a._obs.grow("obs").growth == 1.25
    assert b.nbytes == a.nbytes
    for k in range(40, 200):  # new cells: every observation table extension
        e = ep2([(0, 0), *[(i, k) for i in range(1, 3 + k % 4)]], obs=True)
        a.add_episode(e)
        b.add_episode(e)
        assert b.nbytes == a.nbytes

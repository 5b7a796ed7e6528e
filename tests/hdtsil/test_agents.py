"""The collect-then-update loop: collector bookkeeping, baselines as configurations, smoke runs.

Everything runs on the real Apple-Gold vector env with a few envs and short rollouts.
"""

from __future__ import annotations

import copy
import math
import signal
from collections import defaultdict
from dataclasses import astuple, replace

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import tasks.registry as registry
from hdtsil import FlatDTSIL, TrajectoryBuffer
from hdtsil.buffer import BufferConfig, Episode
from hdtsil.buffer.schedules import ConstantSchedule
from hdtsil.collect.build import build_collector
from hdtsil.collect.collector import EpisodeRecorder
from hdtsil.collect.control import CellCounter
from hdtsil.collect.imitation import DemoFollower
from hdtsil.config import ALGOS, FLAT_ALGOS, ConfigError, apply_overrides, load_json
from hdtsil.config.algos import ALGO_SPECS, algo_spec
from hdtsil.nets import NetConfig, TrajectoryPolicy
from tasks import default_config
from tests.hypothesis_profiles import examples

SMALL = [
    "ppo.num_envs=4",
    "ppo.num_steps=16",
    "sl.min_demos=1",
    "sl.num_segments=8",
    "sil.min_size=32",
    "sil.batch_size=32",
    "sl.updates_below=2",
    "net.hidden_size=32",
    "net.attention_units=32",
    "net.embed_units=16",
    "svpg.policies=2",
    "tensorboard=false",
    "progress=false",
]


def small_config(algo: str, *extra: str):
    return apply_overrides(default_config("apple_gold", algo), [*SMALL, *extra])


# ----------------------------------------------------------------------------- CellCounter


@settings(max_examples=examples(60), deadline=None)
@given(
    st.lists(
        st.lists(st.tuples(st.integers(-2, 2), st.integers(0, 3)), min_size=1, max_size=6),
        min_size=1,
        max_size=8,
    )
)
def test_cell_counter_matches_a_dict(batches):
    counter = CellCounter(2)
    ref: dict[tuple[int, int], int] = defaultdict(int)
    for batch in batches:
        keys = np.array(batch, dtype=np.int64)
        got = counter.visit(keys)
        for row in batch:
            ref[row] += 1
        np.testing.assert_array_equal(got, [ref[row] for row in batch])
        probe = np.array([[0, 0], [5, 5]], dtype=np.int64)
        np.testing.assert_array_equal(counter.count(probe), [ref.get((0, 0), 0), 0])
    assert len(counter) == len(ref)


def test_cell_counter_rejects_wrong_width():
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 3\)"):
        CellCounter(3).visit(np.zeros((2, 2), dtype=np.int64))


# ----------------------------------------------------------------------------- EpisodeRecorder


def test_episode_recorder_appends_restarts_and_grows():
    rec = EpisodeRecorder(2, 1, (), np.dtype(np.int64), hidden_size=2, capacity=2)
    rec.start(np.array([0, 1]), np.array([[0.0], [10.0]]))
    for t in range(5):
        rec.append(
            np.array([t, 100 + t]),
            np.array([1.0, 2.0]),
            np.array([[t + 1.0], [11.0 + t]]),
            hidden=np.full((2, 2), float(t)),
        )
        if t == 1:  # env 1's episode ends after two steps
            ep, hidden = rec.episode(1)
            np.testing.assert_array_equal(ep.embeddings[:, 0], [10, 11, 12])
            np.testing.assert_array_equal(ep.actions, [100, 101])
            np.testing.assert_array_equal(hidden, [[0, 0], [1, 1]])
            rec.start(np.array([1]), np.array([[50.0]]))
    assert rec.capacity >= 5
    ep, hidden = rec.episode(0)
    np.testing.assert_array_equal(ep.embeddings[:, 0], [0, 1, 2, 3, 4, 5])
    np.testing.assert_array_equal(ep.actions, [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(ep.rewards, [1.0] * 5)
    assert rec.returns[0] == 5.0 and rec.returns[1] == 6.0
    ep1, _ = rec.episode(1)
    np.testing.assert_array_equal(ep1.embeddings[:, 0], [50, 13, 14, 15])
    np.testing.assert_array_equal(ep1.actions, [102, 103, 104])


def test_episode_recorder_grows_to_the_time_limit_and_no_further():
    obs = np.zeros((4,), dtype=np.uint8)
    rec = EpisodeRecorder(1, 1, (), np.dtype(np.int64), obs_shape=(4,), obs_dtype=np.uint8,
                          capacity=4, max_len=6)  # fmt: skip
    rec.start(np.array([0]), np.array([[0.0]]), obs[None])
    for t in range(6):
        rec.append(np.array([t]), np.array([0.0]), np.array([[t + 1.0]]), (obs + t + 1)[None])
    assert rec.capacity == 6 and rec.obs.shape[1] == 7  # 4 -> 6, not 8
    ep, _ = rec.episode(0)
    np.testing.assert_array_equal(ep.obs[:, 0], np.arange(7))
    with pytest.raises(ValueError, match="ran past 6 steps"):
        rec.append(np.array([6]), np.array([0.0]), np.array([[7.0]]), obs[None])


def test_episode_recorder_state_holds_only_the_used_steps():
    rec = EpisodeRecorder(2, 1, (), np.dtype(np.int64), capacity=64)
    rec.start(np.array([0, 1]), np.array([[0.0], [1.0]]))
    for _ in range(70):  # grows to 128
        rec.append(np.array([1, 2]), np.array([1.0, 0.0]), np.array([[0.5], [0.5]]))
    assert rec.capacity == 128
    state = rec.state_dict()
    assert state["rewards"].shape == (2, 70) and state["emb"].shape == (2, 71, 1)
    back = EpisodeRecorder(2, 1, (), np.dtype(np.int64))
    back.load_state_dict(state)
    for r in (rec, back):  # both go on alike past the restored capacity
        r.append(np.array([3, 4]), np.array([2.0, 2.0]), np.array([[0.7], [0.8]]))
    a, b = rec.episode(0)[0], back.episode(0)[0]
    np.testing.assert_array_equal(a.embeddings, b.embeddings)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert back.returns[0] == rec.returns[0] == 72.0


# ----------------------------------------------------------------------------- Collector


class RecordingEnv:
    """Delegates to a vector env and keeps every step's (final_embedding, done)."""

    def __init__(self, env):
        self.env = env
        self.final = []
        self.done = []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, **kw):
        return self.env.reset(**kw)

    def step(self, actions):
        out = self.env.step(actions)
        self.final.append(out[4]["final_embedding"].copy())
        self.done.append(out[2] | out[3])
        return out


def make_collector(algo: str, num_envs=4, num_steps=16, buffer=None, coef=0.1, seed=0):
    task = registry.get("apple_gold")
    spec = task.embedding_spec
    env = RecordingEnv(task.make_vector_env(num_envs))
    a = algo_spec(algo)
    buffer = buffer or TrajectoryBuffer(spec, BufferConfig(), seed=seed)
    follower = DemoFollower(spec, num_envs) if a.uses_demo else None
    policy = None
    if a.learns:
        policy = TrajectoryPolicy(
            spec.dim,
            env.single_action_space,
            config=NetConfig(use_demo=a.policy_sees_demo),
            seed=seed,
        )
    col = build_collector(
        env,
        spec,
        a,
        buffer,
        policy,
        follower,
        num_steps,
        count_coef=coef,
        env_seed=seed,
        action_seed=seed + 1,
        random_seed=seed + 2,
    )
    return col, env


@pytest.mark.parametrize("algo", ["dtsil", "ppo"])
def test_collector_rollouts_and_episodes_line_up(algo):
    col, _ = make_collector(algo)
    results = [col.collect(0.5) for _ in range(6)]
    n = col.num_envs
    # Per env, the stream of (e_t, a_t) over all rollouts.
    emb = np.concatenate([r.rollout.emb for r in results])  # (T_all, N, D)
    act = np.concatenate([r.rollout.actions for r in results])
    done = np.concatenate([r.rollout.terminated | r.rollout.truncated for r in results])
    episodes = [fe for r in results for fe in r.episodes]
    assert episodes, "no episode finished in 96 steps"
    by_env: dict[int, list] = defaultdict(list)
    ends = [np.flatnonzero(done[:, i]) for i in range(n)]
    # Finished episodes come in time order; assign each to the env whose next end matches.
    cursor = [0] * n
    start = [0] * n
    for fe in episodes:
        length = len(fe.episode.actions)
        for i in range(n):
            if cursor[i] < len(ends[i]) and ends[i][cursor[i]] - start[i] + 1 == length:
                seg = slice(start[i], ends[i][cursor[i]] + 1)
                if np.array_equal(emb[seg, i], fe.episode.embeddings[:-1]) and np.array_equal(
                    act[seg, i], fe.episode.actions
                ):
                    by_env[i].append(fe)
                    start[i] = ends[i][cursor[i]] + 1
                    cursor[i] += 1
                    break
        else:
            pytest.fail("a finished episode matches no env's step stream")
        assert fe.env_return == pytest.approx(float(fe.episode.rewards.sum()), abs=1e-5)
    assert sum(len(v) for v in by_env.values()) == sum(len(e) for e in ends)


class RecordingSink:
    """An episode sink that forwards to the buffer and keeps each call's episodes."""

    def __init__(self, buffer):
        self.buffer = buffer
        self.calls: list[list[Episode]] = []

    def add_episodes(self, episodes):
        episodes = list(episodes)
        self.calls.append(episodes)
        self.buffer.add_episodes(episodes)


@pytest.mark.parametrize("algo", ["dtra", "ppo"])
def test_collector_hands_the_buffer_exactly_the_finished_episodes_in_env_order(algo):
    """One sink call per step on which episodes ended, holding exactly those episodes, in env
    order; the same Episode objects the result lists; each one is its env's step stream (its
    last state the final_embedding of that env at that step); the buffer sees them all."""
    col, env = make_collector(algo, num_envs=6, num_steps=16)
    (buffer,) = col.sinks  # the flat methods' one sink: the trajectory buffer
    assert isinstance(buffer, TrajectoryBuffer)
    sink = RecordingSink(buffer)
    col.sinks = [sink]
    results = [col.collect(0.5) for _ in range(7)]
    done = np.array(env.done)  # (T_all, N)
    final = np.array(env.final)
    ended = [t for t in range(len(done)) if done[t].any()]
    assert len(ended) > 1 and len(sink.calls) == len(ended)
    finished = [fe for r in results for fe in r.episodes]
    handed = [ep for call in sink.calls for ep in call]
    assert all(a is fe.episode for a, fe in zip(handed, finished, strict=True))
    k = 0
    for t, call in zip(ended, sink.calls, strict=True):
        ids = np.flatnonzero(done[t])
        assert len(call) == len(ids)
        for i, ep in zip(ids.tolist(), call, strict=True):
            assert finished[k].env_id == i
            np.testing.assert_array_equal(ep.embeddings[-1], final[t, i])
            k += 1
    per_env = defaultdict(list)
    for fe in finished:
        per_env[fe.env_id].append(len(fe.episode.actions))
    for i in range(6):  # episode lengths: the gaps between the env's done steps
        ends = np.flatnonzero(done[:, i])
        assert per_env[i] == np.diff(np.r_[-1, ends]).tolist()


def test_reset_flags_mark_episode_ends_and_part_switches():
    col, _ = make_collector("dtsil")
    first = col.collect(0.0)
    assert first.rollout.reset[0].all()  # the very first step starts fresh
    for _ in range(5):
        r = col.collect(0.5).rollout
        done = r.terminated | r.truncated
        changed = (r.demo[1:] != r.demo[:-1]).any(axis=(-1, -2)) | (
            r.demo_mask[1:] != r.demo_mask[:-1]
        ).any(-1)
        # reset[t] = done[t-1] | part switched at t-1; a switch changes the part shown.
        np.testing.assert_array_equal(r.reset[1:] & ~done[:-1], changed & ~done[:-1])
        assert (r.reset[1:] | ~done[:-1]).all()


@pytest.mark.parametrize("algo", ["dtsil", "ppo"])
def test_resample_demos_resets_the_hidden_state_with_the_part(algo):
    """resample_demos gives every env a new demo part: the next step resets every hidden
    state (and nothing else changes for an algo without demos)."""
    col, _ = make_collector(algo)
    for _ in range(4):  # 64 steps: episodes (45 steps at most) have reached the buffer
        col.collect(0.0)
    assert len(col.sinks[0]) > 0
    before = col.reset.copy()
    assert not before.all()  # mid-episode envs keep their state
    col.resample_demos(1.0)
    if algo == "dtsil":
        assert col.reset.all() and col.demos.exploit.all()  # p = 1: every new demo exploits
    else:
        np.testing.assert_array_equal(col.reset, before)
    r = col.collect(1.0).rollout
    assert r.reset[0].all() == (algo == "dtsil")


def test_ppo_reset_is_exactly_the_episode_end():
    col, _ = make_collector("ppo")
    stream = col.rollouts(lambda: 0.0)
    next(stream)
    r = next(stream).rollout
    done = r.terminated | r.truncated
    np.testing.assert_array_equal(r.reset[1:], done[:-1])
    assert r.demo is None and r.demo_mask is None


def test_dtsil_learning_reward_is_the_imitation_reward():
    col, _ = make_collector("dtsil")
    hits = 0
    for _ in range(8):
        r = col.collect(0.5).rollout
        hit = r.rewards != 0
        np.testing.assert_allclose(r.rewards[hit], r.env_rewards[hit] + 0.1, atol=1e-6)
        hits += int(hit.sum())
    assert hits > 0


def test_ppo_exp_bonus_matches_a_reference_count():
    coef = 0.3
    col, env = make_collector("ppo_exp", coef=coef)
    rollouts = [col.collect(0.0).rollout for _ in range(3)]
    rewards = np.concatenate([r.rewards for r in rollouts])
    env_rewards = np.concatenate([r.env_rewards for r in rollouts])
    counts: dict[tuple, int] = defaultdict(int)
    spec = col.spec
    want = np.empty_like(rewards)
    for t, final in enumerate(env.final):
        keys = [tuple(k) for k in spec.cell_keys(final).tolist()]
        for k in keys:
            counts[k] += 1
        want[t] = [coef / math.sqrt(counts[k]) for k in keys]
    np.testing.assert_allclose(rewards - env_rewards, want, rtol=1e-5, atol=1e-6)


def test_dtra_replays_the_demo_actions():
    task = registry.get("apple_gold")
    spec = task.embedding_spec
    buffer = TrajectoryBuffer(spec, BufferConfig(schedule=ConstantSchedule(1.0)), seed=3)
    # One stored episode, scripted: to column 1, up the corridor to row 4, right onto the
    # apple at (4, 2), then noops. Its best entry is the prefix ending on the apple.
    env = task.make_vector_env(1)
    obs, info = env.reset(seed=11)
    col0 = round(float(info["embedding"][0, 0]) * 17)
    row0 = round(float(info["embedding"][0, 1]) * 13)
    script = [2] * (col0 - 1) + [0] * (row0 - 4) + [3] + [4] * 5
    embs, acts, rews = [info["embedding"][0]], [], []
    for a in script:
        obs, r, term, trunc, info = env.step(np.array([a]))
        embs.append(info["final_embedding"][0])
        acts.append(a)
        rews.append(r[0])
    assert sum(rews) == 1.0
    buffer.add_episode(Episode(np.array(embs), np.array(acts), np.array(rews, dtype=np.float32)))
    best = buffer.top(1)[0]
    assert best.total_reward == 1.0 and best.length == len(script) - 5
    steps = best.length + 6
    col, _ = make_collector("dtra", num_envs=3, num_steps=steps, buffer=buffer)
    result = col.collect(1.0)
    assert result.rollout is None and not result.episodes
    acted = col.recorder.actions[:, :steps]
    np.testing.assert_array_equal(acted[:, : best.length], np.tile(best.actions, (3, 1)))
    # After the demo: uniform random actions, each env its own draws (all five actions
    # appear over these 3 x 6 seeded draws).
    tail = acted[:, best.length :]
    assert set(np.unique(tail).tolist()) == set(range(5))
    assert len({tuple(row) for row in tail.tolist()}) == 3


def test_every_algo_has_a_spec():
    assert set(ALGO_SPECS) == set(ALGOS)
    with pytest.raises(ValueError, match="unknown algo 'nope'"):
        algo_spec("nope")


def test_flat_agent_refuses_the_hierarchical_algo():
    with pytest.raises(ConfigError, match="HierarchicalDTSIL"):
        FlatDTSIL("apple_gold", algo="hdtsil")


@pytest.mark.parametrize("algo", FLAT_ALGOS)
def test_smoke_run(algo):
    agent = FlatDTSIL("apple_gold", small_config(algo, "total_steps=2048"))
    before = None if agent.net is None else [p.detach().clone() for p in agent.net.parameters()]
    rows = agent.train()
    assert agent.env_steps == 2048 and len(rows) == 32
    last = rows[-1]
    assert last.episodes > 20 and last.num_cells > 10 and math.isfinite(last.best_reward)
    assert math.isfinite(last.avg_reward) and last.buffer_bytes > 0
    spec = algo_spec(algo)
    if spec.learns:
        after = list(agent.net.parameters())
        assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
        assert all(math.isfinite(r.policy_loss) and math.isfinite(r.entropy) for r in rows)
    else:
        assert agent.net is None and math.isnan(last.policy_loss)
    assert any(r.sl_updates > 0 for r in rows) == spec.sl
    assert any(math.isfinite(r.sil_loss) for r in rows) == spec.sil
    if spec.uses_demo:
        assert math.isfinite(last.success_ratio) and 0.0 <= last.success_ratio <= 1.0
    else:
        assert math.isnan(last.success_ratio)


def save_load_continues_exactly(cfg, tmp_path, steps: int):
    """Train ``steps``, save, train ``steps`` more; the saved agent loaded and trained
    ``steps`` gives the same rows and weights. Returns (agent, loaded agent, their rows)."""
    a = FlatDTSIL("apple_gold", cfg)
    a.train(steps)
    a.save(tmp_path / "a.pt")
    rest_a = a.train(steps)
    b = FlatDTSIL.load(tmp_path / "a.pt")
    rest_b = b.train(steps)
    assert _same(_strip(rest_a), _strip(rest_b))
    for p, q in zip(a.net.parameters(), b.net.parameters(), strict=True):
        assert torch.equal(p, q)
    return a, b, rest_a


def test_same_seed_same_run_and_save_load_continues_exactly(tmp_path):
    cfg = small_config("dtsil", "total_steps=1024")
    _, _, rest_a = save_load_continues_exactly(cfg, tmp_path, 512)
    strip = _strip(rest_a)
    c = FlatDTSIL("apple_gold", cfg)
    assert _same(_strip(c.train(1024)[8:]), strip)


def _strip(rows):
    return [replace(r, time_s=0.0, steps_per_s=0.0) for r in rows]


def test_ctrl_c_finishes_the_iteration_then_saves_and_stops(tmp_path):
    """SIGINT in the middle of iteration 3 (after its rollout, before its update): the
    iteration completes, the checkpoint holds exactly 3 whole iterations (continuing from it
    equals the uninterrupted run), then KeyboardInterrupt; the SIGINT handler is restored."""
    cfg = small_config("dtsil", "total_steps=512", "checkpoint_every=100000")
    reference = _strip(FlatDTSIL("apple_gold", cfg).train(512))
    agent = FlatDTSIL("apple_gold", cfg)
    update = agent.learner.update

    def interrupted_update(result):
        if agent.updates == 2:
            signal.raise_signal(signal.SIGINT)
        return update(result)

    agent.learner.update = interrupted_update
    handler = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt, match="Ctrl-C at 192 steps"):
        agent.train(512, run_dir=tmp_path)
    assert signal.getsignal(signal.SIGINT) is handler
    assert agent.env_steps == 192 and _same(_strip(agent.history), reference[:3])
    resumed = FlatDTSIL.load(tmp_path)
    assert resumed.env_steps == 192 and resumed.updates == 3
    assert _same(_strip(resumed.train(320)), reference[3:])


@pytest.mark.parametrize("error", [RuntimeError("boom"), KeyboardInterrupt()])
def test_an_exception_mid_iteration_keeps_the_last_good_checkpoint(tmp_path, error):
    """Iteration 4 fails after its rollout (the collector has moved on): nothing is saved,
    the checkpoint of iteration 2 stays, and a resume from it equals the uninterrupted run."""
    cfg = small_config("dtsil", "total_steps=512", "checkpoint_every=128")
    reference = _strip(FlatDTSIL("apple_gold", cfg).train(512))
    agent = FlatDTSIL("apple_gold", cfg)
    update = agent.learner.update

    def failing_update(result):
        if agent.updates == 3:
            raise error
        return update(result)

    agent.learner.update = failing_update
    with pytest.raises(type(error)):
        agent.train(512, run_dir=tmp_path)
    assert agent.env_steps == 192  # three whole iterations, the fourth half done
    resumed = FlatDTSIL.load(tmp_path)
    assert resumed.env_steps == 128 and resumed.updates == 2
    assert _same(_strip(resumed.train(384)), reference[2:])


def test_total_steps_is_the_schedule_horizon_and_train_extends_it(tmp_path):
    """FlatDTSIL(..., total_steps=N).train(N) ends exploiting (p = progress / 0.875, the
    Apple-Gold default); a train() past the horizon first extends it to its target."""
    n = 512
    agent = FlatDTSIL("apple_gold", small_config("dtsil"), total_steps=n)
    assert agent.config.total_steps == n  # small_config keeps the default 10M
    rows = agent.train(n)
    assert rows[-1].env_steps == n and rows[-1].exploit_prob == 1.0
    assert [r.exploit_prob for r in rows] == [min(r.env_steps / n / 0.875, 1.0) for r in rows]
    assert rows[0].exploit_prob == pytest.approx(64 / n / 0.875)
    agent.train(128)  # past the horizon: extended
    assert agent.config.total_steps == n + 128

    # A chunk shorter than the horizon leaves it alone (the default 10M: p stays ~ 0).
    chunk = FlatDTSIL("apple_gold", small_config("dtsil"))
    assert chunk.train(128)[-1].exploit_prob < 1e-4
    assert chunk.config.total_steps == 10_000_000

    # A target past a short horizon: extended before training, and recorded in config.json.
    short = FlatDTSIL("apple_gold", small_config("dtsil", "total_steps=128"))
    rows = short.train(n, run_dir=tmp_path)
    assert short.config.total_steps == n and rows[-1].exploit_prob == 1.0
    assert rows[1].exploit_prob == pytest.approx(128 / n / 0.875)
    assert load_json((tmp_path / "config.json").read_text()).total_steps == n
    assert FlatDTSIL.load(tmp_path).config.total_steps == n


def _same(rows_a, rows_b) -> bool:
    def norm(r):
        return tuple("nan" if isinstance(v, float) and math.isnan(v) else v for v in astuple(r))

    return [norm(r) for r in rows_a] == [norm(r) for r in rows_b]


def test_act_and_evaluate():
    agent = FlatDTSIL("apple_gold", small_config("dtsil"))
    agent.train(256)
    emb = np.array([[0.1, 0.6, 0.0], [0.2, 0.6, 1.0]], dtype=np.float32)
    a1, h1 = agent.act(None, emb, deterministic=True)
    a2, h2 = agent.act(None, emb, deterministic=True)
    assert a1.shape == (2,) and h1.shape == (2, agent.net.hidden_size)
    np.testing.assert_array_equal(a1, a2)
    assert torch.equal(h1, h2)
    state_before = copy.deepcopy(agent.collector.state_dict())
    res = agent.evaluate(num_episodes=6)
    assert res.returns.shape == (6,) and np.isfinite(res.returns).all()
    after = agent.collector.state_dict()
    np.testing.assert_array_equal(after["obs"], state_before["obs"])
    assert torch.equal(after["controller"]["generator"], state_before["controller"]["generator"])


def test_fractional_sil_updates_alternate(monkeypatch):
    """M = 0.5: one SIL update every second PPO update, M = 1.5: 1, 2, 1, 2, ...; the owed
    remainder is part of the learner's checkpoint state."""
    import hdtsil.agents.learner as loop

    calls: list[int] = []
    real = loop.sil_update

    def spy(policy, optimizer, buffer, config, num_updates=None):
        out = real(policy, optimizer, buffer, config, num_updates)
        calls.append(out.num_updates)
        return out

    monkeypatch.setattr(loop, "sil_update", spy)
    for m, want in ((0.5, [0, 1, 0, 1, 0, 1]), (1.5, [1, 2, 1, 2, 1, 2])):
        calls.clear()
        agent = FlatDTSIL(
            "apple_gold", small_config("ppo_sil", f"sil.num_updates={m}", "sil.min_size=1")
        )
        for _ in range(4):  # until the replay holds finished episodes
            agent.iterate()
        calls.clear()
        for _ in range(6):
            agent.iterate()
        assert calls == want
        assert agent.learner.state_dict()["sil_credit"] == pytest.approx(0.0)
        agent.iterate()
        assert agent.learner.state_dict()["sil_credit"] == pytest.approx(m % 1)
    with pytest.raises(ValueError, match="fractional"):
        real(None, None, None, agent.config.agent.sil)  # M = 1.5 without a count

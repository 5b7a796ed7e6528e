"""The update half of the loop (hdtsil/agents/learner.py): what Learner.update wires together
(which demos SL draws, min_demos, adaptive J, the SIL replay's hidden states) and the
EpisodeWindow behind the metrics the README quotes."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

import hdtsil.agents.learner as loop
from hdtsil import FlatDTSIL
from hdtsil.agents.learner import EpisodeWindow
from hdtsil.buffer import Episode
from hdtsil.collect.collector import FinishedEpisode
from hdtsil.config import apply_overrides
from hdtsil.learn.sil import discounted_returns
from hdtsil.learn.sl import num_sl_updates
from tasks import default_config

SMALL = [
    "ppo.num_envs=4",
    "ppo.num_steps=16",
    "ppo.epochs=1",
    "sl.num_segments=16",
    "sl.num_minibatches=2",
    "sl.updates_below=3",
    "sl.updates_above=2",
    "sil.min_size=32",
    "sil.batch_size=32",
    "net.hidden_size=32",
    "net.attention_units=32",
    "net.embed_units=16",
    "tensorboard=false",
    "progress=false",
]


def agent_for(algo: str, *extra: str) -> FlatDTSIL:
    return FlatDTSIL("apple_gold", apply_overrides(default_config("apple_gold", algo),
                                                   [*SMALL, *extra]))  # fmt: skip


def collect_until_cells(agent: FlatDTSIL, rollouts: int = 4):
    """Collect (no learning) until episodes have finished; the last result."""
    for _ in range(rollouts):
        result = agent.collector.collect(0.0)
    assert len(agent.buffer) > 1, "no cells after the rollouts"
    return result


class SpyBuffer:
    """The trajectory buffer as the learner sees it, recording sample_uniform's calls."""

    def __init__(self, buffer):
        self.buffer = buffer
        self.calls: list[tuple[int, bool, list]] = []

    def __len__(self) -> int:
        return len(self.buffer)

    def sample_uniform(self, n, with_obs=False):
        demos = self.buffer.sample_uniform(n, with_obs=with_obs)
        self.calls.append((n, with_obs, demos))
        return demos


@pytest.fixture
def sl_calls(monkeypatch):
    """Every sl_update call of the learner: (demos, last_accuracy, result)."""
    calls: list[tuple[list, float | None, object]] = []
    real = loop.sl_update

    def spy(policy, optimizer, demos, part_len, config, rng, last_accuracy, frame_stack=0):
        out = real(policy, optimizer, demos, part_len, config, rng, last_accuracy, frame_stack)
        calls.append((demos, last_accuracy, out))
        return out

    monkeypatch.setattr(loop, "sl_update", spy)
    return calls


def with_sl(agent: FlatDTSIL, **changes) -> None:
    cfg = agent.learner.config
    agent.learner.config = replace(cfg, sl=replace(cfg.sl, **changes))


# ----------------------------------------------------------------------------- SL wiring


def test_sl_trains_on_a_uniform_draw_of_whole_stored_trajectories(sl_calls):
    """SL gets exactly the buffer's uniform draw, as many as the largest J uses (max(J) x
    segments), without observations for a policy without an obs encoder; each demo is the
    full stored trajectory of its cell, not a prefix or an exploration sample."""
    agent = agent_for("dtsil", "sl.min_demos=1")
    result = collect_until_cells(agent)
    spy = SpyBuffer(agent.buffer)
    agent.learner.buffer = spy
    stats = agent.learner.update(result)
    assert [(n, obs) for n, obs, _ in spy.calls] == [(3 * 16, False)]
    assert len(sl_calls) == 1 and sl_calls[0][0] is spy.calls[0][2]
    for demo in sl_calls[0][0]:
        entry = agent.buffer.lookup(demo.embeddings[-1])
        assert entry is not None and not demo.exploit
        np.testing.assert_array_equal(demo.embeddings, entry.demo.embeddings)
        np.testing.assert_array_equal(demo.actions, entry.demo.actions)
    assert stats.sl_updates == 3 and math.isfinite(stats.sl_loss)


def test_min_demos_is_compared_with_the_number_of_cells(sl_calls):
    """With fewer cells than min_demos SL draws nothing and does not run (NaN loss, J = 0, the
    last accuracy kept); with exactly min_demos cells it runs."""
    agent = agent_for("dtsil")
    result = collect_until_cells(agent)
    k = len(agent.buffer)
    spy = SpyBuffer(agent.buffer)
    agent.learner.buffer = spy
    with_sl(agent, min_demos=k + 1)
    stats = agent.learner.update(result)
    assert spy.calls == [] and sl_calls[-1][0] == []
    assert stats.sl_updates == 0 and math.isnan(stats.sl_loss) and math.isnan(stats.sl_accuracy)
    assert agent.learner.sl_accuracy is None
    with_sl(agent, min_demos=k)
    assert k < 3 * 16  # fewer cells than draws (see the next test)
    stats = agent.learner.update(result)
    assert len(spy.calls) == 1 and stats.sl_updates == 3
    assert agent.learner.sl_accuracy == stats.sl_accuracy
    kept = agent.learner.sl_accuracy
    with_sl(agent, min_demos=k + 1)
    agent.learner.update(result)
    assert agent.learner.sl_accuracy == kept  # a skipped SL step does not forget it


def test_sl_runs_once_the_buffer_holds_min_demos_cells_even_above_the_draws(sl_calls):
    """min_demos above max(J) x num_segments: the learner draws min_demos demos, so SL runs
    as soon as the buffer holds that many cells."""
    agent = agent_for("dtsil", "sl.num_segments=4", "sl.num_minibatches=1")
    result = collect_until_cells(agent)
    k = len(agent.buffer)
    assert k > 3 * 4  # more cells than the 12 demos the learner draws
    with_sl(agent, min_demos=k)
    assert agent.learner.update(result).sl_updates == 3


@pytest.mark.parametrize("threshold", [0.0, 1.0])
def test_j_adapts_to_the_last_sl_accuracy(sl_calls, threshold):
    """Each update's J is Table 1's function of the accuracy of the previous SL updates, and
    that accuracy is what the learner hands to sl_update."""
    agent = agent_for("dtsil", "sl.min_demos=1", f"sl.accuracy_threshold={threshold}")
    result = collect_until_cells(agent)
    previous = None
    js = []
    for _ in range(3):
        stats = agent.learner.update(result)
        assert sl_calls[-1][1] == previous
        assert stats.sl_updates == num_sl_updates(previous, agent.learner.config.sl)
        js.append(stats.sl_updates)
        previous = stats.sl_accuracy
        assert agent.learner.sl_accuracy == previous
    if threshold == 0.0:  # any accuracy reaches it: below once, then above
        assert js == [3, 2, 2]
    else:
        assert js[0] == 3


# ----------------------------------------------------------------------------- SIL replay


def recomputed_hidden(policy, fe: FinishedEpisode) -> np.ndarray:
    """The GRU state fed into each step of an episode, stepping the policy from zeros."""
    ep = fe.episode
    t_len = len(ep.actions)
    h = policy.initial_state(1)
    states = []
    with torch.no_grad():
        for t in range(t_len):
            states.append(h[0].clone())
            emb = torch.from_numpy(np.ascontiguousarray(ep.embeddings[t : t + 1, None]))
            obs = None
            if getattr(policy, "obs_shape", None) is not None:
                obs = torch.from_numpy(np.ascontiguousarray(ep.obs[t : t + 1, None]))
            reset = torch.tensor([[t == 0]])
            h = policy(obs, emb, None, None, reset, h).h
    return torch.stack(states).numpy()


def test_sil_replay_gets_each_finished_episode_with_the_hidden_states_it_ran_with():
    """The replay holds s_0 .. s_{T-1}, the actions, the discounted returns and, per step,
    the GRU state the collector fed into it (zero at the episode start)."""
    agent = agent_for("ppo_sil")
    episodes = []
    for _ in range(4):
        episodes += agent.collector.collect(0.0).episodes
    assert episodes and all(fe.hidden is not None for fe in episodes)
    for fe in episodes:
        want = recomputed_hidden(agent.net, fe)
        np.testing.assert_allclose(fe.hidden, want, atol=1e-5, rtol=1e-5)
        assert not fe.hidden[0].any()
    assert any(fe.hidden[1:].any() for fe in episodes)  # states that carry something
    replay = agent.learner.sil_buffer
    assert len(replay) == 0
    agent.learner.add_to_replay(episodes)
    n = sum(len(fe.episode.actions) for fe in episodes)
    assert len(replay) == n
    cat = np.concatenate
    np.testing.assert_array_equal(replay.emb[:n], cat([fe.episode.embeddings[:-1]
                                                       for fe in episodes]))  # fmt: skip
    np.testing.assert_array_equal(replay.actions[:n], cat([fe.episode.actions for fe in episodes]))
    np.testing.assert_array_equal(replay.hidden[:n], cat([fe.hidden for fe in episodes]))
    gamma = agent.learner.config.sil.gamma
    np.testing.assert_allclose(
        replay.returns[:n],
        cat([discounted_returns(fe.episode.rewards, gamma) for fe in episodes]),
        rtol=1e-6,
    )


def test_update_adds_the_rollouts_finished_episodes_to_the_replay_before_sil():
    agent = agent_for("ppo_sil")
    total = 0
    for _ in range(4):
        result = agent.collector.collect(0.0)
        agent.learner.update(result)
        total += sum(len(fe.episode.actions) for fe in result.episodes)
        assert len(agent.learner.sil_buffer) == total
    assert total > 0


# ----------------------------------------------------------------------------- EpisodeWindow


def finished(ret: float, exploit: bool = False, demo_len: int = 0, ratio: float = math.nan):
    ep = Episode(np.zeros((2, 3), np.float32), np.zeros(1, np.int64), np.array([ret], np.float32))
    return FinishedEpisode(ep, None, ret, exploit, demo_len, ratio)


def test_episode_window_by_hand():
    w = EpisodeWindow(3)
    assert w.episodes == 0
    assert all(math.isnan(x) for x in (w.avg_return, w.avg_exploit_return, w.avg_success,
                                       w.best_return))  # fmt: skip
    w.add([finished(5.0, exploit=True, demo_len=4, ratio=0.5), finished(-1.0)])
    assert (w.avg_return, w.avg_exploit_return, w.avg_success) == (2.0, 5.0, 0.5)
    assert w.best_return == 5.0
    w.add([finished(1.0, demo_len=2, ratio=1.0), finished(3.0), finished(2.0, exploit=True)])
    # Last 3 returns: 1, 3, 2; exploitation returns 5, 2; demo-following ratios 0.5, 1.0.
    assert w.avg_return == 2.0 and w.avg_exploit_return == 3.5 and w.avg_success == 0.75
    assert w.best_return == 5.0 and w.episodes == 5  # the best is over all episodes
    w.add([finished(0.0, exploit=True) for _ in range(3)])
    assert w.avg_exploit_return == 0.0 and w.avg_return == 0.0 and w.avg_success == 0.75


def test_concatenation_metrics_by_hand():
    """concat_share: the share of the last demo-following episodes whose demonstration was
    an Alg. 5 concatenation; concat_success: the mean success ratio of the last episodes that
    followed one. Episodes without a demonstration count in neither."""
    w = EpisodeWindow(3)
    assert math.isnan(loop.concat_metrics(w)["concat_share"])
    w.add([finished(0.0, demo_len=4, ratio=0.5)._replace(concatenated=True), finished(1.0)])
    assert loop.concat_metrics(w) == {"concat_share": 1.0, "concat_success": 0.5}
    w.add([finished(0.0, demo_len=2, ratio=1.0), finished(0.0, demo_len=5, ratio=0.2)])
    assert w.concat_share == pytest.approx(1 / 3) and w.avg_concat_success == 0.5
    w.add([finished(0.0, demo_len=3, ratio=1.0)._replace(concatenated=True)])
    # last 3 demo episodes: plain, plain, concatenated; concatenated ratios 0.5, 1.0
    assert w.concat_share == pytest.approx(1 / 3) and w.avg_concat_success == 0.75
    state = w.state_dict()
    back = EpisodeWindow(3)
    back.load_state_dict(state)
    assert list(back.concatenated) == list(w.concatenated)
    assert list(back.concat_success) == list(w.concat_success)
    old = {k: v for k, v in state.items() if k not in ("concatenated", "concat_success")}
    back.load_state_dict(old)  # a checkpoint from before the concatenation windows
    assert math.isnan(back.concat_share) and back.avg_success == w.avg_success


def test_random_initial_runs_report_their_concatenations():
    """A flat DTSIL run whose buffer is in random-initial mode has the two columns, and each
    row's values are those of the episodes it saw, whose flags are those of the demos the
    buffer handed out (here every other demo is marked a concatenation, so that the flags
    travel whether or not the run has grafted yet)."""
    agent = agent_for("dtsil", "buffer.random_initial=true", "window=8")
    assert agent.extra_columns[-3:] == ("concat_share", "concat_success", "end_cells")
    assert "concat_share" not in agent_for("dtsil").extra_columns
    assert "concat_share" not in agent_for("ppo", "buffer.random_initial=true").extra_columns
    seen: list[FinishedEpisode] = []
    handed: list[bool] = []
    collect, sample = agent.collector.collect, agent.buffer.sample

    def recording(progress):
        result = collect(progress)
        seen.extend(result.episodes)
        return result

    def sampling(*args, **kwargs):
        demos = [
            d if d.is_zero or len(handed) % 2 else replace(d, concatenated=True)
            for d in sample(*args, **kwargs)
        ]
        handed.extend(d.concatenated for d in demos if not d.is_zero)
        return demos

    agent.collector.collect, agent.buffer.sample = recording, sampling
    for _ in range(12):
        row = agent.iterate()
        ends = {e.key for e in agent.buffer.entries()}
        assert row.extra["end_cells"] == len(ends) <= row.num_cells
        demo_eps = [fe for fe in seen if fe.demo_len > 0]
        if not demo_eps:
            continue
        flags = [fe.concatenated for fe in demo_eps][-8:]
        assert row.extra["concat_share"] == pytest.approx(np.mean(flags))
        ratios = [fe.success_ratio for fe in demo_eps if fe.concatenated][-8:]
        if ratios:
            assert row.extra["concat_success"] == pytest.approx(np.mean(ratios))
        else:
            assert math.isnan(row.extra["concat_success"])
    assert any(handed) and not all(handed)
    assert any(fe.concatenated for fe in seen) and not all(fe.concatenated for fe in seen)
    assert sum(fe.concatenated for fe in seen) <= sum(handed)


def test_metrics_rows_report_the_window_of_the_last_episodes():
    """avg_reward, avg_exploit_reward, success_ratio, best_reward and episodes of each metrics
    row are those of the last `window` finished episodes (best and count: all of them)."""
    agent = agent_for("dtsil", "sl.min_demos=1", "window=3")
    seen: list[FinishedEpisode] = []
    collect = agent.collector.collect

    def recording(progress):
        result = collect(progress)
        seen.extend(result.episodes)
        return result

    agent.collector.collect = recording
    checked = 0
    for _ in range(8):
        row = agent.iterate()
        assert row.episodes == len(seen)
        if not seen:
            assert math.isnan(row.avg_reward)
            continue
        last = seen[-3:]
        assert row.avg_reward == pytest.approx(np.mean([fe.env_return for fe in last]))
        assert row.best_reward == max(fe.env_return for fe in seen)
        exploit = [fe.env_return for fe in seen if fe.exploit][-3:]
        if exploit:
            assert row.avg_exploit_reward == pytest.approx(np.mean(exploit))
        ratios = [fe.success_ratio for fe in seen if fe.demo_len > 0][-3:]
        if ratios:
            assert row.success_ratio == pytest.approx(np.mean(ratios))
        checked += 1
    assert checked >= 3 and len(seen) > 3

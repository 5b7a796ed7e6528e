"""DTSIL+EXP (``algo = "dtsil_exp"``): Eq. 1's imitation reward plus the count bonus
lambda / sqrt(N(cell)) in exploration episodes, after the demonstration's end (or over the
whole episode): exact rewards on a hand-made episode and against a slow reference on the real
collector, the counts in checkpoints, the counts across collector workers (inline and Ray),
and a short run on every task family."""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import replace

import numpy as np
import pytest

import tasks
from hdtsil import FlatDTSIL, TrajectoryBuffer
from hdtsil.buffer import BufferConfig
from hdtsil.buffer.schedules import ConstantSchedule
from hdtsil.cli.train import main
from hdtsil.collect.control import (
    CellCounter,
    CountBonusReward,
    DemoSource,
    ImitationReward,
    StepOutcome,
)
from hdtsil.collect.imitation import DemoFollower
from hdtsil.config import ConfigError, default_config_for, load_json, save_json
from hdtsil.config.algos import algo_spec
from hdtsil.embedding import EmbeddingSpec
from hdtsil.state.checkpoint import load_checkpoint
from tests.hdtsil.test_agents import (
    _same,
    _strip,
    make_collector,
    save_load_continues_exactly,
    small_config,
)

LINE = EmbeddingSpec(dim=1, location_dims=(0,), low=(0.0,), high=(10.0,), delta=0.1)
"""One location dimension whose cells are the unit intervals [k, k + 1) of [0, 10)."""

LAM = 0.7


def _hand_made(region: str) -> tuple[np.ndarray, CountBonusReward]:
    """Six steps of three envs with a DTSIL+EXP reward; returns the (6, 3) rewards.

    env 0 explores: demo cells 0 -> 1 -> 2 (L = 2), followed in two steps, then cells
    3, 4 (env reward 1 there), 3, 1. env 1 exploits: demo 5 -> 6 -> 7, followed, then cells
    3, 4, 9, 9 (the same cells as env 0 on two steps). env 2 explores the empty demo (L = 0)
    and stays in cell 0.
    """
    follower = DemoFollower(LINE, 3, part_len=2, lookahead=2, r_im=0.1)
    source = DemoSource(None, follower)
    follower.set_demo([0, 1, 2], [np.array([[0.5], [1.5], [2.5]]),
                                  np.array([[5.5], [6.5], [7.5]]), np.zeros((1, 1))])  # fmt: skip
    source.exploit[:] = [False, True, False]
    reward = CountBonusReward(LINE, LAM, ImitationReward(), region)  # type: ignore[arg-type]
    cells = [(1, 6, 0), (2, 7, 0), (3, 3, 0), (4, 4, 0), (3, 9, 0), (1, 9, 0)]
    env_reward = np.zeros((6, 3), dtype=np.float32)
    env_reward[3, 0] = 1.0
    out = np.empty((6, 3))
    for t, c in enumerate(cells):
        final = np.asarray(c, dtype=np.float32)[:, None] + 0.5
        ended = np.zeros(3, dtype=bool)
        scored = source.step(final, env_reward[t], ended)
        out[t] = reward(StepOutcome(env_reward[t], final, ended, scored))
    return out, reward


def test_the_bonus_is_paid_only_after_the_demonstration_of_an_exploration_episode():
    got, reward = _hand_made("after_demo")
    r2, r3 = LAM / math.sqrt(2), LAM / math.sqrt(3)
    want = np.array([
        # env 0: imitation (0.1) while following, nothing on completing; then the bonus of
        # cells 3 (visited by env 1 on the same step: N = 2), 4 (N = 2, its env reward of 1
        # is not paid: no imitation reward once the demo is done), 3 (N = 3), 1 (N = 2)
        [0.1, 0.1, r2, r2, r3, r2],
        # env 1: an exploitation demo, never a bonus (its visits are counted all the same)
        [0.1, 0.1, 0.0, 0.0, 0.0, 0.0],
        # env 2: the empty demo, nothing to follow from the first step: N(0) = 1 .. 6
        [LAM / math.sqrt(k) for k in range(1, 7)],
    ]).T  # fmt: skip
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    # every step of every env counted
    probe = np.arange(10, dtype=np.int64)[:, None]
    np.testing.assert_array_equal(reward.counter.count(probe), [6, 2, 1, 3, 2, 0, 1, 1, 0, 2])


def test_the_episode_region_pays_the_bonus_while_following_too():
    got, _ = _hand_made("episode")
    after, _ = _hand_made("after_demo")
    np.testing.assert_allclose(got[:2, 0], [0.1 + LAM, 0.1 + LAM], rtol=1e-6)  # cells 1, 2
    np.testing.assert_allclose(got[2:, 0], after[2:, 0], rtol=1e-6)
    np.testing.assert_array_equal(got[:, 1:], after[:, 1:])  # exploitation: never; env 2: all


def test_the_bonus_region_needs_a_demo_source():
    reward = CountBonusReward(LINE, LAM, ImitationReward(), "after_demo")
    step = StepOutcome(np.zeros(1, np.float32), np.full((1, 1), 0.5), np.zeros(1, bool), None)
    with pytest.raises(ValueError, match="needs a demo source"):
        reward(step)
    with pytest.raises(ValueError, match="region must be"):
        CountBonusReward(LINE, LAM, region="nowhere")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="exploration.region must be one of"):
        small_config("dtsil_exp", "exploration.region=everywhere")


@pytest.mark.parametrize("region", ["after_demo", "episode"])
def test_collector_rewards_match_a_reference_count(region):
    """On Apple-Gold with half the demos exploitation draws: every step's learning reward is
    the bonus (a dict of counts over every step) where it is paid, and an imitation reward
    (0 or r + 0.1) plus nothing where it is not."""
    spec = tasks.get("apple_gold").embedding_spec
    buffer = TrajectoryBuffer(spec, BufferConfig(schedule=ConstantSchedule(0.5)), seed=4)
    col, env = make_collector("dtsil_exp", num_envs=4, num_steps=32, buffer=buffer, coef=LAM)
    col.reward.region = region
    results = [col.collect(0.5) for _ in range(8)]
    rewards = np.concatenate([r.rollout.rewards for r in results])
    env_r = np.concatenate([r.rollout.env_rewards for r in results])
    free = ~np.concatenate([r.rollout.demo_mask for r in results]).any(-1)  # nothing to follow
    exploit = np.full(rewards.shape, -1, dtype=np.int8)  # per step, from its finished episode
    start = [0] * col.num_envs
    for fe in (fe for r in results for fe in r.episodes):
        n = len(fe.episode.actions)
        exploit[start[fe.env_id] : start[fe.env_id] + n, fe.env_id] = fe.exploit
        start[fe.env_id] += n
    counts: dict[tuple, int] = defaultdict(int)
    bonus = np.empty_like(rewards)
    for t, final in enumerate(env.final):
        keys = [tuple(k) for k in spec.cell_keys(final).tolist()]
        for k in keys:
            counts[k] += 1
        bonus[t] = [LAM / math.sqrt(counts[k]) for k in keys]
    known = exploit >= 0
    paid = known & (exploit == 0) & (free if region == "after_demo" else True)
    unpaid = known & ~paid
    assert paid.sum() > 50 and (known & (exploit == 1)).sum() > 50 and (unpaid & ~free).any()
    if region == "after_demo":
        np.testing.assert_allclose(rewards[paid], bonus[paid], rtol=1e-5)
        assert (free & ~paid & known).any()  # exploitation episodes after their demos
    else:
        im = rewards[paid] - bonus[paid]
        ok = np.isclose(im, 0, atol=1e-5) | np.isclose(im, env_r[paid] + 0.1, atol=1e-5)
        assert ok.all() and (im > 0.05).any()
    imitation = np.isclose(rewards[unpaid], 0.0) | np.isclose(
        rewards[unpaid], env_r[unpaid] + 0.1, atol=1e-6
    )
    assert imitation.all()


# ----------------------------------------------------------------------------- the method


def test_dtsil_exp_is_dtsil_with_the_count_bonus():
    spec, dtsil = algo_spec("dtsil_exp"), algo_spec("dtsil")
    assert spec.label == "DTSIL+EXP" and spec.count_bonus and not dtsil.count_bonus
    assert (spec.uses_demo, spec.sl, spec.sil, spec.actor) == (True, True, False, "policy")
    assert algo_spec("ppo_exp").count_bonus
    for task in ("apple_gold", "deepsea10", "pointmaze1", "pointmaze2", "montezuma", "train12"):
        a = tasks.default_config(task, "dtsil_exp").agent
        b = replace(tasks.default_config(task, "dtsil").agent, algo="dtsil_exp")
        assert a.exploration == tasks.default_config(task, "ppo_exp").agent.exploration, task
        assert a.exploration.region == "after_demo" and a.imitation.after_demo == "policy"
        if task.startswith("pointmaze"):  # DTSIL acts at random there once the demo is done
            b = replace(b, imitation=replace(b.imitation, after_demo="policy", random_hold=1))
        assert a.net.use_demo and a == b, task


def test_the_counts_are_checkpointed_and_resume_is_exact(tmp_path):
    cfg = small_config("dtsil_exp", "total_steps=1024")
    a, b, _ = save_load_continues_exactly(cfg, tmp_path, 256)
    saved = load_checkpoint(tmp_path / "a.pt")
    counts = saved.state["collector"]["reward"]
    assert int(counts["counts"].sum()) == int(saved.counters["env_steps"]) == 256
    for x, y in zip(a.collector.reward.state_dict().values(),
                    b.collector.reward.state_dict().values(), strict=True):  # fmt: skip
        np.testing.assert_array_equal(x, y)
    assert int(b.collector.reward.counter.state_dict()["counts"].sum()) == 512


def _workers_cfg(backend: str):
    return small_config(
        "dtsil_exp", "total_steps=2048", "collectors=2", f"collector_backend={backend}"
    )


def test_every_worker_counts_from_the_learners_counts():
    """Each rollout: worker w starts from the learner's counts and adds its own visits (its
    envs' steps); the learner adds every worker's new visits."""
    agent = FlatDTSIL("apple_gold", _workers_cfg("inline"))
    learner = agent.collector.counter
    workers = [w.collector.reward.counter for w in agent.collector.workers.workers]
    probe = None
    for _ in range(4):
        before = learner.state_dict()
        agent.iterate()
        after = learner.state_dict()
        probe = after["keys"].view(np.int64).reshape(-1, learner.dim)
        base = _count(before, learner.dim, probe)
        own = [w.count(probe) - base for w in workers]
        assert all(int(o.sum()) == 2 * 16 for o in own)  # 2 envs x 16 steps per worker
        np.testing.assert_array_equal(sum(own), learner.count(probe) - base)
    assert int(learner.state_dict()["counts"].sum()) == agent.env_steps == 4 * 64


def _count(state, dim, probe):
    c = CellCounter(dim)
    c.load_state_dict(state)
    return c.count(probe)


def test_ray_workers_give_the_inline_run():
    pytest.importorskip("ray")
    import ray

    inline = FlatDTSIL("apple_gold", _workers_cfg("inline"))
    want = _strip([inline.iterate() for _ in range(3)])
    try:
        remote = FlatDTSIL("apple_gold", _workers_cfg("ray"))
        got = _strip([remote.iterate() for _ in range(3)])
        remote.collector.close()
    finally:
        ray.shutdown()
    assert _same(got, want)
    for x, y in zip(inline.collector.counter.state_dict().values(),
                    remote.collector.counter.state_dict().values(), strict=True):  # fmt: skip
        np.testing.assert_array_equal(x, y)
    assert int(remote.collector.counter.state_dict()["counts"].sum()) == 3 * 64


# ----------------------------------------------------------------------------- every family

CLI_SMALL = ["--no-progress", "--tensorboard", "false", "--set", "ppo.num_envs=4",
             "--set", "net.hidden_size=16", "--set", "net.attention_units=16",
             "--set", "net.embed_units=8", "--set", "sl.min_demos=1",
             "--set", "sl.num_segments=4", "--set", "sl.updates_below=1"]  # fmt: skip
ATARI_SMALL = ["--set", "ppo.minibatches=2", "--set", "ppo.num_envs=2", "--set", "ppo.num_steps=16",
               "--set", "net.cnn_units=16"]  # fmt: skip


@pytest.mark.parametrize(
    ("task", "steps", "extra"),
    [
        ("deepsea10", 240, []),
        ("pointmaze1", 256, ["--set", "ppo.num_steps=32"]),
        ("montezuma", 64, ATARI_SMALL),
        ("train12", 256, ["--set", "ppo.num_steps=32"]),
    ],
)
def test_a_short_run_on_every_family(tmp_path, task, steps, extra):
    """Apple-Gold's single maze is the smoke run of every flat method (test_agents)."""
    if task == "pointmaze1":
        pytest.importorskip("mujoco")
    if task == "montezuma":
        pytest.importorskip("ale_py")
    out = tmp_path / task
    args = ["--tasks", task, "--algo", "dtsil_exp", "--steps", str(steps), "--out", str(out)]
    assert main([*args, *CLI_SMALL, *extra]) == 0
    rows = (out / "metrics.csv").read_text().splitlines()
    last = dict(zip(rows[0].split(","), rows[-1].split(","), strict=True))
    assert int(last["env_steps"]) >= steps and math.isfinite(float(last["value_loss"]))
    cfg = FlatDTSIL.resume(out).config
    assert cfg.agent.algo == "dtsil_exp"
    assert cfg.agent.exploration == default_config_for(tasks.get(task), "ppo_exp").agent.exploration
    ckpt = load_checkpoint(out / "checkpoint.pt")
    counts = ckpt.state["collector"]["reward"]["counts"]
    assert int(counts.sum()) == int(ckpt.counters["env_steps"])


def test_region_override_reaches_the_collector_and_the_config_file():
    cfg = small_config("dtsil_exp", "exploration.region=episode")
    assert FlatDTSIL("apple_gold", cfg).collector.reward.region == "episode"
    assert load_json(save_json(cfg)).agent.exploration.region == "episode"
    assert FlatDTSIL("apple_gold", small_config("ppo_exp")).collector.reward.region == "every_step"

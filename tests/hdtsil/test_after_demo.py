"""Random exploration once the demonstration is completed (``imitation.after_demo=random``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import tasks
from hdtsil import FlatDTSIL
from hdtsil.config import apply_overrides, default_config_for
from tests.hdtsil.test_agents import save_load_continues_exactly, small_config


def _record_rollouts(agent: FlatDTSIL, iterations: int) -> list:
    rollouts = []
    update = agent.learner.update

    def recording(result):
        rollouts.append(result.rollout)
        return update(result)

    agent.learner.update = recording
    for _ in range(iterations):
        agent.iterate()
    return rollouts


def _check_random_where_nothing_is_left(agent: FlatDTSIL, rollouts: list) -> None:
    acted = np.concatenate([r.acted for r in rollouts])
    shown = np.concatenate([r.demo_mask.any(-1) for r in rollouts])
    np.testing.assert_array_equal(acted, shown)  # random exactly where no demo state is shown
    assert acted.any() and (~acted).any()
    # the policy still scores every step: its values and log-probabilities are recorded
    for r in rollouts:
        assert np.isfinite(r.values).all() and np.isfinite(r.log_probs).all()


def test_apple_gold_acts_at_random_where_the_demo_is_done_and_resumes_exactly(tmp_path):
    agent = FlatDTSIL("apple_gold", small_config("dtsil", "imitation.after_demo=random"))
    rollouts = _record_rollouts(agent, 12)
    _check_random_where_nothing_is_left(agent, rollouts)
    # uniform over the 5 actions where random: every action appears
    acts = np.concatenate([r.actions[~r.acted] for r in rollouts])
    assert set(np.unique(acts).tolist()) == set(range(5))
    cfg = small_config("dtsil", "imitation.after_demo=random", "total_steps=1024")
    save_load_continues_exactly(cfg, tmp_path, 512)


def test_the_policy_loss_leaves_the_random_steps_out(monkeypatch):
    """PPO's batch carries the mask: the loss sees ``acted`` for every minibatch."""
    import hdtsil.learn.ppo as ppo

    seen = []
    loss = ppo.ppo_loss

    def spy(*args, **kwargs):
        seen.append(args[8] if len(args) > 8 else kwargs.get("acted"))
        return loss(*args, **kwargs)

    monkeypatch.setattr(ppo, "ppo_loss", spy)
    agent = FlatDTSIL("apple_gold", small_config("dtsil", "imitation.after_demo=random"))
    agent.iterate()
    assert seen and all(a is not None and a.dtype == torch.bool for a in seen)
    assert not any(bool(a.any()) for a in seen)  # empty buffer: nothing to follow yet


def test_point_maze_default_is_random_after_the_demo():
    pytest.importorskip("mujoco")
    task = tasks.get("pointmaze1")
    cfg = default_config_for(task, "dtsil")
    assert cfg.agent.imitation.after_demo == "random"
    assert (
        default_config_for(tasks.get("apple_gold"), "dtsil").agent.imitation.after_demo == "policy"
    )
    small = apply_overrides(
        cfg,
        ["ppo.num_envs=4", "ppo.num_steps=128", "net.hidden_size=16", "net.attention_units=16",
         "net.embed_units=8", "tensorboard=false", "progress=false"],
    )  # fmt: skip
    agent = FlatDTSIL(task, small)
    rollouts = _record_rollouts(agent, 10)  # 1,000-step episodes: demos from the 2nd on
    _check_random_where_nothing_is_left(agent, rollouts)
    random = np.concatenate([r.actions[~r.acted] for r in rollouts])
    assert random.shape[1] == 2 and np.abs(random).max() <= 1.0
    assert abs(float(random.mean())) < 0.1 and 0.25 < float(random.var()) < 0.42  # U(-1, 1)


def test_after_demo_is_checked():
    from hdtsil.config import ConfigError

    with pytest.raises(ConfigError, match="after_demo must be one of"):
        small_config("dtsil", "imitation.after_demo=noise")


def test_random_actions_held_for_random_hold_steps_and_resumed_exactly(tmp_path):
    """imitation.random_hold = 3: in every env's run of random steps the draws change at most
    every 3 steps (a fresh draw where the run starts); the run resumes exactly."""
    hold = "imitation.random_hold=3"
    agent = FlatDTSIL("apple_gold", small_config("dtsil", "imitation.after_demo=random", hold))
    rollouts = _record_rollouts(agent, 12)
    _check_random_where_nothing_is_left(agent, rollouts)
    acts = np.concatenate([r.actions for r in rollouts])  # (T, N)
    acted = np.concatenate([r.acted for r in rollouts])
    changes = runs = 0
    for e in range(acts.shape[1]):
        t = 0
        while t < len(acts):
            if acted[t, e]:
                t += 1
                continue
            end = t
            while end < len(acts) and not acted[end, e]:
                end += 1
            block = acts[t:end, e]
            # only where a hold may end (every 3rd step of the run, or an episode reset)
            # may the action change
            for i in range(1, len(block)):
                if block[i] != block[i - 1]:
                    changes += 1
            runs += 1
            t = end
    steps = int((~acted).sum())
    assert runs > 0 and steps > 30
    assert changes <= steps / 3 + runs  # held: at most one new draw per 3 steps per run
    cfg = small_config("dtsil", "imitation.after_demo=random", hold, "total_steps=1024")
    save_load_continues_exactly(cfg, tmp_path, 512)


def test_random_hold_holds_each_draw_on_a_hand_made_sequence():
    """The controller alone: env 0 free from step 1, env 1 never; hold 2 repeats each draw
    twice, a reset starts a fresh hold, and the draws are the hold-1 controller's draws."""
    import gymnasium as gym

    from hdtsil.collect.control import Condition, RandomAfterDemoController
    from hdtsil.nets import NetConfig, TrajectoryPolicy

    space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
    pol = TrajectoryPolicy(3, space, config=NetConfig(embed_units=8, hidden_size=8,
                                                     attention_units=8))  # fmt: skip

    def run(hold):
        ctl = RandomAfterDemoController(pol, 0, use_obs=False, sees_condition=True,
                                        action_space=space, random_seed=5, hold=hold)  # fmt: skip
        ctl.start(2)
        out = []
        for t in range(7):
            mask = np.ones((2, 4), dtype=bool)
            if t >= 1:
                mask[0] = False
            reset = np.array([t == 5, False])
            cond = Condition(np.zeros((2, 4, 3), np.float32), mask)
            out.append(ctl.act(None, np.zeros((2, 3), np.float32), cond, reset).actions)
        return np.stack(out)

    one, two = run(1), run(2)
    a = two[:, 0]
    np.testing.assert_array_equal(a[1], a[2])  # held
    np.testing.assert_array_equal(a[3], a[4])
    assert not np.array_equal(a[2], a[3])  # the hold ran out: a new draw
    assert not np.array_equal(a[4], a[5])  # reset at step 5: a fresh draw
    np.testing.assert_array_equal(a[5], a[6])
    np.testing.assert_array_equal(a[[1, 3, 5]], one[[1, 3, 5], 0])  # the same draws
    np.testing.assert_array_equal(two[:, 1], one[:, 1])  # the policy's env is unchanged


def test_random_hold_is_checked():
    from hdtsil.config import ConfigError, ImitationConfig

    with pytest.raises(ConfigError, match="random_hold"):
        ImitationConfig(random_hold=0)

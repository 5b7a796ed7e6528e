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
    import hdtsil.ppo as ppo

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

"""Every built-in task's default run config, for every method, field by field.

The presets live with their families (``TaskSpec.presets``); these tables pin what they give:
Apple-Gold's Table-1 values, then each family as the fields it changes from Apple-Gold's
config for the same method (every other field equal). They were checked equal, for every
task and method (``algo=None`` included), to the configs of the presets before they moved
into the family modules.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import tasks
from hdtsil.buffer.schedules import OFFICIAL_RELEASE_SCHEDULE, StepSchedule
from hdtsil.config import ALGOS, RunConfig, algo_spec, default_config_for, to_dict, uses_demo

ROOT = Path(__file__).resolve().parents[2]

BUILTIN = {
    "apple_gold": "apple_gold",
    "apple_gold_fixed": "apple_gold",
    "train12": "apple_gold",
    "test6": "apple_gold",
    "val6": "apple_gold",
    "deepsea10": "deep_sea",
    "deepsea30": "deep_sea",
    "pointmaze1": "point_maze",
    "pointmaze2": "point_maze2",
    **{g: "atari" for g in ("montezuma", "pitfall", "venture")},
    **{f"{g}-sticky": "atari_sticky" for g in ("montezuma", "pitfall", "venture")},
    "navigation": "navigation",
    "bin_picking": "bin_picking",
}
"""Every task the family modules register, and its family."""

APPLE_GOLD = {
    "ppo.gamma": 0.99, "ppo.lam": 0.95, "ppo.clip": 0.1, "ppo.epochs": 4, "ppo.minibatches": 4,
    "ppo.ent_coef": 0.01, "ppo.vf_coef": 0.5, "ppo.max_grad_norm": 0.5, "ppo.adam_eps": 1e-5,
    "ppo.lr": 2.5e-4, "ppo.num_envs": 32, "ppo.num_steps": 128, "ppo.norm_adv": True,
    "ppo.bootstrap_truncated": False,
    "net.encoder": "none", "net.demo_encoder": "gru", "net.demo_offset_scale": 0.0,
    "sl.num_segments": 32, "sl.num_minibatches": 4, "sl.updates_below": 10,
    "sl.updates_above": 1, "sl.accuracy_threshold": 0.75, "sl.lr": 2.5e-4,
    "imitation.part_len": 10, "imitation.lookahead": 10, "imitation.r_im": 0.1,
    "imitation.reward_fn": "identity", "imitation.after_demo": "policy",
    "imitation.random_hold": 1,
    "buffer.top_k": 1, "buffer.include_start": False, "buffer.obs_max_visits": None,
    "exploration.coef": 10.0,
}  # fmt: skip
"""Apple-Gold's Table-1 / release values (every method of the flat agent)."""

APPLE_GOLD_BY_ALGO = {
    "flat": {"sl.min_demos": 33, "buffer.group_dims": (), "buffer.store_obs": True},
    "hdtsil": {
        "sl.min_demos": 1, "buffer.group_dims": (3,), "buffer.store_obs": True,
        # periodic evaluation on the validation suite, never on test6 (issue 30)
        "hier.eval_task": "val6", "hier.eval_episodes": 60, "hier.eval_greedy": "high",
    },
}  # fmt: skip
"""What the hierarchical agent's Apple-Gold defaults change."""

CHANGES: dict[str, dict[str, Any]] = {
    "apple_gold": {},
    "deep_sea": {"ppo.num_steps": 30, "net.encoder": "mlp", "exploration.coef": 0.2},
    "point_maze": {
        "ppo.ent_coef": 0.0, "ppo.lr": 1e-4, "ppo.bootstrap_truncated": True,
        "net.encoder": "mlp", "net.demo_encoder": "fc", "sl.updates_below": 0,
        "sl.updates_above": 0, "sl.lr": 1e-4, "buffer.top_k": 10, "buffer.exploit_gap": 0.0,
        "imitation.after_demo": "random", "exploration.coef": 1.0,
    },
    "atari": {
        "ppo.bootstrap_truncated": True, "net.encoder": "cnn", "net.cnn_dtype": "auto",
        "buffer.top_k": 10, "buffer.obs_max_visits": 100, "imitation.part_len": 20,
        "imitation.lookahead": 20, "imitation.reward_fn": "atari", "exploration.coef": 1.0,
    },
}  # fmt: skip
CHANGES["navigation"] = {
    "net.encoder": "cnn", "buffer.top_k": 10, "buffer.exploit_gap": 0.0,
    "buffer.obs_max_visits": 100,
}  # fmt: skip
CHANGES["bin_picking"] = {
    "ppo.bootstrap_truncated": True, "net.encoder": "mlp", "buffer.top_k": 10,
    "buffer.exploit_gap": 0.0, "imitation.part_len": 40, "imitation.lookahead": 40,
}  # fmt: skip
CHANGES["point_maze2"] = CHANGES["point_maze"]
CHANGES["atari_sticky"] = {**CHANGES["atari"], "buffer.schedule": StepSchedule(0.875)}
"""Each family's changes from Apple-Gold's config of the same method."""

DEMO_CHANGES: dict[str, dict[str, Any]] = {
    "navigation": {"buffer.random_initial": True},  # Alg. 4-5 (C.4)
    "bin_picking": {"buffer.random_initial": True},  # Alg. 4-5 (C.5)
    "point_maze": {"net.demo_offset_scale": 10.0},
    "point_maze2": {
        "net.demo_offset_scale": 10.0, "ppo.norm_adv": False, "imitation.random_hold": 10,
    },
}  # fmt: skip
"""Further changes for the demo-conditioned methods (dtsil, dtsil_exp, dtra)."""

COUNT_DEMO_CHANGES: dict[str, dict[str, Any]] = {
    "point_maze": {"imitation.after_demo": "policy"},
    "point_maze2": {"imitation.after_demo": "policy", "imitation.random_hold": 1},
}
"""And for the demo-conditioned method with a count bonus (dtsil_exp): the policy acts after
the demonstration, where the bonus is paid."""


def _leaves(cfg: RunConfig) -> dict[str, Any]:
    out: dict[str, Any] = {}

    def walk(obj: Any, prefix: str) -> None:
        for name in obj.__dataclass_fields__:
            value = getattr(obj, name)
            if hasattr(value, "__dataclass_fields__") and name != "schedule":
                walk(value, f"{prefix}{name}.")
            else:
                out[prefix + name] = value

    walk(cfg.agent, "")
    return out


def test_the_table_covers_every_registered_family_task():
    registered = {s.name for s in tasks.REGISTRY if s.env_factory.__module__ in tasks.FAMILIES}
    assert registered == set(BUILTIN)
    for name, family in BUILTIN.items():
        assert tasks.resolve(name).family == family and tasks.resolve(name).presets is not None


@pytest.mark.parametrize("algo", ALGOS)
def test_apple_gold_defaults_are_table_1(algo):
    leaves = _leaves(tasks.default_config("apple_gold", algo))
    by_algo = APPLE_GOLD_BY_ALGO["hdtsil" if algo == "hdtsil" else "flat"]
    for path, value in {**APPLE_GOLD, **by_algo}.items():
        assert leaves[path] == value, (algo, path)
    assert leaves["buffer.schedule"] == OFFICIAL_RELEASE_SCHEDULE
    assert leaves["algo"] == algo
    assert leaves["net.use_demo"] == uses_demo(algo)


@pytest.mark.parametrize("name", sorted(BUILTIN))
@pytest.mark.parametrize("algo", [*ALGOS, None])
def test_every_default_is_apple_gold_with_the_family_changes(name, algo):
    spec = tasks.resolve(name)
    cfg = tasks.default_config(name, algo)
    assert cfg == default_config_for(spec, algo)
    assert cfg.task == name and cfg.total_steps == RunConfig().total_steps
    algo = algo or spec.default_algo
    assert cfg.agent.algo == algo
    assert spec.default_algo == ("hdtsil" if name in ("train12", "test6", "val6") else "dtsil")
    assert cfg.agent.ppo.bootstrap_truncated == (not spec.time_limit_terminal)
    family = BUILTIN[name]
    want = dict(CHANGES[family])
    if uses_demo(algo):
        want.update(DEMO_CHANGES.get(family, {}))
    if uses_demo(algo) and algo_spec(algo).count_bonus:
        want.update(COUNT_DEMO_CHANGES.get(family, {}))
    base = _leaves(tasks.default_config("apple_gold", algo))
    got = _leaves(cfg)
    assert {k: v for k, v in got.items() if base[k] != v} == {
        k: v for k, v in want.items() if base[k] != v
    }
    assert all(got[k] == v for k, v in want.items())


def test_configs_round_trip_and_the_task_checks_them():
    for name in BUILTIN:
        for algo in ALGOS:
            cfg = tasks.default_config(name, algo)
            assert tasks.resolve(name).check_config(cfg) == cfg
            assert to_dict(cfg)["task"] == name


def test_family_fields_of_the_task_specs():
    montezuma = tasks.resolve("montezuma")
    assert montezuma.frames_per_step == 4 and montezuma.frame_stack == 4
    f = montezuma.imitation_reward("atari")
    np.testing.assert_array_equal(f(np.array([-1.0, 0.0, 0.5, 3.0])), [0.0, 0.0, 1.0, 2.0])
    assert montezuma.imitation_reward("identity") is None
    for name in BUILTIN:
        spec = tasks.resolve(name)
        assert (spec.frames_per_step is not None) == BUILTIN[name].startswith("atari"), name
        offered = {name for name, _ in spec.imitation_rewards}
        assert offered == ({"atari"} if spec.frames_per_step else set()), name
        hash(spec)  # a task is a value: usable as a key


def test_resolve_takes_a_task_or_a_name():
    spec = tasks.resolve("deepsea10")
    assert tasks.resolve(spec) is spec is tasks.get("deepsea10")
    with pytest.raises(tasks.UnknownTaskError, match="known tasks: apple_gold"):
        tasks.resolve("no_such_task")
    with pytest.raises(TypeError, match="TaskSpec or a task name"):
        tasks.resolve(3)  # type: ignore[arg-type]


def _python(code: str) -> str:
    return subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True,
        env={"PYTHONPATH": str(ROOT), "PATH": ""},
    ).stdout  # fmt: skip


def test_config_is_below_tasks_and_the_optional_families_register_lazily():
    """hdtsil.config imports no task; importing tasks registers every family with its presets
    and imports none of mujoco, ale_py, miniworld, pyglet and robosuite (their envs import
    them when built)."""
    out = _python(
        "import sys, hdtsil.config\n"
        "print('tasks' in sys.modules)\n"
        "import tasks\n"
        "optional = {'mujoco', 'ale_py', 'miniworld', 'pyglet', 'robosuite'}\n"
        "print(sorted(optional & set(sys.modules)))\n"
        "print(tasks.default_config('pitfall').agent.net.encoder,"
        " tasks.default_config('pointmaze1').agent.ppo.lr)\n"
    )
    assert out.split("\n")[:3] == ["False", "[]", "cnn 0.0001"]

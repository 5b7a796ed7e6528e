"""LeRobot export and import, through LeRobot itself (the LeRobot environment).

Run in it: ``bash scripts/setup_lerobot.sh`` once, then ``.venv-lerobot/bin/python -m pytest
tests/lerobot``. In the main environment (no LeRobot) the module is skipped with that reason.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip(
    "lerobot",
    reason="LeRobot is not installed here: `bash scripts/setup_lerobot.sh`, then "
    "`.venv-lerobot/bin/python -m pytest tests/lerobot`",
)

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

from hdtsil.agents import FlatDTSIL, HierarchicalDTSIL  # noqa: E402
from hdtsil.buffer import TrajectoryBuffer  # noqa: E402
from hdtsil.config import apply_overrides  # noqa: E402
from hdtsil.datasets.lerobot import (  # noqa: E402
    LeRobotError,
    export_buffer,
    export_run,
    is_buffer_export,
    read_episodes,
    seed_buffer,
    select_entries,
    train_act,
)
from tasks import default_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
TINY_ACT = {"dim_model": 64, "n_heads": 2, "dim_feedforward": 64, "n_encoder_layers": 1,
            "n_decoder_layers": 1}  # fmt: skip


def _flat_run(tmp_path: Path, task: str, steps: int, *extra: str) -> Path:
    cfg = default_config(task, "dtsil")
    cfg = apply_overrides(
        cfg,
        [
            "ppo.num_envs=8",
            "ppo.num_steps=64",
            "progress=false",
            "tensorboard=false",
            f"total_steps={steps}",
            *extra,
        ],
    )
    run = tmp_path / f"{task}_run"
    FlatDTSIL(task, cfg).train(run_dir=run)
    return run


@pytest.fixture(scope="module")
def apple_run(tmp_path_factory) -> Path:
    return _flat_run(tmp_path_factory.mktemp("ag"), "apple_gold", 4096)


def _by_episode(ds: LeRobotDataset, key: str) -> list[np.ndarray]:
    table = ds.hf_dataset.with_format(None).data
    ep = np.asarray(table.column("episode_index").to_pylist())
    col = np.asarray(table.column(key).to_pylist())
    return [col[ep == i] for i in range(ds.num_episodes)]


def test_apple_gold_export_loads_in_lerobot_with_the_buffers_frames_and_actions(
    apple_run, tmp_path
):
    buffer = TrajectoryBuffer.load(apple_run / "buffer")
    entries = select_entries(buffer)
    assert len(entries) > 10
    out = tmp_path / "ds"
    summary = export_run(apple_run, out)
    assert summary.episodes == len(entries)
    assert summary.frames == sum(e.demo.length for e in entries)
    ds = LeRobotDataset("local/ds", root=out)
    assert ds.num_episodes == len(entries)
    assert ds.num_frames == summary.frames
    assert ds.fps == 10
    lengths = [int(v) for v in ds.meta.episodes["length"]]
    assert lengths == [e.demo.length for e in entries]
    actions = _by_episode(ds, "action")
    states = _by_episode(ds, "observation.state")
    rewards = _by_episode(ds, "next.reward")
    for e, a, s, r in zip(entries, actions, states, rewards, strict=True):
        np.testing.assert_array_equal(a.reshape(-1), e.demo.actions)
        np.testing.assert_array_equal(s, e.demo.embeddings[:-1])
        np.testing.assert_array_equal(r.reshape(-1), e.demo.rewards)
    meta = json.loads((out / "meta" / "hdtsil.json").read_text())
    n_actions = int(FlatDTSIL("apple_gold").collector.env.single_action_space.n)
    assert meta["task"] == "apple_gold"
    assert meta["action"] == {"kind": "discrete", "n": n_actions}
    assert [m["length"] for m in meta["episodes"]] == lengths
    item = ds[0]
    assert item["task"] == summary.tasks[0]


def test_round_trip_seeds_a_buffer_with_the_same_trajectories(apple_run, tmp_path):
    orig = TrajectoryBuffer.load(apple_run / "buffer")
    export_run(apple_run, tmp_path / "ds")
    seeded = TrajectoryBuffer(orig.spec, orig.config, seed=0)
    assert seed_buffer(seeded, tmp_path / "ds", "apple_gold") == len(select_entries(orig))

    def cells(buf):
        return {(e.key, e.start_key): e.demo for e in buf.entries()}

    a, b = cells(orig), cells(seeded)
    assert a.keys() == b.keys()
    for k, demo in a.items():
        np.testing.assert_array_equal(b[k].embeddings, demo.embeddings)
        np.testing.assert_array_equal(b[k].actions, demo.actions)
        np.testing.assert_array_equal(b[k].rewards, demo.rewards)
        assert b[k].total_reward == demo.total_reward


def test_top_k_exports_the_best_trajectories(apple_run, tmp_path):
    buffer = TrajectoryBuffer.load(apple_run / "buffer")
    best = sorted((-e.demo.total_reward, e.demo.length) for e in select_entries(buffer))[:3]
    summary = export_run(apple_run, tmp_path / "top", top=3)
    assert summary.episodes == 3
    meta = json.loads((tmp_path / "top" / "meta" / "hdtsil.json").read_text())
    got = [(-m["total_reward"], m["length"]) for m in meta["episodes"]]
    assert got == best
    assert meta["selection"] == "top 3"


def test_cli_exports_and_refuses_an_existing_directory(apple_run, tmp_path):
    out = tmp_path / "cli"
    cmd = [sys.executable, "-m", "hdtsil.cli.export", "lerobot", str(apple_run), "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert "episodes" in done.stdout and (out / "meta" / "info.json").is_file()
    again = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert again.returncode == 2
    assert f"{out}: exists" in again.stderr
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "hdtsil.cli.export",
            "lerobot",
            str(tmp_path),
            "--out",
            str(out) + "x",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert bad.returncode == 2 and "config.json is missing" in bad.stderr
    assert not Path(str(out) + "x").exists()


def test_continuous_actions_round_trip(tmp_path):
    pytest.importorskip("mujoco")
    run = _flat_run(
        tmp_path,
        "pointmaze1",
        2048,
        "ppo.minibatches=2",
        "ppo.num_envs=2",
        "ppo.num_steps=512",
    )
    buffer = TrajectoryBuffer.load(run / "buffer")
    entries = select_entries(buffer, top=4)
    out = tmp_path / "pm"
    export_buffer(buffer, "pointmaze1", out, top=4)
    ds = LeRobotDataset("local/pm", root=out)
    assert ds.meta.features["action"]["dtype"] == "float32"
    assert tuple(ds.meta.features["action"]["shape"]) == (2,)
    for e, a in zip(entries, _by_episode(ds, "action"), strict=True):
        np.testing.assert_array_equal(a, e.demo.actions.astype(np.float32))
    eps = read_episodes(out, "pointmaze1")
    for e, ep in zip(entries, eps, strict=True):
        np.testing.assert_array_equal(ep.actions, e.demo.actions.astype(np.float32))
        np.testing.assert_array_equal(ep.embeddings, e.demo.embeddings)


@pytest.fixture(scope="module")
def image_export(tmp_path_factory) -> tuple[Path, TrajectoryBuffer]:
    """A tiny hierarchical train12 run (it keeps the map images) exported with its frames."""
    from tests.hdtsil.test_hierarchical import tiny_config

    tmp = tmp_path_factory.mktemp("hier")
    run = tmp / "run"
    HierarchicalDTSIL("train12", tiny_config()).train(run_dir=run)
    buffer = TrajectoryBuffer.load(run / "buffer")
    out = tmp / "ds"
    summary = export_run(run, out, top=8)
    assert summary.images, summary.image_note
    return out, buffer


def test_images_are_the_buffers_observations_and_tasks_name_the_structure(image_export):
    out, buffer = image_export
    entries = select_entries(buffer, top=8)
    ds = LeRobotDataset("local/ds", root=out)
    starts = np.cumsum([0] + [e.demo.length for e in entries])
    for e, s in zip(entries, starts[:-1], strict=True):
        for t in (0, e.demo.length - 1):
            img = ds[int(s + t)]["observation.image"]  # (3, H, W) float in [0, 1]
            back = (img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            np.testing.assert_array_equal(back, e.demo.obs[t])
        sid = int(round(float(e.demo.embeddings[0, 3])))
        assert ds[int(s)]["task"] == f"train12: maze structure {sid}"


def test_an_act_policy_trains_on_the_image_export(image_export):
    losses = train_act(image_export[0], 4, batch_size=4, **TINY_ACT)
    assert len(losses) == 4 and all(np.isfinite(losses))


def test_an_act_policy_trains_on_an_apple_gold_export_with_env_state(apple_run, tmp_path):
    out = tmp_path / "envstate"
    export_run(apple_run, out, env_state=True)
    ds = LeRobotDataset("local/envstate", root=out)
    np.testing.assert_array_equal(
        np.asarray(ds.hf_dataset.with_format(None).data.column("observation.environment_state")
                   .to_pylist()),
        np.asarray(ds.hf_dataset.with_format(None).data.column("observation.state").to_pylist()),
    )  # fmt: skip
    losses = train_act(out, 4, batch_size=4, **TINY_ACT)
    assert len(losses) == 4 and all(np.isfinite(losses))


def test_seed_dataset_fills_a_new_runs_buffer_and_is_not_read_on_resume(apple_run, tmp_path):
    ds = tmp_path / "ds"
    export_run(apple_run, ds)
    n = len(select_entries(TrajectoryBuffer.load(apple_run / "buffer")))
    cfg = default_config("apple_gold", "dtsil")
    cfg = apply_overrides(
        cfg,
        [
            "ppo.num_envs=4",
            "ppo.num_steps=16",
            "progress=false",
            "tensorboard=false",
            "total_steps=128",
            f"buffer.seed_dataset={ds}",
        ],
    )
    agent = FlatDTSIL("apple_gold", cfg)
    assert len(agent.buffer) >= n
    run = tmp_path / "run"
    agent.train(64, run_dir=run)
    saved = json.loads((run / "config.json").read_text())
    assert saved["agent"]["buffer"]["seed_dataset"] == str(ds)
    import shutil

    shutil.rmtree(ds)  # a resumed run takes its buffer from the checkpoint
    resumed = FlatDTSIL.resume(run)
    assert len(resumed.buffer) == len(agent.buffer)
    assert resumed.config.agent.buffer.seed_dataset == str(ds)


def _state_action_dataset(root: Path, actions: list[int]) -> Path:
    feats = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": None},
        "action": {"dtype": "int64", "shape": (1,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    }
    w = LeRobotDataset.create(f"local/{root.name}", fps=10, features=feats, root=root,
                              use_videos=False)  # fmt: skip
    for a in actions:
        w.add_frame(
            {
                "observation.state": np.zeros(3, np.float32),
                "action": np.array([a]),
                "next.reward": np.zeros(1, np.float32),
                "task": "t",
            }
        )
    w.save_episode()
    w.finalize()
    return root


def test_bad_datasets_are_refused_naming_the_field(apple_run, tmp_path):
    out = tmp_path / "ds"
    export_run(apple_run, out)
    with pytest.raises(LeRobotError, match="observation.state has shape"):
        read_episodes(out, "train12")  # 4-dimensional embeddings
    with pytest.raises(LeRobotError, match="not a LeRobot dataset"):
        read_episodes(tmp_path, "apple_gold")
    # written through LeRobot itself, without next.observation.state: the last frame is the
    # end state, its action (here out of range) dropped
    bad = _state_action_dataset(tmp_path / "bad", [1, 1, 7])
    (ep,) = read_episodes(bad, "apple_gold")
    assert ep.length == 2
    assert is_buffer_export(out) and not is_buffer_export(bad)  # a foreign dataset is grafted
    _state_action_dataset(tmp_path / "bad2", [1, 7, 1])  # an action outside the task's space
    with pytest.raises(LeRobotError, match=r"episode 0, frame 1: action 7.0 is not an integer"):
        read_episodes(tmp_path / "bad2", "apple_gold")
    with pytest.raises(LeRobotError, match="ACT needs an image or an environment state"):
        train_act(out, 1)

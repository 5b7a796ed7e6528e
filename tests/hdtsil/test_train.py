"""Config overrides, the training CLI (errors exit 2, resume), metrics logging."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from hdtsil.agents.flat import FlatDTSIL
from hdtsil.buffer.schedules import ConstantSchedule, LinearSchedule
from hdtsil.cli.train import main
from hdtsil.config import (
    ALGOS,
    ConfigError,
    RunConfig,
    apply_overrides,
    leaf_fields,
    load_json,
    parse_override,
    save_json,
)
from hdtsil.state.checkpoint import load_checkpoint, save_checkpoint
from hdtsil.state.metrics import METRIC_NAMES, TIMING_COLUMNS, Metrics, MetricsLogger, read_metrics
from tasks import default_config

SMALL = [
    "--set", "ppo.num_envs=4", "--set", "ppo.num_steps=16", "--set", "sl.min_demos=1",
    "--set", "sl.num_segments=8", "--set", "sl.updates_below=2", "--set", "net.hidden_size=32",
    "--set", "net.attention_units=32", "--set", "net.embed_units=16",
    "--tensorboard", "false", "--no-progress",
]  # fmt: skip


# ----------------------------------------------------------------------------- config


def test_apple_gold_defaults_are_the_official_release_values():
    a = default_config("apple_gold", "dtsil").agent
    assert (a.ppo.num_envs, a.ppo.num_steps, a.ppo.lr, a.ppo.clip) == (32, 128, 2.5e-4, 0.1)
    assert (a.ppo.epochs, a.ppo.minibatches, a.ppo.ent_coef) == (4, 4, 0.01)
    assert (a.imitation.part_len, a.imitation.lookahead, a.buffer.top_k) == (10, 10, 1)
    assert (a.sl.updates_below, a.sl.updates_above, a.sl.accuracy_threshold) == (10, 1, 0.75)
    assert a.buffer.schedule == LinearSchedule(0.875)
    assert a.net.use_demo and not default_config("apple_gold", "ppo").agent.net.use_demo
    assert a.batch_size == 4096


def test_overrides_convert_by_annotation():
    cfg = apply_overrides(
        default_config("apple_gold"),
        [
            "ppo.lr=1e-4",
            "seed=3",
            "total_steps=5e6",
            "agent.ppo.clip_value=false",
            "net.mlp_units=(32, 16)",
            "sl.lr=none",
            "buffer.schedule=constant:0.25",
            "algo=ppo_sil",
        ],
    )
    assert cfg.agent.ppo.lr == 1e-4 and cfg.seed == 3 and cfg.total_steps == 5_000_000
    assert cfg.agent.ppo.clip_value is False and cfg.agent.net.mlp_units == (32, 16)
    assert cfg.agent.sl.lr is None and cfg.agent.buffer.schedule == ConstantSchedule(0.25)
    assert cfg.agent.algo == "ppo_sil"
    assert apply_overrides(cfg, ["buffer.schedule.value=0.5"]).agent.buffer.schedule.value == 0.5


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("ppo.lr=-1", r"agent\.ppo\.lr.*PPOConfig\.lr"),
        ("ppo.nope=1", r"PPOConfig has no field 'nope'"),
        ("seed=abc", r"seed must be an integer"),
        ("ppo.epochs=1.5", r"agent\.ppo\.epochs must be an integer"),
        ("algo=foo", r"agent\.algo must be one of"),
        ("ppo=3", r"agent\.ppo is a section"),
        ("tensorboard=maybe", r"tensorboard must be true or false"),
        ("buffer.schedule=wavy", r"agent\.buffer\.schedule must be linear:END"),
        ("imitation.switch_margin=10", r"ImitationConfig\.switch_margin"),
        ("lr", r"must look like path=value"),
        ("9x=1", r"not a dotted field path"),
    ],
)
def test_bad_overrides_name_the_field(override, message):
    with pytest.raises(ConfigError, match=message):
        apply_overrides(default_config("apple_gold"), [override])


def test_parse_override():
    assert parse_override("ppo.lr = 3e-4") == ("ppo.lr", "3e-4")
    assert parse_override("--seed=1") == ("seed", "1")


@pytest.mark.parametrize("algo", ALGOS)
def test_config_json_round_trip(algo):
    cfg = apply_overrides(default_config("apple_gold", algo), ["buffer.schedule=constant:0.5"])
    assert load_json(save_json(cfg)) == cfg


def test_config_json_errors_name_file_and_field():
    with pytest.raises(ConfigError, match=r"run/config\.json, line 1"):
        load_json("{oops", "run/config.json")
    data = json.loads(save_json(default_config("apple_gold")))
    data["agent"]["ppo"]["lr"] = "fast"
    with pytest.raises(ConfigError, match=r"c\.json: agent\.ppo\.lr must be a number"):
        load_json(json.dumps(data), "c.json")
    data = json.loads(save_json(default_config("apple_gold")))
    data["agent"]["warp"] = 9
    with pytest.raises(ConfigError, match=r"unknown field\(s\) \['warp'\]"):
        load_json(json.dumps(data), "c.json")


def test_every_config_field_has_a_docstring():
    missing = [path for path, _, doc in leaf_fields(RunConfig) if not doc]
    assert not missing, f"config fields without a docstring: {missing}"


# ----------------------------------------------------------------------------- logger


def _row(step: int, reward: float = 1.0) -> Metrics:
    values = {name: math.nan for name in METRIC_NAMES}
    values.update(
        env_steps=step,
        updates=step // 10,
        episodes=0,
        num_cells=3,
        sl_updates=0,
        buffer_bytes=10,
        avg_reward=reward,
    )
    return Metrics(**values)


def test_logger_writes_header_rows_and_truncates_on_resume(tmp_path):
    log = MetricsLogger(tmp_path, tensorboard=False)
    for step in (10, 20, 30):
        log.log(_row(step, reward=step / 10))
    log.close()
    cols = read_metrics(tmp_path / "metrics.csv")
    assert list(cols) == list(METRIC_NAMES)
    assert cols["env_steps"] == [10, 20, 30] and cols["avg_reward"] == [1.0, 2.0, 3.0]
    assert math.isnan(cols["sl_loss"][0])
    log = MetricsLogger(tmp_path, tensorboard=False, resume_steps=20)
    log.log(_row(30, reward=9.0))
    log.close()
    cols = read_metrics(tmp_path / "metrics.csv")
    assert cols["env_steps"] == [10, 20, 30] and cols["avg_reward"] == [1.0, 2.0, 9.0]


def test_logger_refuses_a_foreign_csv_on_resume(tmp_path):
    (tmp_path / "metrics.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="header does not match"):
        MetricsLogger(tmp_path, tensorboard=False, resume_steps=5)


# ----------------------------------------------------------------------------- CLI


def _run(argv, capsys=None) -> int:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    return exc.value.code


def test_cli_unknown_task_exits_2(tmp_path, capsys):
    assert _run(["--tasks", "no_such_task", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "unknown task 'no_such_task'" in err and "apple_gold" in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--set", "ppo.lr=-3"], "PPOConfig.lr"),
        (["--ppo.epochs", "two"], "agent.ppo.epochs must be an integer"),
        (["--steps", "lots"], "total_steps must be an integer"),
        (["--set", "nolr"], "PATH=VALUE"),
        (["--algo", "a2c"], "invalid choice"),
    ],
)
def test_cli_bad_values_exit_2(tmp_path, capsys, args, message):
    assert _run(["--out", str(tmp_path / "r"), *args]) == 2
    assert message in capsys.readouterr().err


def test_cli_unwritable_directory_exits_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    assert _run(["--out", str(blocker / "run"), "--steps", "64"]) == 2
    assert "not writable" in capsys.readouterr().err


def test_cli_refuses_to_overwrite_or_resume_nothing(tmp_path, capsys):
    assert _run(["--out", str(tmp_path / "empty"), "--resume"]) == 2
    assert "holds no config.json" in capsys.readouterr().err
    run = tmp_path / "run"
    assert main(["--out", str(run), "--steps", "64", *SMALL]) == 0
    assert _run(["--out", str(run), "--steps", "128", *SMALL]) == 2
    assert "pass --resume" in capsys.readouterr().err
    assert _run(["--out", str(run), "--resume", "--set", "ppo.lr=1e-3"]) == 2
    assert "cannot change agent.ppo.lr" in capsys.readouterr().err
    assert _run(["--out", str(run), "--resume", "--algo", "ppo"]) == 2


def test_cli_resume_accepts_the_same_typed_task_options(tmp_path, capsys):
    """A resume may repeat the command that started the run: a bool or int task option from
    the command line equals the saved, converted value; another value is refused."""
    run = tmp_path / "run"
    opts = ["--set", "task.start_anywhere=true", "--set", "task.rgb_scale=2"]
    assert main(["--out", str(run), "--steps", "64", *SMALL, *opts]) == 0
    assert main(["--out", str(run), "--steps", "128", "--resume", *SMALL, *opts]) == 0
    assert _run(["--out", str(run), "--resume", "--set", "task.rgb_scale=3"]) == 2
    assert "cannot change task_options.rgb_scale" in capsys.readouterr().err


class _Payload:
    """Unpickling this would create ``path``: the file a crafted checkpoint must never make."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (Path.touch, (self.path,))


def _damage(kind: str, path: Path) -> None:
    """Spoil a checkpoint file: its bytes, its end, the state inside, code inside, its task."""
    if kind == "bytes":
        path.write_bytes(b"this is not a checkpoint")
        return
    if kind == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
        return
    ckpt = load_checkpoint(path)
    if kind == "state":  # the buffer's bytes cut short
        ckpt.state["buffer"]["data"] = ckpt.state["buffer"]["data"][:1000]
    elif kind == "foreign":  # the state of another component where the env's should be
        ckpt.state["collector"]["env"] = {"kind": "SomeOtherEnv", "version": 1}
    elif kind == "crafted":
        payload = {name: getattr(ckpt, name) for name in ckpt.__dataclass_fields__}
        payload["format"] = "hdtsil-checkpoint"
        payload["extra"] = {"elapsed": _Payload(path.parent / "pwned")}
        torch.save(payload, path)
        return
    else:
        ckpt.config["task"] = "task_removed_since"
    save_checkpoint(path, ckpt)


@pytest.mark.parametrize(
    ("kind", "message"),
    [
        ("bytes", "not a readable state file"),
        ("truncated", "not a readable state file"),
        ("state", "cannot restore its state (BufferFormatError"),
        ("foreign", "a SomeOtherEnv state, expected AppleGoldVectorEnv"),
        (
            "crafted",
            "refused: it holds objects other than plain values, arrays and tensors (nothing "
            "in it was run): Unsupported global",
        ),
        ("task", "its config differs from the run's in task"),
    ],
)
def test_cli_resume_from_a_bad_checkpoint_exits_2_naming_the_file(tmp_path, capsys, kind, message):
    run = tmp_path / "run"
    assert main(["--out", str(run), "--steps", "64", *SMALL]) == 0
    _damage(kind, run / "checkpoint.pt")
    capsys.readouterr()
    assert _run(["--out", str(run), "--resume", "--steps", "128", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert str(run / "checkpoint.pt") in err and message in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (run / "pwned").exists()  # nothing in a crafted file ran


def test_cli_agent_that_cannot_be_built_exits_2(tmp_path, capsys, monkeypatch):
    def refuse(self, *args, **kwargs):
        raise ValueError("net: 3 heads do not divide 32 units")

    monkeypatch.setattr(FlatDTSIL, "__init__", refuse)
    assert _run(["--out", str(tmp_path / "a" / "r"), "--steps", "64", *SMALL]) == 2
    err = capsys.readouterr().err
    assert "cannot build the dtsil agent for apple_gold: net: 3 heads" in err
    assert not (tmp_path / "a").exists()  # the run directories it made are gone again
    (tmp_path / "kept").mkdir()
    assert _run(["--out", str(tmp_path / "kept"), "--steps", "64", *SMALL]) == 2
    assert (tmp_path / "kept").is_dir()  # one that existed stays


def _strip_timing(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for col in TIMING_COLUMNS:
            r.pop(col)
    return rows


def test_resume_equals_an_uninterrupted_run(tmp_path):
    full, split = tmp_path / "full", tmp_path / "split"
    common = ["--tasks", "apple_gold", "--algo", "dtsil", "--seed", "5", *SMALL]
    assert main([*common, "--steps", "1024", "--out", str(full)]) == 0
    # Half the run (same 1024-step schedule), stopped, then resumed to the end.
    cfg = load_json((full / "config.json").read_text())
    FlatDTSIL("apple_gold", cfg).train(512, run_dir=split)
    assert (split / "checkpoint.pt").is_file()
    assert main(["--out", str(split), "--resume", "--no-progress"]) == 0
    a, b = _strip_timing(full / "metrics.csv"), _strip_timing(split / "metrics.csv")
    assert len(a) == 16 and a == b
    pa = FlatDTSIL.load(full).net.state_dict()
    pb = FlatDTSIL.load(split).net.state_dict()
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    cfg_saved = json.loads((full / "config.json").read_text())
    assert cfg_saved["seed"] == 5 and cfg_saved["agent"]["ppo"]["num_envs"] == 4
    assert (full / "buffer").is_file()


def test_cli_trains_a_multi_maze_suite_with_the_maze_id_in_the_embedding(tmp_path):
    """train12: the run's buffer keys its cells by maze too (4-dim embedding, exact maze id),
    so one grid square of several mazes is several cells."""
    run = tmp_path / "run"
    assert (
        main(["--tasks", "train12", "--algo", "dtsil", "--steps", "512", "--out", str(run), *SMALL])
        == 0
    )
    agent = FlatDTSIL.load(run)
    assert agent.spec.dim == 4 and agent.env_steps == 512
    keys = [e.key for e in agent.buffer.entries()]
    assert keys and all(len(k) == 4 for k in keys)
    for e in agent.buffer.entries():  # every state of a stored trajectory is in one maze
        mazes = set(e.demo.embeddings[:, 3].tolist())
        assert len(mazes) == 1 and e.key[3] == round(mazes.pop() * 1e6)
    by_square: dict[tuple[int, int], set[int]] = {}
    for k in keys:
        by_square.setdefault(k[:2], set()).add(k[3])
    assert max(len(m) for m in by_square.values()) > 1  # a square reached in several mazes
    assert len(read_metrics(run / "metrics.csv")["env_steps"]) == 8


def test_resume_applies_a_new_torch_threads(tmp_path):
    run = tmp_path / "run"
    before = torch.get_num_threads()
    try:
        assert main(["--out", str(run), "--steps", "64", "--torch_threads", "1", *SMALL]) == 0
        assert torch.get_num_threads() == 1
        argv = ["--out", str(run), "--resume", "--steps", "128", "--torch_threads", "2"]
        assert main([*argv, "--no-progress"]) == 0
        assert torch.get_num_threads() == 2
        assert load_json((run / "config.json").read_text()).torch_threads == 2
    finally:
        torch.set_num_threads(before)


def test_resume_builds_the_agent_with_the_new_config(tmp_path):
    # a field a resume may change takes effect in the rebuilt agent itself (here the device,
    # which places the networks when they are built), not only in its recorded config
    run = tmp_path / "run"
    assert main(["--out", str(run), "--steps", "64", *SMALL]) == 0
    cfg = replace(load_json((run / "config.json").read_text()), device="cpu:0", total_steps=128)
    agent = FlatDTSIL.resume(run, config=cfg)
    assert agent.device == torch.device("cpu:0") and agent.config.device == "cpu:0"
    assert agent.env_steps == 64


def test_resume_can_extend_the_run(tmp_path):
    run = tmp_path / "run"
    assert main(["--out", str(run), "--steps", "128", "--algo", "ppo", *SMALL]) == 0
    assert main(["--out", str(run), "--resume", "--steps", "256", "--no-progress"]) == 0
    cols = read_metrics(run / "metrics.csv")
    assert cols["env_steps"] == [64, 128, 192, 256]
    assert load_json((run / "config.json").read_text()).total_steps == 256


def test_cli_ctrl_c_in_a_real_process_saves_a_checkpoint_and_exits_130(tmp_path):
    """SIGINT to ``python -m hdtsil.train`` once it is training: the iteration finishes, the
    checkpoint is written, the process exits with status 130, and the run resumes from it."""
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "hdtsil.train", "--tasks", "apple_gold", "--steps", "1e7",
           "--out", str(run), "--set", "checkpoint_every=100000000", *SMALL]  # fmt: skip
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root)}
    proc = subprocess.Popen(cmd, cwd=root, env=env, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        metrics = run / "metrics.csv"
        # Training has begun (the driver's SIGINT handler is in place) once a row is logged.
        while not (metrics.is_file() and len(metrics.read_text().splitlines()) >= 3):
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "no metrics rows within 120 s"
            time.sleep(0.1)
        assert not (run / "checkpoint.pt").exists()  # only the exit checkpoint will write it
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "interrupted at" in err
    ckpt = load_checkpoint(run / "checkpoint.pt")
    steps = ckpt.counters["env_steps"]
    assert steps > 0 and steps % (4 * 16) == 0 and steps < 1e7
    assert f"interrupted at {steps} steps" in err
    rows = read_metrics(run / "metrics.csv")
    assert rows["env_steps"][-1] == steps  # the last logged iteration is the saved one


def test_resume_before_the_first_checkpoint_starts_again_from_step_0(tmp_path):
    """A run killed before its first checkpoint left config.json (and some metrics rows):
    --resume trains it from step 0 with that config, the old rows replaced."""
    run = tmp_path / "run"
    assert main(["--out", str(run), "--steps", "64", "--seed", "5", *SMALL]) == 0
    (run / "checkpoint.pt").unlink()
    for f in run.glob("buffer*"):
        f.unlink()
    with open(run / "metrics.csv", "a") as f:  # a row logged after the kill point
        f.write(",".join(["999"] * len(read_metrics(run / "metrics.csv"))) + "\n")
    assert main(["--out", str(run), "--resume", "--steps", "128", "--no-progress"]) == 0
    steps = read_metrics(run / "metrics.csv")["env_steps"]
    assert steps == [64.0, 128.0]  # the stale rows are gone, the run starts from 0
    assert load_json((run / "config.json").read_text()).seed == 5
    assert (run / "checkpoint.pt").is_file()


def _files(run: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(run.iterdir()) if p.is_file()}


def test_a_non_finite_loss_stops_the_run_naming_it_and_resume_works(tmp_path, capsys, monkeypatch):
    """A NaN loss in iteration 6 stops the run before any parameter takes it: exit 1, a
    message naming the loss, the iteration and the checkpoint kept; the files are those of
    the last checkpoint (at 256 steps), and --resume from them finishes the run."""
    import hdtsil.agents.driver as driver_mod
    import hdtsil.learn.ppo as ppo_mod

    run = tmp_path / "run"
    args = ["--out", str(run), "--steps", "512", "--no-progress", *SMALL]
    args += ["--set", "checkpoint_every=256"]
    real_loss, real_train = ppo_mod.ppo_loss, driver_mod.train
    before: dict[str, bytes] = {}

    def poisoned(*a, **kw):
        terms = real_loss(*a, **kw)
        return terms._replace(total=terms.total * float("nan")) if before else terms

    def snapshot(m):  # after iteration 5: the files as the checkpoint at 256 steps left them
        if m.env_steps == 320:
            before.update(_files(run))

    def train(agent, *a, **kw):
        return real_train(agent, *a, **{**kw, "callback": snapshot})

    monkeypatch.setattr(ppo_mod, "ppo_loss", poisoned)
    monkeypatch.setattr(driver_mod, "train", train)
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "PPO loss (policy + value - entropy) is nan in iteration 6 (after 320 environment" in err
    assert f"the last checkpoint in {run} (256 steps) is kept" in err
    after = _files(run)
    for name in ("checkpoint.pt", "buffer", "config.json"):
        assert after[name] == before[name], name
    assert load_checkpoint(run / "checkpoint.pt").counters["env_steps"] == 256
    monkeypatch.setattr(ppo_mod, "ppo_loss", real_loss)
    monkeypatch.setattr(driver_mod, "train", real_train)
    assert main(["--out", str(run), "--resume", "--no-progress"]) == 0
    rows = _strip_timing(run / "metrics.csv")
    assert [int(r["env_steps"]) for r in rows] == list(range(64, 513, 64))


def test_a_checkpoint_that_cannot_be_written_keeps_the_previous_one(tmp_path, capsys, monkeypatch):
    """Disk full at the second checkpoint: the first stays intact and the run says so."""
    import hdtsil.agents.base as base_mod

    run = tmp_path / "run"
    real, writes = base_mod.save_checkpoint, [0]

    def full_disk(path, ckpt):
        writes[0] += 1
        if writes[0] == 2:
            raise OSError(28, "No space left on device")
        real(path, ckpt)

    monkeypatch.setattr(base_mod, "save_checkpoint", full_disk)
    args = ["--out", str(run), "--steps", "512", "--no-progress", *SMALL]
    assert main([*args, "--set", "checkpoint_every=256"]) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"{run / 'checkpoint.pt'}: cannot write at 512 steps (No space left on device)" in err
    assert f"the last checkpoint in {run} (256 steps) is kept" in err
    assert load_checkpoint(run / "checkpoint.pt").counters["env_steps"] == 256
    assert not [p for p in run.iterdir() if p.name.endswith(".tmp")]
    monkeypatch.setattr(base_mod, "save_checkpoint", real)
    assert main(["--out", str(run), "--resume", "--no-progress"]) == 0
    assert load_checkpoint(run / "checkpoint.pt").counters["env_steps"] == 512


def test_a_failed_buffer_write_leaves_the_new_checkpoint_and_resume_resyncs(
    tmp_path, capsys, monkeypatch
):
    import hdtsil.agents.base as base_mod

    run = tmp_path / "run"
    real = base_mod.atomic_write_bytes

    def unwritable(path, data):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(base_mod, "atomic_write_bytes", unwritable)
    assert main(["--out", str(run), "--steps", "128", "--no-progress", *SMALL]) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "buffer: cannot write at 128 steps (Permission denied)" in err
    assert "the new checkpoint (128 steps) was written, the buffer file was not" in err
    assert not (run / "buffer").exists()
    monkeypatch.setattr(base_mod, "atomic_write_bytes", real)
    agent = FlatDTSIL.resume(run)  # rewrites the buffer file from the checkpoint
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert (run / "buffer").read_bytes() == ckpt.state["buffer"]["data"]
    assert agent.env_steps == 128


def test_resume_drops_a_cut_metrics_row_and_stale_temp_files(tmp_path):
    """What a kill -9 mid-write leaves: a temporary checkpoint file and a metrics row cut
    short. The resumed run removes the one and drops the other with the rows logged after the
    checkpoint, and ends with the rows of an uninterrupted run."""
    full, run = tmp_path / "full", tmp_path / "run"
    common = ["--steps", "256", "--no-progress", *SMALL, "--set", "checkpoint_every=128"]
    assert main([*common, "--out", str(full)]) == 0
    cfg = load_json((full / "config.json").read_text())
    FlatDTSIL("apple_gold", cfg).train(128, run_dir=run)  # the same 256-step schedule, half
    with (run / "metrics.csv").open("a") as f:
        f.write("192,3,4,0.5")  # a row cut short (no newline)
    (run / ".checkpoint.pt.abc123.tmp").write_bytes(b"half a checkpoint")
    (run / ".buffer.def456.tmp").write_bytes(b"half a buffer")
    assert main(["--out", str(run), "--resume", "--no-progress"]) == 0
    assert not [p for p in run.iterdir() if p.name.endswith(".tmp")]
    assert _strip_timing(run / "metrics.csv") == _strip_timing(full / "metrics.csv")

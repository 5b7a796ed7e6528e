"""Run directories: one process at a time (run.lock), and the provenance config.json and sweep
summaries record."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from hdtsil.agents import driver
from hdtsil.cli.sweep import RunSpec, summarise
from hdtsil.cli.train import main
from hdtsil.config import load_json, save_json
from hdtsil.state.checkpoint import load_checkpoint
from hdtsil.state.provenance import code_provenance, git_changes, git_commit
from hdtsil.state.rundir import (
    LOCK_FILE,
    RunDirInUse,
    lock_run_dir,
    read_provenance,
    run_dir_holder,
)
from tasks import default_config
from tests.hdtsil.test_seams import CountingAgent, small
from tests.hdtsil.test_train import SMALL

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
HOLD = (
    "import sys, time; from hdtsil.state.rundir import lock_run_dir; "
    "lock_run_dir(sys.argv[1]); print('held', flush=True); time.sleep(600)"
)


@contextmanager
def held_elsewhere(run_dir: Path) -> Iterator[subprocess.Popen]:
    """Another process holding ``run_dir`` (SIGKILLed on leaving, if still alive)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(run_dir)], stdout=subprocess.PIPE, text=True,
        env=ENV, cwd=ROOT,
    )  # fmt: skip
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
        yield proc
    finally:
        proc.kill()
        proc.wait()


def _kill(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)


def _holder_named(message: str, pid: int) -> bool:
    return f"pid {pid} on {socket.gethostname()}, started " in message and "in use" in message


# ----------------------------------------------------------------------------- the lock


def test_a_second_cli_run_exits_2_naming_the_holder_and_a_killed_holder_blocks_no_resume(tmp_path):
    """A real training process holds its run directory: ``--resume`` on it from a second
    process exits 2 naming pid, host, start time and command line, and changes nothing; once the
    holder is SIGKILLed its stale run.lock does not block ``--resume``, which finishes the run
    and removes run.lock at exit."""
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "hdtsil.train", "--out", str(run)]
    holder = subprocess.Popen(
        [*cmd, "--steps", "1e7", "--set", "checkpoint_every=64", *SMALL],
        cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 180
        while not (run / "checkpoint.pt").is_file():
            assert holder.poll() is None, holder.stderr.read() if holder.stderr else ""
            assert time.monotonic() < deadline, "no checkpoint within 180 s"
            time.sleep(0.1)
        info = json.loads((run / LOCK_FILE).read_text())
        assert info["pid"] == holder.pid and "hdtsil.train" in info["command"]
        config = (run / "config.json").read_bytes()
        second = subprocess.run(
            [*cmd, "--resume", "--steps", "2e7", "--no-progress"], cwd=ROOT, env=ENV,
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert holder.poll() is None  # still training
        assert second.returncode == 2, second.stderr
        err = second.stderr.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err
        assert err.startswith("python -m hdtsil.train: error: run directory ")
        assert _holder_named(err, holder.pid) and info["started"] in err
        assert info["command"] in err
        assert (run / "config.json").read_bytes() == config  # nothing was written
        _kill(holder)
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()
    assert json.loads((run / LOCK_FILE).read_text())["pid"] == holder.pid  # stale, left behind
    steps = load_checkpoint(run / "checkpoint.pt").counters["env_steps"]
    resumed = subprocess.run(
        [*cmd, "--resume", "--steps", str(steps + 64), "--no-progress"], cwd=ROOT, env=ENV,
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    assert load_checkpoint(run / "checkpoint.pt").counters["env_steps"] == steps + 64
    assert not (run / LOCK_FILE).exists()  # released at exit
    prov = read_provenance(run / "config.json")
    assert prov is not None and prov["commit"] == git_commit()
    assert prov["first_commit"] == git_commit()


def test_a_new_cli_run_in_a_held_directory_writes_nothing(tmp_path, capsys):
    """Held before its config.json exists (or with a checkpoint in it): a new run exits 2
    naming the holder, before any file of its own is written."""
    run = tmp_path / "run"
    with held_elsewhere(run) as other:
        with pytest.raises(SystemExit) as exc:
            main(["--out", str(run), "--steps", "64", *SMALL])
        assert exc.value.code == 2
        assert _holder_named(capsys.readouterr().err, other.pid)
        assert sorted(p.name for p in run.iterdir()) == [LOCK_FILE]
        (run / "checkpoint.pt").write_bytes(b"the holder's")  # in use comes first
        with pytest.raises(SystemExit) as exc:
            main(["--out", str(run), "--steps", "64", *SMALL])
        assert exc.value.code == 2 and _holder_named(capsys.readouterr().err, other.pid)


def test_the_driver_holds_the_run_dir_for_python_callers_too(tmp_path):
    """``agent.train(run_dir=...)`` from Python: RunDirInUse naming the other process, nothing
    written; after that process is killed, the run trains, holding run.lock meanwhile."""
    run = tmp_path / "run"
    cfg = small("apple_gold", "dtsil")
    with held_elsewhere(run) as other:
        with pytest.raises(RunDirInUse) as exc:
            driver.train(CountingAgent(cfg), 64, run_dir=run)
        assert exc.value.holder is not None and exc.value.holder["pid"] == other.pid
        assert _holder_named(str(exc.value), other.pid)
        assert sorted(p.name for p in run.iterdir()) == [LOCK_FILE]
        _kill(other)
        seen: list[int] = []

        def check(m):
            seen.append(json.loads((run / LOCK_FILE).read_text())["pid"])

        driver.train(CountingAgent(cfg), 128, run_dir=run, callback=check)
    assert seen == [os.getpid(), os.getpid()]
    assert not (run / LOCK_FILE).exists()
    assert load_json((run / "config.json").read_text()).task == "apple_gold"


def test_nested_holds_share_the_lock_and_another_thread_is_refused(tmp_path):
    outer = lock_run_dir(tmp_path)
    inner = lock_run_dir(tmp_path)  # the CLI holds the directory around the driver
    inner.release()
    inner.release()  # once only
    assert (tmp_path / LOCK_FILE).is_file()
    errors: list[BaseException] = []

    def other() -> None:
        try:
            lock_run_dir(tmp_path)
        except RunDirInUse as exc:
            errors.append(exc)

    t = threading.Thread(target=other)
    t.start()
    t.join()
    assert len(errors) == 1 and "another thread of this process" in str(errors[0])
    outer.release()
    assert not (tmp_path / LOCK_FILE).exists()
    with lock_run_dir(tmp_path):  # free again
        assert (tmp_path / LOCK_FILE).is_file()


def test_temp_file_cleanup_never_removes_the_lock_file(tmp_path):
    with lock_run_dir(tmp_path):
        (tmp_path / ".checkpoint.pt.abc.tmp").write_bytes(b"half")
        (tmp_path / ".metrics.csv.def.tmp").write_bytes(b"half")
        removed = driver.remove_stale_temp_files(tmp_path)
        assert sorted(p.name for p in removed) == [".checkpoint.pt.abc.tmp", ".metrics.csv.def.tmp"]
        assert sorted(p.name for p in tmp_path.iterdir()) == [LOCK_FILE]


# ----------------------------------------------------------------------------- provenance


def test_config_json_records_the_commit_and_a_resume_keeps_the_first(tmp_path):
    cfg = small("apple_gold", "dtsil", "checkpoint_every=64")
    agent = CountingAgent(cfg)
    driver.train(agent, 64, run_dir=tmp_path)
    data = json.loads((tmp_path / "config.json").read_text())
    changes = git_changes()
    assert data["provenance"] == {
        "commit": git_commit(),
        "clean": None if changes is None else not changes,
        "written_by": code_provenance()["written_by"],
    }
    assert git_commit() is not None and len(git_commit()) == 40  # the tests run in a checkout
    assert list(data)[:-1] == list(json.loads(save_json(cfg)))  # the config, then provenance
    assert load_json((tmp_path / "config.json").read_text()) == agent.config
    # Started by other code: a resume records its own commit and keeps the first.
    data["provenance"] = {"commit": "0" * 40, "clean": False, "written_by": "hdtsil 0.0.9"}
    (tmp_path / "config.json").write_text(json.dumps(data))
    driver.train(agent, 64, run_dir=tmp_path)
    prov = read_provenance(tmp_path / "config.json")
    assert prov is not None and prov["commit"] == git_commit()
    assert (prov["first_commit"], prov["first_clean"]) == ("0" * 40, False)
    driver.train(agent, 64, run_dir=tmp_path)  # and keeps it through later resumes
    assert read_provenance(tmp_path / "config.json")["first_commit"] == "0" * 40


def test_an_old_config_json_without_provenance_loads_and_resumes(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["--out", str(run), "--steps", "64", *SMALL]) == 0
    data = json.loads((run / "config.json").read_text())
    del data["provenance"]
    (run / "config.json").write_text(json.dumps(data, indent=2) + "\n")  # as before provenance
    assert load_json((run / "config.json").read_text()).total_steps == 64
    assert read_provenance(run / "config.json") is None
    assert main(["--out", str(run), "--resume", "--steps", "128", "--no-progress"]) == 0
    prov = read_provenance(run / "config.json")
    assert prov is not None and prov["commit"] == git_commit()
    assert prov["first_commit"] is None and prov["first_clean"] is None  # unknown
    assert load_json((run / "config.json").read_text()).total_steps == 128


def test_outside_a_git_checkout_provenance_is_unknown(tmp_path):
    assert git_commit(tmp_path) is None and git_changes(tmp_path) is None
    prov = code_provenance(tmp_path)
    assert prov["commit"] is None and prov["clean"] is None
    assert prov["written_by"].startswith("hdtsil ")


def test_a_sweep_summary_records_the_commit(tmp_path):
    runs = [RunSpec("apple_gold_ppo_s0", "apple_gold", "ppo", 0, 64, group="apple_gold_ppo")]
    doc = summarise(tmp_path, runs, "avg_reward", None)
    assert doc["provenance"]["commit"] == git_commit()
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["provenance"] == doc["provenance"]
    assert f"at commit {git_commit()}" in (tmp_path / "summary.md").read_text()


def test_default_config_round_trips_with_provenance():
    cfg = default_config("apple_gold")
    assert load_json(save_json(cfg, {"commit": None, "clean": None})) == cfg


def test_the_holder_of_a_run_dir_is_whoever_holds_its_lock_now(tmp_path):
    assert run_dir_holder(tmp_path) is None and run_dir_holder(tmp_path / "nowhere") is None
    with lock_run_dir(tmp_path):
        holder = run_dir_holder(tmp_path)
        assert holder is not None and holder["pid"] == os.getpid()
    assert run_dir_holder(tmp_path) is None  # released: the file is gone
    stale = {"pid": 1, "host": "x", "started": "then", "command": "gone"}
    (tmp_path / "run.lock").write_text(json.dumps(stale))  # left by a killed run: not held
    assert run_dir_holder(tmp_path) is None
    with lock_run_dir(tmp_path):  # the stale file does not block, and the probe took nothing
        assert run_dir_holder(tmp_path)["pid"] == os.getpid()

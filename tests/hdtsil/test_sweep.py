"""Sweeps on Ray: the grid, run states, a two-run sweep, resuming one finished and one stopped."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hdtsil.cli import train
from hdtsil.cli.sweep import SweepError, SweepSpec, main, parse_seeds, plan_runs, run_state
from hdtsil.state.metrics import read_metrics
from hdtsil.state.rundir import run_dir_holder

TINY = {
    "ppo.num_envs": "4", "ppo.num_steps": "16", "ppo.minibatches": "2", "sl.min_demos": "1",
    "sl.num_segments": "8", "sl.updates_below": "2", "net.hidden_size": "32",
    "net.attention_units": "32", "net.embed_units": "16", "tensorboard": "false",
}  # fmt: skip
TINY_SET = [x for k, v in TINY.items() for x in ("--set", f"{k}={v}")]


def test_seeds_and_grid():
    assert parse_seeds("0-2") == [0, 1, 2]
    assert parse_seeds("0-1,4") == [0, 1, 4]
    for bad in ("2-0", "a", "1,1", ""):
        with pytest.raises(SweepError, match="seeds"):
            parse_seeds(bad)
    spec = SweepSpec(["apple_gold"], ["dtsil", "ppo"], [0, 1], 100,
                     {"ppo.lr": ["1e-4", "2e-4"], "ppo.clip": ["0.2"]})  # fmt: skip
    runs = plan_runs(spec)
    assert len(runs) == 8
    names = [r.name for r in runs]
    assert len(set(names)) == 8 and "apple_gold_dtsil_s1_lr=1e-4" in names
    r = next(r for r in runs if r.name == "apple_gold_ppo_s0_lr=2e-4")
    assert dict(r.overrides) == {"ppo.lr": "2e-4", "ppo.clip": "0.2"}
    assert r.group == "apple_gold_ppo_lr=2e-4"


def test_bad_sweeps_exit_2_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "sw"
    with pytest.raises(SystemExit) as e:
        main(["--tasks", "nope", "--algos", "ppo", "--steps", "64", "--out", str(out)])
    assert e.value.code == 2 and "unknown task 'nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--tasks", "apple_gold", "--algos", "ppo", "--steps", "64", "--out", str(out),
              "--set", "ppo.nope=1"])  # fmt: skip
    assert e.value.code == 2 and "ppo.nope" in capsys.readouterr().err
    bad = tmp_path / "s.json"
    bad.write_text('{"tasks": ["apple_gold"],\n "algos": ')
    with pytest.raises(SystemExit) as e:
        main(["--file", str(bad), "--out", str(out)])
    assert e.value.code == 2 and "s.json, line 2" in capsys.readouterr().err
    assert not any(out.iterdir()) if out.exists() else True


@pytest.fixture(scope="module")
def ray_ok():
    pytest.importorskip("ray")  # the optional `dist` extra


def test_sweep_runs_resumes_and_survives_a_failed_run(tmp_path, ray_ok):
    """Three runs on a local Ray: two train, one fails (its directory holds a damaged
    checkpoint) without stopping them; then, with one run finished and one stopped, the same
    sweep skips the first and resumes the second."""
    out = tmp_path / "sw"
    broken = out / "apple_gold_ppo_exp_s0"
    broken.mkdir(parents=True)
    (broken / "config.json").write_text("{}")
    (broken / "checkpoint.pt").write_text("not a checkpoint")
    base = ["--tasks", "apple_gold", "--algos", "ppo,dtra,ppo_exp", "--seeds", "0",
            "--out", str(out), "--num-cpus", "2", *TINY_SET]  # fmt: skip
    assert main([*base, "--steps", "64", "--threshold", "0.5"]) == 1  # one failed
    ppo, dtra = out / "apple_gold_ppo_s0", out / "apple_gold_dtra_s0"
    for d in (ppo, dtra):
        assert read_metrics(d / "metrics.csv")["env_steps"][-1] == 64
        assert (d / "checkpoint.pt").is_file() and (d / "train.log").is_file()
    assert "checkpoint.pt: not a readable state file" in (broken / "train.log").read_text()
    doc = json.loads((out / "summary.json").read_text())
    assert {g["group"] for g in doc["groups"]} == {
        "apple_gold_ppo", "apple_gold_dtra", "apple_gold_ppo_exp"
    }  # fmt: skip
    assert (out / "summary.md").is_file() and list(out.glob("curves*.png"))

    # ppo finished at 128 (extended outside the sweep), dtra stopped at 64: sweep to 128
    assert train.main(["--out", str(ppo), "--resume", "--steps", "128", "--no-progress"]) == 0
    before = (ppo / "metrics.csv").stat().st_mtime_ns
    assert run_state(ppo, 128) == "finished" and run_state(dtra, 128) == "stopped"
    assert main([*base, "--steps", "128"]) == 1  # the broken run still fails
    assert (ppo / "metrics.csv").stat().st_mtime_ns == before  # skipped, untouched
    steps = read_metrics(dtra / "metrics.csv")["env_steps"]
    assert steps == sorted(set(steps)) and steps[-1] == 128  # resumed: no duplicate rows
    assert "--resume" in (dtra / "train.log").read_text()


def test_run_state(tmp_path):
    d = Path(tmp_path)
    assert run_state(d, 10) == "new"
    (d / "config.json").write_text("{}")
    (d / "checkpoint.pt").write_bytes(b"x")
    assert run_state(d, 10) == "stopped"
    (d / "metrics.csv").write_text("env_steps,updates\n5,1\n12,2\n")
    assert run_state(d, 10) == "finished"


def _train_processes(run_dir: Path) -> list[int]:
    """The pid of the process training in ``run_dir`` (its lock's holder), if any."""
    holder = run_dir_holder(run_dir)
    return [] if holder is None else [int(holder["pid"])]


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds processes through /proc")
def test_a_killed_sweep_worker_fails_its_run_only_and_a_rerun_resumes_it(tmp_path, ray_ok, capsys):
    """SIGKILL to the Ray worker process running one run of a two-run sweep: that run is
    reported failed while the other finishes; its training process does not live on as an
    orphan holding the run directory (it gets SIGINT, saves its iteration and stops); the
    same sweep again resumes it from that checkpoint."""
    import os
    import signal
    import threading
    import time

    out = tmp_path / "sw"
    base = ["--tasks", "apple_gold", "--seeds", "0", "--out", str(out), "--num-cpus", "2",
            *TINY_SET]  # fmt: skip
    victim, other = out / "apple_gold_ppo_s0", out / "apple_gold_dtra_s0"
    result = {}
    sweep = threading.Thread(
        target=lambda: result.setdefault(
            "code", main([*base, "--algos", "ppo,dtra", "--steps", "200000"])
        ),  # fmt: skip
    )
    sweep.start()

    def rows(d: Path) -> int:
        try:
            return len(read_metrics(d / "metrics.csv")["env_steps"])
        except (OSError, ValueError, KeyError):
            return 0

    deadline = time.time() + 120
    while time.time() < deadline and (rows(victim) < 2 or rows(other) < 1):
        time.sleep(0.2)
    pids = _train_processes(victim)
    assert len(pids) == 1, "the run did not start"
    ray_worker = int(Path(f"/proc/{pids[0]}/stat").read_text().split(") ")[1].split()[1])
    os.kill(ray_worker, signal.SIGKILL)
    deadline = time.time() + 60
    while time.time() < deadline and _train_processes(victim):
        time.sleep(0.2)
    assert not _train_processes(victim), "the run's training process outlived its worker"
    at_kill = rows(other)
    deadline = time.time() + 60
    while time.time() < deadline and rows(other) <= at_kill + 1:
        time.sleep(0.2)
    assert rows(other) > at_kill + 1, "the other run did not go on"
    for pid in _train_processes(other):  # then stop it: the test needs only that it went on
        os.kill(pid, signal.SIGINT)
    sweep.join(timeout=180)
    assert not sweep.is_alive() and result["code"] == 1
    printed = capsys.readouterr().out
    assert "apple_gold_ppo_s0: FAILED (exit -1)\nWorkerCrashedError" in printed
    log = (victim / "train.log").read_text()
    assert "interrupted at" in log  # saved its iteration on the way out
    stopped = read_metrics(victim / "metrics.csv")["env_steps"][-1]
    assert run_state(victim, 200_000) == "stopped"
    target = stopped + 128
    assert main([*base, "--algos", "ppo", "--steps", str(target)]) == 0
    steps = read_metrics(victim / "metrics.csv")["env_steps"]
    assert steps[-1] >= target and steps == sorted(set(steps))

"""Zero-shot evaluation: intervals against a slow reference, equal episodes per structure,
evaluation seeds apart from training, maze directories, agent files, the CLI and the table."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

import evaluation.intervals as intervals_module
import tasks
from evaluation.__main__ import main
from evaluation.generalization import (
    METRICS,
    check_eval_seeds,
    combine,
    format_combined,
    load_agent_source,
    load_maze_dir,
    write_combined,
)
from evaluation.intervals import Bootstrap, bootstrap_ci, resample_means
from hdtsil import FlatDTSIL, HierarchicalDTSIL
from hdtsil.agents.base import ZERO_SHOT_COLUMNS
from hdtsil.cli.export import main as export_main
from hdtsil.config import ConfigError, apply_overrides, component_seeds
from hdtsil.state.checkpoint import CheckpointError
from maze_generator.io import StructureFormatError, save

# ----------------------------------------------------------------------------- intervals


def slow_bootstrap_ci(values, groups, samples, seed, confidence):
    """The percentile bootstrap written as plain loops: one scalar index draw at a time, group
    by group in ascending order, resample by resample; the quantile interpolated by hand."""
    rng = np.random.default_rng(seed)
    groups = [0] * len(values) if groups is None else list(groups)
    sums = [0.0] * samples
    for key in sorted(set(groups)):
        xs = [v for v, g in zip(values, groups, strict=True) if g == key]
        for b in range(samples):
            for _ in range(len(xs)):
                sums[b] += xs[int(rng.integers(0, len(xs)))]
    means = sorted(s / len(values) for s in sums)

    def quantile(q):
        pos = (samples - 1) * q
        i = math.floor(pos)
        j = min(i + 1, samples - 1)
        return means[i] + (means[j] - means[i]) * (pos - i)

    alpha = (1 - confidence) / 2
    return quantile(alpha), quantile(1 - alpha)


SAMPLE = [0.0, 1.0, 1.0, 0.5, 2.0, 0.0, 3.0, -1.0, 0.25]
STRATA = [2, 0, 0, 1, 2, 1, 0, 2, 1]


@pytest.mark.parametrize("groups", [None, STRATA])
@pytest.mark.parametrize(("seed", "confidence"), [(0, 0.95), (7, 0.9)])
def test_bootstrap_equals_the_plain_loop(groups, seed, confidence):
    got = bootstrap_ci(np.array(SAMPLE), groups and np.array(groups), 400, seed, confidence)
    want = slow_bootstrap_ci(SAMPLE, groups, 400, seed, confidence)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # stratified resampling keeps every structure's count: a narrower interval here
    assert got[0] < np.mean(SAMPLE) < got[1]


def test_bootstrap_draws_in_chunks_as_in_one_call(monkeypatch):
    x = np.arange(50, dtype=np.float64) ** 1.5
    whole = resample_means(x, None, 300, 3)
    monkeypatch.setattr(intervals_module, "_CHUNK", 120)  # 2 resamples per call
    np.testing.assert_array_equal(resample_means(x, None, 300, 3), whole)


def test_bootstrap_degenerate_cases():
    assert bootstrap_ci(np.array([4.0])) is None  # one episode: no spread to resample
    assert bootstrap_ci(np.array([1.0, 2.0, 3.0]), np.array([0, 0, 1])) is None  # a group of 1
    assert bootstrap_ci(np.array([0.7] * 9)) == (0.7, 0.7)  # all equal: exactly the value
    assert bootstrap_ci(np.array([0.1] * 6), np.array([0, 1] * 3)) == (0.1, 0.1)
    # two values: resample means 0, 0.5, 1 with chances 1/4, 1/2, 1/4
    assert bootstrap_ci(np.array([0.0, 1.0]), samples=4000) == (0.0, 1.0)
    with pytest.raises(ValueError, match="finite"):
        bootstrap_ci(np.array([1.0, np.nan]))
    with pytest.raises(ValueError, match="samples"):
        Bootstrap(samples=0)
    with pytest.raises(ValueError, match="confidence"):
        Bootstrap(confidence=1.0)


def test_bootstrap_is_seeded_and_near_the_normal_interval():
    x = np.random.default_rng(1).normal(2.0, 1.5, size=400)
    a = bootstrap_ci(x, seed=5)
    assert a == bootstrap_ci(x, seed=5) and a != bootstrap_ci(x, seed=6)
    half = 1.96 * x.std(ddof=1) / np.sqrt(x.size)
    np.testing.assert_allclose(a, (x.mean() - half, x.mean() + half), atol=0.1 * half)
    assert Bootstrap(100, 2).ci(x) == list(bootstrap_ci(x, samples=100, seed=2))


# ----------------------------------------------------------------------------- seeds

HIER_SMALL = [
    "ppo.num_envs=4", "ppo.num_steps=16", "ppo.minibatches=2", "sl.num_segments=4",
    "hier.sl_samples=32", "hier.iterations=20", "progress=false", "tensorboard=false",
    "torch_threads=1",
]  # fmt: skip
FLAT_SMALL = [
    "ppo.num_envs=4", "ppo.num_steps=16", "sl.min_demos=1", "sl.num_segments=8",
    "net.hidden_size=32", "net.attention_units=32", "net.embed_units=16", "progress=false",
    "tensorboard=false", "torch_threads=1",
]  # fmt: skip


def hier_config(*extra: str):
    return apply_overrides(tasks.default_config("train12", "hdtsil"), [*HIER_SMALL, *extra])


def flat_config(algo: str, *extra: str):
    return apply_overrides(tasks.default_config("train12", algo), [*FLAT_SMALL, *extra])


def test_evaluation_seeds_are_kept_apart_from_training():
    cfg = hier_config("seed=5")
    env = component_seeds(5).env
    assert check_eval_seeds([1_000_003, 1_000_007], cfg) == [1_000_003, 1_000_007]
    with pytest.raises(ValueError, match="training seed"):
        check_eval_seeds([5], cfg)
    for s in (env, env - 3, env + 3):  # envs s..s+3 share a seed with training's env..env+3
        with pytest.raises(ValueError, match="overlap the training envs"):
            check_eval_seeds([s], cfg)
    check_eval_seeds([env + 4, env - 4], cfg)
    with pytest.raises(ValueError, match="less than 4 apart"):
        check_eval_seeds([100, 103], cfg)
    with pytest.raises(ValueError, match="negative"):
        check_eval_seeds([-1], cfg)


# ----------------------------------------------------------------------------- equal episodes


def test_both_agents_evaluate_every_structure_equally():
    """N * M episodes are N on each of the M structures (the envs cycle the structures),
    whatever the number of envs; before, the structure of each episode was drawn."""
    hier = HierarchicalDTSIL("train12", hier_config())
    for total in (12, 18, 6):  # 4, 3 (of 4 envs: 3 x 6), 2 (x 3) envs
        res = hier.evaluate(total, task="val6", seed=11)
        assert np.bincount(res.local_structure, minlength=6).tolist() == [total // 6] * 6
        assert sorted(set(res.structure.tolist())) == list(range(18, 24))
    flat = FlatDTSIL("train12", flat_config("ppo"))
    res = flat.evaluate(24, task="train12")  # 12 structures over 4 envs x 6
    assert np.bincount(res.local_structure, minlength=12).tolist() == [2] * 12
    res = flat.evaluate(12, task="val6")
    assert np.bincount(res.local_structure, minlength=6).tolist() == [2] * 6


def test_periodic_evaluation_runs_on_val6_in_equal_numbers(monkeypatch):
    agent = HierarchicalDTSIL("train12", hier_config("hier.eval_episodes=12"))
    assert agent.config.agent.hier.eval_task == "val6"  # the default, never test6
    seen = []
    evaluate = agent.evaluate

    def spy(*args, **kwargs):
        res = evaluate(*args, **kwargs)
        seen.append((kwargs["task"].name, np.bincount(res.local_structure).tolist()))
        return res

    monkeypatch.setattr(agent, "evaluate", spy)
    agent._periodic_eval()
    assert seen == [("val6", [2] * 6)]


def test_flat_agents_evaluate_periodically_like_the_hierarchy(tmp_path):
    """A flat baseline on train12 logs the hierarchy's zero-shot columns on the same schedule
    (every 128 steps here: 2 iterations of 64), NaN between, and resumes its schedule."""
    cfg = flat_config("ppo", "hier.eval_every=128", "hier.eval_episodes=6", "total_steps=384")
    run = tmp_path / "flat"
    agent = FlatDTSIL("train12", cfg)
    assert set(ZERO_SHOT_COLUMNS) <= set(agent.extra_columns)
    rows = [agent.iterate() for _ in range(3)]
    got = [r.extra.get("test_norm_return", math.nan) for r in rows]
    assert math.isnan(got[0]) and not math.isnan(got[1]) and math.isnan(got[2])
    assert 0.0 <= rows[1].extra["test_gold_rate"] <= 1.0
    agent.save_run(run)
    back = FlatDTSIL.load(run)
    assert back.zero_shot.next == agent.zero_shot.next == 256
    assert not math.isnan(back.iterate().extra.get("test_norm_return", math.nan))
    with pytest.raises(ConfigError, match="maze structures"):
        FlatDTSIL("deepsea10", apply_overrides(tasks.default_config("deepsea10", "ppo"),
                                              ["hier.eval_every=100"]))  # fmt: skip


# ----------------------------------------------------------------------------- maze dirs

GOOD = [
    "#######",
    "#S..~G#",
    "#s.#~.#",
    "#a.#~.#",
    "#######",
]


def write(path: Path, lines: list[str], name: str = "m", time_limit: int = 45) -> Path:
    path.write_text(f"name: {name}\ntime_limit: {time_limit}\n" + "\n".join(lines) + "\n")
    return path


def test_maze_dir_structures_are_named_by_their_files(tmp_path):
    for i, s in enumerate(tasks.get("test6").structures[:2]):
        save(s, tmp_path / f"{'zb'[i]}_mine.txt")
    spec = load_maze_dir(tmp_path, (13, 17))
    assert [s.name for s in spec.structures] == ["b_mine", "z_mine"]  # sorted by file name
    assert spec.structure_ids == (1000, 1001)
    assert spec.structures[0].gold_cells == tasks.get("test6").structures[1].gold_cells


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"", r"bad\.txt, line 1: missing header"),
        (b"name: x\n#\xff#\n", r"bad\.txt, line 2: not UTF-8"),
        (
            "\n".join(["name: x", "#####", "#S..#", "#...#", "#####"]).encode(),
            r"bad\.txt, lines 2-5: no gold",
        ),
        (  # the gold walled off from the start
            "\n".join(["name: x", "#######", "#S.#.G#", "#..#..#", "#######"]).encode(),
            r"bad\.txt, line 3: gold cell at column 5 \(row 1\) is unreachable",
        ),
        (  # a start on the outer ring is a start on the wall around the maze
            "\n".join(["name: x", "##S####", "#s...G#", "#######"]).encode(),
            r"bad\.txt, line 2: open border: cell 'S'",
        ),
        (  # reachable, but not within the time limit
            "\n".join(
                ["name: x", "time_limit: 3", "#######", "#S...G#", "#.....#", "#.....#", "#######"]
            ).encode(),  # fmt: skip
            r"bad\.txt, line 4: gold cell at column 5 \(row 1\) cannot be reached within "
            r"the time limit \(3 steps\)",
        ),
    ],
)
def test_bad_maze_files_are_refused_naming_file_and_line(tmp_path, content, match):
    write(tmp_path / "fine.txt", GOOD)
    (tmp_path / "bad.txt").write_bytes(content)
    with pytest.raises((StructureFormatError, ValueError), match=match):
        load_maze_dir(tmp_path)


def test_maze_dirs_of_the_wrong_shape_are_refused(tmp_path):
    big = ["#" * 100] + ["#" + "." * 98 + "#"] * 98 + ["#" * 100]
    big[1] = "#S" + "." * 96 + "G#"
    write(tmp_path / "big.txt", big, "big", time_limit=400)
    with pytest.raises(ValueError, match=r"big\.txt: 100x100 \(HxW\); the agent was trained on"):
        load_maze_dir(tmp_path, (13, 17))
    write(tmp_path / "small.txt", GOOD)
    with pytest.raises(ValueError, match=r"small\.txt: 5x7 .* big\.txt is 100x100"):
        load_maze_dir(tmp_path)
    with pytest.raises(ValueError, match="not a directory"):
        load_maze_dir(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no .txt"):
        load_maze_dir(tmp_path / "empty")


# ----------------------------------------------------------------------------- CLI, agent files


@pytest.fixture(scope="module")
def hier_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("hier") / "run"
    HierarchicalDTSIL("train12", hier_config("total_steps=128")).train(run_dir=run)
    return run


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def test_cli_evaluates_n_per_structure_with_intervals_and_writes_where_asked(tmp_path, hier_run):
    out = tmp_path / "res" / "val.json"
    opts = ["--tasks", "val6", "--episodes", "3", "--seeds", "1000003", "1000103", "--greedy",
            "high", "--bootstrap-samples", "200", "--bootstrap-seed", "4"]  # fmt: skip
    assert main(["generalization", str(hier_run), *opts, "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["episodes_per_structure"] == 3 and doc["episodes"] == 36
    assert [r["episodes"] for r in doc["per_structure"]] == [6] * 6  # 3 x 2 seeds
    assert [r["structure"] for r in doc["per_structure"]] == [f"maze-{3000 + i}" for i in range(6)]
    assert doc["seeds"] == [1000003, 1000103] and doc["train_seed"] == 0
    assert doc["bootstrap"]["samples"] == 200 and doc["bootstrap"]["seed"] == 4
    assert doc["protocol"] == {"goal": "own", "greedy": "high"} and doc["goal"] == "own"
    assert [r["episodes"] for r in doc["per_seed"]] == [18, 18]
    for row in [doc["overall"], *doc["per_structure"], *doc["per_seed"]]:
        for m in METRICS:
            ci = row[f"{m}_ci"]
            assert ci is not None and ci[0] <= row[m] + 1e-12 and row[m] <= ci[1] + 1e-12
    rows = read_csv(out.with_suffix(".csv"))
    assert [r["structure"] for r in rows] == [*doc["structures"], "overall", "overall", "overall"]
    assert [r["seed"] for r in rows[-3:]] == ["all", "1000003", "1000103"]
    assert float(rows[6]["normalized_return_lo"]) == doc["overall"]["normalized_return_ci"][0]
    assert not (hier_run / "generalization_val6_greedy_high.json").exists()  # --out only
    # the same evaluation from an agent file (networks only) gives the same numbers
    agent_file = tmp_path / "agents" / "agent.pt"
    assert export_main(["agent", str(hier_run), "--out", str(agent_file)]) == 0
    assert export_main(["agent", str(tmp_path / "nowhere"), "--out", str(agent_file)]) == 2
    assert agent_file.stat().st_size < (hier_run / "checkpoint.pt").stat().st_size
    out2 = tmp_path / "from_file.json"
    assert main(["generalization", str(agent_file), *opts, "--out", str(out2)]) == 0
    doc2 = json.loads(out2.read_text())
    assert doc2["source_kind"] == "agent file" and doc2["overall"] == doc["overall"]
    with pytest.raises(CheckpointError, match="load_agent"):
        HierarchicalDTSIL.load(agent_file)


def test_cli_refuses_bad_evaluations(tmp_path, hier_run, capsys):
    base = ["generalization", str(hier_run), "--tasks", "val6", "--episodes", "1"]
    assert main([*base, "--seeds", "0"]) == 2
    assert "training seed" in capsys.readouterr().err
    assert main([*base, "--seeds", "10", "12"]) == 2
    assert main([*base, "--episodes", "0"]) == 2
    assert main([*base, "--out", str(tmp_path / "x.csv")]) == 2
    assert "names the JSON file" in capsys.readouterr().err
    (tmp_path / "junk.pt").write_bytes(b"junk")
    assert main(["generalization", str(tmp_path / "junk.pt")]) == 2
    assert "junk.pt" in capsys.readouterr().err
    mazes = tmp_path / "mazes"
    mazes.mkdir()
    write(mazes / "tiny.txt", GOOD)
    assert main([*base, "--mazes", str(mazes)]) == 2
    assert "tiny.txt: 5x7" in capsys.readouterr().err


def test_cli_memory_reports_every_point(tmp_path, hier_run, capsys):
    out = tmp_path / "mem.json"
    opts = ["--tasks", "val6", "--episodes", "2", "--memory", "4", "--points", "0,4",
            "--bootstrap-samples", "100"]  # fmt: skip
    assert main(["generalization", str(hier_run), *opts, "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["protocol"] == {"goal": "own", "greedy": "none", "memory": 4}
    assert [p["memory_episodes"] for p in doc["points"]] == [0, 4]
    assert doc["overall"] == doc["points"][-1]["overall"]
    for part in doc["points"]:
        assert [r["episodes"] for r in part["per_structure"]] == [2] * 6
    (seed_row,) = doc["memory"]["per_seed"]
    assert list(seed_row["cells"]) == ["0", "4"]
    assert set(seed_row["cells"]["0"].values()) == {0} and min(seed_row["cells"]["4"].values()) > 0
    rows = read_csv(out.with_suffix(".csv"))
    assert [r["memory_episodes"] for r in rows] == ["0"] * 8 + ["4"] * 8  # 6 + overall + seed
    assert "test-time memory of 4 episodes" in capsys.readouterr().out
    table = combine([out], Bootstrap(100, 0))
    (group,) = table["groups"]
    assert [p["memory_episodes"] for p in group["points"]] == [0, 4]
    for got, want in zip(group["points"], doc["points"], strict=True):
        assert got["normalized_return"] == want["overall"]["normalized_return"]  # one seed
    assert "| 4 | " in format_combined(table)
    base = ["generalization", str(hier_run), "--tasks", "val6", "--episodes", "1"]
    assert main([*base, "--points", "0,2"]) == 2
    assert "give --memory" in capsys.readouterr().err
    assert main([*base, "--memory", "2", "--goal", "given"]) == 2
    assert "--goal own" in capsys.readouterr().err
    assert main([*base, "--memory", "2", "--points", "0,3"]) == 2
    # the memory's envs follow the exploitation envs' seeds: a seed whose memory envs would
    # meet the training envs is refused
    train_env = component_seeds(0).env
    assert main([*base, "--memory", "2", "--seeds", str(train_env - 6)]) == 2
    assert "overlap the training envs" in capsys.readouterr().err


def test_cli_on_a_maze_dir_reports_each_file(tmp_path, hier_run):
    mazes = tmp_path / "mine"
    mazes.mkdir()
    for i, s in enumerate(tasks.get("val6").structures[:2]):
        save(s, mazes / f"level{i}.txt")
    assert main(["generalization", str(hier_run), "--mazes", str(mazes), "--episodes", "2"]) == 0
    doc = json.loads((hier_run / "generalization_mazes_mine.json").read_text())
    assert [(r["structure"], r["file"], r["episodes"]) for r in doc["per_structure"]] == [
        ("level0", "level0.txt", 2), ("level1", "level1.txt", 2)
    ]  # fmt: skip
    assert doc["planner_seconds"] >= 0 and doc["mazes"] == str(mazes)


def test_agent_files_of_flat_agents(tmp_path):
    """A PPO agent acts from its networks alone: its file evaluates as its checkpoint does; a
    flat DTSIL agent's evaluation follows demonstrations of its buffer: its file is refused."""
    for algo in ("ppo", "dtsil"):
        agent = FlatDTSIL("train12", flat_config(algo))
        agent.train(128)
        agent.save(tmp_path / f"{algo}.ckpt")
        agent.save_agent(tmp_path / f"{algo}.agent")
    src = load_agent_source(tmp_path / "ppo.agent")
    assert src.kind == "agent file" and len(src.agent.buffer) == 0
    a = src.agent.evaluate(6, task="val6", seed=10**6)
    b = FlatDTSIL.load(tmp_path / "ppo.ckpt").evaluate(6, task="val6", seed=10**6)
    np.testing.assert_array_equal(a.returns, b.returns)
    with pytest.raises(ValueError, match="holds no buffer, and a flat dtsil agent"):
        load_agent_source(tmp_path / "dtsil.agent")
    assert load_agent_source(tmp_path / "dtsil.ckpt").kind == "checkpoint"


# ----------------------------------------------------------------------------- the table


def result(seed: int, norm: list[float], algo: str = "hdtsil", greedy: str = "high") -> dict:
    """A hand-made result document: one normalised return per structure."""
    per = []
    for k, v in enumerate(norm):
        row = {"structure": f"s{k}", "id": k, "episodes": 4}
        for m in METRICS:
            row[m], row[f"{m}_ci"] = v, [v - 0.1, v + 0.1]
        per.append(row)
    overall = {"episodes": 4 * len(norm)}
    for m in METRICS:
        overall[m] = float(np.mean(norm))
        overall[f"{m}_ci"] = [overall[m] - 0.05, overall[m] + 0.05]
    return {
        "format": "hdtsil-generalization", "version": 2, "task": "test6", "algo": algo,
        "protocol": {"goal": "given", "greedy": greedy}, "structures": [f"s{k}" for k in
        range(len(norm))], "episodes_per_structure": 4, "train_seed": seed, "seeds": [7],
        "env_steps_trained": 100, "overall": overall, "per_structure": per,
    }  # fmt: skip


def test_table_combines_seeds_with_an_interval_over_seeds(tmp_path):
    values = {0: [0.9, 0.7], 1: [0.8, 0.8], 2: [1.0, 0.4], 3: [0.6, 0.6]}
    files = []
    for seed, norm in values.items():
        files.append(tmp_path / f"s{seed}.json")
        files[-1].write_text(json.dumps(result(seed, norm)))
    files.append(tmp_path / "sampled.json")
    files[-1].write_text(json.dumps(result(0, [0.5, 0.5], greedy="none")))
    boot = Bootstrap(500, 1)
    doc = combine(files[::-1], boot)
    assert len(doc["groups"]) == 2
    g = next(g for g in doc["groups"] if g["protocol"]["greedy"] == "high")
    overall = np.array([np.mean(v) for v in values.values()])
    assert g["mean"]["normalized_return"] == pytest.approx(overall.mean())
    assert g["mean"]["normalized_return_ci"] == boot.ci(overall)
    assert [r["train_seed"] for r in g["per_seed"]] == [0, 1, 2, 3]  # sorted by seed
    assert g["per_seed"][2]["normalized_return_ci"] == pytest.approx([0.65, 0.75])  # its own
    second = np.array([v[1] for v in values.values()])
    assert g["per_structure"][1]["normalized_return"] == pytest.approx(second.mean())
    assert g["per_structure"][1]["normalized_return_ci"] == boot.ci(second)
    lone = next(g for g in doc["groups"] if g["protocol"]["greedy"] == "none")
    assert lone["mean"]["normalized_return_ci"] is None  # one seed: no interval over seeds
    md = format_combined(doc)
    assert "| test6 | hdtsil | goal given, greedy high level | mean of 4 |" in md
    assert "| | | | seed 2 | 0.700 [0.650, 0.750] |" in md
    written = write_combined(doc, tmp_path / "t" / "table.md")
    assert [p.suffix for p in written] == [".md", ".json", ".csv"]
    rows = read_csv(tmp_path / "t" / "table.csv")
    assert [r["row"] for r in rows[:5]] == ["mean of 1 seeds", "seed 0", "mean of 1 seeds",
                                            "mean of 1 seeds", "mean of 4 seeds"]  # fmt: skip
    assert main(["generalization-table", *map(str, files), "--out", str(tmp_path / "m.md")]) == 0
    assert (tmp_path / "m.json").is_file() and (tmp_path / "m.csv").is_file()


def test_table_refuses_mixed_or_repeated_runs(tmp_path):
    a, b, c = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    a.write_text(json.dumps(result(0, [0.9, 0.7])))
    b.write_text(json.dumps(result(0, [0.8, 0.8])))
    c.write_text(json.dumps({**result(1, [0.8, 0.8]), "structures": ["x", "y"]}))
    with pytest.raises(ValueError, match="both are training seed 0"):
        combine([a, b])
    with pytest.raises(ValueError, match="different structures"):
        combine([a, c])
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"overall": {}}))
    with pytest.raises(ValueError, match="rerun the evaluation"):
        combine([old])
    with pytest.raises(ValueError, match="names the markdown"):
        write_combined(combine([a]), tmp_path / "t.json")

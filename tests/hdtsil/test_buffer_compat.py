"""TrajectoryBuffer files written by earlier code still load, bit for bit.

``tests/hdtsil/data/buffer_v1_<name>.bin`` were written by ``hdtsil/buffer.py`` as it was
before it became the ``hdtsil.buffer`` package, from the seeded episode streams below, and
``buffer_v1_expected.json`` records what that code reported afterwards: every entry, and the
demos of a fixed script of ``sample`` / ``sample_uniform`` / ``top`` / ``add_episode`` calls.
The tests check that the current code

- loads each file, reports the same entries and gives the same demos for the same script
  (the random generator state travels in the file);
- writes the loaded buffer back to the very same bytes, and restores it from a checkpoint
  state (its ``state_dict``) into a buffer that continues identically;
- builds the same buffer (same bytes) from the same stream, so updates, compaction and the
  file format are unchanged.

Regenerate (only when the format version changes, never to make a failing test pass):
``python -m tests.hdtsil.test_buffer_compat --write``.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from hdtsil.buffer import FORMAT_VERSION, BufferConfig, Demo, Episode, TrajectoryBuffer
from hdtsil.buffer.schedules import ConstantSchedule, LinearSchedule
from hdtsil.embedding import EmbeddingSpec

DATA = Path(__file__).resolve().parent / "data"
VERSION = 1  # the format version the fixtures were written with
EXPECTED = DATA / f"buffer_v{VERSION}_expected.json"

SPEC3 = EmbeddingSpec(dim=3, location_dims=(0, 1), low=(0.0, 0.0), high=(5.0, 5.0), delta=0.2)
NAMES = ("plain", "random_initial", "float_actions")


def _config(name: str) -> BufferConfig:
    if name == "plain":
        return BufferConfig(top_k=2, obs_max_visits=3, schedule=LinearSchedule(0.875))
    if name == "random_initial":
        # the fixture was written when every concatenation ended at every state (files
        # without the field read as "every"; Alg. 5's e_T alone is now the default)
        return BufferConfig(top_k=3, random_initial=True, obs_max_visits=4, graft_ends="every")
    return BufferConfig(include_start=False, store_obs=False, schedule=ConstantSchedule(0.5))


def _starts(name: str) -> list[tuple[int, int]]:
    # nearby starts with frequent rewards in random-initial mode: Alg. 5 grafts happen often
    return [(0, 0), (1, 1), (2, 0)] if name == "random_initial" else [(0, 0), (4, 4)]


def _episode(name: str, rng: np.random.Generator, i: int, t: int) -> Episode:
    starts = _starts(name)
    start = starts[i % len(starts)]
    xy = np.clip(np.array(start) + np.cumsum(rng.integers(-1, 2, (t, 2)), 0), 0, 4)
    emb = np.concatenate([[start], xy]).astype(np.float32)
    rew = rng.choice([0.0, 0.0, 1.0, -0.05, 0.5], t).astype(np.float32)
    cum = np.concatenate([[0.0], np.cumsum(np.maximum(rew, 0.0))]).astype(np.float32)
    third = np.zeros(t + 1, np.float32) if name == "random_initial" else cum
    emb = np.concatenate([emb, third[:, None]], 1)
    if name == "float_actions":
        act = rng.normal(size=(t, 2)).astype(np.float32)
        obs = None
    else:
        act = rng.integers(0, 5, t)
        obs = rng.integers(0, 255, (t + 1, 2, 2)).astype(np.uint8) if i % 3 else None
    return Episode(emb, act, rew, obs)


def build(name: str) -> TrajectoryBuffer:
    """The fixture's buffer: a seeded stream, added one by one and in batches, compacted once."""
    buf = TrajectoryBuffer(SPEC3, _config(name), seed=7)
    rng = np.random.default_rng({"plain": 1, "random_initial": 2, "float_actions": 3}[name])
    eps = [_episode(name, rng, i, int(rng.integers(0, 12))) for i in range(40)]
    for e in eps[:15]:
        buf.add_episode(e)
    buf.sample(4, 0.4, _start_embeddings(name, 4))  # advance the generator
    buf.compact()
    buf.add_episodes(eps[15:30])
    buf.add_episodes(eps[30:])
    buf.sample_uniform(3)
    return buf


def _start_embeddings(name: str, n: int) -> np.ndarray | None:
    if name != "random_initial":
        return None
    starts = _starts(name) + [(4, 4)]  # one start nothing was stored for: the zero demo
    return np.array([[*starts[i % len(starts)], 0.0] for i in range(n)], np.float32)


def _digest(*arrays: np.ndarray | None) -> str:
    h = hashlib.sha256()
    for a in arrays:
        if a is None:
            h.update(b"none")
        else:
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()[:20]


def _demo(d: Demo) -> list:
    return [
        d.exploit,
        d.is_zero,
        d.length,
        d.total_reward,
        d.visits,
        _digest(d.embeddings, d.actions, d.rewards, d.obs),
    ]


def record_entries(buf: TrajectoryBuffer) -> list:
    return [
        [list(e.key), None if e.start_key is None else list(e.start_key), e.visits, _demo(e.demo)]
        for e in buf.entries()
    ]


def run_script(name: str, buf: TrajectoryBuffer) -> dict:
    """A fixed sequence of reads and updates; every demo it returns, described."""
    out: dict = {}
    se = _start_embeddings(name, 16)
    top_start = None if se is None else se[0]
    out["sample_0.1"] = [_demo(d) for d in buf.sample(16, 0.1, se)]
    out["sample_0.9"] = [_demo(d) for d in buf.sample(16, 0.9, se)]
    out["uniform"] = [_demo(d) for d in buf.sample_uniform(8)]
    out["uniform_obs"] = [_demo(d) for d in buf.sample_uniform(8, with_obs=True)]
    out["top"] = [_demo(d) for d in buf.top(3, top_start)]
    rng = np.random.default_rng(99)
    buf.add_episodes([_episode(name, rng, i, int(rng.integers(1, 12))) for i in range(6)])
    out["after_update"] = [_demo(d) for d in buf.sample(16, 0.5, se)]
    out["entries_after_update"] = record_entries(buf)
    s = buf.stats()
    out["stats"] = [s.num_cells, s.num_starts, s.best_total_reward, s.mean_visit_count]
    return out


def _canon(x):
    """JSON round trip, so recorded and fresh records compare alike (tuples become lists)."""
    return json.loads(json.dumps(x))


@pytest.fixture(scope="module")
def expected() -> dict:
    return json.loads(EXPECTED.read_text())


def test_fixture_format_version_is_current():
    assert FORMAT_VERSION == VERSION


@pytest.mark.parametrize("name", NAMES)
def test_old_file_loads_with_the_same_entries_and_samples(name, expected):
    path = DATA / f"buffer_v{VERSION}_{name}.bin"
    data = path.read_bytes()
    want = expected[name]
    assert hashlib.sha256(data).hexdigest() == want["file_sha256"]
    loaded = TrajectoryBuffer.load(path, spec=SPEC3, config=_config(name))
    assert _canon(record_entries(loaded)) == want["entries"]
    assert loaded.to_bytes() == data  # written back bit for bit
    assert _canon(run_script(name, loaded)) == want["script"]


@pytest.mark.parametrize("name", NAMES)
def test_same_stream_gives_the_same_file_and_samples(name, expected):
    path = DATA / f"buffer_v{VERSION}_{name}.bin"
    buf = build(name)
    assert _canon(record_entries(buf)) == expected[name]["entries"]
    if name == "random_initial":
        # the code that wrote the fixture did not record which entries hold concatenations
        # (the optional entry_graft column): the same bytes once the flags are cleared
        flags = buf._entries["graft"]
        assert flags.any()
        saved = flags.copy()
        flags[:] = False
        assert buf.to_bytes() == path.read_bytes()
        buf._entries["graft"][:] = saved  # compaction keeps the entries and their order
    else:
        assert buf.to_bytes() == path.read_bytes()
    assert _canon(run_script(name, buf)) == expected[name]["script"]


@pytest.mark.parametrize("name", NAMES)
def test_buffer_loaded_from_a_checkpoint_state_continues_identically(name, expected):
    """A checkpoint holds the buffer's state_dict (the same bytes as its file): restored into
    a fresh buffer through the checkpoint encoding, it continues as the original would."""
    from hdtsil.state.plain import from_bytes, to_bytes

    loaded = TrajectoryBuffer.load(DATA / f"buffer_v{VERSION}_{name}.bin")
    buf = TrajectoryBuffer(loaded.spec, loaded.config)
    buf.load_state_dict(from_bytes(to_bytes(loaded.state_dict()), "state"))
    assert _canon(record_entries(buf)) == expected[name]["entries"]
    assert _canon(run_script(name, buf)) == expected[name]["script"]


def _write() -> None:
    DATA.mkdir(parents=True, exist_ok=True)
    out = {}
    for name in NAMES:
        buf = build(name)
        data = buf.to_bytes()
        (DATA / f"buffer_v{VERSION}_{name}.bin").write_bytes(data)
        out[name] = {
            "file_sha256": hashlib.sha256(data).hexdigest(),
            "entries": record_entries(buf),
            "script": run_script(name, buf),
        }
    EXPECTED.write_text(json.dumps(_canon(out), indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python -m tests.hdtsil.test_buffer_compat --write")
    _write()

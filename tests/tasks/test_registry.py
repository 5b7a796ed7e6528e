"""The task registry (tasks/registry.py): names, specs, factories and embedding cells."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import tasks
from hdtsil.embedding import EmbeddingSpec
from maze_generator import ROCK, builtin, splits
from tasks import AppleGoldEnv, AppleGoldVectorEnv, Registry, TaskSpec, UnknownTaskError


def test_builtin_names_and_families() -> None:
    assert {"apple_gold", "apple_gold_fixed", "train12", "test6"} <= set(tasks.names())
    assert tasks.names() == sorted(tasks.names())
    for name in ("apple_gold", "apple_gold_fixed", "train12", "test6"):
        spec = tasks.get(name)
        assert spec.name == name and spec.family == "apple_gold" and spec.description


def test_unknown_name_lists_the_known_ones() -> None:
    with pytest.raises(UnknownTaskError) as err:
        tasks.get("montezuma_typo")
    message = str(err.value)
    assert "montezuma_typo" in message
    assert all(name in message for name in tasks.names())
    assert isinstance(err.value, KeyError)


def test_apple_gold_starts_in_the_3x3_block_and_fixed_starts_at_s() -> None:
    spec = tasks.get("apple_gold")
    assert spec.structures == (builtin("original_random"),)
    env = spec.make_env()
    assert isinstance(env, AppleGoldEnv)
    env.reset(seed=0)
    starts = set()
    for _ in range(300):
        starts.add(env.agent_cell)
        env.reset()
    assert starts == {(r, c) for r in (7, 8, 9) for c in (1, 2, 3)}

    fixed = tasks.get("apple_gold_fixed")
    assert fixed.structures == (builtin("original"),)
    vec = fixed.make_vector_env(16)
    assert isinstance(vec, AppleGoldVectorEnv) and vec.num_envs == 16
    vec.reset(seed=0)
    assert {tuple(c) for c in vec.agent_cells.tolist()} == {(7, 1)}


def test_factories_pass_keyword_arguments_on() -> None:
    spec = tasks.get("apple_gold")
    env = spec.make_env(obs_type="rgb", rgb_scale=2, sticky_prob=0.25)
    assert env.observation_space.shape == (26, 34, 3) and env.sticky_prob == 0.25
    vec = spec.make_vector_env(3, obs_type="rgb")
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (3, 13, 17, 3)


def test_embedding_spec_puts_each_grid_square_in_its_own_cell() -> None:
    spec = tasks.get("apple_gold").embedding_spec
    assert spec == EmbeddingSpec(dim=3, location_dims=(0, 1), delta=(1 / 17, 1 / 13))
    vec = tasks.get("apple_gold").make_vector_env(128, start_anywhere=True)
    _, info = vec.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 5, size=(45, 128))
    visited = set()
    for a in actions:
        keys = spec.cell_keys(info["embedding"])
        rows, cols = vec.agent_cells.T
        np.testing.assert_array_equal(keys[:, 0], cols)
        np.testing.assert_array_equal(keys[:, 1], rows)
        visited |= set(zip(rows.tolist(), cols.tolist(), strict=True))
        _, _, _, _, info = vec.step(a)
        # the cumulative positive reward is an exact dimension: whole apples and the gold
        np.testing.assert_array_equal(spec.cell_keys(info["final_embedding"])[:, 2] % 1_000_000, 0)
    grid = builtin("original").grid
    assert len(visited) > 60 and sum(grid[rc] == ROCK for rc in visited) > 5  # rock too


def test_registry_register_get_and_duplicates() -> None:
    registry = Registry()
    spec = TaskSpec(
        name="toy",
        description="one toy Apple-Gold",
        family="apple_gold",
        embedding_spec=EmbeddingSpec(dim=3, location_dims=(0, 1)),
        env_factory=lambda **kw: AppleGoldEnv("original", **kw),
        vector_env_factory=lambda n, **kw: AppleGoldVectorEnv(n, "original", **kw),
    )
    assert registry.register(spec) is spec
    assert registry.get("toy") is spec and "toy" in registry and registry.names() == ["toy"]
    assert list(registry) == [spec] and spec.structures == ()
    assert spec.make_vector_env(2).num_envs == 2
    with pytest.raises(ValueError, match="already registered"):
        registry.register(spec)
    with pytest.raises(TypeError, match="TaskSpec"):
        registry.register("toy")
    with pytest.raises(UnknownTaskError, match="known tasks: toy"):
        registry.get("other")
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.name = "changed"


@pytest.mark.parametrize("name, count", [("train12", 12), ("test6", 6), ("val6", 6)])
def test_suites_take_their_structures_from_the_splits(name: str, count: int) -> None:
    spec = tasks.get(name)
    structures = spec.structures
    assert len(structures) == count and list(structures) == list(splits.split(name))
    vec = spec.make_vector_env(32)
    _, info = vec.reset(seed=0)
    assert set(info["maze_id"].tolist()) <= set(range(count))
    assert len(set(info["maze_id"].tolist())) > 1
    for i, m in enumerate(info["maze_id"].tolist()):
        assert tuple(vec.agent_cells[i]) in structures[m].start_cells
    env = spec.make_env()
    _, info = env.reset(seed=1)
    assert env.structure is structures[info["maze_id"]]


def test_suites_put_the_same_square_of_two_mazes_in_different_cells() -> None:
    """train12 / test6 / val6 embed the structure id (exact dim 3): a grid square of one maze
    is never the same cell as that square in another maze; single-structure tasks keep 3
    dims. The ids are global: train12 has 0-11, test6 12-17, val6 18-23 (info["maze_id"]
    stays the index in the suite); networks are not given the id."""
    assert tasks.get("apple_gold").embedding_spec.dim == 3
    assert tasks.get("apple_gold").embedding_spec.net_dims == (0, 1, 2)
    for name, first in (("train12", 0), ("test6", 12), ("val6", 18)):
        spec = tasks.get(name)
        es = spec.embedding_spec
        assert es == EmbeddingSpec(dim=4, location_dims=(0, 1), delta=(1 / 17, 1 / 13))
        assert es.exact_dims == (2, 3)
        vec = spec.make_vector_env(64, start_anywhere=True)
        _, info = vec.reset(seed=0)
        emb, maze = info["embedding"], info["maze_id"]
        assert emb.shape == (64, 4)
        np.testing.assert_array_equal(emb[:, 3], maze + first)
        assert spec.structure_ids == tuple(range(first, first + len(spec.structures)))
        assert es.net_dims == (0, 1, 2) and es.net_scale[2] < 1.0
        single = spec.make_env()
        e0, i0 = single.reset(seed=0)[1]["embedding"], single.reset(seed=0)[1]["maze_id"]
        assert e0.shape == (4,) and e0[3] == i0 + first
        # Same square, same reward, two mazes: different cells.
        a = np.array([0.5, 0.5, 0.0, 0.0], dtype=np.float32)
        b = a.copy()
        b[3] = 1.0
        assert not es.same_cell(a, b)
        assert len(set(es.cell_ids(np.stack([a, b])))) == 2
        # The envs themselves: pairs of envs on one square of different mazes.
        cells = [tuple(c) for c in vec.agent_cells.tolist()]
        pairs = [
            (i, j)
            for i in range(64)
            for j in range(i)
            if cells[i] == cells[j] and maze[i] != maze[j]
        ]
        assert pairs, "no two envs share a square of different mazes at reset"
        for i, j in pairs:
            np.testing.assert_array_equal(emb[i, :3], emb[j, :3])
            assert not es.same_cell(emb[i], emb[j])
        with pytest.raises(ValueError, match="embed_maze_id is fixed"):
            spec.make_vector_env(2, embed_maze_id=False)
        with pytest.raises(ValueError, match="maze_id_offset is fixed"):
            spec.make_vector_env(2, maze_id_offset=first + 1)


def test_an_optional_module_missing_names_the_extra_to_install():
    from tasks.registry import optional_module

    assert optional_module("json", "none", "this test").__name__ == "json"
    with pytest.raises(ImportError, match=r"the robot tasks need the `robot` extra: pip install"):
        optional_module("no_such_module_here", "robot", "the robot tasks")

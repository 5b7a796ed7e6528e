"""The fixed splits: committed files equal their seeds, pinned checksums, disjointness."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from maze_generator.generator import check_structure, near_duplicate
from maze_generator.splits import (
    DATA_DIR,
    SHA256,
    SPLITS,
    digest,
    file_name,
    regenerate,
    split,
    split_files,
)

# Pinned here on purpose (not read from splits.SHA256): changing a split must touch this test.
PINNED = {
    "train12": "3fb80eebdbc449909098668062aa80eae6a29a756584126589efdf5cc32d805b",
    "test6": "e165288534dc2bae2d69733468891d1299627176e7a66f7c2b5f5d370840b8c7",
    "val6": "3b1ecb12eb58697b21b70561936f87c247cec0d9aa870a4b0f6aeba16a18fb32",
}


@pytest.mark.parametrize("name", ["train12", "test6", "val6"])
def test_checksum_is_pinned(name: str) -> None:
    assert digest(split_files(name)) == PINNED[name]
    assert SHA256[name] == PINNED[name]


@pytest.mark.parametrize(("name", "count"), [("train12", 12), ("test6", 6), ("val6", 6)])
def test_committed_files_equal_regeneration_from_seeds(name: str, count: int) -> None:
    loaded = split(name)
    assert len(loaded) == count == SPLITS[name].count
    assert loaded == regenerate(name)
    assert [p.name for p in split_files(name)] == [file_name(i, s) for i, s in enumerate(loaded)]


def test_splits_are_valid_disjoint_and_not_near_duplicates() -> None:
    train, test, val = split("train12"), split("test6"), split("val6")
    for s in train + test + val:
        assert check_structure(s) == [], s.name
    names = [s.name for s in train + test + val]
    assert len(set(names)) == len(names)
    for a in test:
        assert all(not near_duplicate(a, b) for b in train), a.name
    for a in val:  # the validation suite is apart from both the training and the test suite
        assert all(not near_duplicate(a, b) for b in train + test), a.name
        assert all(a.grid.tobytes() != b.grid.tobytes() for b in train + test), a.name
    for group in (train, test, val):
        for i, a in enumerate(group):
            assert all(not near_duplicate(a, b) for b in group[i + 1 :])


def test_val6_is_generated_with_train12_and_test6_excluded() -> None:
    assert SPLITS["val6"].exclude == ("train12", "test6")
    # its seeds are apart from the other splits' candidate seeds: no structure is shared
    seeds = {n: {int(s.name.split("-")[1]) for s in split(n)} for n in ("train12", "test6", "val6")}
    assert not seeds["val6"] & (seeds["train12"] | seeds["test6"])
    assert min(seeds["val6"]) > max(seeds["test6"]) > max(seeds["train12"])


def test_split_refuses_unknown_names_and_tampered_files(tmp_path: Path) -> None:
    with pytest.raises(KeyError, match="unknown split 'train13'"):
        split("train13")
    shutil.copytree(DATA_DIR / "test6", tmp_path / "test6")
    assert split("test6", root=tmp_path) == split("test6")
    victim = split_files("test6", tmp_path)[2]
    victim.write_text(victim.read_text().replace("time_limit: 45", "time_limit: 44"))
    with pytest.raises(RuntimeError, match="sha256"):
        split("test6", root=tmp_path)
    victim.unlink()
    with pytest.raises(RuntimeError, match="found 5 files"):
        split("test6", root=tmp_path)
    shutil.copytree(DATA_DIR / "val6", tmp_path / "val6")
    victim = split_files("val6", tmp_path)[0]
    victim.write_text(victim.read_text().replace("a.a", "..a", 1))
    with pytest.raises(RuntimeError, match="split 'val6'.*sha256"):
        split("val6", root=tmp_path)


def test_checksum_reads_crlf_as_lf(tmp_path: Path) -> None:
    shutil.copytree(DATA_DIR / "train12", tmp_path / "train12")
    for p in split_files("train12", tmp_path):
        p.write_bytes(p.read_bytes().replace(b"\n", b"\r\n"))
    assert digest(split_files("train12", tmp_path)) == PINNED["train12"]

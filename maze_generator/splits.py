"""The fixed task suites: ``train12`` (12 structures), ``val6`` (6 validation structures) and
``test6`` (6 held-out test structures).

All come from seeds (:data:`SPLITS`) through :func:`maze_generator.generator.generate`;
``test6`` excludes every near-duplicate of a ``train12`` structure, ``val6`` every
near-duplicate of a ``train12`` or ``test6`` one, and their seeds are far apart, so the splits
are disjoint. ``val6`` is for every choice made while developing (periodic evaluation during
training, hyperparameters, protocols); ``test6`` is evaluated once per final run. The
generated files are committed under ``maze_generator/data/<split>/NN_<name>.txt`` (package
data) and :func:`split` loads those, so a split is identical on every machine and release
even if numpy's random streams ever change; :func:`split` also verifies the files against
:data:`SHA256`. After a deliberate change to the generator, rewrite the files with ``python
-m maze_generator --write-splits`` and update :data:`SHA256` (the command prints the new
digests; ``--check-splits`` compares files and seeds).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from maze_generator import io
from maze_generator.generator import generate
from maze_generator.structure import Structure

DATA_DIR = Path(__file__).resolve().parent / "data"
"""Where the committed split files live."""


@dataclass(frozen=True)
class SplitSpec:
    """How a split is generated."""

    seed: int
    """First candidate seed (candidates are seed, seed + 1, ...)."""
    count: int
    """Number of structures."""
    exclude: tuple[str, ...] = ()
    """Splits whose structures (and near-duplicates of them) this split may not contain."""


SPLITS: dict[str, SplitSpec] = {
    "train12": SplitSpec(seed=1000, count=12),
    "test6": SplitSpec(seed=2000, count=6, exclude=("train12",)),
    "val6": SplitSpec(seed=3000, count=6, exclude=("train12", "test6")),
}
"""The named splits."""

SHA256: dict[str, str] = {
    "train12": "3fb80eebdbc449909098668062aa80eae6a29a756584126589efdf5cc32d805b",
    "test6": "e165288534dc2bae2d69733468891d1299627176e7a66f7c2b5f5d370840b8c7",
    "val6": "3b1ecb12eb58697b21b70561936f87c247cec0d9aa870a4b0f6aeba16a18fb32",
}
"""Digest of each split's committed files (see :func:`digest`)."""


def _spec(name: str) -> SplitSpec:
    if name not in SPLITS:
        raise KeyError(f"unknown split {name!r}; known: {', '.join(SPLITS)}")
    return SPLITS[name]


def split_files(name: str, root: Path = DATA_DIR) -> list[Path]:
    """The committed files of split ``name``, in split order."""
    _spec(name)
    return sorted((root / name).glob("*.txt"))


def digest(paths: list[Path]) -> str:
    """sha256 over each file's name and bytes (CRLF read as LF), in the given order."""
    h = hashlib.sha256()
    for path in paths:
        h.update(path.name.encode("utf-8") + b"\n")
        h.update(path.read_bytes().replace(b"\r\n", b"\n"))
    return h.hexdigest()


def split(name: str, root: Path = DATA_DIR) -> list[Structure]:
    """The structures of split ``name`` ("train12", "val6" or "test6"), from the package data.

    Raises:
        KeyError: unknown split name.
        RuntimeError: the committed files are missing or do not match :data:`SHA256`.
    """
    spec = _spec(name)
    paths = split_files(name, root)
    if len(paths) != spec.count:
        raise RuntimeError(
            f"split {name!r}: found {len(paths)} files in {root / name}, expected {spec.count}"
        )
    found = digest(paths)
    if found != SHA256[name]:
        raise RuntimeError(
            f"split {name!r}: files in {root / name} have sha256 {found}, expected "
            f"{SHA256[name]} (modified or corrupted)"
        )
    return [io.load(p) for p in paths]


def regenerate(name: str) -> list[Structure]:
    """Split ``name`` built from its seed (what the committed files must equal)."""
    spec = _spec(name)
    excluded = [s for other in spec.exclude for s in regenerate(other)]
    return generate(spec.seed, spec.count, exclude=excluded)


def file_name(index: int, structure: Structure) -> str:
    """File name of the ``index``-th structure of a split: ``NN_<name>.txt``."""
    return f"{index:02d}_{structure.name}.txt"


def matches_seeds(name: str, root: Path = DATA_DIR) -> bool:
    """Whether the files of split ``name`` under ``root`` equal its regeneration from seeds."""
    return [io.load(p) for p in split_files(name, root)] == regenerate(name)


def write_split(name: str, root: Path = DATA_DIR) -> list[Path]:
    """Regenerate split ``name`` and write its files under ``root / name`` (replacing old ones)."""
    structures = regenerate(name)
    directory = root / name
    directory.mkdir(parents=True, exist_ok=True)
    paths = [directory / file_name(i, s) for i, s in enumerate(structures)]
    for old in directory.glob("*.txt"):
        if old not in paths:
            old.unlink()
    for path, s in zip(paths, structures, strict=True):
        io.save(s, path)
    return paths

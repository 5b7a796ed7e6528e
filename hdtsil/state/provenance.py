"""Which code wrote a file: the git commit of the checkout hdtsil is imported from, and
whether its working tree was clean. Outside a git checkout (an installed package) both are
unknown (None)."""

from __future__ import annotations

import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = ["ROOT", "code_provenance", "git_changes", "git_commit"]

ROOT = Path(__file__).resolve().parents[2]
"""The directory holding the ``hdtsil`` package: the repository root in a checkout."""


def _git(root: Path, *args: str) -> str | None:
    if not (root / ".git").exists():  # not a checkout's root (e.g. site-packages)
        return None
    try:
        return subprocess.run(
            ["git", *args], cwd=root, capture_output=True, text=True, check=True, timeout=60
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return None


def _version() -> str:
    """The installed hdtsil's version (``unknown`` where it is not installed)."""
    try:
        return metadata.version("hdtsil")
    except metadata.PackageNotFoundError:
        return "unknown"


def git_commit(root: Path = ROOT) -> str | None:
    """The commit checked out at ``root``; None when git cannot say."""
    out = _git(root, "rev-parse", "HEAD")
    return out.strip() if out else None


def git_changes(root: Path = ROOT) -> list[str] | None:
    """Paths with uncommitted changes (``git status --porcelain`` lines, untracked files
    included); None when git cannot say."""
    out = _git(root, "status", "--porcelain")
    return None if out is None else [line for line in out.splitlines() if line.strip()]


def code_provenance(root: Path = ROOT) -> dict[str, Any]:
    """``{"commit", "clean", "written_by"}`` of the code at ``root`` (None where unknown)."""
    changes = git_changes(root)
    return {
        "commit": git_commit(root),
        "clean": None if changes is None else not changes,
        "written_by": f"hdtsil {_version()}",
    }

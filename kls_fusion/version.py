"""The software's version for ``kls-fusion --version`` and every report: the package version and,
when the code runs from a git checkout, its commit (with ``+dirty`` for uncommitted changes)."""
from __future__ import annotations

import functools
import subprocess
from pathlib import Path

from kls_fusion import __version__


@functools.lru_cache(maxsize=1)
def git_commit() -> str | None:
    """Short commit of the checkout the package runs from (None when installed or git is absent)."""
    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return None
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                                text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty else "") if commit else None


def describe() -> str:
    """'0.1.0' or '0.1.0 (commit 1a2b3c4d5e6f)'."""
    commit = git_commit()
    return __version__ if commit is None else f"{__version__} (commit {commit})"

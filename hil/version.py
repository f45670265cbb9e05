"""The package's version and the checkout's commit: what ``hil --version`` prints and every
output records (standard library only, so that ``hil --version`` imports nothing else)."""

from __future__ import annotations

import functools
import shutil
import subprocess
from pathlib import Path


def package_version() -> str:
    """The installed ``hil`` version."""
    from hil import __version__

    return __version__


@functools.lru_cache(maxsize=1)
def source_commit() -> str | None:
    """The git commit of the checkout ``hil`` runs from (``+dirty`` with local changes), or
    ``None`` for an installed package."""
    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists() or shutil.which("git") is None:
        return None

    def git(*args: str) -> str:
        run = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=5)
        run.check_returncode()
        return run.stdout.strip()

    try:
        head = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")


def version_line() -> str:
    """``hil 0.1.0`` and the checkout's commit, if any."""
    commit = source_commit()
    return f"hil {package_version()}" + (f" (git {commit})" if commit else "")

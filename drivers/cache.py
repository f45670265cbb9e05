"""Results that take long to compute and depend only on their inputs, kept on disk between runs.

A run's analysis (the physical bound's LPs, the fastest-feasible scan of nominal moves, ``J*``
by its fixed point of QPs) costs about a second a move, ten times the loop it analyses, and a
bench re-runs the same move again and again; a KF's gain schedule is filterpy's covariance
recursion, and filterpy's import alone costs a run 0.45 s; the fast SDRE's backward Riccati
solve costs ~40 ms. Each result is a function of its
inputs and of this code: the key is a hash of those inputs and of every source file of ``hil``,
``drivers`` and ``estimators``, so an edit to the code, installed or in a checkout, is a new
key. A first run computes and stores; later ones read. (numba's ``cache=True`` does the same
for compiled functions.) It is in the bottom layer so that every layer may use it.

Where: ``$HIL_CACHE_DIR``, else ``$XDG_CACHE_HOME/hil``, else ``~/.cache/hil``; an empty
``HIL_CACHE_DIR`` turns the cache off. A cache that cannot be read or written is passed by
(the result is computed), never an error: it only ever saves time.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import os
import pickle
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")

#: The packages whose source is part of every key.
SOURCES = ("hil", "drivers", "estimators")


def cache_dir() -> Path | None:
    """The cache's folder, or ``None`` when it is turned off (``HIL_CACHE_DIR=""``)."""
    given = os.environ.get("HIL_CACHE_DIR")
    if given is not None:
        return Path(given) if given else None
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hil"


@functools.cache
def code_fingerprint() -> str:
    """A hash of every ``.py`` file of :data:`SOURCES`, as this process imported them."""
    digest = hashlib.sha256()
    for name in SOURCES:
        root = Path(str(importlib.import_module(name).__file__)).parent
        for path in sorted(root.rglob("*.py")):
            digest.update(str(path.relative_to(root)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def cached(kind: str, inputs: object, compute: Callable[[], T]) -> T:
    """``compute()``, or what it returned before for the same ``inputs`` and code.

    Parameters
    ----------
    kind : str
        What is cached (a folder of the cache: ``"analysis"``).
    inputs : object
        Everything the result depends on, picklable (frozen dataclasses, numbers, strings).
    compute : callable
        Computes the result (picklable).
    """
    folder = cache_dir()
    if folder is None:
        return compute()
    key = hashlib.sha256(code_fingerprint().encode() + pickle.dumps(inputs)).hexdigest()
    path = folder / kind / f"{key}.pickle"
    try:
        with open(path, "rb") as f:
            found: T = pickle.load(f)
        return found
    except (OSError, EOFError, pickle.UnpicklingError, AttributeError, ImportError, ValueError):
        pass  # not there yet, or unreadable: computed again
    result = compute()
    part: str | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # Written aside and renamed: a reader in another process never sees half a file.
        with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".part", delete=False) as f:
            part = f.name
            pickle.dump(result, f)
        os.replace(part, path)
    except OSError:
        # A read-only or full disk costs the next run the time, nothing else.
        if part is not None:
            Path(part).unlink(missing_ok=True)
    return result

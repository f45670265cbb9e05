"""python-can, its MF4 support imported only when an MF4 file is asked for.

``import can`` imports asammdf, and asammdf pandas, whenever they are installed: python-can's
``can.io.mf4`` does so at import for its MF4 reader and writer (hardbyte/python-can#935). That
was 0.35 s of a 0.43 s ``import can`` here, paid by every bus server, emulator and bench on a
bus, though only a run asked for ``--mf4`` and the readers of a ``can.mf4`` use it.

:func:`defer_mf4`, called first thing in a process, holds that one import back: python-can then
leaves its MF4 classes unset, as it does where asammdf is not installed. :func:`mf4_module`
gives python-can's MF4 module imported with asammdf, for the code that reads or writes MF4.
"""

from __future__ import annotations

import functools
import importlib.abc
import importlib.util
import sys
from collections.abc import Sequence
from types import ModuleType

_MF4 = "can.io.mf4"


class _HoldBackAsammdf(importlib.abc.MetaPathFinder):
    """Refuses asammdf to python-can's MF4 module while it is first imported, and to no one
    else; :func:`mf4_module` lifts it."""

    holding = True

    def find_spec(
        self, name: str, path: Sequence[str] | None = None, target: ModuleType | None = None
    ) -> None:
        mf4 = sys.modules.get(_MF4)
        if self.holding and name == "asammdf" and mf4 is not None and _initializing(mf4):
            raise ImportError("asammdf: held back from python-can until an MF4 file is asked for")
        return None  # (the other finders find it)


def _initializing(module: ModuleType) -> bool:
    """Whether ``module``'s own code is still running (the import machinery's flag)."""
    return bool(getattr(module.__spec__, "_initializing", False))


_FINDER = _HoldBackAsammdf()


def defer_mf4() -> None:
    """Hold asammdf back from python-can in this process (before python-can is imported: where
    it is already, nothing changes)."""
    if _FINDER not in sys.meta_path:
        sys.meta_path.insert(0, _FINDER)


@functools.cache
def mf4_module() -> ModuleType:
    """python-can's ``can.io.mf4`` with asammdf: the one imported, or, where :func:`defer_mf4`
    held asammdf back, a copy of it imported with asammdf (``can.MF4Reader``,
    ``can.MF4Writer`` and ``can.LogReader``'s ``.mf4`` stay python-can's unset ones)."""
    import can.io.mf4

    if can.io.mf4.asammdf is not None or importlib.util.find_spec("asammdf") is None:
        return can.io.mf4
    _FINDER.holding = False
    spec = importlib.util.find_spec(_MF4)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module

"""Registries of pluggable parts: a name maps to a factory, declared next to its implementation.

Every pluggable kind of ``hil`` (drives, estimators, controllers, fault kinds, scenario kinds,
experiment data readers) has one :class:`Registry`. An implementation registers itself where
it is defined::

    @CONTROLLERS.register("fast-sdre", "the paper's fast finite-time SDRE")
    def make_fast_sdre(...): ...

and the command line's choices, the configuration's validation and ``hil list`` read the
registry. As python-can's ``can.interfaces.BACKENDS`` does, a registry knows the packages
that hold its implementations and imports them on first use (``discover``), and it loads
third-party implementations from an entry-point group (``hil.<kind>``), so a plug-in is one
module and one registration. It lives in ``drivers/`` because that is the bottom layer:
every other package may import it.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.metadata
import pkgutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

T = TypeVar("T")


class UnknownNameError(KeyError):
    """A name that no implementation registered; ``str()`` is one line with a did-you-mean."""

    def __str__(self) -> str:
        return str(self.args[0])


@dataclass(frozen=True, slots=True)
class Entry(Generic[T]):
    """One registered implementation.

    Attributes
    ----------
    name : str
        The name users give (``--controller fast-sdre``).
    factory : T
        What builds it (a class or a function).
    summary : str
        One line for ``hil list``.
    interfaces : tuple of str
        The drive command interfaces (``"voltage"``, ``"current"``) a controller or estimator
        works on; the paper's voltage unless its registration says more.
    """

    name: str
    factory: T
    summary: str
    interfaces: tuple[str, ...] = ("voltage",)


class Registry(Generic[T]):
    """Names to factories of one pluggable kind.

    Parameters
    ----------
    kind : str
        What is registered, for messages (``"controller"``).
    discover : tuple of str
        Packages whose modules register implementations; imported on first lookup.
    entry_point_group : str or None
        Entry-point group of third-party implementations (default ``hil.<kind>``, spaces as
        underscores).
    where : dict of str to str
        The module that registers a name, where it is known (as python-can's ``BACKENDS``): a
        lookup of that name imports that one module, not every module of ``discover``; a
        command's start-up then does not pay for the implementations it does not use
        (python-can, canopen, numba). A name not listed is found by discovery.
    """

    def __init__(
        self,
        kind: str,
        discover: tuple[str, ...] = (),
        entry_point_group: str | None = None,
        where: dict[str, str] | None = None,
    ) -> None:
        self.kind = kind
        self._discover = discover
        self.where = dict(where or {})
        self._group = entry_point_group or "hil." + kind.replace(" ", "_")
        self._entries: dict[str, Entry[T]] = {}
        self._loaded = False

    def register(
        self, name: str, summary: str = "", interfaces: tuple[str, ...] = ("voltage",)
    ) -> Callable[[T], T]:
        """Decorator: register ``factory`` under ``name`` (working on drives of ``interfaces``).

        Raises
        ------
        ValueError
            When ``name`` is taken by another factory.
        """

        def decorate(factory: T) -> T:
            known = self._entries.get(name)
            if known is not None and known.factory is not factory:
                raise ValueError(f"{self.kind} {name!r} is registered twice")
            doc = (getattr(factory, "__doc__", None) or "").strip().splitlines()
            self._entries[name] = Entry(name, factory, summary or (doc[0] if doc else ""), interfaces)
            return factory

        return decorate

    def unregister(self, name: str) -> None:
        """Remove ``name`` (a plug-in withdrawn, a test's temporary registration)."""
        self._entries.pop(name, None)

    def _load(self) -> None:
        if self._loaded:
            return
        self._loaded = True
        for package in self._discover:
            module = importlib.import_module(package)
            for info in pkgutil.iter_modules(module.__path__, package + "."):
                importlib.import_module(info.name)
        for point in importlib.metadata.entry_points(group=self._group):
            point.load()

    def _find(self, name: str) -> Entry[T] | None:
        """The entry of ``name``: from its module in :attr:`where`, else by discovery."""
        entry = self._entries.get(name)
        if entry is None and name in self.where:
            importlib.import_module(self.where[name])
            entry = self._entries.get(name)
        if entry is None:
            self._load()
            entry = self._entries.get(name)
        return entry

    def get(self, name: str) -> T:
        """The factory registered as ``name``.

        Raises
        ------
        UnknownNameError
            With the known names and the closest one.
        """
        entry = self._find(name)
        if entry is None:
            close = difflib.get_close_matches(name, self._entries, n=1, cutoff=0.5)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise UnknownNameError(f"unknown {self.kind} {name!r}{hint} (known: {', '.join(self.names())})")
        return entry.factory

    def check_interface(self, name: str, interface: str) -> None:
        """Refuse ``name`` on a drive of ``interface`` it does not declare.

        Raises
        ------
        UnknownNameError
            No implementation of that name.
        ValueError
            One line: what it works on.
        """
        self.get(name)
        supported = self._entries[name].interfaces
        if interface not in supported:
            raise ValueError(
                f"{self.kind} {name!r} works on {' or '.join(supported)} drives, and this drive "
                f"takes {interface}"
            )

    def names(self) -> tuple[str, ...]:
        """The registered names, in registration order."""
        self._load()
        return tuple(self._entries)

    def entries(self) -> Iterator[Entry[T]]:
        self._load()
        return iter(tuple(self._entries.values()))

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and self._find(name) is not None


def registry_at(location: str) -> Registry[Any]:
    """The registry at ``"module:NAME"``, imported now: for those who name a registry before
    they need it (the command line's choices, ``hil list``)."""
    module, _, name = location.partition(":")
    found = getattr(importlib.import_module(module), name)
    if not isinstance(found, Registry):
        raise TypeError(f"{location} is not a registry")
    return found

"""Typed, checked access to a parsed TOML table, so every config error names file and key."""

from __future__ import annotations

import difflib
import math
import tomllib
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """Bad input: a config, a scenario or a data file. Printed as one line, exit status 2."""


def load_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file, turning every failure into a :class:`ConfigError`."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


class Table:
    """One TOML table being read; :meth:`done` rejects keys nobody asked for.

    Parameters
    ----------
    data : the parsed table.
    file : where it came from, for messages.
    path : its dotted name inside the file (``""`` for the top level).
    """

    def __init__(self, data: Any, file: Path | str, path: str = "") -> None:
        self.file = file
        self.path = path
        if not isinstance(data, dict):
            raise self.error(path or "(top level)", "must be a table")
        self.data = data
        self._seen: set[str] = set()

    def key_name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(f"{self.file}: {key}: {message}")

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = None) -> Any:
        self._seen.add(key)
        return self.data.get(key, default)

    def table(self, key: str) -> Table:
        """A sub-table (empty when absent)."""
        return Table(self.raw(key, {}), self.file, self.key_name(key))

    def tables(self, key: str) -> list[Table]:
        """An array of tables (``[[key]]``), empty when absent."""
        value = self.raw(key, [])
        if not isinstance(value, list):
            raise self.error(self.key_name(key), "must be an array of tables ([[...]])")
        return [Table(v, self.file, f"{self.key_name(key)}[{n}]") for n, v in enumerate(value)]

    def number(
        self,
        key: str,
        default: float | None = None,
        *,
        positive: bool = False,
        nonnegative: bool = False,
        symbols: dict[str, float] | None = None,
    ) -> float:
        """A finite real number; with ``symbols``, also a symbol name or ``"1/name"``."""
        value = self.raw(key, default)
        name = self.key_name(key)
        if value is None:
            raise self.error(name, "is required")
        number = self._to_number(name, value, symbols)
        if positive and not number > 0.0:
            raise self.error(name, f"must be positive, got {number:g}")
        if nonnegative and not number >= 0.0:
            raise self.error(name, f"must not be negative, got {number:g}")
        return number

    def _to_number(self, name: str, value: Any, symbols: dict[str, float] | None) -> float:
        if isinstance(value, str) and symbols is not None:
            inverse = value.replace(" ", "").startswith("1/")
            symbol = value.replace(" ", "")[2:] if inverse else value.strip()
            if symbol not in symbols:
                raise self.error(
                    name, f"unknown symbol {value!r} (use a number, a plant symbol or '1/symbol')"
                )
            return 1.0 / symbols[symbol] if inverse else symbols[symbol]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(name, f"must be a number, got {type(value).__name__} {value!r}")
        if not math.isfinite(value):
            raise self.error(name, f"must be finite, got {value}")
        return float(value)

    def numbers(
        self,
        key: str,
        default: list[float] | None = None,
        *,
        length: int | None = None,
        symbols: dict[str, float] | None = None,
    ) -> list[float]:
        """A list of numbers (of ``length`` when given)."""
        value = self.raw(key, default)
        name = self.key_name(key)
        if value is None:
            raise self.error(name, "is required")
        if not isinstance(value, list):
            raise self.error(name, f"must be a list of numbers, got {value!r}")
        if length is not None and len(value) != length:
            raise self.error(name, f"must have {length} entries, got {len(value)}")
        return [self._to_number(f"{name}[{n}]", v, symbols) for n, v in enumerate(value)]

    def matrix(self, key: str, n: int, symbols: dict[str, float] | None = None) -> list[list[float]]:
        """An ``n x n`` matrix given as rows, or as its diagonal (a list of ``n``)."""
        value = self.raw(key)
        name = self.key_name(key)
        if isinstance(value, list) and len(value) == n and all(not isinstance(v, list) for v in value):
            diag = self.numbers(key, length=n, symbols=symbols)
            return [[diag[r] if r == c else 0.0 for c in range(n)] for r in range(n)]
        if not isinstance(value, list) or len(value) != n or not all(isinstance(r, list) for r in value):
            raise self.error(name, f"must be {n} rows of {n} numbers, or a diagonal of {n}")
        rows = []
        for r, row in enumerate(value):
            if len(row) != n:
                raise self.error(f"{name}[{r}]", f"must have {n} entries, got {len(row)}")
            rows.append([self._to_number(f"{name}[{r}][{c}]", v, symbols) for c, v in enumerate(row)])
        return rows

    def string(self, key: str, default: str | None = None, choices: tuple[str, ...] = ()) -> str:
        value = self.raw(key, default)
        name = self.key_name(key)
        if not isinstance(value, str):
            raise self.error(name, f"must be a string, got {value!r}")
        if choices and value not in choices:
            raise self.error(name, f"must be one of {', '.join(choices)}; got {value!r}")
        return value

    def integer(self, key: str, default: int | None = None, *, minimum: int = 0) -> int:
        value = self.raw(key, default)
        name = self.key_name(key)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"must be an integer, got {value!r}")
        if value < minimum:
            raise self.error(name, f"must be at least {minimum}, got {value}")
        return value

    def boolean(self, key: str, default: bool) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise self.error(self.key_name(key), f"must be true or false, got {value!r}")
        return value

    def done(self) -> None:
        """Reject every key that was not read: a misspelt key must not be silently ignored."""
        for key in self.data:
            if key not in self._seen:
                known = sorted(self._seen)
                close = difflib.get_close_matches(key, known, n=1, cutoff=0.5) or [
                    k for k in known if key.lower().startswith(k.lower())
                ]
                hint = f"; did you mean {close[0]!r}?" if close else f" (known: {', '.join(known)})"
                raise self.error(self.key_name(key), f"unknown key{hint}")


def resolve_packaged(name_or_path: str, folder: Path, what: str) -> Path:
    """A packaged ``what`` by name (a ``.toml`` in ``folder``) or an existing ``.toml`` path."""
    path = Path(name_or_path)
    if path.suffix == ".toml" and path.exists():
        return path
    candidate = folder / f"{name_or_path}.toml"
    if candidate.is_file():
        return candidate
    known = ", ".join(sorted(p.stem for p in folder.glob("*.toml")))
    raise ConfigError(f"{name_or_path}: unknown {what} (known: {known}; or give a path to a .toml file)")

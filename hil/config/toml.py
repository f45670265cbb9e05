"""Reading TOML files into validated dataclasses, with one-line errors that name file and key.

The schema is the dataclasses themselves (each field declares its type, unit, default and
bounds, :mod:`drivers.units`); pydantic validates a TOML table against them. This module
turns pydantic's errors into the bench's one line, ``FILE: KEY: MESSAGE``, with a
did-you-mean for a misspelt key.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar, cast

from pydantic import Field, TypeAdapter, ValidationError

from drivers.registry import Registry, UnknownNameError
from drivers.units import FieldError
from hil.config.errors import ConfigError
from hil.stop_signals import stops_after

T = TypeVar("T")


def load_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file, turning every failure into a :class:`ConfigError`.

    Raises
    ------
    ConfigError
        No such file, unreadable, or not TOML.
    """
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a TOML file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


_ADAPTERS: dict[type, TypeAdapter[Any]] = {}


def _adapter(cls: type) -> TypeAdapter[Any]:
    """One pydantic adapter per dataclass (building one costs milliseconds)."""
    adapter = _ADAPTERS.get(cls)
    if adapter is None:
        adapter = _ADAPTERS[cls] = TypeAdapter(cls)
    return adapter


def validate(
    schema: type[T],
    data: Any,
    file: Path | str,
    prefix: str = "",
    context: Mapping[str, Any] | None = None,
) -> T:
    """``data`` (a TOML table) as an instance of the dataclass ``schema``.

    Parameters
    ----------
    schema : type
        A dataclass whose fields are the table's keys.
    data : Any
        The parsed table.
    file : Path or str
        Where it came from, for the message.
    prefix : str
        The table's dotted name in the file (``"plant"``), for the message.
    context : Mapping, optional
        Passed to field validators (the plant's symbols, for weights).

    Raises
    ------
    ConfigError
        ``FILE: KEY: MESSAGE`` for the first problem.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{file}: {prefix or '(top level)'}: must be a table")
    try:
        with stops_after():  # (pydantic-core swallows a Ctrl-C raised inside its callbacks)
            return cast(T, _adapter(schema).validate_python(data, context=dict(context or {})))
    except ValidationError as exc:
        raise ConfigError(describe(exc, schema, file, prefix)) from None


def key_path(prefix: str, loc: tuple[int | str, ...]) -> str:
    """``("moves", 0, "tf")`` under ``prefix`` -> ``prefix.moves[0].tf``."""
    name = prefix
    for part in loc:
        if isinstance(part, str) and ("-" in part or "[" in part):
            continue  # pydantic's tag of a union's branch ("constrained-float"), not a key
        if isinstance(part, int):
            name += f"[{part}]"
        else:
            name = f"{name}.{part}" if name else str(part)
    return name


#: pydantic's errors for a value of the wrong kind (a table where a list was expected, ...).
_WRONG_KIND = ("tuple_type", "list_type", "dict_type", "dataclass_type", "dataclass_args_type", "model_type")


def describe(exc: ValidationError, cls: type, file: Path | str, prefix: str = "") -> str:
    """The first error of ``exc`` as one line, ``FILE: KEY: MESSAGE``."""
    errors = exc.errors(include_url=False)
    err = errors[0]
    if err["type"] in _WRONG_KIND:
        # A union (a list or a {start, stop, num} table): the branch that took the value
        # errs deeper; name its problem, not the other branch's "must be a list".
        at = tuple(err["loc"])[:-1]  # (its last part is the branch's tag)
        deeper = [e for e in errors[1:] if len(e["loc"]) > len(at) + 1 and tuple(e["loc"])[: len(at)] == at]
        if deeper:
            err = {**deeper[0], "loc": (*at, *tuple(deeper[0]["loc"])[len(at) + 1 :])}  # (less the tag)
    loc = tuple(err["loc"])
    if err["type"] == "missing" and loc and isinstance(loc[-1], int) and isinstance(err.get("input"), list):
        # A fixed-length list one short: name the list, not its missing entry.
        return (
            f"{file}: {key_path(prefix, loc[:-1])}: must have {loc[-1] + 1} entries, got {len(err['input'])}"
        )
    cause = (err.get("ctx") or {}).get("error")
    if isinstance(cause, FieldError):
        return f"{file}: {key_path(prefix, (*loc, cause.key))}: {cause}"
    return f"{file}: {key_path(prefix, loc) or '(top level)'}: {_message(err, cls, loc)}"


def _message(err: Any, cls: type, loc: tuple[int | str, ...]) -> str:
    kind, value, ctx = err["type"], err.get("input"), err.get("ctx") or {}
    shown = f"{type(value).__name__} {value!r}"
    if kind in ("unexpected_keyword_argument", "extra_forbidden"):
        known = _fields_at(cls, loc[:-1])
        close = difflib.get_close_matches(str(loc[-1]), known, n=1, cutoff=0.5) or [
            k for k in known if str(loc[-1]).lower().startswith(k.lower())
        ]
        return (
            f"unknown key; did you mean {close[0]!r}?"
            if close
            else f"unknown key (known: {', '.join(known)})"
        )
    if kind in ("missing", "missing_argument"):
        return "is required"
    if kind == "greater_than":
        return (
            f"must be positive, got {value:g}"
            if ctx.get("gt") == 0
            else f"must exceed {ctx['gt']}, got {value}"
        )
    if kind == "greater_than_equal":
        return (
            f"must not be negative, got {value:g}"
            if ctx.get("ge") == 0
            else f"must be at least {ctx['ge']}, got {value}"
        )
    if kind == "less_than_equal":
        return f"must be at most {ctx['le']:g}, got {value}"
    if kind in ("float_type", "float_parsing"):
        return f"must be a number, got {shown}"
    if kind == "finite_number":
        return f"must be finite, got {value}"
    if kind in ("int_type", "int_from_float", "int_parsing"):
        return f"must be an integer, got {value!r}"
    if kind == "bool_type":
        return f"must be true or false, got {value!r}"
    if kind == "string_type":
        return f"must be a string, got {value!r}"
    if kind == "literal_error":
        return f"must be one of {ctx.get('expected', '')}; got {value!r}"
    if kind in ("too_short", "too_long"):
        wanted = ctx.get("min_length", ctx.get("max_length"))
        return f"must have {wanted} entries, got {ctx.get('actual_length')}"
    if kind in ("tuple_type", "list_type"):
        return f"must be a list, got {value!r}"
    if kind in ("dataclass_type", "dict_type", "dataclass_args_type", "model_type"):
        return f"must be a table, got {value!r}"
    if kind == "value_error":
        return str(ctx.get("error", err["msg"]))
    return str(err["msg"])


def _fields_at(cls: Any, loc: tuple[int | str, ...]) -> list[str]:
    """The field names of the dataclass found at ``loc`` inside ``cls``."""
    for part in loc:
        cls = _dataclass_in(_hints(cls).get(str(part)) if isinstance(part, str) else cls)
        if cls is None:
            return []
    return [f.name for f in dataclasses.fields(cls)] if dataclasses.is_dataclass(cls) else []


def _hints(cls: Any) -> dict[str, Any]:
    return typing.get_type_hints(cls) if dataclasses.is_dataclass(cls) else {}


def _dataclass_in(tp: Any) -> Any:
    """The dataclass inside ``tp`` (``X``, ``X | None``, ``tuple[X, ...]``), or ``None``."""
    if tp is None:
        return None
    if dataclasses.is_dataclass(tp):
        return tp
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType, tuple, list):
        for arg in typing.get_args(tp):
            found = _dataclass_in(arg)
            if found is not None:
                return found
    return None


def resolve_packaged(name_or_path: str, folder: Path, what: str) -> Path:
    """A packaged ``what`` by name (a ``.toml`` in ``folder``) or an existing ``.toml`` path.

    Raises
    ------
    ConfigError
        Neither a packaged name nor a file.
    """
    path = Path(name_or_path)
    if path.suffix == ".toml" and path.exists():
        return path
    candidate = folder / f"{name_or_path}.toml"
    if candidate.is_file():
        return candidate
    if path.suffix == ".toml" or len(path.parts) > 1:  # meant as a path, not a name
        raise ConfigError(f"{name_or_path}: no such file")
    known = ", ".join(sorted(p.stem for p in folder.glob("*.toml")))
    raise ConfigError(f"{name_or_path}: unknown {what} (known: {known}; or give a path to a .toml file)")


def notes(data: Mapping[str, Any], file: Path | str) -> tuple[str, ...]:
    """A file's ``notes`` (a list of strings: what it changed and why)."""
    return validate(_Notes, {"notes": data.get("notes", [])}, file).notes


@dataclasses.dataclass(frozen=True)
class _Notes:
    notes: tuple[typing.Annotated[str, Field(strict=True)], ...] = ()


def unknown_key(file: Path | str, where: str, key: str, known: tuple[str, ...]) -> ConfigError:
    """The one-line error of a key that is none of ``known``, with a did-you-mean."""
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.5)
    hint = f"; did you mean {close[0]!r}?" if close else f" (known: {', '.join(known)})"
    return ConfigError(f"{file}: {key_path(where, (key,))}: unknown key{hint}")


def kind_table(
    table: Any, file: Path | str, where: str, registry: Registry[Any], common: tuple[str, ...]
) -> tuple[str, Any, tuple[str, ...]]:
    """A table of a registered kind (``[[faults]]``, ``[[assessments]]``): its ``kind``, the
    kind's spec from ``registry`` and the names of the kind's own keys (its ``Params``); every
    key is one of ``common`` or the kind's.

    Raises
    ------
    ConfigError
        Not a table, no or an unknown ``kind``, an unknown key.
    """
    if not isinstance(table, dict):
        raise ConfigError(f"{file}: {where}: must be a table")
    kind = table.get("kind")
    if not isinstance(kind, str):
        raise ConfigError(f"{file}: {where}.kind: is required (one of {', '.join(registry.names())})")
    try:
        spec = registry.get(kind)
    except UnknownNameError as exc:
        raise ConfigError(f"{file}: {where}.kind: {exc}") from None
    own = tuple(f.name for f in dataclasses.fields(spec.Params))
    for key in table:
        if key not in common and key not in own:
            raise unknown_key(file, where, key, (*common, *own))
    return kind, spec, own

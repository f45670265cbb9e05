"""Declaring a configuration key once: its type, unit, default and bounds, on the dataclass field.

The configuration dataclasses (``PlantParams``, ``Limits``, ``SensorConfig``, ``[safety]``,
...) are validated by pydantic (:mod:`hil.config.toml`) straight from the TOML tables, so each
key is written exactly once::

    M: Annotated[float, quantity("kg", gt=0)] = 0.25

Numbers are strict (a TOML string or boolean is not a number) and finite. Checks that involve
several keys raise :class:`FieldError` in ``__post_init__``, naming the key to blame.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field

#: pydantic configuration of every configuration dataclass: a misspelt key is an error.
FORBID_EXTRA: dict[str, Any] = {"extra": "forbid"}


#: The longest text of a record (a serial, a name): what every file and report holds of it.
TEXT_MAX = 200


def text_problem(value: str) -> str | None:
    """Why ``value`` cannot be a record's text (a DUT serial, an operator, a station name), or
    ``None``: longer than :data:`TEXT_MAX`, a control character (raw in a JUnit file, it no
    longer parses), or bytes that were not UTF-8 (a lone surrogate from the command line)."""
    if len(value) > TEXT_MAX:
        return f"{len(value):,} characters, at most {TEXT_MAX}"
    for c in value:
        if 0xDC80 <= ord(c) <= 0xDCFF:
            return "not UTF-8"
        if ord(c) < 0x20 or 0x7F <= ord(c) < 0xA0:
            return f"a control character ({ord(c):#04x})"
    return None


def quantity(
    unit: str,
    *,
    gt: float | None = None,
    ge: float | None = None,
    le: float | None = None,
) -> Any:
    """A finite, strictly typed number in ``unit`` with optional bounds (a pydantic ``Field``).

    Parameters
    ----------
    unit : str
        The SI unit, for the schema and messages (``"kg"``, ``"V"``, ``"1"`` for none).
    gt, ge, le : float, optional
        Exclusive lower, inclusive lower and inclusive upper bound.
    """
    return Field(gt=gt, ge=ge, le=le, strict=True, allow_inf_nan=False, json_schema_extra={"unit": unit})


def count(*, ge: int = 0, le: int | None = None) -> Any:
    """A strictly typed integer of at least ``ge`` (and at most ``le``)."""
    return Field(ge=ge, le=le, strict=True)


class FieldError(ValueError):
    """A value that its own bounds allow but the rest of its table does not.

    Parameters
    ----------
    key : str
        The key to name in the message (relative to the table).
    message : str
        What is wrong.
    """

    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key = key

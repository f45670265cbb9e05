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

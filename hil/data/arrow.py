"""Arrow columns built from their buffers, and Parquet files read, without pandas.

pyarrow's ``pa.array`` (and so ``Table.from_pylist``) imports pandas to ask whether what it is
given is a pandas object, and ``pq.read_table`` imports ``pyarrow.dataset``, which imports
pandas: 0.2 s of every process that builds or reads a table that way (a sweep's), and pandas is
used nowhere else here. These build the same columns from numpy buffers, and read a file
with ``pq.ParquetFile``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def float_column(values: np.ndarray) -> pa.Array:
    """``values`` as a float64 column, NaN as null (an empty cell in a CSV)."""
    data = np.ascontiguousarray(values, dtype=np.float64)
    valid = np.packbits(~np.isnan(data), bitorder="little")
    return pa.Array.from_buffers(pa.float64(), len(data), [pa.py_buffer(valid), pa.py_buffer(data)])


def _validity(present: np.ndarray) -> pa.Buffer | None:
    return None if present.all() else pa.py_buffer(np.packbits(present, bitorder="little"))


def python_column(values: list[Any]) -> pa.Array:
    """``pa.array(values)`` for a column of Python (or numpy) scalars: bools, integers, numbers
    (NaN stays NaN), strings, ``None`` as null. Any other column (lists, mixed kinds, integers
    past int64) is ``pa.array``'s, pandas and all."""
    n = len(values)
    present = np.array([v is not None for v in values], dtype=bool)
    kinds = {_kind(v) for v in values if v is not None}
    validity = _validity(present)
    if not kinds:
        return pa.nulls(n)
    if kinds == {"bool"}:
        bits = np.packbits(np.array([bool(v) for v in values], dtype=bool), bitorder="little")
        return pa.Array.from_buffers(pa.bool_(), n, [validity, pa.py_buffer(bits)])
    if kinds <= {"int", "float"}:
        dtype, kind = (np.int64, pa.int64()) if kinds == {"int"} else (np.float64, pa.float64())
        try:
            data = np.array([0 if v is None else v for v in values], dtype=dtype)
        except OverflowError:
            return pa.array(values)
        return pa.Array.from_buffers(kind, n, [validity, pa.py_buffer(data)])
    if kinds == {"str"}:
        encoded = [b"" if v is None else v.encode() for v in values]
        offsets = np.zeros(n + 1, dtype=np.int64)
        np.cumsum([len(e) for e in encoded], out=offsets[1:])
        if offsets[-1] >= 2**31:
            return pa.array(values)  # (a large_string column)
        data = pa.py_buffer(b"".join(encoded))
        return pa.Array.from_buffers(pa.string(), n, [validity, pa.py_buffer(offsets.astype(np.int32)), data])
    return pa.array(values)


def _kind(value: Any) -> str:
    if isinstance(value, bool | np.bool_):
        return "bool"
    if isinstance(value, int | np.integer):
        return "int"
    if isinstance(value, float | np.floating):
        return "float"
    return "str" if isinstance(value, str) else "other"


def rows_table(rows: list[dict[str, Any]]) -> pa.Table:
    """``pa.Table.from_pylist(rows)``: the first row's keys are the columns, in its order, and a
    row without one is null there; each column by :func:`python_column`."""
    names = list(rows[0]) if rows else []
    columns = [python_column([row.get(name) for row in rows]) for name in names]
    return pa.Table.from_arrays(columns, names=names)


def read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    """``pq.read_table(path, columns=columns)`` of one file."""
    with pq.ParquetFile(path) as file:
        return file.read(columns=columns)

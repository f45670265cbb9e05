"""CSV with a header of column names (``trace.csv`` among them), read by pyarrow; empty cells are NaN."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv

from hil.config.toml import ConfigError
from hil.data.readers import READERS, Table


@READERS.register(".csv", "CSV with named columns")
def read_csv(path: Path) -> Table:
    """Columns of a CSV file as float arrays."""
    try:
        table = pa_csv.read_csv(path, convert_options=pa_csv.ConvertOptions(strings_can_be_null=True))
    except pa.ArrowInvalid as exc:
        detail = str(exc).splitlines()[0]
        if "columns" in detail:
            raise ConfigError(f"{path}: cannot read: rows of different lengths ({detail})") from None
        raise ConfigError(f"{path}: cannot read: {detail}") from None
    out = {}
    for name, column in zip(table.column_names, table.columns, strict=True):
        try:
            values = column.cast(pa.float64())
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            raise ConfigError(f"{path}: cannot read: column {name!r} is not numeric") from None
        out[name.strip()] = _floats(values)
    return out


def _floats(column: pa.ChunkedArray) -> np.ndarray:
    """A float64 column as an array, a null (an empty cell) as NaN, read from its buffers:
    pyarrow's ``to_numpy`` imports pandas (0.2 s of every command that reads a CSV) to do it."""
    parts = []
    for chunk in column.chunks:
        if not len(chunk):
            continue  # (its buffers may be absent)
        start, end = chunk.offset, chunk.offset + len(chunk)
        validity, data = chunk.buffers()[:2]
        values = np.frombuffer(data, dtype=np.float64, count=end)[start:]
        if chunk.null_count:
            valid = np.unpackbits(np.frombuffer(validity, dtype=np.uint8), count=end, bitorder="little")
            values = np.where(valid[start:].astype(bool), values, np.nan)
        parts.append(values)
    return np.concatenate(parts) if parts else np.empty(0)

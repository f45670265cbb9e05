"""A run folder of this toolkit: its ``trace.csv``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.data.readers import READERS, Table
from hil.data.readers.csv import read_csv


@READERS.register("folder", "a run folder of this toolkit (its trace.csv)")
def read_run_folder(path: Path) -> Table:
    """``trace.csv`` of a run, less its final row (the stop: 0 V, no measurement)."""
    table = read_csv(path / "trace.csv")
    if len(table["t"]) > 1 and np.isnan(table["x_meas"][-1]):
        table = {k: v[:-1] for k, v in table.items()}
    return table

"""MATLAB ``.mat`` files (scipy), as the EMPS benchmark ships."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.data.readers import READERS, Table


@READERS.register(".mat", "MATLAB .mat: arrays as columns, 1x1 values as scalars")
def read_mat(path: Path) -> Table:
    """Numeric arrays of a .mat file as columns; 1x1 values under ``__scalars__``."""
    import scipy.io

    raw = scipy.io.loadmat(path)
    table: dict = {"__scalars__": {}}  # a scalar parameter (a gain) may be named in the experiment
    for name, value in raw.items():
        if name.startswith("__") or not isinstance(value, np.ndarray) or value.dtype.kind not in "fiu":
            continue
        if value.size == 1:
            table["__scalars__"][name] = float(value.item())
        else:
            table[name] = value.astype(float).ravel()
    return table

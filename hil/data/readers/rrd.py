"""A rerun recording of this toolkit (``run.rrd``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.config.toml import ConfigError
from hil.data.readers import READERS, Table
from hil.data.recording import read_rrd


@READERS.register(".rrd", "a rerun recording of this toolkit")
def read_recording(path: Path) -> Table:
    """Series of a recording on the time of ``/control/u`` (the command grid); ``time`` column."""
    series = read_rrd(path)
    if "/control/u" not in series:
        raise ConfigError(f"{path}: the recording has no /control/u")
    t = series["/control/u"][0]
    table = {"time": t}
    for entity, (te, v) in series.items():
        table[entity] = np.interp(t, te, v) if len(te) > 1 else np.full_like(t, np.nan)
    return table

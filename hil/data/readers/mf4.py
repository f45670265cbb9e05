"""MF4 (ASAM MDF 4) files, read by asammdf: a run's ``trace.mf4`` (its channels by name, ``t``
the time) or ASAM bus logging (``can.mf4``: decoded with the bench's signal map, as a CAN log)."""

from __future__ import annotations

import gc
import sys
from pathlib import Path
from typing import Any

import numpy as np

from hil.config import load_bench
from hil.config.toml import ConfigError
from hil.data.readers import READERS, Table
from hil.data.readers.can_log import decode_can_log


def _open(path: Path) -> Any:
    from asammdf import MDF

    # A file that starts as MDF and breaks later leaves asammdf a half-made MDF4 whose __del__
    # fails again ("Exception ignored in MDF4.__del__", a traceback after the one line): it is
    # collected, quietly, before this returns.
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _unraisable: None
    try:
        try:
            return MDF(str(path))
        except Exception as exc:  # asammdf raises many kinds for a file that is not MDF
            why = " ".join(str(exc).split())
        gc.collect()
    finally:
        sys.unraisablehook = hook
    raise ConfigError(f"{path}: not an MF4 file asammdf reads: {why}")


def is_bus_logging(path: Path) -> bool:
    """Whether ``path`` holds ASAM CAN bus logging (``CAN_DataFrame``) rather than signals.

    Raises
    ------
    ConfigError
        Not an MF4 file.
    """
    mdf = _open(path)
    try:
        return any(ch.name == "CAN_DataFrame" for group in mdf.groups for ch in group.channels)
    finally:
        mdf.close()


@READERS.register(".mf4", "MF4 (ASAM MDF 4): channels by name, or CAN bus logging (asammdf)")
def read_mf4(path: Path) -> Table:
    """Channels of an MF4 file as float arrays; a bus log's frames as :func:`decode_can_log`."""
    if is_bus_logging(path):
        return decode_can_log(path, load_bench().can)
    mdf = _open(path)
    try:
        names = {ch.name for group in mdf.groups for ch in group.channels}
        out: Table = {}
        for name in sorted(names):
            if name in ("time", "t") or name in out:
                continue
            signal = mdf.get(name)
            if signal.samples.dtype.kind not in "fiub":
                continue
            out[name] = np.asarray(signal.samples, dtype=float)
            out.setdefault("t", np.asarray(signal.timestamps, dtype=float))
        if not out:
            raise ConfigError(f"{path}: no numeric channels")
        return out
    finally:
        mdf.close()

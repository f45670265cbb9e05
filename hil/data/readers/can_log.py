"""python-can logs (``.asc``, ``.blf``) of the drive's frames, decoded with the bench's signal map."""

from __future__ import annotations

import math
from pathlib import Path

import can
import numpy as np

from drivers.can_protocol import CanConfig, decode, signal_map_of
from drivers.python_can import mf4_module
from hil.config import load_bench
from hil.config.toml import ConfigError
from hil.data.readers import READERS, Table


@READERS.register(".asc", "a python-can log (ASC), decoded with the bench's signal map")
@READERS.register(".blf", "a python-can log (BLF), decoded with the bench's signal map")
def read_can_log(path: Path) -> Table:
    """:func:`decode_can_log` with the frame IDs of the bench in force (``[can]``)."""
    return decode_can_log(path, load_bench().can)


def decode_can_log(path: Path, ids: CanConfig) -> Table:
    """Status frames (position, current) on their time stamps, each paired with the command
    that followed it (the one computed from it, applied until the next status). Columns
    ``time``, ``position``, ``current``, ``voltage_setpoint``; frame IDs and signals those of
    ``ids`` and its signal map."""
    smap = signal_map_of(ids)
    status, command = smap.status.message, smap.command.message
    command_id, status_id = ids.command_id, ids.status_id
    t: list[float] = []
    pos: list[float] = []
    cur: list[float] = []
    t_cmd: list[float] = []
    volts: list[float] = []
    # (python-can's MF4 reader from drivers.python_can: a bench process defers its import)
    log = mf4_module().MF4Reader(str(path)) if path.suffix == ".mf4" else can.LogReader(str(path))
    for msg in log:
        if smap.matches("command", msg, command_id) and len(msg.data) == command.length:
            t_cmd.append(msg.timestamp)
            volts.append(smap.command_of(decode(command, bytes(msg.data)))[0])
        elif smap.matches("status", msg, status_id) and len(msg.data) == status.length:
            position, current, *_ = smap.status_of(decode(status, bytes(msg.data)))
            t.append(msg.timestamp)
            pos.append(position)
            cur.append(math.nan if current is None else current)
    t_arr = np.asarray(t, dtype=float)
    if not volts:
        raise ConfigError(f"{path}: no command frames in the log")
    following = np.minimum(np.searchsorted(np.asarray(t_cmd), t_arr), len(volts) - 1)
    return {
        "time": t_arr - (t_arr[0] if t_arr.size else 0.0),
        "position": np.asarray(pos),
        "current": np.asarray(cur),
        "voltage_setpoint": np.asarray(volts)[following],
    }

"""python-can logs (``.asc``, ``.blf``) of the drive's frames, decoded with ``actuator.dbc``."""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np

from drivers.can_protocol import COMMAND, STATUS, CanConfig, database, decode
from hil.config import load_bench
from hil.config.toml import ConfigError
from hil.data.readers import READERS, Table


@READERS.register(".asc", "a python-can log (ASC), decoded with actuator.dbc")
@READERS.register(".blf", "a python-can log (BLF), decoded with actuator.dbc")
def read_can_log(path: Path) -> Table:
    """:func:`decode_can_log` with the frame IDs of the bench in force (``[can]``)."""
    return decode_can_log(path, load_bench().can)


def decode_can_log(path: Path, ids: CanConfig) -> Table:
    """Status frames (position, current) on their time stamps, each paired with the command
    that followed it (the one computed from it, applied until the next status). Columns
    ``time``, ``position``, ``current``, ``voltage_setpoint``; frame IDs those of ``ids``."""
    db = database()
    status, command = db.get_message_by_name(STATUS), db.get_message_by_name(COMMAND)
    t: list[float] = []
    pos: list[float] = []
    cur: list[float] = []
    t_cmd: list[float] = []
    volts: list[float] = []
    for msg in can.LogReader(str(path)):
        if msg.arbitration_id == ids.command_id and len(msg.data) == command.length:
            t_cmd.append(msg.timestamp)
            volts.append(decode(command, bytes(msg.data))["voltage_setpoint"])
        elif msg.arbitration_id == ids.status_id and len(msg.data) == status.length:
            values = decode(status, bytes(msg.data))
            t.append(msg.timestamp)
            pos.append(values["position"])
            cur.append(values["current"])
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

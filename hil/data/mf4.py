"""MF4 (ASAM MDF 4.10) files of a run, for CANoe, CANape, ControlDesk or MATLAB.

- ``trace.mf4``: every column of ``trace.csv`` as a channel with its unit and comment, on the
  period's time ``t``, written by asammdf; the resolved bench and scenario attached (embedded).
- ``can.mf4``: a bus run's frames as ASAM bus logging (``CAN_DataFrame``), written by
  python-can's MF4 writer from the run's ``can.asc`` once the run is over: at about 0.1 ms a
  frame the writer is too slow for the loop's own threads.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.data.trace import COLUMNS, INDEX

#: Unit and comment of each trace column (``u`` and ``u_demand``: V, or A for a current drive).
CHANNELS: dict[str, tuple[str, str]] = {
    "x": ("m", "true position (simulation only)"),
    "v": ("m/s", "true speed (simulation only)"),
    "i": ("A", "true current (simulation only)"),
    "u": ("V", "command applied, held until the next period"),
    "target": ("m", "the move's target"),
    "x_meas": ("m", "measured position"),
    "i_meas": ("A", "measured current"),
    "x_hat": ("m", "estimated position"),
    "v_hat": ("m/s", "estimated speed"),
    "i_hat": ("A", "estimated current"),
    "skipped": ("", "periods the loop skipped before this one"),
    "stale": ("", "1: the period's sample was not used"),
    "wall_time": ("s", "UNIX time the measurement was read"),
    "jitter_us": ("us", "lateness of the tick"),
    "step_us": ("us", "read to command"),
    "estimator_us": ("us", "estimator step"),
    "controller_us": ("us", "controller step"),
    "u_demand": ("V", "what the controller asked for, before the envelope"),
}


def write_trace_mf4(path: Path, table: np.ndarray, command_unit: str, attachments: dict[str, str]) -> None:
    """``table`` (rows of :data:`~hil.data.trace.COLUMNS`) as MDF 4.10 at ``path``, whole or not
    at all, with ``attachments`` (file name -> text) embedded.

    Raises
    ------
    OSError
        The file cannot be written.
    """
    from asammdf import MDF, Signal

    t = table[:, INDEX["t"]].astype(float)
    signals = []
    for name in COLUMNS:
        if name == "t":
            continue
        unit, comment = CHANNELS[name]
        if name in ("u", "u_demand"):
            unit = command_unit
        signals.append(Signal(table[:, INDEX[name]].astype(float), t, name=name, unit=unit, comment=comment))
    mdf = MDF(version="4.10")
    mdf.append(signals, comment="hil run: the control loop's periods")
    for file_name, text in attachments.items():
        mdf.attach(text.encode(), file_name=file_name, comment=file_name, embedded=True)
    tmp = path.with_name(path.name + ".tmp.mf4")
    try:
        mdf.save(tmp, overwrite=True)
        tmp.replace(path)
    finally:
        mdf.close()
        tmp.unlink(missing_ok=True)


def can_log_to_mf4(log: Path, path: Path) -> int:
    """The frames of the python-can log ``log`` as ASAM bus logging at ``path``, by python-can's
    own reader and MF4 writer; returns how many.

    Raises
    ------
    OSError
        A file cannot be read or written.
    """
    import can

    from drivers.python_can import mf4_module

    tmp = path.with_name(path.name + ".tmp.mf4")
    count = 0
    try:
        with can.LogReader(str(log)) as reader, mf4_module().MF4Writer(str(tmp)) as writer:
            for msg in reader:
                writer.on_message_received(msg)
                count += 1
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return count

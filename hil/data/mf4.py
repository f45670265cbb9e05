"""MF4 (ASAM MDF 4.10) files of a run, for CANoe, CANape, ControlDesk or MATLAB.

- ``trace.mf4``: every column of ``trace.csv`` as a channel with its unit and comment, on the
  period's time ``t``, written by asammdf; the resolved bench and scenario attached (embedded).
- ``can.mf4``: a bus run's frames as ASAM bus logging (``CAN_DataFrame``), written by
  python-can's MF4 writer from the run's ``can.asc`` once the run is over: at about 0.1 ms a
  frame the writer is too slow for the loop's own threads.

Both headers start at an absolute time and both time axes at 0 from there: ``trace.mf4`` at
the first period's wall time, ``can.mf4`` at its first frame's; so the two line up in any MDF
tool by ``header.start_time + t``. (python-can's writer takes absolute stamps and starts its
header when it is created: fed the ASC's relative stamps, a file written after the run had
its frames at -1.8e9 s.) Each header names the DUT, the station and the operator.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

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


@dataclass(frozen=True)
class Mf4Header:
    """What an MF4 file's header says of its run: who measured what, where.

    Attributes
    ----------
    author : str
        The operator.
    project : str
        The scenario.
    subject : str
        The device under test (serial, part, firmware).
    comment : str
        The station and anything else.
    """

    author: str = ""
    project: str = ""
    subject: str = ""
    comment: str = ""

    def apply(self, mdf: Any, start: float) -> None:
        """Set ``mdf``'s header: these fields, and its start at ``start`` (UNIX time, s)."""
        header = mdf.header
        header.start_time = datetime.fromtimestamp(start, tz=UTC)
        header.comment = self.comment  # (first: asammdf's comment holds the fields below too)
        header.author, header.project, header.subject = self.author, self.project, self.subject


def write_trace_mf4(
    path: Path,
    table: np.ndarray,
    command_unit: str,
    attachments: dict[str, str],
    header: Mf4Header | None = None,
) -> None:
    """``table`` (rows of :data:`~hil.data.trace.COLUMNS`) as MDF 4.10 at ``path``, whole or not
    at all, with ``attachments`` (file name -> text) embedded; the header starts at the first
    row's wall time.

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
    walls = table[:, INDEX["wall_time"]]
    start = float(walls[0]) if len(walls) and np.isfinite(walls[0]) else float(np.nan)
    (header or Mf4Header()).apply(mdf, start if np.isfinite(start) else datetime.now(UTC).timestamp())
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


def can_log_to_mf4(log: Path, path: Path, header: Mf4Header | None = None) -> int:
    """The frames of the python-can log ``log`` as ASAM bus logging at ``path``, by python-can's
    own reader and MF4 writer; returns how many. The header starts at the first frame's
    absolute time (the ASC read with absolute stamps), the frames' time from 0.

    Raises
    ------
    OSError
        A file cannot be read or written.
    """
    import can

    from drivers.python_can import mf4_module

    tmp = path.with_name(path.name + ".tmp.mf4")
    count = 0
    # (absolute stamps: the writer subtracts its start from each)
    reader = (
        can.ASCReader(str(log), relative_timestamp=False) if log.suffix == ".asc" else can.LogReader(str(log))
    )
    try:
        with reader, mf4_module().MF4Writer(str(tmp)) as writer:
            for msg in reader:
                if not count:  # the measurement starts with its first frame (python-can's own fields)
                    writer._start_time = writer.last_timestamp = msg.timestamp
                    (header or Mf4Header()).apply(writer._mdf, msg.timestamp)
                writer.on_message_received(msg)
                count += 1
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return count

"""The bench side of a CAN-connected drive, behind the same ``Drive`` protocol as the simulator.

Commands go out once per control period (``command``); status frames are consumed as they
arrive by a python-can ``Notifier`` in its own thread, never by a blocking receive in the
loop. ``read`` returns the latest valid status and its age; a status older than
``status_timeout`` stops the run (:class:`~drivers.base.DriveError`). Every frame sent and
received is logged to an ``.asc`` file, decodable with ``actuator.dbc``.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers.base import DriveError, Measurement, TimeSource
from drivers.can_protocol import STATUS, CanConfig, Receiver, encode_command, faults_of, open_bus

_FIRST_STATUS_WAIT = 2.0  # s to wait for the drive's first status on open


class CanDrive:
    """A drive on a python-can bus speaking ``actuator.dbc``.

    Parameters
    ----------
    config : the ``[can]`` settings.
    now : the loop's clock (s); measurement times are reported on it.
    log_path : where to write the CAN log (``.asc`` or ``.blf``); ``None`` for none.
    """

    name = "can"

    def __init__(self, config: CanConfig, now: TimeSource, log_path: Path | None = None) -> None:
        self.config = config
        self._now = now
        self._log_path = log_path
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._writer: can.Listener | None = None
        self._log_lock = threading.Lock()
        self._receiver = Receiver(STATUS, config.status_id)
        self._latest: tuple[float, dict[str, float]] | None = None  # (monotonic t_rx, values)
        self._enable = False
        self._clear_faults = True  # the first commands clear what a previous run latched
        self._counter = 0
        self._sent_at = np.full(256, np.nan)  # monotonic send time by command counter
        self._latencies: list[float] = []
        self._last_rx: float | None = None
        self.frames_sent = 0
        self.frames_received = 0
        self.late_status = 0
        self.status_gap_max = 0.0  # s, the longest time between two valid status frames
        self.bus_errors: list[str] = []

    # Drive protocol --------------------------------------------------------------------
    def open(self) -> None:
        try:
            self._bus = open_bus(self.config)
        except can.CanError as exc:
            raise DriveError(str(exc)) from None
        listeners: list[Any] = [self._on_message]
        if self._log_path is not None:
            self._writer = can.Logger(str(self._log_path))
        self._notifier = can.Notifier(self._bus, listeners, timeout=0.005)
        deadline = time.monotonic() + _FIRST_STATUS_WAIT
        while self._latest is None and time.monotonic() < deadline:
            self.command(0.0)  # disabled commands keep the drive's watchdog fed while we wait
            time.sleep(self.config.status_period)
        if self._latest is None:
            raise DriveError(f"no status from the drive on {self.config.bus} within {_FIRST_STATUS_WAIT:g} s")

    def close(self) -> None:
        if self._notifier is not None:
            self._notifier.stop()
            self._notifier = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
        if self._writer is not None:
            with self._log_lock:
                self._writer.stop()
            self._writer = None

    def enable(self) -> None:
        self._enable = True

    def disable(self) -> None:
        self._enable = False
        self.command(0.0)

    def command(self, voltage: float) -> None:
        if self._bus is None:
            raise DriveError("the CAN drive is not open")
        self._counter = (self._counter + 1) % 256
        msg = encode_command(
            self.config, voltage if self._enable else 0.0, self._enable, self._clear_faults, self._counter
        )
        self._clear_faults = False
        try:
            self._bus.send(msg)
        except can.CanError as exc:
            self.bus_errors.append(str(exc))
            raise DriveError(f"bus error sending a command: {exc}") from None
        self._sent_at[self._counter] = time.monotonic()
        self.frames_sent += 1
        self._log(msg, rx=False)

    def read(self) -> Measurement:
        latest = self._latest
        if latest is None:
            raise DriveError("no status from the drive")
        t_rx, values = latest
        age = time.monotonic() - t_rx
        if age > self.config.status_timeout:
            raise DriveError(f"status timeout: no valid status from the drive for {age * 1e3:.1f} ms")
        return Measurement(
            t=self._now() - age,
            position=values["position"],
            current=values["current"],
            faults=faults_of(values),
            age=age,
        )

    # Notifier thread ---------------------------------------------------------------------
    def _on_message(self, msg: can.Message) -> None:
        t_rx = time.monotonic()
        self._log(msg, rx=True)
        if msg.is_error_frame:
            self.bus_errors.append("error frame")
            return
        values = self._receiver.accept(msg)
        if values is None:
            return
        self.frames_received += 1
        if self._last_rx is not None:
            gap = t_rx - self._last_rx
            self.status_gap_max = max(self.status_gap_max, gap)
            if gap > 1.5 * self.config.status_period:
                self.late_status += 1
        self._last_rx = t_rx
        sent = self._sent_at[int(values["command_counter"])]
        if not np.isnan(sent):
            self._latencies.append(t_rx - sent)
            self._sent_at[int(values["command_counter"])] = np.nan  # first status only
        self._latest = (t_rx, values)

    def _log(self, msg: can.Message, rx: bool) -> None:
        writer = self._writer
        if writer is not None:
            stamped = can.Message(
                timestamp=time.time(),
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_rx=rx,
                dlc=msg.dlc,
                data=msg.data,
            )
            with self._log_lock:
                writer.on_message_received(stamped)

    # Figures ------------------------------------------------------------------------------
    def can_metrics(self) -> dict[str, Any]:
        lat = np.asarray(self._latencies) * 1e6
        pct = np.percentile(lat, [50, 99]).tolist() if lat.size else [None, None]
        return {
            "bus": self.config.bus,
            "frames_sent": self.frames_sent,
            "frames_received": self.frames_received,
            "frames_lost": self._receiver.lost,
            "rejected": dict(self._receiver.rejected),
            "late_status": self.late_status,
            "status_gap_max_ms": self.status_gap_max * 1e3,
            "latency_us": {"p50": pct[0], "p99": pct[1], "max": float(lat.max()) if lat.size else None},
            "bus_errors": self.bus_errors[:10],
        }

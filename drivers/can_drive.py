"""The bench side of a CAN-connected drive, behind the same ``Drive`` protocol as the simulator.

Commands go out once per control period (``command``); status frames are consumed as they
arrive by a python-can ``Notifier`` in its own thread, never by a blocking receive in the
loop. ``read`` returns the latest valid status and its age, from its reception stamp (a status
that waited in the notifier's queue is as old as it is); a status older than
``status_timeout`` stops the run (:class:`~drivers.base.DriveLostError`: "the drive stopped
answering at t = ... s"). Every frame sent and received is logged to an ``.asc`` file,
decodable with ``actuator.dbc``.

Start-up: commands with enable off until the first valid status (``_FIRST_STATUS_WAIT``; if
none comes, the line says what the bus carried instead: frames that failed a check, the status
PGN from another source address, other IDs, or silence); a fault a previous run latched is
acknowledged by one ``clear_faults`` pulse an attempt (one frame at 1, then 0: an ECU that
acknowledges on the edge sees each); ``enable`` is confirmed from the drive's own state within
``[can] enable_timeout``, else one line before any move (a drive that ignores the bench's
commands: a wrong address). The drive's own name of a fault code goes with the bench's fault
bit into the summary, the events and ``metrics.json``.
"""

from __future__ import annotations

import contextlib
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import can
import cantools.j1939
import numpy as np

from drivers.base import (
    DRIVES,
    CommandInterface,
    DriveBase,
    DriveConnectionError,
    DriveError,
    DriveHandle,
    DriveKind,
    DriveLostError,
    DriveSetup,
    DriveTimeoutError,
    Fault,
    Measurement,
    TimeSource,
    lost_message,
)
from drivers.can_protocol import (
    NOTIFIER_TIMEOUT,
    STATUS,
    CanConfig,
    CanLog,
    Receiver,
    arrival,
    bus_gone,
    latency_figures,
    node_database,
    open_bus,
    parse_bus_spec,
    send_frame,
    serving,
    shutdown_bus,
    signal_map_of,
    watch_bus,
)
from drivers.current_loop import DriveConfig
from drivers.emulator import DriveEmulator
from drivers.plant import Limits
from drivers.signal_map import LATCHED

_FIRST_STATUS_WAIT = 2.0  # s to wait for the drive's first status on open
#: A clear_faults pulse: one frame at 1, then at least this long (s) at 0 before the next.
_CLEAR_PULSE_GAP = 0.05
#: Frame IDs counted at start-up for the diagnosis of a drive that is not heard.
_CENSUS_IDS = 64
#: Faults a drive latches and clears on clear_faults (a mapped drive's fault state among them).
CLEARABLE = LATCHED | Fault.DRIVE_FAULT


class CanDrive(DriveBase):
    """A drive on a python-can bus speaking its DBC through a signal map (``[can] map``).

    Parameters
    ----------
    config : CanConfig
        The ``[can]`` settings.
    now : TimeSource
        The loop's clock (s); measurement times are reported on it.
    log_path : Path or None
        Where to write the CAN log (``.asc`` or ``.blf``); ``None`` for none.
    """

    name = "can"

    def __init__(self, config: CanConfig, now: TimeSource, log_path: Path | None = None) -> None:
        super().__init__()
        self.config = config
        self._now = now
        self._log_path = log_path
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._log: CanLog | None = None
        self._map = signal_map_of(config)
        # A map's set-point is a voltage, or a current to a drive with its own current loop.
        current = self._map.setpoint == "current"
        self.interface = CommandInterface.CURRENT if current else CommandInterface.VOLTAGE
        self._command_id = config.command_id
        command = self._map.command
        self._modulus = command.counter_modulus if command.counter is not None else 256
        self._receiver = Receiver(STATUS, config.status_id, self._map)
        # (monotonic t_rx, t_rx on the loop's clock, (position m, current A, faults, enabled,
        # command counter))
        self._latest: tuple[float, float, tuple[float, float | None, Fault, bool, int | None]] | None = None
        self._latest_values: dict[str, float] = {}  # the latest valid status, decoded
        self._codes = ""  # the drive's own name of its active fault code
        self._census: Counter[int] = Counter()  # frames not ours, by ID (until the first status)
        self._enabled = False
        self._clear_faults = True  # the first commands clear what a previous run latched
        self._counter = 0
        self._sent_at = np.full(256, np.nan)  # monotonic send time by command counter
        self._latencies: list[float] = []
        self._last_rx: float | None = None
        self._rejected_at_last = 0  # refusals counted when the latest valid status came
        self.frames_sent = 0
        self.frames_received = 0
        self.late_status = 0
        self.status_gap_max = 0.0  # s, the longest time between two valid status frames
        self.bus_errors: list[str] = []
        self.events: list[tuple[float, str]] = []  # (t on the loop's clock s, what the drive did)
        self.fault_codes: Counter[str] = Counter()  # the drive's own fault names, as they came

    # Drive protocol --------------------------------------------------------------------
    def _open(self) -> None:
        try:
            self._bus = open_bus(self.config)
        except can.CanError as exc:
            raise DriveConnectionError(str(exc)) from None
        listeners: list[Any] = [self._on_message]
        if self._log_path is not None:
            self._log = CanLog(self._log_path)
        self._notifier = watch_bus(can.Notifier(self._bus, listeners, timeout=NOTIFIER_TIMEOUT))
        try:
            self._first_status()
        except BaseException:
            self._close()
            raise

    def _first_status(self) -> None:
        deadline = time.monotonic() + _FIRST_STATUS_WAIT
        while self._latest is None and time.monotonic() < deadline:
            self._send(0.0)  # disabled commands keep the drive's watchdog fed while we wait
            time.sleep(self.config.status_period)
        if self._latest is None:
            raise DriveTimeoutError(
                f"no valid status from the drive on {self.config.bus} within {_FIRST_STATUS_WAIT:g} s: "
                + self._diagnosis()
            )
        # A fault a previous run latched: a clear_faults pulse an attempt until it is gone.
        pulses = 0
        while self._latched() and time.monotonic() < deadline:
            self._clear_faults = True
            pulses += 1
            gap_end = time.monotonic() + max(_CLEAR_PULSE_GAP, 3 * self.config.status_period)
            while time.monotonic() < gap_end:
                self._send(0.0)  # (the first frame carries the pulse, the rest clear_faults 0)
                time.sleep(self.config.status_period)
        if self._latched():
            code = f" (the drive's code: {self._codes})" if self._codes else ""
            raise DriveError(
                f"the drive reports {self._latched().describe()}{code} and does not clear it on "
                f"{pulses} clear_faults pulses"
            )

    def _diagnosis(self) -> str:
        """What the bus showed instead of a valid status (start-up)."""
        smap, receiver = self._map, self._receiver
        name = f"{smap.status.message.name} ({self.config.status_id:#x})"
        rejected = receiver.rejected
        if rejected:
            reasons = ", ".join(f"{n:,} {why.replace('_', ' ')}" for why, n in rejected.most_common())
            return f"{sum(rejected.values()):,} frames of {name} were refused ({reasons})"
        census = self._census
        if smap.ids == "j1939":
            pgn = cantools.j1939.pgn_from_frame_id(self.config.status_id)
            others = sorted(
                {i & 0xFF for i in census if i > 0x7FF and cantools.j1939.pgn_from_frame_id(i) == pgn}
            )
            if others:
                seen = ", ".join(f"{a:#04x}" for a in others)
                return (
                    f"status PGN {pgn:#06x} ({smap.status.message.name}) seen from {seen}, not from "
                    f"{self.config.node_id:#04x}: is [can] node_id right?"
                )
        if census:
            common = ", ".join(f"{i:#x} x{n:,}" for i, n in census.most_common(4))
            return (
                f"the bus carried {sum(census.values()):,} frames of other IDs ({common}), none of {name}: "
                "are [can] node_id and the map's IDs right?"
            )
        return f"the bus was silent: is the drive powered and connected to {self.config.bus}?"

    def _latched(self) -> Fault:
        """The latest status's faults that clear_faults clears (none before a status)."""
        latest = self._latest
        return latest[2][2] & CLEARABLE if latest is not None else Fault.NONE

    def _close(self) -> None:
        if self._notifier is not None:
            self._notifier.stop()
            self._notifier = None
        if self._bus is not None:
            shutdown_bus(self._bus)
            self._bus = None
        if self._log is not None:
            self._log.stop()
            self._log = None

    def _enable(self) -> None:
        """Enable, confirmed from the drive's own state within ``[can] enable_timeout``."""
        self._enabled = True
        asked = time.monotonic()
        deadline = asked + self.config.enable_timeout
        while True:
            self._send(0.0)
            latest = self._latest
            if latest is not None and latest[0] > asked and latest[2][3]:
                return
            if latest is not None and time.monotonic() - latest[0] > self.config.status_timeout:
                self._enabled = False
                silent = (time.monotonic() - latest[0]) * 1e3
                why = self._refused_since()
                raise DriveLostError(lost_message(None, f"enable: no valid status for {silent:.1f} ms{why}"))
            if time.monotonic() > deadline:
                break
            time.sleep(self.config.status_period)
        self._enabled = False
        with contextlib.suppress(DriveError):
            self._send(0.0)
        state = self._map.state_name(self._latest_values) if self._latest_values else "nothing"
        raise DriveError(
            f"the drive reports {state} {self.config.enable_timeout:g} s after enable: it does not take "
            f"the bench's commands; {self._map.command_address_hint()}"
        )

    def _disable(self) -> None:
        self._enabled = False
        self._send(0.0)

    def command(self, value: float) -> None:
        if not self._ready:
            raise self._not_ready("command")
        self._send(value)

    def _send(self, value: float) -> None:
        assert self._bus is not None
        self._counter = (self._counter + 1) % self._modulus
        msg = self._map.encode_command(
            value if self._enabled else 0.0,
            self._enabled,
            self._clear_faults,
            self._counter,
            self._command_id,
        )
        self._clear_faults = False
        try:
            send_frame(self._bus, msg)
        except can.CanError as exc:
            self.bus_errors.append(str(exc))
            raise DriveConnectionError(f"bus error sending a command: {exc}") from None
        self._sent_at[self._counter] = time.monotonic()
        self.frames_sent += 1
        self._write_log(msg, rx=False)

    def read(self) -> Measurement:
        if not self._ready:
            raise self._not_ready("read")
        gone = bus_gone(self._notifier)
        if gone is not None:
            raise DriveConnectionError(f"the bus {self.config.bus} went away: {gone}")
        latest = self._latest
        if latest is None:
            raise DriveTimeoutError("no status from the drive")
        t_rx, t_sample, (position, current, faults, _enabled, _echo) = latest
        age = time.monotonic() - t_rx
        if age > self.config.status_timeout:
            why = self._refused_since()
            # (before the enable, the loop's clock has not started: the start-up's)
            when = t_sample if self._enabled else None
            raise DriveLostError(
                lost_message(
                    when, f"status timeout: no valid status from the drive for {age * 1e3:.1f} ms{why}"
                )
            )
        # t is the sample's, fixed when it arrived: a sample read again is the same sample (the
        # supervisor tells a repeat by it), where a time worked back from its age moved by the
        # microseconds between two clock reads.
        return Measurement(t_sample, position, current, faults, age, self._codes)

    def _refused_since(self) -> str:
        """``"; N frames refused since (checksum N, ...)"``: the frames refused since the latest
        valid status, by reason (all reasons so far), or ``""``."""
        rejected = self._receiver.rejected
        refused = sum(rejected.values()) - self._rejected_at_last
        if not refused:
            return ""
        reasons = ", ".join(f"{why.replace('_', ' ')} {n:,}" for why, n in rejected.most_common())
        return f"; {refused:,} frames refused since ({reasons})"

    # Notifier thread ---------------------------------------------------------------------
    def _on_message(self, msg: can.Message) -> None:
        # When the frame was on the bus (its reception stamp), not when this thread got round to
        # it: a status that waited in the queue through a stall is read as old as it is.
        t_rx = arrival(msg.timestamp)
        t_sample = self._now() - (time.monotonic() - t_rx)
        self._write_log(msg, rx=True)
        if msg.is_error_frame:
            self.bus_errors.append("error frame")
            return
        values = self._receiver.accept(msg)
        if values is None:
            if (
                self._latest is None
                and len(self._census) < _CENSUS_IDS
                and not self._map.matches("status", msg, self.config.status_id)
            ):
                self._census[msg.arbitration_id] += 1
            return
        self._rejected_at_last = sum(self._receiver.rejected.values())
        self.frames_received += 1
        if self._last_rx is not None:
            gap = t_rx - self._last_rx
            self.status_gap_max = max(self.status_gap_max, gap)
            if gap > 1.5 * self.config.status_period:
                self.late_status += 1
        self._last_rx = t_rx
        status = self._map.status_of(values)
        self._latest_values = values
        codes = self._map.fault_code_name(values)
        if codes != self._codes:
            self._codes = codes
            if codes:
                self.fault_codes[codes] += 1
                bits = status[2].describe()
                self.events.append((t_sample, f"drive fault code {codes} (the bench's fault: {bits})"))
            else:
                self.events.append((t_sample, "drive fault code cleared"))
        echo = status[4]
        if echo is not None:  # (a drive that echoes the command counter: the latency)
            sent = self._sent_at[echo]
            if not np.isnan(sent):
                self._latencies.append(t_rx - sent)
                self._sent_at[echo] = np.nan  # first status only
        self._latest = (t_rx, t_sample, status)

    def _write_log(self, msg: can.Message, rx: bool) -> None:
        log = self._log
        if log is not None:
            log.write(msg, rx)

    # Figures ------------------------------------------------------------------------------
    def can_metrics(self) -> dict[str, Any]:
        return {
            "bus": self.config.bus,
            "frames_sent": self.frames_sent,
            "frames_received": self.frames_received,
            "frames_lost": self._receiver.lost,
            "rejected": dict(self._receiver.rejected),
            "late_status": self.late_status,
            "status_gap_max_ms": self.status_gap_max * 1e3,
            "latency_us": latency_figures(self._latencies),
            "bus_errors": self.bus_errors[:10],
            "drive_fault_codes": dict(self.fault_codes),
            "events": [{"t_s": t, "text": text} for t, text in self.events],
        }


@contextmanager
def _start(setup: DriveSetup) -> Iterator[DriveHandle]:
    """The CAN drive on ``setup.can.bus``. On a ``virtual`` bus (one process) the drive emulator
    runs in a thread of this process, and its simulated plant is the handle's plant."""
    config = setup.can
    drive = setup.drive or DriveConfig()
    _check(config, setup.limits, drive, None)
    interface, _ = parse_bus_spec(config.bus)
    with contextlib.ExitStack() as stack:
        plant = None
        if interface == "virtual":
            emulator = DriveEmulator(
                setup.params, setup.limits, setup.sensor, config, setup.x0, setup.substeps, drive
            )
            plant = emulator.drive
            stack.enter_context(serving(emulator, "drive-emulator"))
        log = setup.log_dir / "can.asc" if setup.log_dir is not None else None
        if setup.log_dir is not None:  # the log's DBC beside it: IDs as on the bus, node included
            (setup.log_dir / "can.dbc").write_text(node_database(config).as_dbc_string())
        yield DriveHandle(CanDrive(config, setup.now, log), plant)


def _check(config: CanConfig, lim: Limits, drive: DriveConfig | None, _cia402: object) -> None:
    """Before a bus opens: the map and its DBC, and a signal too narrow for the bench's limits
    (:class:`~drivers.map_files.MapError`)."""
    peak = (drive or DriveConfig()).max_current
    smap = signal_map_of(config)
    smap.check_ranges((lim.stroke_min, lim.stroke_max), lim.supply_voltage, lim.clutch_current, peak)
    if smap.ids == "j1939" and smap.bench_address == config.node_id:
        raise ValueError(
            f"the map's bench_address {smap.bench_address:#04x} is the drive's address ([can] node_id): "
            "two nodes cannot share a J1939 source address"
        )


DRIVES.register(
    "can", "a drive on a CAN bus speaking its DBC through a signal map (python-can), in real time"
)(DriveKind(_start, realtime=True, uses_bus=True, check=_check))

"""A drive emulator: the simulated actuator served as a real drive on a CAN bus.

It decodes ``BENCH_COMMAND`` frames (rejecting bad length, range or counter), integrates the
plant in real time, and sends ``DRIVE_STATUS`` every ``status_period``. It enforces what a
real drive does:

- a command watchdog: no valid command for ``watchdog_timeout`` -> 0 V, brake engaged, the
  ``fault_watchdog`` bit latched;
- latched faults keep the drive disabled until ``clear_faults`` rises (0 -> 1, as an ECU that
  acknowledges on the edge), and then until ``enable`` rises again (0 -> 1);
- the supply limit (saturation), end stops, clutch and brake of the simulated plant;
- rejected commands are never applied and raise ``fault_command_rejected`` in the next status.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from drivers.base import Fault
from drivers.can_protocol import (
    COMMAND,
    NOTIFIER_TIMEOUT,
    BusGoneError,
    CanConfig,
    Receiver,
    arrival,
    bus_gone,
    open_bus,
    send_frame,
    shutdown_bus,
    signal_map_of,
    watch_bus,
)
from drivers.current_loop import DriveConfig
from drivers.plant import Limits, PlantParams
from drivers.simulated import SensorConfig, SimulatedDrive

LATCHING = Fault.WATCHDOG


@dataclass
class EmulatorStats:
    commands_applied: int = 0
    status_sent: int = 0
    watchdog_trips: int = 0


#: The busy-wait before each status of an emulator in its own process (``hil emulate``), s.
OWN_PROCESS_SPIN = 2e-4


class DriveEmulator:
    """Serve a :class:`~drivers.simulated.SimulatedDrive` on a bus, in real time.

    Parameters
    ----------
    params, limits, sensor : PlantParams, Limits, SensorConfig
        The simulated actuator.
    config : CanConfig
        The ``[can]`` settings (IDs, status period, watchdog).
    x0 : (float, float, float)
        Initial true state ``(x, v, i)`` (m, m/s, A).
    substeps : int
        Plant sub-steps around events.
    drive : DriveConfig, optional
        The current loop and limit, for a map whose set-point is a current.
    spin : float
        How long before each status it busy-waits (s), to send it on time: for an emulator in
        a process of its own (:data:`OWN_PROCESS_SPIN`). In a thread of the bench's process
        (the default, 0) a spin holds the interpreter's lock that the bench's loop waits for
        at its tick, for up to the switch interval (5 ms): with the J1939 map's frames, a run
        skipped 386-1,461 of its 3,000 periods.

    Raises
    ------
    drivers.map_files.MapError
        The signal map's signals are too narrow for the actuator's limits.
    """

    def __init__(
        self,
        params: PlantParams,
        limits: Limits,
        sensor: SensorConfig,
        config: CanConfig,
        x0: tuple[float, float, float] = (0.0, 0.0, 0.0),
        substeps: int = 20,
        drive: DriveConfig | None = None,
        spin: float = 0.0,
    ) -> None:
        self.config = config
        self.spin = spin
        self._t0 = time.monotonic()
        self.map = signal_map_of(config)
        # A map with a current set-point is a drive that closes its own current loop.
        drive = dataclasses.replace(drive or DriveConfig(), interface=self.map.setpoint)
        self.drive = SimulatedDrive(
            params, limits, sensor, config.status_period, self._clock, x0, substeps, drive, False
        )
        self.drive.open()  # configured from the start: a command may arrive before serve() runs
        # A map too narrow for the actuator it serves (MapError), before the bus opens.
        self.map.check_ranges(
            (limits.stroke_min, limits.stroke_max),
            limits.supply_voltage,
            limits.clutch_current,
            drive.max_current,
        )
        self._status_id = config.status_id
        self.receiver = Receiver(COMMAND, config.command_id, self.map)
        self.stats = EmulatorStats()
        self.faults = Fault.NONE
        self._rejected_since_status = False
        self._last_valid = time.monotonic()
        self._enable_seen = False  # the previous valid command's enable bit
        self._clear_seen = False  # the previous valid command's clear_faults bit
        self._command_counter = 0
        self._lock = threading.Lock()

    def _clock(self) -> float:
        return time.monotonic() - self._t0

    def on_message(self, msg: can.Message) -> None:
        """Notifier thread: validate and apply a command frame."""
        rejected_before = sum(self.receiver.rejected.values())
        values = self.receiver.accept(msg)
        if values is None:
            if sum(self.receiver.rejected.values()) != rejected_before:
                self._rejected_since_status = True
            return
        setpoint, enable, clear_faults = self.map.command_of(values)
        counter = self.map.command.counter
        with self._lock:
            # The watchdog counts from when the command was on the bus, as a drive's would, not
            # from when this thread got round to it (a stall of this process is not the bench's).
            self._last_valid = arrival(msg.timestamp)
            self._command_counter = int(values[counter]) if counter is not None else 0
            if clear_faults and not self._clear_seen:  # on the rising edge, as an ECU acknowledges
                self.faults &= ~LATCHING
            self._clear_seen = clear_faults
            rising = enable and not self._enable_seen
            self._enable_seen = enable
            if not enable or self.faults & LATCHING:
                self.drive.disable()
            elif rising or self.drive.enabled:
                self.drive.enable()
                self.drive.command(setpoint)
                self.stats.commands_applied += 1

    def serve(
        self,
        stop: threading.Event,
        duration: float | None = None,
        on_ready: Callable[[], None] | None = None,
    ) -> None:
        """Run until ``stop`` is set (or ``duration`` s): watchdog, plant, status frames.

        ``on_ready`` is called once the bus is open and the first period is about to start
        (``threading.Event.set`` for a caller that waits in another thread).
        """
        bus = open_bus(self.config)
        self._t0 = time.monotonic()
        notifier = watch_bus(can.Notifier(bus, [self.on_message], timeout=NOTIFIER_TIMEOUT))
        period = self.config.status_period
        counter = 0
        try:
            if on_ready is not None:
                on_ready()
            k = 0
            while not stop.is_set() and (duration is None or k * period < duration):
                gone = bus_gone(notifier)
                if gone is not None:
                    raise BusGoneError(f"the bus {self.config.bus} went away: {gone}")
                k += 1
                deadline = self._t0 + k * period
                remaining = deadline - time.monotonic()
                if remaining > self.spin:
                    time.sleep(remaining - self.spin)
                while time.monotonic() < deadline:
                    pass
                self._watchdog()
                with self._lock:
                    m = self.drive.read()
                    faults = self.faults | m.faults
                    if self._rejected_since_status:
                        faults |= Fault.COMMAND_REJECTED
                        self._rejected_since_status = False
                    enabled = self.drive.enabled
                    command_counter = self._command_counter
                counter = (counter + 1) % 256
                msg = self.map.encode_status(
                    m.position, m.current or 0.0, faults, enabled, counter, command_counter, self._status_id
                )
                try:
                    send_frame(bus, msg)  # stamped now: its content is the state of now
                    self.stats.status_sent += 1
                except can.CanError:
                    pass  # a real drive keeps going; the bench sees the gap
        finally:
            notifier.stop()
            with self._lock:
                self.drive.disable()
            shutdown_bus(bus)

    def describe(self) -> str:
        """Its frames and what it has done, in one line."""
        c, s = self.config, self.stats
        return (
            f"commands {c.command_id:#x}, status {c.status_id:#x} every {c.status_period * 1e3:g} ms; "
            f"{s.status_sent} status sent, {s.commands_applied} commands applied, "
            f"{dict(self.receiver.rejected)} rejected, {s.watchdog_trips} watchdog trips"
        )

    def _watchdog(self) -> None:
        with self._lock:
            if self.drive.enabled and time.monotonic() - self._last_valid > self.config.watchdog_timeout:
                self.drive.disable()  # 0 V, brake engaged
                self.faults |= Fault.WATCHDOG
                self.stats.watchdog_trips += 1

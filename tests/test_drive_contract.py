"""The drive contract (:mod:`drivers.base`), one test class that every backend subclasses, as
python-can's back-to-back tests are subclassed per interface: the simulated drive, the CAN drive
with the emulator in a thread on a ``virtual`` bus, and the CAN drive over python-can-remote
with the emulator in another OS process. A new backend subclasses :class:`DriveContract`,
says how to make one and how to let time pass, and inherits every test."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
from collections.abc import Iterator

import pytest
from helpers import BENCH_FILE, CI_BENCH

from drivers.base import (
    DRIVES,
    READY,
    TRANSITIONS,
    CommandInterface,
    Drive,
    DriveError,
    DriveSetup,
    DriveState,
    DriveStateError,
    Fault,
    Measurement,
)
from drivers.can_drive import CanDrive
from drivers.can_protocol import CanConfig
from hil.bench.clock import VirtualClock
from hil.config import load_bench

BENCH = load_bench(BENCH_FILE)
X0 = (0.05, 0.0, 0.0)
#: CAN timeouts for a shared CI machine (as tests/ci_bench.toml).
CI_CAN = {"watchdog_timeout": 0.1, "status_timeout": 0.1}


class DriveContract:
    """What every backend must do. Subclasses provide :meth:`drive` and :meth:`hold`, and
    ``start`` if their plant does not start at ``X0``."""

    __test__ = False
    start = X0[0]
    push = 12.0  # what moves the stroke out: V, or A for a current interface

    @contextlib.contextmanager
    def drive(self) -> Iterator[Drive]:
        """A new, unconfigured drive whose plant starts at ``X0``."""
        raise NotImplementedError

    def hold(self, drive: Drive, value: float, seconds: float) -> None:
        """Command ``value`` every period for ``seconds`` of the drive's time."""
        raise NotImplementedError

    def test_satisfies_the_protocol_and_declares_its_interface(self) -> None:
        with self.drive() as drive:
            assert isinstance(drive, Drive)
            assert drive.interface in CommandInterface
            assert drive.name in DRIVES

    def test_starts_unconfigured_and_refuses_io(self) -> None:
        with self.drive() as drive:
            assert drive.state is DriveState.UNCONFIGURED
            for call in (drive.read, lambda: drive.command(0.0), drive.enable, drive.disable):
                with pytest.raises(DriveStateError):
                    call()

    def test_open_gives_a_measurement_near_the_start(self) -> None:
        with self.drive() as drive:
            drive.open()
            assert drive.state is DriveState.INACTIVE
            m = drive.read()
            assert isinstance(m, Measurement) and isinstance(m.faults, Fault)
            assert abs(m.position - self.start) < 1e-4

    def test_life_cycle_follows_the_table(self) -> None:
        with self.drive() as drive:
            drive.open()
            drive.enable()
            assert drive.state is DriveState.ACTIVE
            drive.enable()  # idempotent
            drive.disable()
            assert drive.state is DriveState.INACTIVE
            drive.disable()  # idempotent
            drive.enable()
            drive.close()  # from ACTIVE: disables first
            assert drive.state is DriveState.FINALIZED
            drive.close()  # idempotent
            for call in (drive.open, drive.enable, drive.read):
                with pytest.raises(DriveStateError):
                    call()

    def test_a_disabled_drive_applies_nothing_and_its_brake_holds(self) -> None:
        with self.drive() as drive:
            drive.open()
            before = drive.read().position
            self.hold(drive, self.push, 0.2)
            assert abs(drive.read().position - before) < 5e-5

    def test_an_enabled_drive_follows_the_command(self) -> None:
        with self.drive() as drive:
            drive.open()
            drive.enable()
            before = drive.read().position
            # +12 V (or 3 A) moves the stroke out. Over CAN beside two CPU hogs, a drive served
            # by another process moved its first 0.1 mm only after more than 0.3 s: each
            # 0.3 s of holding is a try, ten in all.
            for _ in range(10):
                self.hold(drive, self.push, 0.3)
                if drive.read().position > before + 1e-4:
                    break
            assert drive.read().position > before + 1e-4
            drive.disable()
            # Let the disable reach the drive and its status come back (over CAN a status may be
            # a few periods old, more on a loaded machine) before taking the held position:
            # until two readings a hold apart agree.
            stopped = drive.read().position
            for _ in range(10):
                self.hold(drive, 0.0, 0.05)
                previous, stopped = stopped, drive.read().position
                if abs(stopped - previous) < 2e-5:
                    break
            self.hold(drive, self.push, 0.1)
            assert abs(drive.read().position - stopped) < 5e-5  # disabled: 0 V, brake

    def test_as_a_context_manager_it_ends_finalized(self) -> None:
        with self.drive() as drive:
            with drive:  # type: ignore[attr-defined]
                assert drive.state in READY
                drive.enable()
                self.hold(drive, self.push / 2, 0.05)
            assert drive.state is DriveState.FINALIZED

    def test_a_failing_block_still_ends_finalized(self) -> None:
        with self.drive() as drive:
            with pytest.raises(RuntimeError, match="boom"), drive:  # type: ignore[attr-defined]
                drive.enable()
                raise RuntimeError("boom")
            assert drive.state is DriveState.FINALIZED


def test_the_transition_table_is_closed() -> None:
    """Every state the table reaches is one of the four, and FINALIZED only closes."""
    assert {after for after in TRANSITIONS.values()} <= set(DriveState)
    assert [call for (state, call) in TRANSITIONS if state is DriveState.FINALIZED] == ["close"]


class TestSimulatedDrive(DriveContract):
    __test__ = True

    @contextlib.contextmanager
    def drive(self) -> Iterator[Drive]:
        self.clock = VirtualClock(BENCH.loop.dt)
        b = BENCH
        setup = DriveSetup(b.plant, b.limits, b.sensor, b.can, b.loop.dt, self.clock.now, X0, b.substeps)
        with DRIVES.get("sim").start(setup) as handle:
            yield handle.drive

    def hold(self, drive: Drive, value: float, seconds: float) -> None:
        k0 = round(self.clock.now() / self.clock.dt)
        for k in range(round(seconds / self.clock.dt)):
            self.clock.wait_tick(k0 + k + 1)
            drive.command(value)


class RealTimeCan(DriveContract):
    """A CAN drive on the wall clock: holding means commanding every millisecond."""

    def hold(self, drive: Drive, value: float, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            drive.command(value)
            time.sleep(0.001)
        time.sleep(0.01)  # the next status frames report where the stroke went


#: The signal maps of the CAN drive, and the node each serves at (a J1939 ECU's address).
MAPS = {"actuator": 1, "spreader-ecu": 0x80}


class TestCanDriveOnVirtualBus(RealTimeCan):
    """The CAN backend as ``hil run --drive can --bus virtual:...`` starts it: the emulator in a
    thread of this process, on the packaged ``actuator`` map."""

    __test__ = True
    can_map = "actuator"

    @contextlib.contextmanager
    def drive(self) -> Iterator[Drive]:
        b = BENCH
        can = dataclasses.replace(
            b.can,
            bus=f"virtual:contract-{os.getpid()}-{time.monotonic_ns()}",
            map=self.can_map,
            node_id=MAPS[self.can_map],
            **CI_CAN,
        )
        t0 = time.monotonic()
        setup = DriveSetup(
            b.plant, b.limits, b.sensor, can, b.loop.dt, lambda: time.monotonic() - t0, X0, b.substeps
        )
        with DRIVES.get("can").start(setup) as handle:
            yield handle.drive
            with contextlib.suppress(DriveError):
                handle.drive.close()


class TestCanDriveOverRemoteBus(RealTimeCan):
    """The CAN drive in this process, python-can-remote's bus server and ``hil emulate`` in two
    more: the process boundary of a rig. The emulator starts at the bench's rest position, 0."""

    __test__ = True
    start = 0.0
    can_map = "actuator"

    @pytest.fixture(autouse=True)
    def _rig(self, class_remote_bus: str, tmp_path) -> Iterator[None]:
        from hil.bench.rig import emulating

        self.spec = class_remote_bus
        bench = tmp_path / "bench.toml"  # the CI bench, on this class's map
        ci_bench = CI_BENCH.read_text()
        bench.write_text(
            ci_bench.replace("[can]\n", f'[can]\nmap = "{self.can_map}"\nnode_id = {MAPS[self.can_map]}\n', 1)
        )
        with emulating(class_remote_bus, bench=bench):
            yield

    @contextlib.contextmanager
    def drive(self) -> Iterator[Drive]:
        t0 = time.monotonic()
        config = CanConfig(bus=self.spec, map=self.can_map, node_id=MAPS[self.can_map], **CI_CAN)
        drive = CanDrive(config, lambda: time.monotonic() - t0)
        try:
            yield drive
        finally:
            with contextlib.suppress(DriveError):
                drive.close()


class TestJ1939EcuOnVirtualBus(TestCanDriveOnVirtualBus):
    """The CAN drive on the J1939 example map (``spreader-ecu``: 29-bit IDs, mm and mA, a state
    enum, a 4-bit counter, a CRC-8), the emulator in a thread."""

    can_map = "spreader-ecu"


class TestJ1939EcuOverRemoteBus(TestCanDriveOverRemoteBus):
    """The J1939 example map across processes: ``hil emulate`` configured by a bench file."""

    can_map = "spreader-ecu"

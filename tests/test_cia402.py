"""The CiA 402 drive (``--drive cia402``) and its emulator (``hil emulate --drive cia402``).

The bench's master is checked against the emulator, in one process on a ``virtual`` bus and
across processes over python-can-remote; each start-up failure is provoked by an EDS variant
or a drive that misbehaves in one way. The emulator's state machine is checked against the
standard's table, written out here, and against canopen's own statusword masks. The CAN log
of a run decodes with canopen's object dictionary of the EDS alone.
"""

from __future__ import annotations

import configparser
import contextlib
import dataclasses
import os
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
import pytest
from canopen.profiles.p402 import State402
from helpers import BENCH_FILE, CI_BENCH, HIL, HIL_ENV, passed_in_real_time
from test_drive_contract import CI_CAN, X0, DriveContract

from drivers import state402
from drivers.base import DRIVES, Drive, DriveError, DriveSetup, DriveTimeoutError, Fault
from drivers.cia402 import Cia402Config, Cia402Drive, StartupError, eds_path, time_period_code
from drivers.cia402_emulator import EMCY_HEARTBEAT, EMCY_OVERCURRENT, Cia402Emulator
from drivers.current_loop import DriveConfig
from hil.config import load_bench

BENCH = load_bench(BENCH_FILE)
PACKAGED = eds_path("hil-actuator")
#: The CI machine's tolerances, as tests/ci_bench.toml's [cia402].
CI_CIA402 = load_bench(CI_BENCH).cia402


def eds_variant(
    tmp_path: Path, name: str, edits: dict[str, dict[str, str]], without: tuple[str, ...] = ()
) -> Path:
    """The packaged EDS with some keys of some sections changed and the objects ``without``
    (``"6007"``) left out (a drive the bench did not write)."""
    parser = configparser.RawConfigParser()
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read(PACKAGED)
    for section, keys in edits.items():
        for key, value in keys.items():
            parser[section][key] = value
    if without:
        for section in [s for s in parser.sections() if s.startswith(without)]:
            parser.remove_section(section)
        gone = {f"0x{index}" for index in without}
        kept = [v for k, v in parser["OptionalObjects"].items() if k != "SupportedObjects" and v not in gone]
        parser.remove_section("OptionalObjects")
        parser["OptionalObjects"] = {
            "SupportedObjects": str(len(kept)),
            **{str(n): v for n, v in enumerate(kept, 1)},
        }
    path = tmp_path / f"{name}.eds"
    with path.open("w") as f:
        parser.write(f)
    return path


def hil_run(bench: Path, bus: str, out: Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``hil run paper-tf3 --drive cia402`` as a user runs it (the move's analysis is
    test_can.py's)."""
    args = ["run", "paper-tf3", "--drive", "cia402", "--bench", str(bench), "--bus", bus, "--out", str(out)]
    args.append("--no-analysis")
    return subprocess.run([*HIL, *args], capture_output=True, text=True, env=HIL_ENV, timeout=120, cwd=cwd)


def unique_bus() -> str:
    return f"virtual:cia402-{os.getpid()}-{time.monotonic_ns()}"


@contextlib.contextmanager
def rig(
    *,
    drive_eds: Path = PACKAGED,
    bench_eds: Path = PACKAGED,
    drive_node: int = 1,
    bench_node: int = 1,
    limits: Any = None,
    emulator_class: type[Cia402Emulator] = Cia402Emulator,
    config: Cia402Config = CI_CIA402,
    emulate: bool = True,
) -> Iterator[tuple[Cia402Drive, Cia402Emulator | None]]:
    """A master (closed on leaving) and an emulator in a thread, on one virtual bus."""
    bus = unique_bus()
    b = BENCH
    can_cfg = dataclasses.replace(b.can, bus=bus, node_id=bench_node, **CI_CAN)
    emulator = None
    stop = threading.Event()
    thread = None
    if emulate:
        emulator = emulator_class(
            b.plant, limits or b.limits, b.sensor, dataclasses.replace(can_cfg, node_id=drive_node), config,
            b.drive, drive_eds, b.loop.dt, X0, b.substeps,
        )  # fmt: skip
        ready = threading.Event()
        thread = threading.Thread(target=emulator.serve, args=(stop, None, ready.set), daemon=True)
        thread.start()
        assert ready.wait(5.0)
    t0 = time.monotonic()
    drive = Cia402Drive(can_cfg, config, b.drive, b.loop.dt, lambda: time.monotonic() - t0, bench_eds)
    try:
        yield drive, emulator
    finally:
        with contextlib.suppress(DriveError):
            drive.close()
        stop.set()
        if thread is not None:
            thread.join(5.0)


def periods(drive: Drive, value: float, seconds: float) -> list[Any]:
    """Run the loop's period (read: SYNC and TPDO; command: RPDO) every millisecond."""
    seen = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        seen.append(drive.read())
        drive.command(value)
        time.sleep(0.001)
    return seen


# The contract ----------------------------------------------------------------------------
class Cia402Contract(DriveContract):
    """A CiA 402 drive in real time: holding is the loop's period, SYNC and all."""

    push = 3.0  # A

    def hold(self, drive: Drive, value: float, seconds: float) -> None:
        periods(drive, value, seconds)


class TestCia402OnVirtualBus(Cia402Contract):
    """As ``hil run --drive cia402 --bus virtual:...`` starts it: the emulator in a thread."""

    __test__ = True

    @contextlib.contextmanager
    def drive(self) -> Iterator[Drive]:
        b = BENCH
        can_cfg = dataclasses.replace(b.can, bus=unique_bus(), **CI_CAN)
        t0 = time.monotonic()
        setup = DriveSetup(
            b.plant, b.limits, b.sensor, can_cfg, b.loop.dt, lambda: time.monotonic() - t0, X0, b.substeps,
            None, b.drive, CI_CIA402,
        )  # fmt: skip
        with DRIVES.get("cia402").start(setup) as handle:
            yield handle.drive
            with contextlib.suppress(DriveError):
                handle.drive.close()


class TestCia402OverRemoteBus(Cia402Contract):
    """The master here, python-can-remote's server and ``hil emulate --drive cia402`` in two
    more processes. The emulator starts at the bench's rest position, 0."""

    __test__ = True
    start = 0.0

    @pytest.fixture(autouse=True)
    def _rig(self, class_remote_bus: str) -> Iterator[None]:
        from hil.bench.rig import emulating

        self.spec = class_remote_bus
        with emulating(class_remote_bus, bench=CI_BENCH, drive="cia402"):
            yield

    @contextlib.contextmanager
    def drive(self) -> Iterator[Drive]:
        can_cfg = dataclasses.replace(BENCH.can, bus=self.spec, **CI_CAN)
        t0 = time.monotonic()
        drive = Cia402Drive(
            can_cfg, CI_CIA402, BENCH.drive, BENCH.loop.dt, lambda: time.monotonic() - t0, PACKAGED
        )
        try:
            yield drive
        finally:
            with contextlib.suppress(DriveError):
                drive.close()


# The state machine against the standard ----------------------------------------------------
S = state402
#: IEC 61800-7-201 (CiA 402) figure "state machine", the transitions the controlword causes:
#: (number, from, controlword, to). Written from the standard, not from the code.
STANDARD = [
    (2, S.SWITCH_ON_DISABLED, 0x06, S.READY),
    (3, S.READY, 0x07, S.SWITCHED_ON),
    (4, S.SWITCHED_ON, 0x0F, S.OPERATION_ENABLED),
    (5, S.OPERATION_ENABLED, 0x07, S.SWITCHED_ON),
    (6, S.SWITCHED_ON, 0x06, S.READY),
    (7, S.READY, 0x00, S.SWITCH_ON_DISABLED),
    (7, S.READY, 0x02, S.SWITCH_ON_DISABLED),  # quick stop from READY TO SWITCH ON
    (8, S.OPERATION_ENABLED, 0x06, S.READY),
    (9, S.OPERATION_ENABLED, 0x00, S.SWITCH_ON_DISABLED),
    (10, S.SWITCHED_ON, 0x00, S.SWITCH_ON_DISABLED),
    (10, S.SWITCHED_ON, 0x02, S.SWITCH_ON_DISABLED),
    (11, S.OPERATION_ENABLED, 0x02, S.QUICK_STOP),
    (12, S.QUICK_STOP, 0x00, S.SWITCH_ON_DISABLED),
    (16, S.QUICK_STOP, 0x0F, S.OPERATION_ENABLED),
]
#: Commands a state does not take: it stays.
NO_TRANSITION = [
    (S.SWITCH_ON_DISABLED, 0x07),
    (S.SWITCH_ON_DISABLED, 0x0F),
    (S.FAULT, 0x06),
    (S.FAULT, 0x0F),
    (S.QUICK_STOP, 0x06),
    (S.QUICK_STOP, 0x07),
]


@pytest.mark.parametrize(("number", "before", "controlword", "after"), STANDARD)
def test_each_transition_of_the_standard(number: int, before: str, controlword: int, after: str) -> None:
    assert S.next_state(before, controlword) == after, f"transition {number}"
    # Bits the command does not use (4-6, 8-15: operation mode specific, halt) change nothing.
    assert S.next_state(before, controlword | 0xFF70 & ~0x0080) == after, f"transition {number}"


@pytest.mark.parametrize(("state", "controlword"), NO_TRANSITION)
def test_commands_a_state_does_not_take_leave_it(state: str, controlword: int) -> None:
    assert S.next_state(state, controlword) == state


def test_a_fault_is_reset_only_on_the_rising_edge_of_bit_7() -> None:
    assert S.next_state(S.FAULT, 0x80, previous=0x00) == S.SWITCH_ON_DISABLED  # transition 15
    assert S.next_state(S.FAULT, 0x80, previous=0x80) == S.FAULT
    assert S.next_state(S.FAULT, 0x00, previous=0x80) == S.FAULT


@pytest.mark.parametrize("state", list(S.STATUSWORD))
def test_each_statusword_decodes_to_its_state_with_canopens_masks(state: str) -> None:
    word = S.statusword(state)
    decoded = [name for name, (mask, value) in State402.SW_MASK.items() if word & mask == value]
    assert decoded == [state]


def test_a_walk_by_canopens_transition_table_reaches_operation() -> None:
    """canopen's master table (the bench's) drives the emulator's state machine to the end."""
    state = S.SWITCH_ON_DISABLED
    for target in (S.READY, S.SWITCHED_ON, S.OPERATION_ENABLED):
        state = S.next_state(state, State402.TRANSITIONTABLE[(state, target)])
        assert state == target


@pytest.mark.parametrize(
    ("dt", "code"), [(1e-3, (1, -3)), (0.5e-3, (5, -4)), (0.25e-3, (25, -5)), (0.01, (1, -2))]
)
def test_the_interpolation_period_code(dt: float, code: tuple[int, int]) -> None:
    assert time_period_code(dt) == code
    assert code[0] * 10.0 ** code[1] == pytest.approx(dt)


# Start-up failures -------------------------------------------------------------------------
def test_no_boot_up_names_the_step() -> None:
    with (
        rig(emulate=False, config=dataclasses.replace(CI_CIA402, boot_timeout=0.3)) as (drive, _),
        pytest.raises(StartupError, match=r"reset communication: no boot-up from node 1"),
    ):
        drive.open()


def test_a_drive_at_another_node_id_is_named() -> None:
    with (
        rig(drive_node=5) as (drive, _),
        pytest.raises(StartupError, match=r"no boot-up from node 1 .*; node 5 answered instead"),
    ):
        drive.open()


#: Drives that refuse the start-up, each by one difference from the packaged EDS: (what, the
#: drive's EDS edits, whether the bench has the same EDS, the one line it must give).
REFUSALS = [
    ("an SDO abort", {"6073": {"AccessType": "ro"}}, False,
     r"max current: the drive refused 6073\.0 = 2222: SDO abort.*0x06010002"),
    ("no CST", {"6502": {"DefaultValue": "0x00000080"}}, True,
     r"6502 supported drive modes 0x00000080 lacks cyclic synchronous torque"),
    ("a mapping refused", {"6078": {"PDOMapping": "0"}}, False,
     r"PDO mapping: the drive refused TPDO1 = 6041, 6064, 6078: SDO abort.*0x06040041"),
    ("another device", {"1018sub2": {"DefaultValue": "0x00000999"}}, False,
     r"identity: 1018\.2 product code is 0x00000999, the EDS says 0x00000402"),
]  # fmt: skip


@pytest.mark.parametrize(("what", "edits", "same_eds", "message"), REFUSALS, ids=[r[0] for r in REFUSALS])
def test_a_start_up_the_drive_refuses_names_the_step_and_the_object(
    tmp_path: Path, what: str, edits: dict[str, dict[str, str]], same_eds: bool, message: str
) -> None:
    eds = eds_variant(tmp_path, what.replace(" ", "-"), edits)
    with rig(drive_eds=eds, bench_eds=eds if same_eds else PACKAGED) as (drive, _):
        with pytest.raises(StartupError, match=message):
            drive.open()
        assert drive.state.value == "unconfigured"


class _StuckEmulator(Cia402Emulator):
    """A drive that never leaves SWITCHED ON: enable operation is ignored."""

    def _controlword(self, controlword: int) -> None:
        super()._controlword(controlword & ~0x08)


def test_a_state_not_reached_in_time_names_the_step() -> None:
    config = dataclasses.replace(CI_CIA402, state_timeout=0.3)
    with rig(emulator_class=_StuckEmulator, config=config) as (drive, _):
        drive.open()
        with pytest.raises(
            StartupError, match=r"enable operation: controlword 0x000f did not bring OPERATION ENABLED"
        ):
            drive.enable()


def test_a_drive_in_fault_is_reset_only_when_asked_for() -> None:
    config = dataclasses.replace(CI_CIA402)
    with rig(config=config) as (drive, emulator):
        assert emulator is not None
        time.sleep(0.05)
        with emulator._lock:
            emulator._fault(EMCY_OVERCURRENT)
        with pytest.raises(
            StartupError, match=r"the drive is in FAULT \(603F = 0x2310\).*reset_fault = true"
        ):
            drive.open()
    with rig(config=dataclasses.replace(config, reset_fault=True)) as (drive, emulator):
        assert emulator is not None
        time.sleep(0.05)
        with emulator._lock:
            emulator._fault(EMCY_OVERCURRENT)
        drive.open()
        drive.enable()
        assert emulator.state == S.OPERATION_ENABLED
        assert any("fault reset at start-up (603F = 0x2310)" in text for _, text in drive.events)


def test_each_failure_is_one_line_exit_2_and_no_run_folder(tmp_path: Path, remote_bus: str) -> None:
    """Through the command line: no drive on the bus; an EDS that is not one."""
    bench = tmp_path / "bench.toml"
    bench.write_text(CI_BENCH.read_text().replace("boot_timeout = 2.0", "boot_timeout = 0.3"))
    bad = tmp_path / "bad.eds"
    bad.write_text("this is not an EDS\n")
    bench_bad = tmp_path / "bench-bad.toml"
    bench_bad.write_text(CI_BENCH.read_text().replace("[cia402]\n", f'[cia402]\neds = "{bad.name}"\n'))
    for bench_file, bus, expected in (
        (bench, remote_bus, "start-up, reset communication: no boot-up from node 1"),
        (bench_bad, unique_bus(), "cia402.eds: "),
    ):
        out = tmp_path / "run"
        r = hil_run(bench_file, bus, out, tmp_path)
        assert r.returncode == 2, r.stdout + r.stderr
        errors = [line for line in r.stderr.strip().splitlines() if not line.startswith("note:")]
        assert len(errors) == 1 and expected in errors[0], r.stderr
        assert "Traceback" not in r.stderr
        assert not out.exists()


@pytest.mark.no_bus
def test_an_eds_edited_after_it_was_read_is_read_again(tmp_path: Path) -> None:
    """A bench's EDS is read once per version of the file (a sweep's points share it), never
    from a copy the file no longer is."""
    from hil.config import ConfigError

    eds = tmp_path / "drive.eds"
    eds.write_bytes(PACKAGED.read_bytes())
    bench = tmp_path / "bench.toml"
    bench.write_text(CI_BENCH.read_text().replace("[cia402]\n", f'[cia402]\neds = "{eds.name}"\n'))
    assert load_bench(bench).cia402.eds == str(eds.resolve())
    assert load_bench(bench).cia402.eds == str(eds.resolve())
    eds.write_text("this is not an EDS any more\n")
    with pytest.raises(ConfigError, match=r"cia402\.eds: .*not a readable EDS"):
        load_bench(bench)
    eds.unlink()
    with pytest.raises(ConfigError, match=r"cia402\.eds: .*no such EDS"):
        load_bench(bench)


# Supervision -------------------------------------------------------------------------------
def test_the_drives_heartbeat_lost_stops_the_run() -> None:
    with rig() as (drive, emulator):
        assert emulator is not None
        drive.open()
        drive.enable()
        periods(drive, 0.0, 0.1)
        emulator._heartbeat_period = 0.0  # the drive's heartbeat stops; its PDOs go on
        lost = time.monotonic()
        with pytest.raises(DriveTimeoutError, match=r"heartbeat lost: none from node 1"):
            periods(drive, 0.0, 5.0)
        # Within the timeout, and the loop's own period and one heartbeat of slack.
        assert time.monotonic() - lost < CI_CIA402.heartbeat_timeout + CI_CIA402.heartbeat_period + 0.2


def test_the_benchs_heartbeat_lost_takes_the_drive_out_of_operation() -> None:
    with rig() as (drive, emulator):
        assert emulator is not None
        drive.open()
        drive.enable()
        periods(drive, 1.0, 0.1)
        drive._heartbeat_stop.set()  # the bench's heartbeat stops; SYNC and RPDOs go on
        seen = periods(drive, 1.0, CI_CIA402.heartbeat_timeout + 0.3)
        assert emulator.stats.heartbeat_losses == 1
        assert emulator.state == S.SWITCH_ON_DISABLED  # 6007 = quick stop, then (605A = 2) disabled
        assert any(code == EMCY_HEARTBEAT for _, code, _ in drive._emcy)
        assert seen[-1].faults & Fault.WATCHDOG and seen[-1].faults & Fault.DRIVE_FAULT


def test_an_overcurrent_is_an_emcy_a_fault_and_an_event() -> None:
    low_clutch = dataclasses.replace(BENCH.limits, clutch_current=1.0)
    with rig(limits=low_clutch) as (drive, emulator):
        assert emulator is not None
        drive.open()
        drive.enable()
        seen = periods(drive, 3.0, 0.2)  # 3 A through a clutch that slips at 1 A
        faulted = [m for m in seen if m.faults & Fault.DRIVE_FAULT]
        assert faulted and faulted[-1].faults & Fault.OVERCURRENT
        assert emulator.state == S.FAULT and emulator.error_code == EMCY_OVERCURRENT
        assert any("EMCY 0x2310" in text for _, text in drive.events)
        drive.close()
        assert any("603F error code 0x2310" in text for _, text in drive.events)


def test_a_tpdo_that_stops_stops_the_run() -> None:
    with rig() as (drive, emulator):
        assert emulator is not None
        drive.open()
        drive.enable()
        periods(drive, 0.0, 0.1)
        emulator._tpdo_frames = []  # the drive goes on with heartbeats, not with TPDOs
        stopped = time.monotonic()
        repeats = [drive.read() for _ in range(3)]  # (within the TPDO timeout)
        assert len({m.t for m in repeats}) == 1, "a missed TPDO repeats the last sample, and its time"
        assert repeats[0].age < repeats[1].age < repeats[2].age
        with pytest.raises(DriveTimeoutError, match=r"TPDO timeout: no TPDO1 from node 1"):
            periods(drive, 0.0, 5.0)
        assert time.monotonic() - stopped < CI_CAN["status_timeout"] + 0.2
        assert drive.tpdo_missed > 0


class _LateOnce(Cia402Emulator):
    """Answers the SYNC after ``late_next`` is set 5 ms late: after the bench's deadline."""

    late_next = False

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.late_next:
            self.late_next = False
            time.sleep(0.005)
        super()._on_sync(can_id, data, timestamp)


def test_a_pause_of_the_bench_is_not_a_tpdo_timeout() -> None:
    """A synchronous drive owes no TPDO while the bench sends no SYNC. The timeout counted from
    the last TPDO, so a bench that paused beyond ``status_timeout`` (a stall under load) and
    then met one late reply stopped on a drive that had missed nothing (seen: "no TPDO1 from
    node 1 for 122.6 ms (2 missed SYNCs)")."""
    with rig(emulator_class=_LateOnce) as (drive, emulator):
        assert isinstance(emulator, _LateOnce)
        drive.open()
        drive.enable()
        periods(drive, 0.0, 0.1)
        time.sleep(CI_CAN["status_timeout"] + 0.05)  # no SYNC, no read
        missed = drive.tpdo_missed
        emulator.late_next = True
        seen = periods(drive, 0.0, 0.1)
        assert drive.tpdo_missed > missed, "the late reply was not late: nothing was tested"
        assert len(seen) > 10


def test_stopping_leaves_the_drive_disabled_and_pre_operational() -> None:
    with rig() as (drive, emulator):
        assert emulator is not None
        drive.open()
        drive.enable()
        periods(drive, 2.0, 0.2)
        drive.close()
        time.sleep(0.05)
        assert emulator.state == S.SWITCH_ON_DISABLED
        assert emulator.nmt == 127
        assert not emulator.drive.enabled  # the brake holds
        assert emulator.stats.heartbeat_losses == 0  # the bench said it would stop (1016 = 0)


# Runs and logs -----------------------------------------------------------------------------
def test_a_run_logs_a_can_file_that_canopen_decodes_from_the_eds_alone(tmp_path: Path) -> None:
    """``hil run --drive cia402`` on a virtual bus; its can.asc decoded with the EDS's object
    dictionary: the PDO mapping from the SDO writes in the log, TPDO1's position from it."""
    out = tmp_path / "run"
    r = hil_run(CI_BENCH, unique_bus(), out, tmp_path)
    metrics = passed_in_real_time(out, r.returncode, r.stdout + r.stderr, final_error_max=0.5e-3)
    assert metrics["can"]["tpdo_lost"] == 0 and metrics["command_interface"] == "current"
    od = canopen.import_od(str(PACKAGED), 1)
    mapping: dict[int, list[int]] = {}
    positions = []
    frames = list(can.ASCReader(str(out / "can.asc")))
    for msg in frames:
        data = bytes(msg.data)
        if msg.arbitration_id == 0x601 and len(data) == 8 and data[0] & 0xE0 == 0x20:  # SDO download
            index, sub = int.from_bytes(data[1:3], "little"), data[3]
            if index == 0x1A00 and sub:
                mapping.setdefault(index, []).append(int.from_bytes(data[4:8], "little"))
    entries = mapping[0x1A00]
    assert [e >> 16 for e in entries] == [0x6041, 0x6064, 0x6078]
    for msg in frames:
        if msg.arbitration_id == 0x181 and msg.is_rx:
            offset = 0
            for entry in entries:
                index, bits = entry >> 16, entry & 0xFF
                var = od[index]
                assert isinstance(var, canopen.objectdictionary.ODVariable)
                value = var.decode_raw(bytes(msg.data)[offset // 8 : (offset + bits) // 8])
                if index == 0x6064:
                    positions.append(value / 1e6)  # [cia402] counts_per_metre
                offset += bits
    trace = np.genfromtxt(out / "trace.csv", delimiter=",", names=True)
    measured = trace["x_meas"][np.isfinite(trace["x_meas"])]
    assert len(positions) >= 0.9 * len(measured)
    # The log's positions are the trace's measurements (1 count = 1 um), in order.
    assert set(np.round(measured * 1e6).astype(int)) <= set(np.round(np.array(positions) * 1e6).astype(int))


def test_the_paper_move_across_processes(tmp_path: Path, remote_bus: str) -> None:
    """``hil emulate --drive cia402`` and ``hil run --drive cia402`` as a user starts them."""
    from hil.bench.rig import start_emulator, stop_process

    emulator = start_emulator(remote_bus, "paper-tf3", bench=CI_BENCH, drive="cia402")
    out = tmp_path / "run"
    try:
        r = hil_run(CI_BENCH, remote_bus, out, tmp_path)
    finally:
        stop_process(emulator)
    m = passed_in_real_time(out, r.returncode, r.stdout + r.stderr, final_error_max=0.5e-3)
    assert m["can"]["tpdo_lost"] == 0
    assert m["can"]["sync_to_tpdo_us"]["p50"] is not None
    # A real drive's figures (they were "-"): J (7) of the measured position, the estimated
    # speed and the measured current; energy through R i + ke v (6078 is measured).
    assert m["cost_j"] > 0 and m["cost_state"].startswith("measured")
    assert m["copper_loss_j"] > 0 and m["energy_delivered_j"] > 0 and m["not_computed"] == {}
    tr = np.loadtxt(out / "trace.csv", delimiter=",", skiprows=1, usecols=(0, 4))
    assert tr[-1, 1] == 0.0  # the run ends without torque


def test_the_bench_configures_what_the_eds_has_and_notes_the_rest(tmp_path: Path) -> None:
    """A drive without 6007, 60C2 or 1016 still starts; what was not written is noted."""
    lean = eds_variant(tmp_path, "lean", {}, without=("6007", "60C2", "1016"))
    with rig(drive_eds=lean, bench_eds=lean) as (drive, _):
        drive.open()
        drive.enable()
        periods(drive, 1.0, 0.05)
        assert any(n.startswith("6007") for n in drive.notes)
        assert any(n.startswith("1016") for n in drive.notes)


def test_the_current_interface_config_is_checked() -> None:
    with pytest.raises(ValueError, match="at least twice current_bandwidth"):
        DriveConfig(current_bandwidth=8e3, current_loop_rate=10e3)
    with pytest.raises(ValueError, match="longer than heartbeat_period"):
        Cia402Config(heartbeat_period=0.5, heartbeat_timeout=0.2)


def test_a_drive_that_keeps_its_own_period_torque_and_counter_still_starts(tmp_path: Path) -> None:
    """6076, 1019, 1006 and 60C2 read-only: best effort, noted; SYNC goes without a counter."""
    edits = {key: {"AccessType": "ro"} for key in ("6076", "1019", "1006", "60C2sub1", "60C2sub2")}
    stubborn = eds_variant(tmp_path, "stubborn", edits)
    with rig(drive_eds=stubborn, bench_eds=stubborn) as (drive, emulator):
        assert emulator is not None
        drive.open()
        drive.enable()
        periods(drive, 1.0, 0.05)
        for index in ("6076", "1019", "1006", "60C2"):
            assert any(n.startswith(index) and "left as the drive has it" in n for n in drive.notes), index
        assert not drive._sync_counted


def test_the_current_is_scaled_by_the_rated_current_the_drive_keeps(tmp_path: Path) -> None:
    """6075 read-only at 2 A (the bench says 5 A): per mille of the drive's 2 A, both ways."""
    fixed = eds_variant(tmp_path, "fixed-6075", {"6075": {"AccessType": "ro", "DefaultValue": "2000"}})
    with rig(drive_eds=fixed, bench_eds=fixed) as (drive, emulator):
        assert emulator is not None
        drive.open()
        drive.enable()
        periods(drive, 1.5, 0.2)
        assert any(n.startswith("6075 reads 2 A") for n in drive.notes)
        assert emulator._raw(0x6071) == 750  # 1.5 A of 2 A
        # The drive's peak, 10 A / 0.9 (no [drive] peak_current) of 2 A; the bench's limit below it.
        assert emulator._raw(0x6073) == round(1000 * 10 / 0.9 / 2)
        periods(drive, 12.0, 0.01)  # (beyond max_current)
        assert emulator._raw(0x6071) == 5000  # the bench's own limit, max_current 10 A of 2 A
        assert abs(drive.read().current - emulator.drive.true_state()[2]) < 0.05


def test_a_drive_without_a_heartbeat_is_watched_by_its_tpdos(tmp_path: Path) -> None:
    silent = eds_variant(tmp_path, "no-heartbeat", {}, without=("1017",))
    with rig(drive_eds=silent, bench_eds=silent) as (drive, emulator):
        assert emulator is not None
        drive.open()
        drive.enable()
        periods(drive, 0.5, 0.5)  # longer than the heartbeat timeout: no heartbeat, no stop
        assert any(n.startswith("1017") for n in drive.notes)
        emulator._tpdo_frames = []
        with pytest.raises(DriveTimeoutError, match="TPDO timeout"):
            periods(drive, 0.0, 5.0)


def test_a_drive_that_leaves_cst_is_a_drive_fault() -> None:
    """Someone switches the drive to CSP at its own panel mid-run: TPDO2's 6061 says so."""
    with rig() as (drive, emulator):
        assert emulator is not None
        drive.open()
        drive.enable()
        assert not periods(drive, 1.0, 0.05)[-1].faults
        with emulator._lock:
            emulator.node.data_store[0x6060] = {0: bytes([8])}
            emulator._cache.clear()
        seen = periods(drive, 1.0, 0.05)
        assert seen[-1].faults & Fault.DRIVE_FAULT
        assert not emulator.drive.enabled  # and the drive applies no torque outside CST


def test_the_controllers_limit_keeps_a_margin_below_the_drives_peak() -> None:
    assert DriveConfig(max_current=9.0, peak_current=10.0).drive_peak_current == 10.0
    assert DriveConfig(max_current=9.0).drive_peak_current == pytest.approx(10.0)
    with pytest.raises(ValueError, match="10 A leaves no margin below the drive's peak_current 10 A"):
        DriveConfig(max_current=10.0, peak_current=10.0)


def test_the_emulator_boots_with_its_boot_up_alone_and_canopen_waits_for_it(tmp_path: Path) -> None:
    """With 1017 = 0 a reset gives the boot-up and nothing after it on 0x701 (a heartbeat a
    moment later hid the boot-up from canopen's ``wait_for_bootup``); an outside master waits for
    it five times of five."""
    quiet = eds_variant(tmp_path, "no-producer", {"1017": {"DefaultValue": "0"}})
    with rig(drive_eds=quiet, bench_eds=quiet, emulate=True) as (drive, emulator):
        assert emulator is not None
        network = canopen.Network()
        network.connect(interface="virtual", channel=drive.can_config.bus.partition(":")[2])
        seen: list[tuple[float, bytes]] = []
        network.subscribe(0x701, lambda _id, data, _t: seen.append((time.monotonic(), bytes(data))))
        node = network.add_node(1, str(quiet))
        try:
            for _ in range(5):
                seen.clear()
                node.nmt.send_command(0x82)
                node.nmt.wait_for_bootup(2.0)
                time.sleep(0.2)
                assert [data for _, data in seen] == [b"\x00"], seen
        finally:
            network.disconnect()


def test_an_eds_with_a_default_that_is_no_number_is_refused(tmp_path: Path) -> None:
    """canopen keeps a DefaultValue it cannot read as None: the emulator served such an EDS."""
    from drivers.cia402 import load_eds

    bad = eds_variant(tmp_path, "lots", {"6072": {"DefaultValue": "lots"}})
    with pytest.raises(ValueError, match=r"6072\.0 DefaultValue 'lots' is not a number of its type"):
        load_eds(bad, 1)
    with pytest.raises(ValueError, match="not a number of its type"):
        Cia402Emulator(
            BENCH.plant, BENCH.limits, BENCH.sensor, dataclasses.replace(BENCH.can, bus=unique_bus()),
            CI_CIA402, BENCH.drive, bad, BENCH.loop.dt,
        )  # fmt: skip

"""The CAN drive: the DBC protocol, the emulator, buses across a process boundary."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import can
import cantools
import numpy as np
import pytest
from helpers import CI_BENCH, HIL_ENV, hil_process, passed_in_real_time, run_hil
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.base import DriveError, Fault
from drivers.can_drive import CanDrive
from drivers.can_protocol import (
    CanConfig,
    Receiver,
    bus_load,
    dbc_path,
    encode_command,
    encode_status,
    frame_bits,
    parse_bus_spec,
    serving,
)
from drivers.emulator import DriveEmulator
from hil.bench import rig
from hil.bench.rig import stop_process
from hil.config import load_bench

CONFIG = CanConfig()
#: The messages of the packaged actuator map's DBC.
COMMAND, STATUS = "BENCH_COMMAND", "DRIVE_STATUS"


def test_dbc_defines_the_documented_frames():
    db = cantools.database.load_file(dbc_path())
    cmd, status = db.get_message_by_name(COMMAND), db.get_message_by_name(STATUS)
    assert (cmd.frame_id, cmd.length, cmd.cycle_time) == (0x200, 4, 1)
    assert (status.frame_id, status.length, status.cycle_time) == (0x180, 8, 1)
    assert {s.name for s in cmd.signals} == {"voltage_setpoint", "enable", "clear_faults", "counter"}
    assert {"position", "current", "fault_watchdog", "counter", "command_counter"} <= {
        s.name for s in status.signals
    }


def test_command_and_status_round_trip_through_cantools():
    db = cantools.database.load_file(dbc_path())
    msg = encode_command(CONFIG, -23.456, True, False, 300)
    assert msg.arbitration_id == 0x201
    assert db.decode_message(COMMAND, msg.data) == {
        "voltage_setpoint": pytest.approx(-23.46),
        "enable": 1,
        "clear_faults": 0,
        "counter": 300 % 256,
    }
    msg = encode_status(CONFIG, 0.0123456, -2.5, Fault.WATCHDOG | Fault.END_STOP, False, 7, 9)
    values = db.decode_message(STATUS, msg.data)
    assert values["position"] == pytest.approx(0.012346, abs=1e-9)
    assert (
        values["fault_watchdog"] == 1 and values["fault_end_stop"] == 1 and values["fault_overcurrent"] == 0
    )
    assert (values["counter"], values["command_counter"], values["enabled"]) == (7, 9, 0)


def status_frames(n: int, start: int = 0) -> list[can.Message]:
    return [encode_status(CONFIG, 0.01, 0.0, Fault.NONE, True, start + k, 0) for k in range(n)]


def test_receiver_rejects_and_counts_bad_frames():
    rx = Receiver("status", CONFIG.status_id)
    good = status_frames(6)
    assert rx.accept(good[0]) is not None
    assert rx.accept(can.Message(arbitration_id=0x123, data=good[1].data, is_extended_id=False)) is None
    assert rx.rejected == {}  # foreign IDs are ignored, not counted
    assert (
        rx.accept(can.Message(arbitration_id=CONFIG.status_id, data=good[1].data[:5], is_extended_id=False))
        is None
    )
    assert rx.accept(good[0]) is None  # repeated counter
    assert rx.accept(good[1]) is not None
    assert rx.accept(good[3]) is None  # skipped counter 2: rejected, re-synchronised
    assert rx.accept(good[4]) is not None
    # Out of range: current raw 0x7FFF = 32.767 A > 30 A.
    data = bytearray(good[5].data)
    data[3:5] = (0x7FFF).to_bytes(2, "little")
    assert (
        rx.accept(can.Message(arbitration_id=CONFIG.status_id, data=bytes(data), is_extended_id=False))
        is None
    )
    assert rx.rejected == {"length": 1, "repeated_counter": 1, "skipped_counter": 1, "range": 1}
    assert rx.lost == 1


@settings(max_examples=300, deadline=None)
@given(
    arbitration_id=st.sampled_from([CONFIG.command_id, CONFIG.status_id, 0x000, 0x7FF]),
    data=st.binary(min_size=0, max_size=8),
)
def test_fuzzed_frames_never_crash_and_are_never_applied_unless_valid(arbitration_id, data):
    """Random and truncated frames into the drive emulator's command path."""
    emulator = DriveEmulator_for_fuzz()
    msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
    emulator.on_message(msg)
    values = Receiver("command", CONFIG.command_id).accept(msg)
    applied = emulator.stats.commands_applied
    # A frame applies only if it is a valid enabling command (first counter: no history).
    assert applied == (1 if values is not None and values["enable"] else 0)
    if values is None:
        assert not emulator.drive.enabled


def DriveEmulator_for_fuzz() -> DriveEmulator:
    from drivers.plant import Limits, PlantParams
    from drivers.simulated import SensorConfig

    return DriveEmulator(PlantParams(), Limits(), SensorConfig(), CONFIG, (0.05, 0.0, 0.0))


def test_bus_spec_and_bus_load():
    assert parse_bus_spec("remote:ws://127.0.0.1:54701/") == ("remote", "ws://127.0.0.1:54701/")
    with pytest.raises(ValueError, match="INTERFACE:CHANNEL"):
        parse_bus_spec("vcan0")
    with pytest.raises(ValueError, match="unknown python-can interface"):
        parse_bus_spec("nosuch:x")
    assert frame_bits(8) == (111, 135)
    load = bus_load(CONFIG, 1000.0)
    # 4-byte command (79..95 bits) + 8-byte status (111..135 bits) per ms at 500 kbit/s.
    assert load["load_percent_min"] == pytest.approx(100 * (79 + 111) * 1000 / 500_000)
    assert load["load_percent_worst"] == pytest.approx(100 * (95 + 135) * 1000 / 500_000)


def exchange(bus_spec: str, seconds: float = 0.5, emulator_in_thread: bool = True):
    """Cyclic 1 kHz exchange between a CanDrive and an emulator on ``bus_spec``."""
    from drivers.plant import Limits, PlantParams
    from drivers.simulated import SensorConfig

    config = CanConfig(bus=bus_spec, watchdog_timeout=0.1, status_timeout=0.1)  # as CI_BENCH
    stop = threading.Event()
    if emulator_in_thread:
        emulator = DriveEmulator(PlantParams(), Limits(), SensorConfig(), config, (0.05, 0.0, 0.0))
        ready = threading.Event()
        thread = threading.Thread(target=emulator.serve, args=(stop, None, ready.set), daemon=True)
        thread.start()
        ready.wait(5)
    t0 = time.monotonic()
    drive = CanDrive(config, lambda: time.monotonic() - t0)
    drive.open()
    drive.enable()
    try:
        positions = []
        for _k in range(int(seconds * 1000)):
            drive.command(12.0)
            positions.append(drive.read().position)
            time.sleep(0.001)
    finally:
        drive.disable()
        drive.close()
        stop.set()
        if emulator_in_thread:
            thread.join(5)
    return drive.can_metrics(), np.array(positions)


@pytest.mark.parametrize("interface", ["virtual", "remote", "socketcan"])
def test_cyclic_exchange_over_each_interface(interface, request):
    if interface == "socketcan":
        if not Path("/sys/class/net/vcan0").exists():
            pytest.skip(
                "no vcan0: this kernel has no SocketCAN (`ip link add dev vcan0 type vcan` where it does)"
            )
        spec = "socketcan:vcan0"
    elif interface == "remote":
        spec = request.getfixturevalue("remote_bus")
    else:
        spec = f"virtual:exchange-{os.getpid()}"
    metrics, positions = exchange(spec)
    assert metrics["frames_sent"] >= 500
    assert metrics["frames_received"] > 400
    assert metrics["frames_lost"] == 0 and metrics["rejected"] == {}
    assert positions[-1] > positions[0] + 1e-4  # +12 V moved the emulated stroke out
    assert metrics["latency_us"]["p50"] is not None


def test_a_status_read_again_is_the_same_sample_with_the_same_time():
    """The supervisor tells a repeated sample (no new status since the last read) by its time.
    A time worked back from the sample's age at each read moved by the microseconds between two
    clock reads, so about half the repeats passed as new samples: on a loaded machine whose
    notifier thread fell behind, a run tripped sensor-implausible on its own stale position."""
    with emulated_drive() as (drive, stop_emulator):
        fresh = drive.read()
        stop_emulator()  # the drive goes silent: every read from now on repeats its last status
        time.sleep(0.02)  # (a status on its way as the drive stopped is taken in first)
        last = drive.read()
        repeats = []
        for _ in range(5):
            time.sleep(0.005)
            repeats.append(drive.read())
        assert last.t >= fresh.t
        assert {m.t for m in repeats} == {last.t}
        ages = [m.age for m in (last, *repeats)]
        assert ages == sorted(ages) and ages[-1] >= ages[0] + 0.02  # its age grows, its time does not


def test_a_status_that_waited_in_the_queue_is_read_as_old_as_it_is():
    """Statuses are stamped when they were on the bus, not when the notifier thread got round to
    them: after a stall of this process its queue holds statuses tens of milliseconds old, which
    were read as fresh (age 0, sampled now) while the loop took them for the position of now."""
    with emulated_drive() as (drive, _):
        assert drive._notifier is not None
        held, ages = threading.Event(), []

        def probe(msg: can.Message) -> None:  # after the drive's own listener, in its thread
            if not held.is_set():
                held.set()
                time.sleep(0.05)  # the notifier thread held up: 50 statuses queue behind
                return
            before = time.time() - msg.timestamp
            m = drive.read()  # (the status just taken in)
            ages.append((before, m.age, time.time() - msg.timestamp, drive._now() - m.t))

        drive._notifier.add_listener(probe)
        time.sleep(0.15)
        drive._notifier.remove_listener(probe)
        time.sleep(0.01)  # (a call of it under way ends before the drive closes)
    assert len(ages) > 30
    for before, age, after, since_sampled in ages:
        assert before - 1e-4 <= age <= after + 1e-4  # the status's age on the bus
        assert since_sampled >= age - 1e-4  # and its time, on the loop's clock, is when it was sent
    assert max(age for _, age, _, _ in ages) > 0.02  # the first of the queue: up to 50 ms old


@contextlib.contextmanager
def emulated_drive():
    """A CanDrive, opened, and an emulator serving it in a thread (and a call to stop that)."""
    from drivers.plant import Limits, PlantParams
    from drivers.simulated import SensorConfig

    config = CanConfig(bus=f"virtual:queue-{time.monotonic_ns()}", watchdog_timeout=0.1, status_timeout=0.1)
    emulator = DriveEmulator(PlantParams(), Limits(), SensorConfig(), config, (0.05, 0.0, 0.0))
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=emulator.serve, args=(stop, None, ready.set), daemon=True)
    thread.start()
    assert ready.wait(5)

    def stop_emulator() -> None:
        stop.set()
        thread.join(5)

    t0 = time.monotonic()
    drive = CanDrive(config, lambda: time.monotonic() - t0)
    try:
        drive.open()
        yield drive, stop_emulator
    finally:
        drive.close()
        stop_emulator()


@pytest.mark.parametrize("map_name", ["actuator", "spreader-ecu"])
def test_an_emulator_in_the_benchs_process_sleeps_to_each_status_and_does_not_spin(map_name, monkeypatch):
    """In a thread of the bench's process an emulator that spins before each status holds the
    interpreter's lock that the bench's loop waits for at its tick (a J1939 run skipped more
    than half of its periods). Its clock reads tell: a spin reads it hundreds of times a status."""
    import drivers.emulator as emulator_module
    from drivers.plant import Limits, PlantParams
    from drivers.simulated import SensorConfig

    reads = [0]

    def monotonic() -> float:
        reads[0] += 1
        return time.monotonic()

    monkeypatch.setattr(emulator_module, "time", SimpleNamespace(monotonic=monotonic, sleep=time.sleep))
    node = {"map": map_name, "node_id": 0x80} if map_name != "actuator" else {}
    config = CanConfig(bus=f"virtual:spin-{time.monotonic_ns()}", **node)  # type: ignore[arg-type]
    emulator = DriveEmulator(PlantParams(), Limits(), SensorConfig(), config)
    with serving(emulator, "drive-emulator"):  # (as --drive can serves it on a virtual bus)
        time.sleep(0.3)
    assert emulator.stats.status_sent > 100  # it served
    assert reads[0] / emulator.stats.status_sent < 20


def test_no_drive_on_the_bus_is_a_clear_drive_error():
    drive = CanDrive(CanConfig(bus=f"virtual:empty-{os.getpid()}"), time.monotonic)
    with pytest.raises(DriveError, match=r"no valid status from the drive .* the bus was silent"):
        drive.open()
    drive.close()


def start_emulator(bus: str, scenario: str):
    return rig.start_emulator(bus, scenario, env=HIL_ENV, bench=CI_BENCH)  # returns once on the bus


def run_over_can(scenario: str, bus: str, out):
    return hil_process(
        "run", scenario, "--drive", "can", "--bus", bus, "--bench", str(CI_BENCH), "--out", str(out)
    )


def test_paper_scenario_over_can_across_processes(tmp_path, remote_bus):
    """Bus server, emulator and bench in three OS processes; the move arrives as in simulation.

    Tolerance 0.2 mm: the CAN loop sees the drive's 1 um position through a 1 ms status period
    and up to ~1.5 ms command-to-status latency, against 0.04 mm in virtual time."""
    emulator = start_emulator(remote_bus, "paper-tf2")
    out = tmp_path / "run"
    try:
        bench = run_over_can("paper-tf2", remote_bus, out)
        stdout, stderr = bench.communicate(timeout=60)
    finally:
        stop_process(emulator)
    _, emu_err = emulator.communicate(timeout=10)
    assert emulator.returncode == 0 and "stopped:" in emu_err
    m = passed_in_real_time(out, bench.returncode, stdout + stderr, final_error_max=0.2e-3)
    assert m["drive"] == "can"
    # The move's analysis from the state it started in as the bench estimated it (no truth).
    (move,) = m["moves"]
    assert move["tf_feasible"] is True and 0.9 < move["min_time_bound_s"] < move["tf_s"], move
    can_m = m["can"]
    assert can_m["frames_lost"] == 0 and can_m["rejected"] == {}
    loop = m["loop"]
    # One command per period run; the periods run and those skipped after stalls make the 3 s.
    assert loop["steps"] + loop["skipped_periods"] == 3000
    assert can_m["frames_sent"] >= loop["steps"] and can_m["frames_received"] >= 2900
    # The log decodes with the DBC, frame for frame.
    db = cantools.database.load_file(dbc_path())
    sent = received = 0
    for msg in can.ASCReader(str(out / "can.asc")):
        name = {0x201: COMMAND, 0x181: STATUS}[msg.arbitration_id]
        db.decode_message(name, msg.data)
        sent += not msg.is_rx
        received += msg.is_rx
    assert sent == can_m["frames_sent"]
    assert received >= can_m["frames_received"]
    tr = np.loadtxt(out / "trace.csv", delimiter=",", skiprows=1, usecols=(0, 4))
    assert tr[-1, 1] == 0.0  # the final 0 V command


def test_watchdog_stops_the_actuator_when_the_bench_dies(tmp_path, remote_bus):
    """SIGKILL the bench mid-move: the emulated drive stops within its watchdog time and holds."""
    emulator = start_emulator(remote_bus, "paper-tf3")
    out = tmp_path / "run"
    listener = can.Bus(interface="remote", channel=remote_bus.partition(":")[2])
    try:
        bench = run_over_can("paper-tf3", remote_bus, out)
        db = cantools.database.load_file(dbc_path())
        deadline = time.monotonic() + 30
        moving = False
        while time.monotonic() < deadline and not moving:  # wait until the stroke moves
            msg = listener.recv(1.0)
            if msg is not None and msg.arbitration_id == 0x181:
                moving = db.decode_message(STATUS, msg.data)["position"] < 0.095
        assert moving, "the move never started"
        os.kill(bench.pid, signal.SIGKILL)
        killed = time.time()  # frames carry their send time on the wall clock of this machine
        bench.wait(10)
        samples = []
        deadline = time.monotonic() + 10
        # Read on, through any backlog, until frames sent 0.5 s after the kill arrive.
        while time.monotonic() < deadline and (not samples or samples[-1][0] < 0.5):
            msg = listener.recv(0.1)
            if msg is not None and msg.arbitration_id == 0x181:
                samples.append((msg.timestamp - killed, db.decode_message(STATUS, msg.data)))
    finally:
        listener.shutdown()
        stop_process(emulator)
    watchdog = load_bench(CI_BENCH).can.watchdog_timeout
    late = [v for t, v in samples if t > watchdog + 0.01]  # 10 ms: the emulator's own period and jitter
    assert late, "no status after the kill"
    assert all(v["fault_watchdog"] == 1 and v["enabled"] == 0 for v in late)
    held = np.array([v["position"] for v in late])
    # The brake holds: what varies is the 10 um sensor noise; still moving it would cover
    # more than 5 mm in this window.
    spread = float(held.max() - held.min())
    assert spread < 0.1e-3


def test_status_timeout_stops_the_run_safely(tmp_path, remote_bus):
    """The emulator dies mid-run: the bench commands 0 V, stops, and its files are complete."""
    emulator = start_emulator(remote_bus, "paper-tf3")
    out = tmp_path / "run"
    try:
        bench = run_over_can("paper-tf3", remote_bus, out)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (
            (out / "trace.csv").exists() and (out / "trace.csv").stat().st_size > 30_000
        ):
            time.sleep(0.05)
        emulator.kill()
        stdout, stderr = bench.communicate(timeout=30)
    finally:
        stop_process(emulator)
    assert bench.returncode == 1, stderr
    assert "Traceback" not in stderr
    assert "status timeout" in stdout
    m = json.loads((out / "metrics.json").read_text())
    assert m["end_reason"].startswith("drive fault: the drive stopped answering at t = ")
    assert "status timeout" in m["end_reason"]
    tr = np.loadtxt(out / "trace.csv", delimiter=",", skiprows=1, usecols=(0, 4))
    assert tr[-1, 1] == 0.0 and len(tr) == m["loop"]["steps"] + 1


def test_bad_bus_spec_is_exit_2(tmp_path):
    proc = hil_process("run", "paper-tf2", "--drive", "can", "--bus", "vcan0", cwd=tmp_path)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "INTERFACE:CHANNEL" in stderr and len(stderr.strip().splitlines()) == 1


class _FaultyForever(DriveEmulator):
    """A drive whose watchdog fault does not clear (clear_faults is ignored)."""

    def on_message(self, msg: can.Message) -> None:
        super().on_message(msg)
        self.faults |= Fault.WATCHDOG


@pytest.mark.parametrize("clears", [True, False])
def test_a_fault_latched_before_the_run_is_cleared_at_open_or_refused(clears):
    """A drive that a previous run left with its watchdog fault latched: the bench's open sends
    clear_faults until the status says it is gone (the run does not trip on its first read), or
    names the fault that stays."""
    from drivers.plant import Limits, PlantParams
    from drivers.simulated import SensorConfig

    config = CanConfig(bus=f"virtual:latched-{time.monotonic_ns()}", watchdog_timeout=0.1, status_timeout=0.1)
    kind = DriveEmulator if clears else _FaultyForever
    emulator = kind(PlantParams(), Limits(), SensorConfig(), config, (0.05, 0.0, 0.0))
    emulator.faults = Fault.WATCHDOG
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=emulator.serve, args=(stop, None, ready.set), daemon=True)
    thread.start()
    ready.wait(5)
    drive = CanDrive(config, time.monotonic)
    try:
        if clears:
            drive.open()
            assert not drive.read().faults & Fault.WATCHDOG
        else:
            with pytest.raises(
                DriveError, match=r"reports watchdog and does not clear it on [0-9]+ clear_faults pulses"
            ):
                drive.open()
    finally:
        drive.close()
        stop.set()
        thread.join(5)


class _LatchesAgain(DriveEmulator):
    """An ECU that acknowledges on the edge, and whose fault comes back once after the first
    acknowledge: only a second edge clears it (a level held at 1 never gives one)."""

    relatched = False

    def on_message(self, msg: can.Message) -> None:
        had = bool(self.faults & Fault.WATCHDOG)
        super().on_message(msg)
        if had and not self.faults & Fault.WATCHDOG and not self.relatched:
            self.relatched = True
            self.faults |= Fault.WATCHDOG


def _serving(emulator: DriveEmulator) -> tuple[threading.Event, threading.Thread]:
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=emulator.serve, args=(stop, None, ready.set), daemon=True)
    thread.start()
    assert ready.wait(5)
    return stop, thread


def test_an_edge_triggered_acknowledge_gets_a_pulse_an_attempt():
    from drivers.plant import Limits, PlantParams
    from drivers.simulated import SensorConfig

    config = CanConfig(bus=f"virtual:edge-{time.monotonic_ns()}", watchdog_timeout=0.1, status_timeout=0.1)
    emulator = _LatchesAgain(PlantParams(), Limits(), SensorConfig(), config, (0.05, 0.0, 0.0))
    emulator.faults = Fault.WATCHDOG
    stop, thread = _serving(emulator)
    drive = CanDrive(config, time.monotonic)
    try:
        drive.open()
        assert emulator.relatched and not drive.read().faults & Fault.WATCHDOG
    finally:
        drive.close()
        stop.set()
        thread.join(5)


def test_the_drives_own_fault_code_name_is_in_the_line_the_measurement_and_the_metrics():
    """The J1939 ECU reports its fault code OVERCURRENT (the DBC's name), which the map gives
    the bench's overcurrent bit: both appear, in the refusal, the events and metrics."""
    from drivers.plant import Limits, PlantParams
    from drivers.simulated import SensorConfig

    config = CanConfig(
        bus=f"virtual:code-{time.monotonic_ns()}", map="spreader-ecu", node_id=0x80,
        watchdog_timeout=0.1, status_timeout=0.1,
    )  # fmt: skip
    emulator = _FaultyForever(PlantParams(), Limits(), SensorConfig(), config, (0.05, 0.0, 0.0))
    emulator.faults = Fault.OVERCURRENT
    stop, thread = _serving(emulator)
    drive = CanDrive(config, time.monotonic)
    try:
        with pytest.raises(DriveError, match=r"reports overcurrent.* \(the drive's code: OVERCURRENT\)"):
            drive.open()
        figures = drive.can_metrics()
        assert figures["drive_fault_codes"].get("OVERCURRENT", 0) >= 1
        assert any("drive fault code OVERCURRENT" in e["text"] for e in figures["events"])
    finally:
        drive.close()
        stop.set()
        thread.join(5)


def test_the_drives_code_names_the_trip_of_the_supervisor():
    from drivers.base import Measurement
    from hil.bench.safety import drive_fault_cause

    m = Measurement(0.0, 0.0, 0.0, Fault.OVERCURRENT, 0.0, "PHASE_SHORT")
    assert (
        drive_fault_cause(int(m.faults), m.codes)
        == "the drive reports overcurrent (the drive's code: PHASE_SHORT)"
    )


def test_a_map_too_narrow_is_refused_before_any_bus_opens(tmp_path):
    """The actuator map's set-point spans +-300 V: a 400 V supply is refused by the map, before
    the bus (no server at port 1) is tried."""
    from helpers import MOVE_SCENARIO

    scenario = tmp_path / "high.toml"
    scenario.write_text(MOVE_SCENARIO.replace("supply_voltage = 100.0", "supply_voltage = 400.0"))
    nowhere = "remote:ws://127.0.0.1:1/"
    r = run_hil("run", str(scenario), "--drive", "can", "--bus", nowhere, "--out", "r", cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--drive can" in lines[0] and "voltage" in lines[0], lines
    assert "--bus" not in lines[0]


@pytest.mark.parametrize("kind", ["can", "cia402"])
def test_hil_emulate_whose_bus_server_goes_away_says_so_and_exits_1(kind):
    """The server killed under a running emulator: one line, exit 1, no traceback, within 5 s."""
    from hil.bench.rig import start_emulator as start
    from hil.bench.rig import start_remote_bus

    server, bus = start_remote_bus("gone")
    emulator = start(bus, drive=kind)
    server.kill()
    server.wait()
    try:
        emulator.wait(5)
    finally:
        if emulator.poll() is None:
            emulator.kill()
    assert emulator.stderr is not None
    err = emulator.stderr.read()
    assert emulator.returncode == 1, err
    assert "went away" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err

"""Signal maps (:mod:`drivers.signal_map`): a drive's own DBC, read by cantools, mapped onto what
the bench needs. The J1939 example map is checked against its DBC read by cantools alone, and
its CRC against a bitwise CRC-8/SAE-J1850 written from the standard's parameters."""

from __future__ import annotations

import dataclasses
import functools
import operator
import subprocess
import threading
import time
import tomllib
from collections import Counter
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest
import tomli_w
from helpers import CI_BENCH, HIL, HIL_ENV, ROOT, passed_in_real_time

from drivers.base import DriveTimeoutError, Fault
from drivers.can_drive import CanDrive
from drivers.can_protocol import CanConfig, Receiver, signal_map_of
from drivers.emulator import DriveEmulator
from drivers.map_files import MapError, maps_dir
from drivers.signal_map import crc8_sae_j1850, load_signal_map
from hil.config import load_bench

MAPS = maps_dir()
ECU = CanConfig(map="spreader-ecu", node_id=0x80)
ECU_DBC = cantools.database.load_file(MAPS / "spreader-ecu.dbc")
#: The bench of the real-time CAN tests (timeouts for a shared CI machine).
BENCH = tomllib.loads(CI_BENCH.read_text())


def bench_with(path: Path, **can: object) -> Path:
    """The CI bench with some ``[can]`` keys changed, written to ``path``."""
    doc = {**BENCH, "can": {**BENCH.get("can", {}), **can}}
    path.write_text(tomli_w.dumps(doc))
    return path


def crc8_j1850_bitwise(data: bytes) -> int:
    """CRC-8/SAE-J1850 bit by bit: poly 0x1D, init 0xFF, no reflection, xorout 0xFF."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def test_the_crc_is_the_standards():
    assert crc8_sae_j1850(b"123456789") == crc8_j1850_bitwise(b"123456789") == 0x4B
    for data in (b"", b"\x00" * 7, bytes(range(7)), b"\xff" * 7):
        assert crc8_sae_j1850(data) == crc8_j1850_bitwise(data)


def test_a_j1939_command_decodes_with_the_dbc_alone():
    smap = signal_map_of(ECU)
    msg = smap.encode_command(-23.456, True, False, 37, ECU.command_id)
    assert msg.is_extended_id
    pgn = cantools.j1939.frame_id_unpack(msg.arbitration_id)
    assert (pgn.priority, pgn.pdu_format, pgn.pdu_specific, pgn.source_address) == (3, 0xEF, 0x80, 0xF9)
    values = ECU_DBC.get_message_by_name("ACT_CMD").decode(msg.data)
    assert values["ACT_VoltReq"] == pytest.approx(-23.46, abs=0.006)  # 0.01 V, offset -320 V
    assert values["ACT_Enable"] == "ON" and values["ACT_ClrFlt"] == "NO" and values["ACT_Mode"] == "VOLTAGE"
    assert values["ACT_AliveCnt"] == 37 % 16  # a 4-bit counter
    assert msg.data[7] == crc8_j1850_bitwise(bytes(msg.data[:7]))


def test_a_j1939_status_carries_mm_ma_the_state_and_the_fault_code():
    smap = signal_map_of(ECU)
    msg = smap.encode_status(0.0123456, -2.5, Fault.WATCHDOG, False, 7, 0, ECU.status_id)
    values = ECU_DBC.get_message_by_name("ACT_STAT").decode(msg.data)
    assert values["ACT_Pos"] == pytest.approx(12.35, abs=0.006) and values["ACT_Curr"] == -2500
    assert values["ACT_State"] == "FAULT" and values["ACT_FltCode"] == "WATCHDOG"
    position, current, faults, enabled, echo = smap.status_of(
        ECU_DBC.get_message_by_name("ACT_STAT").decode(msg.data, decode_choices=False)
    )
    assert position == pytest.approx(0.01235, abs=6e-6) and current == pytest.approx(-2.5)
    assert faults == Fault.WATCHDOG | Fault.DRIVE_FAULT and not enabled and echo is None


def _status_frames(n: int, start: int = 0) -> list[can.Message]:
    smap = signal_map_of(ECU)
    return [smap.encode_status(0.01, 0.0, Fault.NONE, True, start + k, 0, ECU.status_id) for k in range(n)]


def test_the_receiver_checks_crc_counter_pgn_and_source_address():
    rx = Receiver("status", ECU.status_id, signal_map_of(ECU))
    frames = _status_frames(20, start=10)  # the 4-bit counter wraps 15 -> 0 inside
    assert all(rx.accept(f) is not None for f in frames[:10])
    bad = frames[10]
    bad.data = bytearray(bad.data)
    bad.data[0] ^= 0x01  # one bit flipped: the CRC no longer holds
    assert rx.accept(bad) is None and rx.rejected["checksum"] == 1
    assert rx.accept(frames[12]) is None and rx.rejected["skipped_counter"] == 1  # frame 11 lost
    assert rx.accept(frames[13]) is not None
    other_source = can.Message(arbitration_id=ECU.status_id + 1, data=frames[14].data, is_extended_id=True)
    assert rx.accept(other_source) is None  # another ECU's status: not ours, not counted
    standard = can.Message(arbitration_id=ECU.status_id & 0x7FF, data=frames[14].data, is_extended_id=False)
    assert rx.accept(standard) is None
    assert sum(rx.rejected.values()) == 2


@pytest.mark.no_bus
def test_the_receiver_works_out_a_j1939_ids_pgn_and_source_once_per_id(monkeypatch):
    """cantools' J1939 helpers cost about 60 us a call here: unpacking both IDs of every frame
    took 0.25 ms a status in the notifier thread, under the lock the bench's loop waits for."""
    unpacked: Counter[int] = Counter()
    unpack = cantools.j1939.frame_id_unpack

    def counting(frame_id: int) -> Any:
        unpacked[frame_id] += 1
        return unpack(frame_id)

    status_id, frames = ECU.status_id, _status_frames(300)
    other_source = [
        can.Message(arbitration_id=status_id + 1, data=f.data, is_extended_id=True) for f in frames[:50]
    ]
    rx = Receiver("status", status_id, signal_map_of(ECU))
    monkeypatch.setattr(cantools.j1939, "frame_id_unpack", counting)
    assert all(rx.accept(f) is not None for f in frames)
    assert all(rx.accept(f) is None for f in other_source)
    assert sum(unpacked.values()) <= 8  # (each pair of IDs once: its two IDs and their PGNs)


def test_a_drive_at_another_source_address_is_never_taken_for_ours():
    bus = f"virtual:other-{time.monotonic_ns()}"
    b = load_bench(ROOT / "bench.toml")
    emulated = dataclasses.replace(ECU, bus=bus, node_id=0x81)
    emulator = DriveEmulator(b.plant, b.limits, b.sensor, emulated)
    stop = threading.Event()
    thread = threading.Thread(target=emulator.serve, args=(stop,), daemon=True)
    thread.start()
    try:
        drive = CanDrive(dataclasses.replace(ECU, bus=bus), time.monotonic)
        # The start-up says what the bus showed: the status PGN from another source address.
        seen = (
            r"status PGN 0x[0-9a-f]+ \(ACT_STAT\) seen from 0x81, not from 0x80: is \[can\] node_id right\?"
        )
        with pytest.raises(DriveTimeoutError, match=seen):
            drive.open()
    finally:
        stop.set()
        thread.join(5)


def _map_file(tmp_path: Path, old: str, new: str, dbc: str | None = None) -> Path:
    text = (MAPS / "spreader-ecu.toml").read_text()
    assert old in text, old
    dbc_text = (MAPS / "spreader-ecu.dbc").read_text()
    (tmp_path / "spreader-ecu.dbc").write_text(dbc if dbc is not None else dbc_text)
    path = tmp_path / "my-map.toml"
    path.write_text(text.replace(old, new, 1))
    return path


DBC = (MAPS / "spreader-ecu.dbc").read_text()
BAD_MAPS = [
    ('message = "ACT_CMD"', 'message = "ACT_COMMAND"', None, "command.message: no message 'ACT_COMMAND'"),
    ('voltage = "ACT_VoltReq"', 'voltage = "ACT_Volt"', None, "command.voltage: no signal 'ACT_Volt'"),
    ('position = "ACT_Pos"\n', "", None, "status.position: the bench needs it mapped"),
    (
        'algorithm = "crc8-sae-j1850" }\nconstants',
        'algorithm = "crc16" }\nconstants',
        None,
        "'crc16' is not one of",
    ),
    ('enabled = ["ACTIVE"]', 'enabled = ["RUNNING"]', None, "'RUNNING' is not a value of ACT_State"),
    ("OVERCURRENT = ", "OVERHEAT = ", None, "'OVERHEAT' is not a value of ACT_FltCode"),
    ('"overcurrent"', '"explosion"', None, "'explosion' is not a fault"),
    ('ids = "j1939"', 'ids = "j1940"', None, 'ids: must be "node", "dbc" or "j1939"'),
    ("dbc = ", "dbcfile = ", None, "dbcfile: unknown key"),
    ("[command]", "[command]\nvoltage_gain = 2", None, "command.voltage_gain: unknown key"),
    (
        'dbc = "spreader-ecu.dbc"',
        'dbc = "spreader-ecu.dbc"',
        DBC.replace("BO_ 2364506361", "BO_ x"),
        "not a DBC",
    ),
    (
        'dbc = "spreader-ecu.dbc"',
        'dbc = "spreader-ecu.dbc"',
        DBC.replace('"mm"', '"in"'),
        "unit 'in' of ACT_Pos",
    ),
    # Each as found: it passed the map check, then died in the loop or was ignored.
    (
        'constants = { ACT_Mode = "VOLTAGE" }',
        "constants = { ACT_Mode = 99 }",
        None,
        "99 is outside the signal's range",
    ),
    (
        'constants = { ACT_Mode = "VOLTAGE" }',
        "constants = { ACT_Mode = nan }",
        None,
        "must be a finite number",
    ),
    ('OVERCURRENT = "overcurrent"', 'OVERCURRENT = "NONE"', None, "'NONE' is not a fault"),
    ("bench_address = 0xF9", "bench_address = true", None, "j1939.bench_address: must be a J1939 address"),
    ('ids = "j1939"\n', 'ids = "j1939"\n[units]\nACT_Foo = "m"\n', None, "units.ACT_Foo: unknown key"),
    # Too narrow: a set-point of +-10 V cannot carry the 24 V supply.
    (
        'dbc = "spreader-ecu.dbc"',
        'dbc = "spreader-ecu.dbc"',
        DBC.replace("(0.01,-320) [-320|335.35]", "(0.001,-10) [-10|10]"),
        "ACT_VoltReq: carries -10 to 10 (V), narrower than the supply",
    ),
]


@pytest.mark.no_bus
@pytest.mark.parametrize(("old", "new", "dbc", "message"), BAD_MAPS)
def test_a_bad_map_or_dbc_is_one_line_before_the_bus_opens(tmp_path, old, new, dbc, message):
    path = _map_file(tmp_path, old, new, dbc)
    bench = bench_with(tmp_path / "bench.toml", node_id=128, map=path.name)
    for args in (["run", "paper-tf2", "--drive", "can", "--out", "run"], ["emulate", "--duration", "1"]):
        r = subprocess.run(
            [*HIL, *args, "--bench", str(bench)], cwd=tmp_path, capture_output=True, text=True, env=HIL_ENV,
            timeout=60,
        )  # fmt: skip
        assert r.returncode == 2, (args, r.stderr)
        assert message in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert not (tmp_path / "run").exists()


@pytest.mark.no_bus
def test_an_unknown_map_name_is_refused(tmp_path):
    bench = bench_with(tmp_path / "bench.toml", map="vendor-x")
    r = subprocess.run([*HIL, "run", "paper-tf2", "--bench", str(bench)], cwd=tmp_path, capture_output=True,
                       text=True, env=HIL_ENV, timeout=60)  # fmt: skip
    assert r.returncode == 2 and "can.map: map 'vendor-x': not a packaged map" in r.stderr, r.stderr


@pytest.mark.no_bus
def test_every_packaged_map_loads_and_covers_the_default_limits():
    for path in sorted(MAPS.glob("*.toml")):
        smap = load_signal_map(path)
        smap.check_ranges((-0.01, 0.15), 100.0, 15.0)
    with pytest.raises(MapError, match="narrower than the supply"):
        load_signal_map(MAPS / "actuator.toml").check_ranges((-0.01, 0.15), 2000.0, 15.0)


def test_the_paper_move_over_the_j1939_map_and_its_log_decodes_with_the_dbc_alone(tmp_path):
    bench = bench_with(tmp_path / "bench.toml", node_id=128, map="spreader-ecu")
    out = tmp_path / "run"
    args = ["run", "paper-tf2", "--drive", "can", "--bench", str(bench), "--out", str(out), "--no-analysis"]
    r = subprocess.run([*HIL, *args], cwd=tmp_path, capture_output=True, text=True, env=HIL_ENV, timeout=120)
    passed_in_real_time(out, r.returncode, r.stdout + r.stderr)
    db = cantools.database.load_file(out / "can.dbc")  # the run's DBC, IDs as on the bus
    names: dict[str, int] = {}
    positions = []
    for msg in can.LogReader(str(out / "can.asc")):
        message = db.get_message_by_frame_id(msg.arbitration_id)
        values = message.decode(msg.data)
        names[message.name] = names.get(message.name, 0) + 1
        if message.name == "ACT_STAT":
            positions.append(values["ACT_Pos"] * 1e-3)
    assert names["ACT_CMD"] > 1500 and names["ACT_STAT"] > 1500
    assert min(positions) > -0.01 and max(positions) < 0.15
    # Every position the bench measured is one the DBC alone decodes from the log (to its
    # 0.01 mm scale). (Whether the move arrived is the run's own final error at t_f, above: the
    # log's last status is from after t_f, where the stroke rests where a stall before t_f left it.)
    measured = np.genfromtxt(out / "trace.csv", delimiter=",", names=True)["x_meas"]
    measured = measured[np.isfinite(measured)]
    assert len(measured) > 100 and {round(z / 1e-5) for z in measured} <= {round(p / 1e-5) for p in positions}


def test_a_map_inline_in_the_bench_file_runs_and_its_resolved_bench_repeats_it(tmp_path):
    """``[can.map]`` in the bench file itself, its DBC beside the bench: a device configured only
    through its own DBC and the bench file."""
    (tmp_path / "ecu.dbc").write_text(DBC)
    table = tomllib.loads((MAPS / "spreader-ecu.toml").read_text())
    table["dbc"] = "ecu.dbc"
    bench = bench_with(tmp_path / "bench.toml", node_id=128, map=table)
    for out, args in (
        ("run", ["paper-tf2", "--bench", str(bench)]),
        ("again", ["run/scenario.resolved.toml", "--bench", "run/bench.resolved.toml"]),
    ):
        args += ["--drive", "can", "--out", out, "--no-analysis"]
        r = subprocess.run([*HIL, "run", *args], cwd=tmp_path, capture_output=True, text=True, env=HIL_ENV,
                           timeout=120)  # fmt: skip
        passed_in_real_time(tmp_path / out, r.returncode, r.stdout + r.stderr)
        assert cantools.database.load_file(tmp_path / out / "can.dbc").get_message_by_name("ACT_CMD")
    resolved = tomllib.loads((tmp_path / "run" / "bench.resolved.toml").read_text())
    assert resolved["can"]["map"]["command"]["voltage"] == "ACT_VoltReq"


@pytest.mark.parametrize("algorithm", ["xor", "sum8", "crc8-sae-j1850"])
def test_a_checksum_in_a_big_endian_byte_is_found_and_checked(tmp_path, algorithm):
    dbc = DBC.replace("ACT_Crc : 56|8@1+", "ACT_Crc : 63|8@0+")  # Motorola: starts at the MSB
    old = 'algorithm = "crc8-sae-j1850" }\nconstants'
    path = _map_file(tmp_path, old, old.replace("crc8-sae-j1850", algorithm), dbc)
    smap = load_signal_map(path)
    msg = smap.encode_command(12.0, True, False, 3, ECU.command_id)
    expected = {"xor": lambda d: functools.reduce(operator.xor, d, 0), "sum8": lambda d: sum(d) % 256,
                "crc8-sae-j1850": crc8_j1850_bitwise}[algorithm]  # fmt: skip
    assert msg.data[7] == expected(bytes(msg.data[:7]))
    rx = Receiver("command", ECU.command_id, smap)
    assert rx.accept(msg) is not None


def current_setpoint_map(folder: Path) -> Path:
    """The J1939 example with a current set-point: ACT_CurrReq in mA (offset -32 A) where the
    voltage was, ACT_Mode = CURRENT."""
    dbc = (MAPS / "spreader-ecu.dbc").read_text()
    dbc = dbc.replace(
        'SG_ ACT_VoltReq : 0|16@1+ (0.01,-320) [-320|335.35] "V" ACT',
        'SG_ ACT_CurrReq : 0|16@1+ (1,-32000) [-32000|33535] "mA" ACT',
    )
    dbc = dbc.replace("ACT_VoltReq", "ACT_CurrReq").replace('5 "VOLTAGE"', '5 "VOLTAGE" 6 "CURRENT"')
    (folder / "ecu-current.dbc").write_text(dbc)
    doc = tomllib.loads((MAPS / "spreader-ecu.toml").read_text())
    doc["dbc"] = "ecu-current.dbc"
    del doc["command"]["voltage"]
    doc["command"]["current"] = "ACT_CurrReq"
    doc["command"]["constants"] = {"ACT_Mode": "CURRENT"}
    path = folder / "ecu-current.toml"
    path.write_text(tomli_w.dumps(doc))
    return path


def test_a_current_set_point_map_commands_a_current_drive(tmp_path):
    """A mapped drive that closes its own current loop: the command is a current (mA on the
    wire, decoded by cantools alone), the drive is current-commanded, and a run reaches."""
    path = current_setpoint_map(tmp_path)
    smap = load_signal_map(path)
    assert smap.setpoint == "current"
    config = CanConfig(map=str(path), node_id=0x80)
    msg = smap.encode_command(-2.5, True, False, 1, config.command_id)
    values = cantools.database.load_file(tmp_path / "ecu-current.dbc").decode_message(
        msg.arbitration_id, msg.data
    )
    assert values["ACT_CurrReq"] == -2500 and values["ACT_Mode"] == "CURRENT"
    assert CanDrive(config, time.monotonic).interface.value == "current"
    bench = bench_with(tmp_path / "bench.toml", map=path.name, node_id=0x80)
    out = tmp_path / "run"
    args = [
        "run",
        "paper-tf3",
        "--drive",
        "can",
        "--bench",
        str(bench),
        "--bus",
        "virtual:cur",
        "--out",
        str(out),
        "--no-analysis",
    ]
    r = subprocess.run([*HIL, *args], capture_output=True, text=True, env=HIL_ENV, timeout=120, cwd=tmp_path)
    passed_in_real_time(out, r.returncode, r.stdout + r.stderr)
    assert "max |i*|" in r.stdout and "final position error" in r.stdout


def test_a_map_with_both_or_no_set_point_is_refused(tmp_path):
    path = current_setpoint_map(tmp_path)
    doc = tomllib.loads(path.read_text())
    doc["command"]["voltage"] = "ACT_CurrReq"
    path.write_text(tomli_w.dumps(doc))
    with pytest.raises(MapError, match="map one set-point, voltage"):
        load_signal_map(path)
    del doc["command"]["voltage"], doc["command"]["current"]
    path.write_text(tomli_w.dumps(doc))
    with pytest.raises(MapError, match="map one set-point, voltage"):
        load_signal_map(path)


@pytest.mark.parametrize(("raw", "on"), [(0, False), (1, True), (2, False), (3, False)])
def test_a_j1939_two_bit_enable_is_on_only_at_1(raw, on):
    """J1939 two-bit states: 0 off, 1 on, 2 error, 3 not available. Only 1 enables."""
    smap = signal_map_of(ECU)
    msg = smap.encode_command(1.0, True, False, 1, ECU.command_id)
    values = ECU_DBC.get_message_by_name("ACT_CMD").decode(msg.data, decode_choices=False)
    values["ACT_Enable"] = raw
    values["ACT_ClrFlt"] = raw
    _setpoint, enable, clear = smap.command_of(values)
    assert enable is on and clear is on


@pytest.mark.no_bus
def test_a_bench_at_the_drives_own_address_is_refused_before_the_bus_opens(tmp_path):
    path = _map_file(tmp_path, "bench_address = 0xF9", "bench_address = 0x80")
    bench = bench_with(tmp_path / "bench.toml", node_id=0x80, map=path.name)
    r = subprocess.run(
        [*HIL, "run", "paper-tf2", "--drive", "can", "--bench", str(bench), "--bus", "remote:ws://127.0.0.1:1/"],
        cwd=tmp_path, capture_output=True, text=True, env=HIL_ENV, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2 and "cannot share a J1939 source address" in r.stderr.strip().splitlines()[-1]


@pytest.mark.no_bus
def test_a_date_in_an_inline_map_is_one_line(tmp_path):
    (tmp_path / "spreader-ecu.dbc").write_text(DBC)
    (tmp_path / "bench.toml").write_text(
        '[can]\nnode_id = 0x80\n[can.map]\ndbc = "spreader-ecu.dbc"\nids = "j1939"\n'
        "description = 2026-01-01\n"
    )
    r = subprocess.run([*HIL, "run", "paper-tf2", "--drive", "can", "--bench", "bench.toml"], cwd=tmp_path,
                       capture_output=True, text=True, env=HIL_ENV, timeout=60)  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr and "date" in r.stderr, r.stderr

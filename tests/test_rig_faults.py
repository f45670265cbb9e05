"""A real rig's bad days, as they happen: a CAN cable that misbehaves on purpose (``hil wire``)
between the bench and each drive, across processes.

The bench (``hil run``), its bus server, the wire and the drive (``hil emulate``) are four OS
processes. The wire cuts the drive's power at points of a run (start-up, enable, mid-move, the
end and its stop), delays the drive's frames by 0.5-3 periods, corrupts bytes (a CRC error, an
alive-counter skip) and stands in front of a drive at another address. Each ends as a user must
see it: a safe stop with one line that says why, the files complete and the last command zero,
within the configured timeouts, or a refusal before any move. The wire itself is checked
in-process against frames of a virtual bus.
"""

from __future__ import annotations

import json
import re
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from helpers import HIL, HIL_ENV

from drivers.can_config import CanConfig
from drivers.can_protocol import open_bus
from hil.bench.rig import start_emulator, start_wire, stop_process
from hil.bench.wire import Wire, WireFault

#: The rig's tolerances for these runs: a shared 2-core machine with four processes of the rig
#: beside the suite (in CI a drive's side starved 108 ms before a run began, past 0.1 s) or two
#: CPU hogs (a third of the periods skipped), at 500 Hz; start-up exchanges kept short.
BENCH_TEXT = """
[loop]
rate_hz = 500.0
max_stall_s = 0.3
skipped_max = 1.0
overruns_max = 1.0
longest_stall_max_s = 0.3
[can]
watchdog_timeout = 0.3
status_timeout = 0.3
{can}
[safety]
dropout_time = 0.3
[cia402]
heartbeat_timeout = 0.5
state_timeout = 0.5
sdo_timeout = 0.3
boot_timeout = 2.0
"""
#: The J1939 ECU of the packaged map, at its example address.
ECU_CAN = 'map = "spreader-ecu"\nnode_id = 0x80'
SCENARIO = "paper-tf2"
#: The slowest exchange a stop or start-up may wait for (s): the bench's status, SDO and state
#: timeouts above.
SLOWEST_EXCHANGE = 0.5


def bench_file(tmp_path: Path, drive: str, extra: str = "") -> Path:
    path = tmp_path / f"bench-{drive}.toml"
    path.write_text(BENCH_TEXT.format(can=(ECU_CAN if drive == "can" else "") + extra))
    return path


def plan_file(tmp_path: Path, *faults: dict[str, Any]) -> Path:
    """A wire's plan of ``faults`` (TOML tables)."""
    lines = []
    for fault in faults:
        lines.append("[[fault]]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in fault.items()]
    path = tmp_path / "plan.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def wired_run(
    tmp_path: Path, remote_bus: str, drive: str, plan: Path | None, bench: Path | None = None
) -> tuple[subprocess.CompletedProcess[str], float, dict[str, Any], Path]:
    """``hil run`` on the bench's bus, the drive behind a wire with ``plan``; returns the run,
    the monotonic time it ended, the wire's report and the run folder."""
    bench = bench or bench_file(tmp_path, drive)
    wire, drive_bus = start_wire(remote_bus, plan)
    emulator = None
    try:
        emulator = start_emulator(drive_bus, SCENARIO, bench=bench, drive=drive)
        out = tmp_path / "run"
        args = ["run", SCENARIO, "--drive", drive, "--bench", str(bench), "--bus", remote_bus]
        args += ["--out", str(out), "--no-record", "--no-analysis"]
        r = subprocess.run(
            [*HIL, *args], capture_output=True, text=True, env=HIL_ENV, timeout=120, cwd=tmp_path
        )
        ended = time.monotonic()
    finally:
        if emulator is not None:
            stop_process(emulator)
        stop_process(wire)
    assert wire.stderr is not None
    report = json.loads(wire.stderr.read().strip().splitlines()[-1])["wire"]
    return r, ended, report, out


def trace_of(out: Path) -> np.ndarray:
    return np.genfromtxt(out / "trace.csv", delimiter=",", names=True)


def assert_safe_stop(r: subprocess.CompletedProcess[str], out: Path) -> dict[str, Any]:
    """Files complete, the last command zero, one line saying why; the metrics."""
    assert (out / "metrics.json").is_file(), r.stdout + r.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    trace = trace_of(out)
    assert np.atleast_1d(trace["u"])[-1] == 0.0, "the run ends without command"
    assert "Traceback" not in r.stderr
    return metrics


# Power cuts --------------------------------------------------------------------------------
#: Where the power goes: by the bench's frames (start-up), or by time from its first frame.
CUTS = {
    "start-up": {"after_frame": 30},
    "enable": {"after_frame": 200},
    "mid-move": {"after_s": 1.2},
    "end of the move": {"after_s": 2.3},
    "the stop": {"after_s": 3.0},
}


@pytest.mark.parametrize("drive", ["cia402", "can"])
@pytest.mark.parametrize("point", list(CUTS))
def test_a_power_cut_is_a_safe_stop_with_its_reason(tmp_path: Path, remote_bus: str, drive: str, point: str):
    """Each time the bench ends within the timeouts, one line saying why, exit 1 (0 when the
    power went after the move was over), files complete, the last command zero."""
    plan = plan_file(tmp_path, {"kind": "power-cut", **CUTS[point]})
    r, ended, report, out = wired_run(tmp_path, remote_bus, drive, plan)
    cut_at = report["power_cut_at"]
    if cut_at is None:
        assert r.returncode == 0, r.stdout + r.stderr  # (the run was over before the cut)
        return
    assert ended - cut_at < SLOWEST_EXCHANGE + 1.0 + 1.0, "the stop took longer than its deadlines"
    if r.returncode == 2:  # the drive never answered a status: a silent bus, before any move
        assert drive == "can" and point == "start-up", r.stderr
        assert "no valid status from the drive" in r.stderr and "the bus was silent" in r.stderr
        return
    metrics = assert_safe_stop(r, out)
    if metrics["end_reason"] == "completed":
        assert point in ("the stop", "end of the move") and r.returncode == 0
        return
    assert r.returncode == 1, r.stdout + r.stderr
    assert re.search(r"the drive stopped answering (at t = -?[0-9.]+ s|during the start-up)", r.stdout)
    assert "stopped answering" in metrics["end_reason"]


def test_a_cable_pulled_and_put_back_is_a_stop_and_nothing_after(tmp_path: Path, remote_bus: str):
    plan = plan_file(tmp_path, {"kind": "cut", "after_s": 1.0, "duration_s": 0.5})
    r, _, report, out = wired_run(tmp_path, remote_bus, "cia402", plan)
    assert r.returncode == 1
    metrics = assert_safe_stop(r, out)
    assert "stopped answering" in metrics["end_reason"]
    assert report["faults"]["cut to-drive"] > 0


# Late, corrupt and foreign frames -------------------------------------------------------------
@pytest.mark.parametrize("periods", [0.5, 1.5, 3.0])
def test_late_tpdos_are_counted_and_used_not_a_trip(tmp_path: Path, remote_bus: str, periods: float):
    """Every TPDO of 1 s delayed by 0.5-3 periods: the move completes, and the late ones are
    counted, in the latencies too."""
    dt = 1 / 500.0
    plan = plan_file(
        tmp_path,
        {
            "kind": "delay",
            "direction": "to-bench",
            "after_s": 0.8,
            "duration_s": 1.0,
            "delay_s": periods * dt,
        },
    )
    r, _, report, out = wired_run(tmp_path, remote_bus, "cia402", plan)
    assert r.returncode == 0, r.stdout
    can_figures = json.loads((out / "metrics.json").read_text())["can"]
    assert report["faults"]["delay to-bench"] > 300
    assert can_figures["tpdo_lost"] == 0
    if periods >= 1.0:
        assert can_figures["tpdo_late"] > 200
        assert can_figures["sync_to_tpdo_us"]["p99"] > periods * dt * 1e6


def test_a_burst_of_crc_errors_is_refused_counted_and_a_long_one_named(tmp_path: Path, remote_bus: str):
    """The ECU's status with its CRC byte flipped: a short burst is refused and counted, the
    run goes on; a long one stops it, and the line names the CRC."""
    short = plan_file(
        tmp_path, {"kind": "corrupt", "direction": "to-bench", "after_s": 1.0, "duration_s": 0.02, "byte": 7}
    )
    r, _, _, out = wired_run(tmp_path, remote_bus, "can", short)
    assert r.returncode == 0, r.stdout
    rejected = json.loads((out / "metrics.json").read_text())["can"]["rejected"]
    assert rejected.get("checksum", 0) > 5
    long = plan_file(tmp_path, {"kind": "corrupt", "direction": "to-bench", "after_s": 1.0, "byte": 7})
    (tmp_path / "long").mkdir()
    r, _, _, out = wired_run(tmp_path / "long", remote_bus, "can", long)
    assert r.returncode == 1
    metrics = assert_safe_stop(r, out)
    assert "stopped answering" in metrics["end_reason"] and "checksum" in metrics["end_reason"]


def test_a_start_up_whose_every_status_fails_its_crc_says_so(tmp_path: Path, remote_bus: str):
    """From the first frame on, the ECU's CRC byte flipped: no valid status, and the line says
    what the bus showed (it said only "no status ... within 2 s")."""
    plan = plan_file(tmp_path, {"kind": "corrupt", "direction": "to-bench", "after_frame": 1, "byte": 7})
    r, _, _, out = wired_run(tmp_path, remote_bus, "can", plan)
    assert r.returncode == 2, r.stdout + r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert re.search(r"[0-9,]+ frames of ACT_STAT \(0x[0-9a-f]+\) were refused \([0-9,]+ checksum\)", line), (
        line
    )
    assert not out.exists()


def test_alive_counter_skips_are_refused_and_counted(tmp_path: Path, remote_bus: str):
    """One status frame in ten dropped: each next one skips the alive counter, is refused
    and counted, and the run completes."""
    plan = plan_file(
        tmp_path, {"kind": "drop", "direction": "to-bench", "after_s": 0.5, "duration_s": 1.0, "every": 10}
    )
    r, _, _, out = wired_run(tmp_path, remote_bus, "can", plan)
    assert r.returncode == 0, r.stdout
    figures = json.loads((out / "metrics.json").read_text())["can"]
    assert figures["rejected"].get("skipped_counter", 0) > 20
    assert figures["frames_lost"] > 20


def test_a_drive_at_another_bench_address_is_one_line_before_any_move(tmp_path: Path, remote_bus: str):
    """The ECU listens for commands from source address 0xF9; a bench whose map says 0xF8 is
    ignored: its state stays STANDBY, and enable is refused in one line, exit 2, no folder."""
    from helpers import ROOT

    map_text = (ROOT / "drivers" / "maps" / "spreader-ecu.toml").read_text()
    own = tmp_path / "ecu-f8.toml"
    own.write_text(map_text.replace("bench_address = 0xF9", "bench_address = 0xF8"))
    (tmp_path / "spreader-ecu.dbc").write_text((ROOT / "drivers" / "maps" / "spreader-ecu.dbc").read_text())
    drive_bench = bench_file(tmp_path, "can")
    bench = tmp_path / "bench-f8.toml"
    bench.write_text(BENCH_TEXT.format(can=f'map = "{own}"\nnode_id = 0x80'))
    emulator = start_emulator(remote_bus, SCENARIO, bench=drive_bench, drive="can")
    try:
        args = ["run", SCENARIO, "--drive", "can", "--bench", str(bench), "--bus", remote_bus, "--out", "r"]
        r = subprocess.run(
            [*HIL, *args], capture_output=True, text=True, env=HIL_ENV, timeout=60, cwd=tmp_path
        )
    finally:
        stop_process(emulator)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "reports STANDBY" in lines[0] and "bench_address (0xf8)" in lines[0], lines
    assert not (tmp_path / "r").exists()


# The wire itself --------------------------------------------------------------------------------
class _Collect:
    """A bus stand-in that keeps what is sent to it (the wire's far side)."""

    def __init__(self) -> None:
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message) -> None:
        self.sent.append(msg)


def frames(n: int, can_id: int = 0x181) -> list[can.Message]:
    return [
        can.Message(arbitration_id=can_id, data=bytes([k % 256, 0, 0, 0]), is_extended_id=False)
        for k in range(n)
    ]


def carried(faults: tuple[WireFault, ...], n: int, clock: list[float] | None = None) -> list[int]:
    """The first byte of each frame that reached the bench, ``n`` frames from the drive."""
    bench, drive = _Collect(), _Collect()
    now = clock or [0.0]
    wire = Wire(bench, drive, faults, now=lambda: now[0])
    wire.carry("to-drive", can.Message(arbitration_id=0x80, data=b""))  # (the bench's first frame)
    for msg in frames(n):
        wire.carry("to-bench", msg)
        now[0] += 0.001
        wire.due("to-bench")
    now[0] += 1.0
    wire.due("to-bench")
    return [m.data[0] for m in bench.sent]


def test_the_wire_drops_one_in_every_n_within_its_window():
    got = carried((WireFault("drop", "to-bench", after_frame=3, duration_s=0.0045, every=2),), 10)
    assert got == [0, 1, 3, 5, 7, 8, 9]  # (frames 3-7 in the window: the 1st, 3rd, 5th dropped)


def test_the_wire_delays_in_order_and_reorders_a_pair():
    delayed = carried((WireFault("delay", "to-bench", after_frame=2, duration_s=0.002, delay_s=0.0035),), 6)
    assert delayed == [0, 1, 2, 3, 4, 5]  # later, but in order
    swapped = carried((WireFault("reorder", "to-bench", after_frame=2, duration_s=0.0005),), 4)
    assert swapped == [0, 2, 1, 3]


def test_the_wire_corrupts_the_byte_asked_for():
    bench, drive = _Collect(), _Collect()
    wire = Wire(bench, drive, (WireFault("corrupt", "to-drive", byte=1, xor=0x0F),))
    wire.carry("to-drive", can.Message(arbitration_id=1, data=bytes([1, 2, 3])))
    assert list(drive.sent[0].data) == [1, 2 ^ 0x0F, 3]


def test_a_power_cut_stops_both_ways_for_ever_and_kills_the_drive():
    child = subprocess.Popen(["sleep", "30"])
    try:
        bench, drive = _Collect(), _Collect()
        now = [0.0]
        wire = Wire(
            bench, drive, (WireFault("power-cut", after_s=0.5, kill_pid=child.pid),), now=lambda: now[0]
        )
        wire.carry("to-drive", can.Message(arbitration_id=1, data=b""))
        now[0] = 0.6
        wire.carry("to-bench", can.Message(arbitration_id=2, data=b""))
        now[0] = 100.0
        wire.carry("to-drive", can.Message(arbitration_id=1, data=b""))
        assert len(drive.sent) == 1 and not bench.sent
        assert child.wait(5) == -9 and wire.report()["power_cut_at"] == 0.6
    finally:
        child.kill()
        child.wait()


def test_the_wire_between_two_buses_carries_each_way():
    """Over real python-can buses (virtual, one process): frames cross both ways, unchanged."""
    from hil.bench.wire import _pump

    name = f"wire-test-{time.monotonic_ns()}"
    bench_side = [open_bus(CanConfig(bus=f"virtual:{name}-a")) for _ in range(2)]
    drive_side = [open_bus(CanConfig(bus=f"virtual:{name}-b")) for _ in range(2)]
    wire = Wire(bench_side[1], drive_side[1], ())
    stop = threading.Event()
    pumps = [
        threading.Thread(target=_pump, args=(wire, d, stop), daemon=True) for d in ("to-drive", "to-bench")
    ]
    for p in pumps:
        p.start()
    try:
        bench_side[0].send(can.Message(arbitration_id=0x601, data=b"\x40\x00\x10\x00"))
        got = drive_side[0].recv(2.0)
        assert got is not None and got.arbitration_id == 0x601 and bytes(got.data) == b"\x40\x00\x10\x00"
        drive_side[0].send(can.Message(arbitration_id=0x581, data=b"\x43"))
        back = bench_side[0].recv(2.0)
        assert back is not None and back.arbitration_id == 0x581
    finally:
        stop.set()
        for p in pumps:
            p.join(2)
        for bus in bench_side + drive_side:
            bus.shutdown()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[[fault]]\nkind = "melt"', "kind"),
        ('[[fault]]\nkind = "delay"', "delay_s"),
        ('[[fault]]\nkind = "cut"\ndirection = "to-bench"', "direction"),
        ('[[fault]]\nkind = "power-cut"\nduration_s = 1.0', "duration_s"),
        ('[faults]\nkind = "drop"', "unknown table"),
        ("[[fault]\n", "TOML"),
    ],
)
def test_a_bad_plan_is_one_line_exit_2(tmp_path: Path, text: str, message: str):
    plan = tmp_path / "plan.toml"
    plan.write_text(text)
    r = subprocess.run(
        [*HIL, "wire", "--bus", "virtual:x", "--port", "1", "--plan", str(plan)],
        capture_output=True, text=True, env=HIL_ENV, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], lines

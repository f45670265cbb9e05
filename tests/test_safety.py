"""Fault injection, the safety supervisor, pass/fail criteria and the suite runner."""

from __future__ import annotations

import dataclasses
import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from click.testing import CliRunner
from helpers import CI_BENCH, ROOT
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.plant import Limits, PlantParams
from hil.bench.runner import RunOptions, run_scenario
from hil.bench.safety import Supervisor
from hil.cli import main
from hil.config import SafetyConfig, load_bench, load_scenario, scenario_names
from hil.data.trace import read_trace_csv

FAULT_SCENARIOS = [n for n in scenario_names() if n.startswith("fault-")] + ["passing-car-sensor-dropout"]


def run(tmp_path, name: str, **options):
    scenario = load_scenario(name, load_bench(ROOT / "bench.toml"))
    outcome = run_scenario(scenario, RunOptions(out=tmp_path / name, **options))
    return scenario, outcome.metrics, read_trace_csv(outcome.out / "trace.csv")


@pytest.mark.parametrize("name", FAULT_SCENARIOS)
def test_fault_scenario_meets_its_criteria(tmp_path, name):
    scenario, m, tr = run(tmp_path, name)
    failed = [c for c in m["measurements"] if not c["passed"]]
    assert not failed, failed
    assert m["safety"]["injected"], "the fault was never injected"
    events = m["safety"]["events"]
    if scenario.criteria.safe_state:
        # The reaction comes in the period of detection: from that row on, 0 V.
        first_brake = next(e["t"] for e in events if e["reaction"] == "brake")
        k = round(first_brake / 1e-3)
        assert tr["u"][k] == 0.0 and np.all(tr["u"][k:] == 0.0)
        # ... and the stroke stops: the brake holds it (true state, simulation).
        after = tr["x"][k + 50 :]
        assert np.ptp(after) < 0.5e-3


def test_detection_is_in_the_injection_period(tmp_path):
    _, m, tr = run(tmp_path, "fault-controller-nan")
    event = m["safety"]["events"][0]
    assert event["kind"] == "software" and event["t"] == pytest.approx(1.0)
    assert tr["u"][999] != 0.0 and tr["u"][1000] == 0.0


def test_undetectable_bias_is_not_a_trip_but_moves_the_stroke(tmp_path):
    _, m, tr = run(tmp_path, "fault-sensor-bias")
    assert m["safety"]["events"] == []
    assert tr["x"][3000] == pytest.approx(-1e-3, abs=0.3e-3)  # the bench follows the reading


def test_spikes_are_rejected_not_tripped_on(tmp_path):
    _, m, _ = run(tmp_path, "fault-sensor-spikes")
    assert m["safety"]["rejected_samples"] > 50 and m["safety"]["events"] == []


@settings(max_examples=400, deadline=None)
@given(
    u=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e9, 1e9)),
    v_hat=st.floats(-1.0, 1.0),
    x_hat=st.floats(-0.05, 0.2),
)
def test_commands_never_leave_the_envelope(u, v_hat, x_hat):
    p, lim = (
        PlantParams(),
        Limits(stroke_min=-0.01, stroke_max=0.15, supply_voltage=100.0, clutch_current=5.0),
    )
    sup = Supervisor(SafetyConfig(), p, lim, 1e-3)
    out = sup.envelope(0.0, u, v_hat, x_hat, lim.supply_voltage)
    assert math.isfinite(out) and abs(out) <= lim.supply_voltage
    assert out == 0.0 or abs(out - p.ke * v_hat) <= p.R * lim.clutch_current + 1e-9
    if x_hat >= lim.stroke_max - 1e-3:
        assert out <= 0.0
    if x_hat <= lim.stroke_min + 1e-3:
        assert out >= 0.0
    if not math.isfinite(u):
        assert out == 0.0 and sup.events[0].kind == "software"


class WildController:
    """Commands anything: the envelope must hold regardless."""

    name = "wild"

    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)

    def plan(self, move, x_hat) -> None:
        pass

    def command(self, t, x_hat) -> float:
        return float(self.rng.choice([-1e6, 1e6, 3e3, -3e3, 0.0, 50.0, -50.0]))


def test_a_wild_controller_stays_inside_voltage_current_and_stroke(tmp_path, monkeypatch):
    import hil.bench.runner

    monkeypatch.setattr(hil.bench.runner, "build_controller", lambda scenario, name: WildController())
    scenario, m, tr = run(tmp_path, "paper-tf3")
    b = scenario.bench
    u, v_hat = tr["u"], tr["v_hat"]
    assert np.all(np.abs(u) <= b.limits.supply_voltage)
    assert np.all(np.abs(u - b.plant.ke * v_hat) <= b.plant.R * b.limits.clutch_current + 1e-9)
    assert m["safety"]["envelope_clamps"] > 100
    assert np.all(tr["x"] >= b.limits.stroke_min) and np.all(tr["x"] <= b.limits.stroke_max)


def test_failed_criteria_exit_1_and_suite_junit(tmp_path):
    strict = tmp_path / "too-strict.toml"
    text = (
        (ROOT / "scenarios" / "paper-tf2.toml")
        .read_text()
        .replace("final_error_max = 0.5e-3", "final_error_max = 1e-9")
    )
    strict.write_text(text)
    result = CliRunner().invoke(main, ["run", str(strict), "--out", str(tmp_path / "one")])
    assert result.exit_code == 1 and "FAIL" in result.output and "final error at t_f" in result.output
    out = tmp_path / "suite"
    result = CliRunner().invoke(
        main, ["suite", "paper-tf2", str(strict), "fault-sensor-dropout", "--out", str(out)]
    )
    assert result.exit_code == 1, result.output
    root = ET.parse(out / "junit.xml").getroot()
    cases = {c.get("name"): c for c in root.iter("testcase")}
    assert set(cases) == {"paper-tf2", "too-strict", "fault-sensor-dropout"}
    assert cases["too-strict"].find("failure") is not None
    assert (
        cases["paper-tf2"].find("failure") is None and cases["fault-sensor-dropout"].find("failure") is None
    )
    assert root.get("tests") == "3" and root.get("failures") == "1"
    for name in cases:
        assert (out / name / "metrics.json").exists()


def test_suite_rejects_a_bad_scenario_before_running(tmp_path):
    result = CliRunner().invoke(
        main, ["suite", "paper-tf2", "no-such-scenario", "--out", str(tmp_path / "s")]
    )
    assert result.exit_code == 2 and "unknown scenario" in result.output
    assert not (tmp_path / "s" / "paper-tf2").exists()


def test_plant_faults_over_remote_can_are_refused_clearly(tmp_path, remote_bus):
    result = CliRunner().invoke(
        main, ["run", "fault-load-step", "--drive", "can", "--bus", remote_bus, "--out", str(tmp_path / "r")]
    )
    assert result.exit_code == 2 and "plant faults need the simulated plant" in result.output


@pytest.mark.realtime
@pytest.mark.parametrize(
    ("name", "kind", "dropout_time"),
    [
        ("fault-sensor-dropout", "sensor-dropout", 0.02),
        # Its subject is the drive's overcurrent bit: a late status frame must not trip first.
        ("fault-clutch-release", "drive-fault", 0.1),
    ],
)
def test_fault_scenario_on_the_can_drive(tmp_path, name, kind, dropout_time):
    """A sensor fault applied between the CAN drive and the loop, and a plant fault through the
    in-process emulator: detected and safely stopped as on the simulated drive.

    The CI bench (100 ms status timeout) and an allowance of 10 ms on detection times stand
    for the CAN path: 1 ms status period, ~2 ms latency p99, stalls of the shared machine."""
    bench = load_bench(CI_BENCH)
    bench = bench.replace(safety=dataclasses.replace(bench.safety, dropout_time=dropout_time))
    scenario = load_scenario(name, bench)
    m = run_scenario(scenario, RunOptions(out=tmp_path, drive="can", bus=f"virtual:{name}")).metrics
    tr = read_trace_csv(tmp_path / "trace.csv")
    assert m["drive"] == "can"
    assert m["safety"]["events"][0]["kind"] == kind, m["safety"]["events"]
    by_name = {c["name"]: c for c in m["measurements"]}
    for criterion in by_name.values():
        if criterion["name"] == "detection time":
            assert criterion["value"] <= criterion["high"] + 0.01, criterion
        else:
            assert criterion["passed"], criterion
    assert tr["u"][-1] == 0.0


def test_soak_short(tmp_path):
    result = CliRunner().invoke(main, ["soak", "--hours", "0.005", "--out", str(tmp_path / "soak")])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "soak" / "soak.json").read_text())
    assert report["rows"] == report["rows_expected"] == 18001
    assert report["time_gaps"] == 0 and report["moves_reached"] == report["moves"] >= 3


def test_a_faulty_can_drive_offers_no_true_state(tmp_path):
    """FaultyDrive has no true state of its own: wrapping a CAN drive must not pass the
    TrueStateSource check and then raise."""
    import time as _time

    from drivers.base import TrueStateSource
    from drivers.can_drive import CanDrive
    from drivers.can_protocol import CanConfig
    from hil.bench.clock import VirtualClock
    from hil.bench.faults import FaultInjector, FaultyDrive

    drive = CanDrive(CanConfig(bus="virtual:nobody"), _time.monotonic)
    faulty = FaultyDrive(drive, FaultInjector((), None), VirtualClock(1e-3))
    assert not isinstance(faulty, TrueStateSource)


def test_tf_and_final_error_are_of_the_same_move(tmp_path):
    scenario = load_scenario("passing-car", load_bench(ROOT / "bench.toml"))
    m = run_scenario(scenario, RunOptions(out=tmp_path, record=False, analysis=False)).metrics
    assert m["tf_s"] == m["moves"][-1]["tf_s"]
    assert m["final_position_error_m"] == m["moves"][-1]["final_position_error_m"]

"""Sign-off: measurements with units, limits, marginal bands and requirement IDs; signal
assessments against closed forms; verdicts that agree with the trace; DUT and station records
in provenance and JUnit; bad input in one line."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from helpers import MOVE_SCENARIO, ROOT, one_line_exit_2, run_hil

from hil.bench.runner import RunOptions, run_scenario
from hil.config import load_bench, parse_scenario
from hil.config.assessments import Reporting, RunShape, parse_assessments
from hil.config.toml import load_toml
from hil.data.assessments import RunView, evaluate_assessments
from hil.data.measurements import FAIL, MARGINAL, PASS, Measurement

MOVE = MOVE_SCENARIO


def scenario_file(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# -- measurements ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("value", "low", "high", "band", "outcome"),
    [
        (0.4, None, 1.0, (None, 0.5), PASS),
        (0.6, None, 1.0, (None, 0.5), MARGINAL),
        (1.0, None, 1.0, (None, 0.5), MARGINAL),  # the limit is inclusive
        (1.0 + 1e-12, None, 1.0, (None, 0.5), FAIL),
        (-0.2, -1.0, 1.0, (-0.5, 0.5), PASS),
        (-0.7, -1.0, 1.0, (-0.5, 0.5), MARGINAL),
        (-1.5, -1.0, 1.0, (-0.5, 0.5), FAIL),
        (math.nan, None, 1.0, (None, None), FAIL),  # no value is no pass
    ],
)
def test_a_measurement_is_judged_against_its_limits_and_marginal_band(value, low, high, band, outcome):
    m = Measurement(
        "x", value, "m", low=low, high=high, reporting=Reporting(marginal_low=band[0], marginal_high=band[1])
    )
    assert m.outcome == outcome
    d = m.as_dict()
    assert d["passed"] == (outcome != FAIL)
    if math.isfinite(value):
        assert d["margin"] == pytest.approx(
            min(v for v in (value - (low if low is not None else -math.inf), high - value))
        )


def test_criteria_as_tables_carry_requirements_and_a_marginal_band_into_every_output(tmp_path):
    text = (
        MOVE
        + """
[criteria]
final_error_max = { limit = 1e-3, marginal_high = 1e-6, requirements = ["SPR-101", "SPR-102"], \
description = "arrives" }
peak_current_max = 15.0
positions = [{t = 1.9, target = 0.05, tolerance = 1e-3, marginal_tolerance = 5e-4, requirements = ["SPR-7"]}]
"""
    )
    path = scenario_file(tmp_path, text)
    r = run_hil(
        "run",
        str(path),
        "--out",
        str(tmp_path / "run"),
        "--dut-serial",
        "SN-7",
        "--operator",
        "tester",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stdout + r.stderr  # MARGINAL passes
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    by_name = {x["name"]: x for x in m["measurements"]}
    final = by_name["final error at t_f"]
    assert final["unit"] == "m" and final["high"] == 1e-3 and final["marginal_high"] == 1e-6
    assert final["requirements"] == ["SPR-101", "SPR-102"] and final["description"] == "arrives"
    assert final["source"] == "criteria.final_error_max"
    assert final["outcome"] == MARGINAL and m["verdict"] == MARGINAL and m["passed"]
    # The value is the trace's own: |x(t_f) - target|.
    trace = np.genfromtxt(tmp_path / "run" / "trace.csv", delimiter=",", names=True)
    k = int(np.argmin(np.abs(trace["t"] - 1.5)))
    assert final["value"] == pytest.approx(abs(trace["x"][k] - 0.05), rel=1e-12)
    assert by_name["position at 1.9 s"]["requirements"] == ["SPR-7"]
    assert (
        "MARGINAL" in r.stdout
        and "[SPR-101, SPR-102]" in r.stdout
        and "<- criteria.final_error_max" in r.stdout
    )
    prov = json.loads((tmp_path / "run" / "provenance.json").read_text())
    assert prov["dut"]["serial"] == "SN-7" and prov["operator"] == {"name": "tester", "from": "--operator"}
    # Resolved, the tables parse back to the same measurements.
    again = parse_scenario(
        load_toml(tmp_path / "run" / "scenario.resolved.toml"),
        path,
        load_bench(tmp_path / "run" / "bench.resolved.toml"),
    )
    assert again.reporting["final_error_max"].requirements == ("SPR-101", "SPR-102")
    assert again.criteria.positions[0].marginal_tolerance == 5e-4


def test_a_miss_without_criteria_fails_on_the_implicit_arrival_measurement(tmp_path):
    """At 24 V, fast-sdre with t_f = 3.9 s ends millimetres short: a scenario with no
    [criteria] fails (it passed before), and the summary says where the limit came from."""
    text = (ROOT / "scenarios" / "paper-tf3.toml").read_text()
    doc = load_toml(ROOT / "scenarios" / "paper-tf3.toml")
    assert "criteria" in doc
    stripped = text.split("[criteria]")[0]
    stripped = stripped.replace("supply_voltage = 100.0", "supply_voltage = 24.0").replace(
        "tf = 3.0", "tf = 3.9"
    )
    stripped = stripped.replace("duration = 4.0", "duration = 4.5")
    path = scenario_file(tmp_path, stripped)
    r = run_hil("run", str(path), "--no-record", "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert r.returncode == 1, r.stdout + r.stderr
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    arrival = next(x for x in m["measurements"] if x["name"].startswith("arrival error"))
    assert arrival["outcome"] == FAIL and arrival["value"] > 1e-3
    assert arrival["high"] == 0.5e-3 and "arrival_tolerance" in arrival["source"]
    assert "implicit" in r.stdout and m["tf_feasible"] is False


def test_tf_min_with_a_controller_that_cannot_plan_it_is_refused(tmp_path):
    one_line_exit_2(
        run_hil(
            "run", "paper-min-time", "--controller", "fast-sdre", "--out", str(tmp_path / "r"), cwd=tmp_path
        ),
        'tf = "min" needs a controller that plans a minimum-time move (friction-lqr)',
    )
    assert not (tmp_path / "r").exists()


def test_feasibility_is_judged_for_the_runs_own_controller_and_estimator(bench):
    """friction-lqr plans paper-min-time and arrives: feasible, by its own nominal move; the
    classic SDRE misses paper-tf3 by 2 mm: not feasible (both were told the opposite)."""
    from hil.config import load_scenario

    m = run_scenario(load_scenario("paper-min-time", bench), RunOptions(out=None, record=False)).metrics
    assert m["controller"] == "friction-lqr" and m["passed"]
    assert m["tf_feasible"] is True and m["feasibility_of"] == "friction-lqr + kf"
    # Its nominal demand is its plan's (the supply, plus the feedback's share); fast-sdre's was 2357 V.
    assert m["moves"][0]["nominal_peak_voltage_v"] < 1.2 * bench.limits.supply_voltage
    sdre = run_scenario(
        load_scenario("paper-tf3", bench), RunOptions(controller="sdre", record=False)
    ).metrics
    assert not sdre["passed"] and sdre["tf_feasible"] is False and sdre["feasibility_of"] == "sdre + kf"


# -- assessments against closed forms -----------------------------------------------------------

DT = 1e-3
T = np.arange(0.0, 2.0 + DT / 2, DT)


def view(**columns: np.ndarray) -> RunView:
    base = {c: np.full(T.size, np.nan) for c in ("x", "v", "i", "u", "target", "x_meas", "i_meas", "v_hat")}
    base.update(columns)
    return RunView.of({"t": T, **base}, "V")


def assess(tmp_path: Path, tables: str, run: RunView) -> list[dict]:
    import tomllib

    parsed = parse_assessments(tomllib.loads(tables)["assessments"], RunShape(tmp_path / "s.toml", 2.0, DT))
    return [m.as_dict() for m in evaluate_assessments(parsed, run)]


def test_bounds_finds_the_extreme_nearest_its_limit(tmp_path):
    # u = 10 sin(2 pi t): max 10 V at t = 0.25 s, min -10 V at 0.75 s.
    run = view(u=10.0 * np.sin(2 * np.pi * T))
    inside, outside = assess(
        tmp_path,
        '[[assessments]]\nkind = "bounds"\nsignal = "u"\nlow = -20.0\nhigh = 11.0\n'
        '[[assessments]]\nkind = "bounds"\nsignal = "u"\nname = "tight"\nhigh = 9.0\nt_start = 0.5\n',
        run,
    )
    assert (
        inside["outcome"] == PASS
        and inside["value"] == pytest.approx(10.0)
        and inside["at_s"] == pytest.approx(0.25)
    )
    assert inside["margin"] == pytest.approx(1.0)
    # From 0.5 s on, the first maximum is at 1.25 s; above 9 V from asin(0.9)/(2 pi) + 1 s.
    assert outside["outcome"] == FAIL and outside["at_s"] == pytest.approx(1.25)
    first = 1.0 + math.asin(0.9) / (2 * math.pi)
    assert (
        f"outside from {first:.4g} s" in outside["detail"]
        or f"outside from {first + DT:.4g} s" in outside["detail"]
    )


def test_settle_is_the_largest_deviation_from_a_time_on(tmp_path):
    # x = 0.05 (1 - exp(-t / 0.1)): within 1e-4 m of 0.05 m from t = 0.1 ln(500) = 0.621 s.
    x = 0.05 * (1 - np.exp(-T / 0.1))
    run = view(x=x, target=np.full(T.size, 0.05))
    late, early = assess(
        tmp_path,
        '[[assessments]]\nkind = "settle"\ntolerance = 1e-4\nt_start = 0.7\n'
        '[[assessments]]\nkind = "settle"\nname = "early"\ntolerance = 1e-4\nt_start = 0.5\n',
        run,
    )
    assert late["outcome"] == PASS and late["value"] == pytest.approx(0.05 * math.exp(-7.0), rel=1e-3)
    assert early["outcome"] == FAIL and early["value"] == pytest.approx(0.05 * math.exp(-5.0), rel=1e-3)
    assert "last at 0.62 s" in early["detail"] or "last at 0.621 s" in early["detail"]


def test_trigger_response_measures_the_delay_and_the_hold(tmp_path):
    # The trigger: position above 0.02 m from 0.5 s; the response: u below 1 V from 0.58 s.
    x = np.where(T >= 0.5, 0.03, 0.0)
    u = np.where(T >= 0.58, 0.0, 12.0)
    run = view(x=x, u=u)
    ok, slow, brief = assess(
        tmp_path,
        '[[assessments]]\nkind = "trigger_response"\ntrigger = {signal = "x", above = 0.02}\n'
        'response = {signal = "u", below = 1.0}\nwithin = 0.1\nhold = 0.5\n'
        '[[assessments]]\nkind = "trigger_response"\nname = "slow"\ntrigger = {signal = "x", above = 0.02}\n'
        'response = {signal = "u", below = 1.0}\nwithin = 0.05\n'
        '[[assessments]]\nkind = "trigger_response"\nname = "never"\ntrigger = {signal = "x", above = 0.5}\n'
        'response = {signal = "u", below = 1.0}\nwithin = 0.05\n',
        run,
    )
    assert (
        ok["outcome"] == PASS
        and ok["value"] == pytest.approx(0.08, abs=DT / 2)
        and ok["at_s"] == pytest.approx(0.5)
    )
    assert (
        slow["outcome"] == FAIL and "1 of 1 trigger(s) not answered in time, first at 0.5 s" in slow["detail"]
    )
    assert brief["outcome"] == FAIL and "never became true" in brief["detail"]


def test_baseline_with_time_and_absolute_tolerance(tmp_path):
    # The run is the reference delayed by 5 ms: a 10 ms time tolerance absorbs it, 1 ms does not.
    # (Both at rest for the first 0.1 s, as a run and its reference start in the same state.)
    ref = np.sin(2 * np.pi * np.maximum(T - 0.1, 0.0))
    (tmp_path / "ref.csv").write_text(
        "t,x\n" + "".join(f"{a:.17g},{b:.17g}\n" for a, b in zip(T, ref, strict=True))
    )
    run = view(x=np.sin(2 * np.pi * np.maximum(T - 0.105, 0.0)))
    wide, narrow = assess(
        tmp_path,
        '[[assessments]]\nkind = "baseline"\nfile = "ref.csv"\nsignal = "x"\nabs_tol = 1e-3\n'
        "time_tol = 0.01\n"
        '[[assessments]]\nkind = "baseline"\nname = "narrow"\nfile = "ref.csv"\nsignal = "x"\n'
        "abs_tol = 1e-3\ntime_tol = 0.001\n",
        run,
    )
    assert wide["outcome"] == PASS and wide["value"] == 0.0
    # The run, sin(w (t - d)), lies above the band's top, sin(w (t - tau')), tau' = 1 ms the
    # far edge of the window, by sin(a) - sin(b) = 2 cos((a + b)/2) sin((a - b)/2): largest
    # where the mean crosses zero (t = 0.603 s, on the grid): 2 sin(w (d - tau) / 2).
    assert narrow["outcome"] == FAIL
    excess = 2 * math.sin(2 * math.pi * (0.005 - 0.001) / 2)
    assert narrow["value"] == pytest.approx(excess / 1e-3, rel=1e-9)


# -- bad input: one line, exit 2, before anything runs -------------------------------------------


@pytest.mark.parametrize(
    ("tables", "message"),
    [
        (
            '[[assessments]]\nkind = "bounds"\nsignal = "volts"\nhigh = 1.0\n',
            "assessments[0].signal: no signal 'volts'",
        ),
        (
            '[[assessments]]\nkind = "bounds"\nsignal = "u"\nhigh = 1.0\nt_end = 5.0\n',
            "t_end: 5 s is after the run's end",
        ),
        (
            '[[assessments]]\nkind = "bounds"\nsignal = "u"\nhigh = 1.0\nt_start = 3.0\n',
            "t_start: 3 s is not before",
        ),
        (
            '[[assessments]]\nkind = "baseline"\nfile = "missing.csv"\nabs_tol = 1e-3\n',
            "missing.csv does not exist",
        ),
        ('[[assessments]]\nkind = "baseline"\nfile = "short.csv"\nabs_tol = 1e-3\n', "another length"),
        ('[[assessments]]\nkind = "baseline"\nfile = "slow.csv"\nabs_tol = 1e-3\n', "another rate"),
        (
            '[[assessments]]\nkind = "bounds"\nsignal = "u"\nhigh = 1.0\nmarginal_high = 2.0\n',
            "marginal_high: 2 is outside the limits",
        ),
        (
            '[[assessments]]\nkind = "bounds"\nsignal = "u"\nhigh = 1.0\nrequirements = [42]\n',
            "requirements[0]: must be a string",
        ),
        ('[[assessments]]\nkind = "wobble"\n', "unknown assessment kind 'wobble'"),
        (
            "[criteria]\nfinal_error_max = { limit = 1e-3, marginal_high = 2e-3 }\n",
            "criteria.final_error_max.marginal_high",
        ),
        ('[criteria]\nfinal_error_max = { limit = 1e-3, requirements = "SPR-1" }\n', "requirements"),
        (
            "[criteria]\npositions = [{t = 1.0, target = 0.05, tolerance = 1e-3, "
            "marginal_tolerance = 2e-3}]\n",
            "marginal_tolerance",
        ),
    ],
)
def test_bad_sign_off_input_is_one_line_and_exit_2(tmp_path, tables, message):
    (tmp_path / "short.csv").write_text("t,x\n" + "".join(f"{k * DT:.17g},0.0\n" for k in range(100)))
    (tmp_path / "slow.csv").write_text("t,x\n" + "".join(f"{k * 2 * DT:.17g},0.0\n" for k in range(1001)))
    path = scenario_file(tmp_path, MOVE + tables)
    one_line_exit_2(run_hil("run", str(path), "--out", str(tmp_path / "run"), cwd=tmp_path), message)
    assert not (tmp_path / "run").exists()


def test_a_report_target_that_cannot_be_written_is_refused(tmp_path, bench):
    from hil.config import load_scenario

    run_scenario(
        load_scenario("paper-tf3", bench), RunOptions(out=tmp_path / "run", record=False, analysis=False)
    )
    one_line_exit_2(
        run_hil("report", str(tmp_path / "run"), "--out", "/proc/hil-report.html", cwd=tmp_path),
        "cannot write",
    )
    one_line_exit_2(
        run_hil("report", str(tmp_path / "run"), "--out", str(tmp_path / "no" / "r.html"), cwd=tmp_path),
        "no folder",
    )
    one_line_exit_2(run_hil("report", str(tmp_path), cwd=tmp_path), "not a folder hil reports on")


# -- suites: JUnit properties an importer reads ---------------------------------------------------


def test_suite_junit_has_requirements_dut_station_and_measurements_per_case(tmp_path):
    # The packaged bench with its own [dut] and [station] (its last tables) replaced.
    bench = (ROOT / "bench.toml").read_text().split("\n[dut]")[0] + (
        '\n[dut]\nname = "width actuator"\nserial = "SN-1"\nfirmware = "1.2.3"\n'
        '[station]\nname = "bench-3"\n[[station.instruments]]\nname = "DMM"\nmodel = "34465A"\n'
        'serial = "MY123"\n'
    )
    (tmp_path / "bench.toml").write_text(bench)
    text = MOVE + '[criteria]\nfinal_error_max = { limit = 1e-3, requirements = ["SPR-101"] }\n'
    path = scenario_file(tmp_path, text, "move.toml")
    r = run_hil(
        "suite", str(path), "--bench", "bench.toml", "--out", "suite", "--operator", "op", cwd=tmp_path
    )
    assert r.returncode == 0, r.stdout + r.stderr
    case = next(ET.parse(tmp_path / "suite" / "junit.xml").getroot().iter("testcase"))
    props = {p.get("name"): p.get("value") for p in case.find("properties")}
    assert props["requirements"] == "SPR-101" and props["verdict"] == PASS
    assert (
        props["dut_serial"] == "SN-1" and props["dut_firmware"] == "1.2.3" and props["station"] == "bench-3"
    )
    assert props["instrument:DMM"] == "34465A MY123" and props["operator"] == "op"
    m = json.loads((tmp_path / "suite" / "move" / "metrics.json").read_text())
    final = next(x for x in m["measurements"] if x["name"] == "final error at t_f")
    assert props["measurement:final error at t_f"].startswith(f"{final['value']:.6g} m (PASS")
    assert (tmp_path / "suite" / "report.html").is_file()


# -- pictures a reader can judge -------------------------------------------------------------


def test_plot_marks_limits_and_keeps_event_labels_apart(tmp_path, bench):
    """fault-sensor-dropout: the dropout's start (1.00 s) and its detection (1.02 s) labelled
    without overlapping; t_f, the supply and clutch lines, and the measurement marks drawn."""
    from hil.config import load_scenario
    from hil.data.report import read_run, run_figure

    run_scenario(
        load_scenario("fault-sensor-dropout", bench), RunOptions(out=tmp_path / "run", analysis=False)
    )
    fig = run_figure(read_run(tmp_path / "run"))
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    top = fig.axes[0]
    labels = [t for t in top.texts if "sensor-dropout" in t.get_text()]
    assert len(labels) >= 2
    boxes = [t.get_window_extent(renderer) for t in labels]
    for n, a in enumerate(boxes):
        for b in boxes[n + 1 :]:
            assert not a.overlaps(b), [t.get_text() for t in labels]
    levels = {
        abs(float(line.get_ydata()[0]))
        for ax in fig.axes
        for line in ax.get_lines()
        if len(line.get_ydata()) and len(set(line.get_ydata())) == 1
    }
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert {m["supply_voltage_v"], m["clutch_current_a"]} <= levels  # the supply and the clutch lines
    assert any(t.get_text() == "t_f" for t in top.texts)
    assert fig.axes[1].get_yscale() == "symlog"  # the error panel: a 0.5 mm miss is visible


def test_a_run_without_rows_is_not_drawn(tmp_path, bench):
    from hil.config import load_scenario

    run_scenario(
        load_scenario("paper-tf3", bench), RunOptions(out=tmp_path / "run", record=False, analysis=False)
    )
    trace = tmp_path / "run" / "trace.csv"
    trace.write_text(trace.read_text().splitlines()[0] + "\n")
    one_line_exit_2(run_hil("plot", str(tmp_path / "run"), cwd=tmp_path), "trace.csv has no rows")
    assert not (tmp_path / "run" / "plot.png").exists()


def test_compare_names_the_scenario_once_and_keeps_coinciding_curves_visible(tmp_path, bench):
    from hil.config import load_scenario
    from hil.data.report import _distinguishing_labels, plot_comparison, read_run

    runs = []
    for controller in ("fast-sdre", "lqr"):  # (these two coincide exactly on this plant: K2 = 0)
        out = tmp_path / controller
        run_scenario(
            load_scenario("paper-tf3", bench),
            RunOptions(controller=controller, out=out, record=False, analysis=False),
        )
        runs.append(read_run(out))
    assert _distinguishing_labels(runs) == ["fast-sdre", "lqr"]
    import matplotlib.pyplot as plt

    captured = {}
    original = plt.Figure.savefig

    def keep(fig, *args, **kwargs):
        captured["fig"] = fig
        return original(fig, *args, **kwargs)

    plt.Figure.savefig = keep
    try:
        plot_comparison(runs, tmp_path / "c.png")
    finally:
        plt.Figure.savefig = original
    fig = captured["fig"]
    assert fig._suptitle.get_text().count("paper-tf3") == 1
    position = fig.axes[0].get_lines()
    styles = {(line.get_linestyle(), line.get_linewidth()) for line in position[:2]}
    assert len(styles) == 2  # the second curve drawn differently, so the first shows under it
    assert any(line.get_label() == "target" for line in position)
    assert fig.axes[1].get_ylabel() == "speed (mm/s)"


BRAKE_ON_SENSOR_LOSS = """
[[assessments]]
kind = "trigger_response"
name = "brake on sensor loss"
trigger = { signal = "stale", above = 0.5 }
response = { signal = "u", above = -0.01, below = 0.01 }
within = 0.03
hold = 0.5
requirements = ["SAF-4"]
"""


@pytest.mark.parametrize(("base", "event"), [("paper-tf3", False), ("fault-sensor-dropout", True)])
def test_the_brake_on_sensor_loss_check_judges_only_a_run_with_sensor_loss(tmp_path, base, event):
    """docs/signoff.md's example: without a fault the trigger never comes, and the check fails
    (the stop row, the final 0 V with its sample marked stale, had answered it at once); with
    the dropout it answers the one trigger, not two."""
    from helpers import BENCH_FILE

    from hil.config import load_scenario

    source = (ROOT / "scenarios" / f"{base}.toml").read_text()
    scenario_file = tmp_path / f"{base}-saf4.toml"
    scenario_file.write_text(source + BRAKE_ON_SENSOR_LOSS)
    scenario = load_scenario(str(scenario_file), load_bench(BENCH_FILE))
    m = run_scenario(scenario, RunOptions(out=tmp_path / "run", record=False, analysis=False)).metrics
    check = next(c for c in m["measurements"] if c["name"] == "brake on sensor loss")
    if event:
        assert check["outcome"] == "PASS" and check["detail"].startswith("1 trigger(s)"), check
    else:
        assert check["outcome"] == "FAIL" and "never became true" in check["detail"], check


def test_the_cost_of_a_run_with_skipped_periods_counts_their_time_and_stays_above_the_optimum(tmp_path):
    """paper-tf3 with 40 stalls of 30 ms (each under max_stall_s, so skipped and counted): J
    counts each row for the time it covers; counted by rows it fell to 0.675 J*."""
    from helpers import BENCH_FILE

    from hil.config import load_scenario

    stalls = "".join(
        f'\n[[faults]]\nkind = "loop-stall"\nt = {0.05 + 0.07 * k:.2f}\nstall = 0.03\n' for k in range(40)
    )
    scenario_file = tmp_path / "stalled.toml"
    scenario_file.write_text((ROOT / "scenarios" / "paper-tf3.toml").read_text() + stalls)
    scenario = load_scenario(str(scenario_file), load_bench(BENCH_FILE))
    m = run_scenario(scenario, RunOptions(out=tmp_path / "run", record=False)).metrics
    assert m["loop"]["skipped_periods"] > 1000
    assert m["cost_j"] >= m["optimal_cost_j"], (m["cost_j"], m["optimal_cost_j"])


STATION_WITH_PROBE = """
[station]
name = "bench-3"{policy}
[[station.instruments]]
name = "current probe"
model = "TCP0030A"
serial = "C012345"
calibration_due = {due}
"""


def test_an_expired_calibration_marks_the_run_or_refuses_it(tmp_path):
    """Due 2026-01-31, run later: MARGINAL (it was accepted without a word), its date in the
    JUnit record; with ``expired_calibration = "refuse"`` one line, exit 2, no run."""
    import datetime

    from hil.bench.suite import run_properties
    from hil.data.criteria import calibrations

    bench_file = tmp_path / "bench.toml"
    bench_file.write_text(STATION_WITH_PROBE.format(policy="", due="2026-01-31"))
    r = run_hil("run", "paper-tf2", "--bench", str(bench_file), "--out", "run", "--no-record", cwd=tmp_path)
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    today = datetime.datetime.now(datetime.UTC).date()
    expired = today > datetime.date(2026, 1, 31)
    check = next(x for x in m["measurements"] if x["name"] == "calibration of current probe")
    assert check["value"] == (datetime.date(2026, 1, 31) - today).days
    assert check["outcome"] == (MARGINAL if expired else PASS) and r.returncode == 0
    props = dict(run_properties(m, m["verdict"], ""))
    assert props["instrument:current probe"] == "TCP0030A C012345 calibration due 2026-01-31"
    bench_file.write_text(
        STATION_WITH_PROBE.format(policy='\nexpired_calibration = "refuse"', due="2026-01-31")
    )
    refused = run_hil("run", "paper-tf2", "--bench", str(bench_file), "--out", "r2", cwd=tmp_path)
    if expired:
        one_line_exit_2(refused, "calibration due 2026-01-31")
        assert not (tmp_path / "r2").exists()
    scenario = parse_scenario(
        load_toml(ROOT / "scenarios" / "paper-tf2.toml"), tmp_path / "s.toml", load_bench(bench_file)
    )
    (late,) = calibrations(scenario, today=datetime.date(2026, 2, 1))
    assert late.outcome == MARGINAL and late.value == -1.0


def test_a_calibration_date_that_is_no_date_is_refused(tmp_path):
    bench_file = tmp_path / "bench.toml"
    bench_file.write_text(STATION_WITH_PROBE.format(policy="", due='"soon"'))
    one_line_exit_2(run_hil("run", "paper-tf2", "--bench", str(bench_file), cwd=tmp_path), "not a date")

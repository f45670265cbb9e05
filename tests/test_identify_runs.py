"""The bench reads its own data back: identification and validation of simulated runs, whose
truth is known (the run's bench), from the run folder, its trace.csv and its CAN log."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from hil.cli import main
from hil.config import load_bench

TRUTH = load_bench().plant


def invoke(*args: str, expect: int = 0) -> str:
    result = CliRunner().invoke(main, list(args))
    assert result.exit_code == expect, result.output
    return result.output


@pytest.fixture(scope="module")
def excitation_run(tmp_path_factory):
    """The packaged identification scenario on the simulated actuator (default bench)."""
    run = tmp_path_factory.mktemp("ident") / "run"
    invoke("run", "ident-excitation", "--out", str(run))
    return run


def identified(out) -> dict:
    return json.loads((out / "identified.json").read_text())


def test_output_error_recovers_the_plant_within_1_percent_and_its_3_sigma(excitation_run, tmp_path):
    out = tmp_path / "id"
    text = invoke("identify", str(excitation_run), "--out", str(out))
    report = identified(out)
    p, std = report["parameters"], report["std"]
    assert set(p) == {"M", "beta", "Fc", "Fm", "R", "ke"}
    for name in ("M", "beta", "Fm", "R"):  # what the data show sharply
        assert p[name] == pytest.approx(getattr(TRUTH, name), rel=0.01), name
    for name in p:  # and every estimate is honest about itself
        assert abs(p[name] - getattr(TRUTH, name)) < 3 * std[name], (name, p[name], std[name])
    # Fc is all but collinear with beta here (the paper's alpha): its deviation says so.
    assert std["Fc"] / p["Fc"] > 0.01
    extra = report["extra"]
    assert "HAC" in extra["std_method"]
    # The model is the plant: the residuals are the sensors' own noise (10 um, 10 mA), white.
    assert extra["residual_rms_position"] == pytest.approx(10e-6, rel=0.2)
    assert extra["residual_rms_current"] == pytest.approx(0.01, rel=0.2)
    assert abs(extra["residual_lag1_autocorrelation_position"]) < 0.1
    assert "bench.resolved.toml" in text


def test_output_error_from_wrong_start_values(excitation_run, tmp_path):
    out = tmp_path / "id"
    invoke(
        "identify", str(excitation_run), "--params", "M,beta,Fm", "--start", "M=0.2", "--start", "beta=1.0",
        "--out", str(out),
    )  # fmt: skip
    p = identified(out)["parameters"]
    for name in p:
        assert p[name] == pytest.approx(getattr(TRUTH, name), rel=0.01), name


def test_inverse_method_is_unbiased_and_honest(excitation_run, tmp_path):
    """IDIM-IV: least squares alone put M 8 % low (noise in the differentiated position)."""
    out = tmp_path / "id"
    invoke("identify", str(excitation_run), "--method", "inverse", "--params", "M,beta,Fm", "--out", str(out))
    report = identified(out)
    p, std = report["parameters"], report["std"]
    for name in ("M", "beta"):
        assert p[name] == pytest.approx(getattr(TRUTH, name), rel=0.02), name
    for name in p:  # Fm is within its (wider, 4 %) deviation
        assert abs(p[name] - getattr(TRUTH, name)) < 3 * std[name], name
    assert "instrumental variables" in report["message"]


def test_paper_tf2_truth_inside_3_sigma(tmp_path):
    """One move: M and beta are sharp, the friction is not, and the deviations say so."""
    run = tmp_path / "run"
    invoke("run", "paper-tf2", "--no-record", "--out", str(run))
    out = tmp_path / "id"
    invoke("identify", str(run), "--params", "M,beta,Fc", "--out", str(out))
    p, std = identified(out)["parameters"], identified(out)["std"]
    assert p["M"] == pytest.approx(TRUTH.M, rel=0.01) and p["beta"] == pytest.approx(TRUTH.beta, rel=0.01)
    for name in p:
        assert abs(p[name] - getattr(TRUTH, name)) < 3 * std[name], name


def test_a_bare_trace_csv_with_skipped_periods_is_resampled(excitation_run, tmp_path):
    """A trace.csv on its own (no bench beside it) whose t jumps, as after a stall."""
    lines = (excitation_run / "trace.csv").read_text().splitlines()
    kept = lines[:2001] + lines[2041:]  # 40 periods missing at t = 2 s
    (tmp_path / "trace.csv").write_text("\n".join(kept) + "\n")
    out = tmp_path / "val"
    text = invoke("validate", str(tmp_path / "trace.csv"), "--out", str(out))
    assert "resampled onto the 1 ms control grid" in text
    assert "the bench in force" in text
    signals = json.loads((out / "validation.json").read_text())["signals"]
    assert signals["position"]["fit_percent"] > 99.0


def test_another_csv_needs_an_experiment_file(tmp_path):
    (tmp_path / "data.csv").write_text("time,volts,pos\n0,1,2\n")
    r = CliRunner().invoke(main, ["validate", str(tmp_path / "data.csv"), "--out", str(tmp_path / "v")])
    assert r.exit_code == 2 and "not a trace.csv of this toolkit" in r.output


def test_validate_names_its_parameter_values(tmp_path):
    text = invoke("validate", "emps", "--set", "beta=210", "--out", str(tmp_path / "v"))
    assert "beta = 210 *" in text and "M = 100" in text and "(* from --set" in text


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--set", "M=-5"], "--set M=-5: must be positive"),
        (["--set", "M=nan"], "M = nan is not a finite number"),
        (["--set", "M"], "expected NAME=VALUE"),
    ],
)
def test_bad_parameter_values_are_refused(tmp_path, args, message):
    r = CliRunner().invoke(main, ["validate", "emps", *args, "--out", str(tmp_path / "v")])
    assert r.exit_code == 2 and message in r.output
    assert not (tmp_path / "v").exists()


def test_an_identified_json_with_a_bad_value_is_refused(tmp_path):
    bad = tmp_path / "identified.json"
    bad.write_text('{"parameters": {"M": "x"}}')
    r = CliRunner().invoke(main, ["validate", "emps", "--identified", str(bad), "--out", str(tmp_path / "v")])
    assert r.exit_code == 2 and "M = 'x' is not a finite number" in r.output


def test_a_copied_run_folder_still_validates(excitation_run, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(excitation_run, copy)
    out = tmp_path / "val"
    invoke("validate", str(copy), "--out", str(out))
    scores = json.loads((out / "validation.json").read_text())["signals"]
    assert scores["current"]["fit_percent"] > 99.0
    assert np.isfinite(scores["velocity"]["fit_percent"])


def test_inverse_method_settles_and_does_not_hang_on_the_datas_last_digits(excitation_run):
    """IDIM-IV's refinement is a contraction: it settles, and data that differ in their last
    digits (1e-13 m, as two CPUs' BLAS kernels left the same run) give the same estimate. With
    the friction's bare sign in the instruments it wandered over beta 1.36-1.43 for its ten
    refinements and stopped where the kernel had led it (1.36 on one CPU: 2.9 % off)."""
    from hil.ident.identify import IV_ITERATIONS, inverse_fit
    from hil.ident.run_data import experiment_from_run

    exp = experiment_from_run(excitation_run)
    wobble = 1e-13 * np.sin(np.arange(len(exp.position)))  # (m: the kernels' difference)
    fits = [
        inverse_fit(e, ("M", "beta", "Fm"))
        for e in (exp, dataclasses.replace(exp, position=exp.position + wobble))
    ]
    for fit in fits:
        assert fit.converged, fit.message
        assert fit.evaluations < IV_ITERATIONS, fit.message
    for name in ("M", "beta", "Fm"):
        assert fits[1].parameters[name] == pytest.approx(fits[0].parameters[name], rel=1e-6), name
        assert abs(fits[0].parameters[name] - getattr(TRUTH, name)) < 3 * fits[0].std[name], name


def integrator_steps(exp, values, x0):
    """The experiment as the model stepped it in Python before its compiled form: the
    integrator's step a period, the experiment's PD (if any) between."""
    from drivers.plant import Limits, PlantIntegrator

    params, offset = exp.plant(values)
    limits = exp.limits or Limits(-1e9, 1e9, np.inf, np.inf)
    plant = PlantIntegrator(params, limits, exp.dt, exp.substeps)
    pd, reference = exp.closed_loop, exp.reference
    x, q_prev = x0, x0[0] - x0[1] * exp.dt
    rows = []
    for k in range(len(exp.t)):
        if pd is None:
            u = float(exp.u[k])
        else:
            u = pd.kp * pd.kv * (float(reference[k]) - x[0]) - pd.kv * ((x[0] - q_prev) / exp.dt)
            u = min(max(u, -pd.saturation), pd.saturation)
        q_prev = x[0]
        rows.append((x[0], x[2], u))
        x = plant.step(x, u, load_force=offset)
    return np.array(rows).T


CASES = ["open loop, a run", "closed loop, force mode", "closed loop, stops and clutch"]


@pytest.mark.parametrize("case", CASES)
def test_the_compiled_simulation_is_the_integrators_steps(excitation_run, case):
    """The experiment's simulation (output error's hundreds of them) steps the plant in compiled
    code: it is the integrator's own steps, period by period, open and closed loop, through
    sticking, the end stops and clutch slip, with a load offset."""
    from drivers.plant import Limits
    from hil.ident.experiment import PDController, load_experiment
    from hil.ident.run_data import experiment_from_run
    from hil.ident.validation import simulate

    run = experiment_from_run(excitation_run)
    values = {"beta": 1.3, "Fm": 0.012, "offset": 0.002}
    if case == "open loop, a run":
        exp, x0 = run, (0.05, 0.0, 0.0)
    elif case == "closed loop, force mode":
        exp, x0 = load_experiment("emps"), (0.0, 0.0, 0.0)
        values = {"offset": -0.3, "beta": 210.0}
    else:  # a PD pushing past the stroke, the clutch slipping under its 100 V
        steps = 0.02 + 0.2 * (np.arange(len(run.t)) // 1500 % 2)
        pd = PDController(kp=400.0, kv=2000.0, saturation=100.0)
        limits = Limits(-0.01, 0.12, 100.0, 4.0)
        exp = dataclasses.replace(run, closed_loop=pd, reference=steps, limits=limits)
        x0, values = (0.02, 0.0, 0.0), {**values, "beta": 0.3}
    position, current, u = integrator_steps(exp, values, x0)
    sim = simulate(exp, values, x0)
    np.testing.assert_allclose(sim.position, position, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(sim.current, current, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(sim.u, u, rtol=1e-12, atol=1e-12)
    if case == "closed loop, stops and clutch":
        assert position.max() == pytest.approx(0.12) and np.abs(current).max() > 4.0  # (both reached)

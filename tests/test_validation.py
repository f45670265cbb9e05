"""Validation and identification on the real EMPS measurement, on synthetic data with known
parameters (from an independent Radau reference), and on bad data files."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.integrate import solve_ivp

from hil.cli import main
from hil.config.toml import ConfigError
from hil.ident.experiment import experiment_dir, load_experiment

# The EMPS benchmark's published figures (README of the data set).
PUBLISHED = {"M": 95.1089, "beta": 203.5034, "Fc": 20.3935, "offset": -3.1648}
PUBLISHED_REL_ERROR = {"position": 0.0138, "velocity": 0.229, "force": 5.85}


def invoke(*args: str, expect: int = 0):
    result = CliRunner().invoke(main, list(args))
    assert result.exit_code == expect, result.output
    return result.output


def test_emps_identify_recovers_the_published_parameters(tmp_path):
    out = tmp_path / "id"
    invoke("identify", "emps", "--out", str(out))
    report = json.loads((out / "identified.json").read_text())
    assert report["converged"] is True
    p = report["parameters"]
    assert p["M"] == pytest.approx(PUBLISHED["M"], rel=0.005)
    assert p["beta"] == pytest.approx(PUBLISHED["beta"], rel=0.02)
    assert p["Fc"] == pytest.approx(PUBLISHED["Fc"], rel=0.02)
    assert p["offset"] == pytest.approx(PUBLISHED["offset"], rel=0.05)
    # Force reconstruction error of the fit: the benchmark reports 4.08 %.
    assert report["extra"]["force_relative_error_percent"] < 4.5
    assert report["fit_percent"]["after"]["force"] > report["fit_percent"]["before"]["force"]
    fragment = (out / "bench-fragment.toml").read_text()
    assert "[plant]" in fragment and "M = 95.0" in fragment

    # Validated with those values, the model matches at least as well as the published fit.
    val = tmp_path / "val"
    invoke("validate", "emps", "--identified", str(out / "identified.json"), "--out", str(val))
    signals = json.loads((val / "validation.json").read_text())["signals"]
    for name, published in PUBLISHED_REL_ERROR.items():
        assert signals[name]["relative_error_percent"] <= published, name
    assert (val / "validation.png").stat().st_size > 10_000
    from hil.data.recording import read_rrd

    series = read_rrd(val / "validation.rrd")
    assert len(series["/validation/position/measured"][0]) == 24841
    assert len(series["/validation/force/model"][0]) == 24841


def test_emps_holdout_fit_on_data_it_did_not_fit(tmp_path):
    out = tmp_path / "id"
    text = invoke("identify", "emps-first-half", "--holdout", "emps-second-half", "--out", str(out))
    report = json.loads((out / "identified.json").read_text())
    assert "holdout" in text
    assert report["fit_percent"]["holdout"]["force"] > 90.0
    assert report["fit_percent"]["holdout"]["position"] > 99.9


def synthetic_open_loop_csv(path, M=0.3, beta=1.2):
    """The paper's actuator under a voltage staircase, by Radau (independent of our model),
    sampled at 1 kHz, with a known M and beta; friction kept as in Table 1 but the motion
    never reverses (so sign(v) is constant after the start)."""
    p = dict(kf=0.02, Fc=0.005, Fm=0.01, alpha=2.0, R=9.75, L=2.4e-3, ke=0.75)
    t = np.arange(0, 2.0, 1e-3)
    u = np.where(t < 0.5, 10.0, np.where(t < 1.2, 24.0, 16.0))

    def rhs(tt, y):
        _, v, i = y
        uu = 10.0 if tt < 0.5 else (24.0 if tt < 1.2 else 16.0)
        fcm = p["Fc"] + (p["Fm"] - p["Fc"]) * math.exp(-p["alpha"] * abs(v))
        return [v, (p["kf"] * i - fcm - beta * v) / M, (uu - p["ke"] * v - p["R"] * i) / p["L"]]

    # Breakaway at 10 V: the current reaches Fm/kf = 0.5 A after tau; before, stuck.
    tau = -p["L"] / p["R"] * math.log(1 - p["Fm"] * p["R"] / (p["kf"] * 10.0))
    i_tau = 10.0 / p["R"] * (1 - math.exp(-p["R"] * tau / p["L"]))
    sol = solve_ivp(
        rhs,
        [tau, 2.0],
        [0.01, 0.0, i_tau],
        method="Radau",
        rtol=1e-10,
        atol=1e-12,
        dense_output=True,
        max_step=1e-3,
    )
    y = sol.sol(np.maximum(t, tau))
    with open(path, "w") as f:
        f.write("time_ms,volts,pos_mm,amps\n")
        for k in range(len(t)):
            f.write(f"{t[k] * 1e3:.6f},{u[k]:.6f},{y[0, k] * 1e3:.9f},{y[2, k]:.9f}\n")


EXPERIMENT = """
description = "synthetic open-loop step, known M = 0.3 kg and beta = 1.2 N s/m"
[data]
file = "{file}"
time = "time_ms"
input = "volts"
position = "pos_mm"
current = "amps"
[units]
time = "ms"
position = "mm"
[model]
M = 0.25
beta = 1.4
[identify]
params = ["M", "beta"]
method = "output-error"
{extra}
"""


def write_experiment(tmp_path, file="data.csv", extra="", text=EXPERIMENT):
    path = tmp_path / "exp.toml"
    path.write_text(text.format(file=file, extra=extra))
    return path


def test_output_error_recovers_known_parameters_from_synthetic_data(tmp_path):
    synthetic_open_loop_csv(tmp_path / "data.csv")
    exp = write_experiment(tmp_path)
    out = tmp_path / "id"
    invoke("identify", str(exp), "--out", str(out))
    report = json.loads((out / "identified.json").read_text())
    assert report["converged"] is True
    assert report["parameters"]["M"] == pytest.approx(0.3, rel=0.01)
    assert report["parameters"]["beta"] == pytest.approx(1.2, rel=0.01)
    assert report["fit_percent"]["after"]["position"] > 99.9 > report["fit_percent"]["before"]["position"]


def test_identification_that_does_not_converge_says_so_and_writes_no_fragment(tmp_path):
    synthetic_open_loop_csv(tmp_path / "data.csv")
    exp = write_experiment(tmp_path, extra="max_evaluations = 2")
    out = tmp_path / "id"
    text = invoke("identify", str(exp), "--out", str(out), expect=1)
    assert "did not converge" in text
    report = json.loads((out / "identified.json").read_text())
    assert report["converged"] is False and "M" in report["parameters"]
    assert not (out / "bench-fragment.toml").exists()


def test_validate_a_run_folder_and_its_recording(tmp_path):
    """A simulated run read back as measured data: the model reproduces its own plant."""
    run = tmp_path / "run"
    invoke("run", "paper-open-loop", "--out", str(run))
    for data, columns in (
        (run, 'time = "t"\ninput = "u"\nposition = "x_meas"'),
        (run / "run.rrd", 'time = "time"\ninput = "/control/u"\nposition = "/measured/x"'),
    ):
        exp = tmp_path / "exp.toml"
        exp.write_text(f'[data]\nfile = "{data}"\n{columns}\n[model]\nM = 0.25\n')
        out = tmp_path / f"val-{data.name}"
        invoke("validate", str(exp), "--out", str(out))
        signals = json.loads((out / "validation.json").read_text())["signals"]
        # Sensor noise (10 um) and the final 0 V row are all that differ.
        assert signals["position"]["fit_percent"] > 99.0
        # The speed of both sides through one filter: the plant's own model scores a few per
        # cent on it (a bare finite difference of the noisy position scored 39.5 %).
        assert signals["velocity"]["relative_error_percent"] < 5.0, signals["velocity"]


@pytest.mark.parametrize("node_id", [1, 5])
def test_validate_a_can_log(tmp_path, node_id, monkeypatch):
    """A python-can log decoded with the DBC (frames written here with cantools' encoding), at
    the node ID of the bench in force (./bench.toml): the reader takes the IDs from [can]."""
    import can

    from drivers.base import Fault
    from drivers.can_protocol import CanConfig, encode_command, encode_status
    from drivers.plant import Limits, PlantIntegrator, PlantParams

    config = CanConfig(node_id=node_id)
    (tmp_path / "bench.toml").write_text(f"[can]\nnode_id = {node_id}\n")
    monkeypatch.chdir(tmp_path)
    plant = PlantIntegrator(PlantParams(), Limits(), 1e-3)
    x = (0.05, 0.0, 0.0)
    log = tmp_path / "run.asc"
    with can.ASCWriter(str(log)) as writer:
        for k in range(1500):
            u = 12.0 if k < 1000 else 0.0
            status = encode_status(config, x[0], x[2], Fault.NONE, True, k, k)
            status.timestamp = 1000.0 + k * 1e-3
            writer.on_message_received(status)
            cmd = encode_command(config, u, True, False, k)
            cmd.timestamp = 1000.0 + k * 1e-3 + 2e-4
            writer.on_message_received(cmd)
            x = plant.step(x, u)
    exp = tmp_path / "exp.toml"
    columns = 'time = "time"\ninput = "voltage_setpoint"\nposition = "position"\ncurrent = "current"'
    exp.write_text(f'[data]\nfile = "{log}"\n{columns}\n')
    loaded = load_experiment(str(exp))
    assert len(loaded.t) == 1500
    np.testing.assert_array_equal(loaded.u[:1000], 12.0)  # each status with the command after it
    out = tmp_path / "val"
    invoke("validate", str(exp), "--out", str(out))
    signals = json.loads((out / "validation.json").read_text())["signals"]
    assert signals["position"]["fit_percent"] > 99.0


BAD = [
    ("missing column", 'position = "pos_mm"', 'position = "pos_cm"', "no column 'pos_cm'"),
    ("unit", 'position = "mm"', 'position = "furlong"', "unit 'furlong' is not understood"),
    ("unreadable", 'file = "{file}"', 'file = "nothing.csv"', "does not exist"),
]


@pytest.mark.parametrize(("label", "old", "new", "message"), BAD, ids=[b[0] for b in BAD])
def test_bad_experiment_files(tmp_path, label, old, new, message):
    synthetic_open_loop_csv(tmp_path / "data.csv")
    exp = write_experiment(tmp_path, text=EXPERIMENT.replace(old, new, 1))
    text = invoke("validate", str(exp), "--out", str(tmp_path / "v"), expect=2)
    assert message in text and len(text.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda rows: rows.__setitem__(5, rows[4]), "duplicated time stamp"),
        (lambda rows: rows.__setitem__(5, rows[3]), "non-monotonic time stamp"),
        (lambda rows: rows.__setitem__(7, rows[7].replace(rows[7].split(",")[2], "", 1)), "NaN/inf samples"),
        (lambda rows: rows.__setitem__(9, rows[9] + ",1.0"), "rows of different lengths"),
        (lambda rows: rows.__setitem__(9, "garbage"), "cannot read"),
    ],
    ids=["duplicate", "non-monotonic", "nan", "lengths", "unreadable"],
)
def test_bad_data_is_one_line(tmp_path, edit, message):
    synthetic_open_loop_csv(tmp_path / "data.csv")
    rows = (tmp_path / "data.csv").read_text().splitlines()
    edit(rows)
    (tmp_path / "data.csv").write_text("\n".join(rows) + "\n")
    exp = write_experiment(tmp_path)
    with pytest.raises(ConfigError, match=message) as info:
        load_experiment(str(exp))
    assert str(tmp_path / "data.csv") in str(info.value)
    text = invoke("validate", str(exp), "--out", str(tmp_path / "v"), expect=2)
    assert len(text.strip().splitlines()) == 1 and "Traceback" not in text


def test_mismatched_lengths_in_a_mat_file(tmp_path):
    import scipy.io

    shutil.copy(experiment_dir() / "emps.toml", tmp_path / "exp.toml")
    scipy.io.savemat(
        tmp_path / "DATA_EMPS.mat",
        {
            "t": np.arange(100) * 1e-3,
            "vir": np.zeros(100),
            "qm": np.zeros(99),
            "qg": np.zeros(100),
            "gtau": 35.0,
            "kp": 1.0,
            "kv": 1.0,
        },
    )
    with pytest.raises(ConfigError, match="mismatched lengths"):
        load_experiment(str(tmp_path / "exp.toml"))

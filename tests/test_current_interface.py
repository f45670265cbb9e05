"""Drives that close their own current loop (``[drive] interface = "current"``, CiA 402 CST):
the controller's model (mechanics + first-order lag), the simulated drive's PI current loop,
the physical bound with the current limit, and the runs of every controller that declares it.

References are independent of the code: the closed forms of a first-order lag and of an RL
circuit under a constant voltage, and the closed-form minimum time of a rest-to-rest move of the
mechanics under a bounded force (bang-bang with one switch).
"""

from __future__ import annotations

import dataclasses
import math
import subprocess

import numpy as np
import pytest
from helpers import BENCH_FILE, HIL, HIL_ENV
from scipy.optimize import brentq

from drivers.base import CommandInterface
from drivers.current_loop import CurrentLoop, DriveConfig, current_limits, current_model
from drivers.plant import Limits, PlantParams, linear_matrices
from hil.bench.runner import RunOptions, simulate_run
from hil.config import ConfigError, load_bench, load_scenario, model_bench
from hil.control import CONTROLLERS, make_controller
from hil.control.bound import minimum_time

P = PlantParams()
LOOP = DriveConfig(interface="current")
DT = 1e-3


def current_bench(tmp_path, extra: str = "") -> object:
    path = tmp_path / "bench.toml"
    path.write_text(BENCH_FILE.read_text() + '\n[drive]\ninterface = "current"\n' + extra)
    return path


def test_the_model_is_the_mechanics_with_a_first_order_lag() -> None:
    A1, B = linear_matrices(current_model(P, LOOP))
    w = 2 * math.pi * LOOP.current_bandwidth
    expected_A = [[0, 1, 0], [0, -P.beta / P.M, P.kf / P.M], [0, 0, -w]]
    np.testing.assert_allclose(A1, expected_A, rtol=1e-12)
    np.testing.assert_allclose(B.ravel(), [0, 0, w], rtol=1e-12)
    assert current_limits(Limits(), LOOP).supply_voltage == LOOP.max_current


def braked_response(loop: CurrentLoop, i_ref: float, periods: int) -> np.ndarray:
    x = (0.05, 0.0, 0.0)
    out = []
    for _ in range(periods):
        x = loop.step(x, i_ref, braked=True)
        out.append(x[2])
    return np.array(out)


def test_the_pi_loop_is_the_lag_the_controller_assumes() -> None:
    """Unsaturated, the drive's current follows ``i* (1 - exp(-w_c t))`` (to the discrete PI's
    few per cent at w_c Ts = 0.31)."""
    loop = CurrentLoop(P, Limits(supply_voltage=100.0), DT, LOOP)
    i = braked_response(loop, 2.0, 10)
    t = DT * np.arange(1, 11)
    lag = 2.0 * (1 - np.exp(-2 * math.pi * LOOP.current_bandwidth * t))
    np.testing.assert_allclose(i, lag, atol=0.05 * 2.0)
    assert abs(i[-1] - 2.0) < 1e-3  # no steady-state error: the integral


def test_a_saturated_loop_is_the_winding_under_the_supply() -> None:
    """Asking 10 A of a 24 V supply through 9.75 ohm: the voltage saturates and the current is the
    RL circuit's ``V/R (1 - exp(-R t / L))``, towards 2.46 A; no wind-up once it is reachable."""
    loop = CurrentLoop(P, Limits(supply_voltage=24.0), DT, LOOP)
    i = braked_response(loop, 10.0, 5)
    t = DT * np.arange(1, 6)
    rl = 24.0 / P.R * (1 - np.exp(-P.R * t / P.L))
    np.testing.assert_allclose(i, rl, rtol=2e-3)
    # Back inside the supply's reach, it settles on the new set-point at once (no wind-up).
    i = braked_response(loop, 1.0, 10)
    assert abs(i[-1] - 1.0) < 0.02


def closed_form_minimum_time(p: PlantParams, force: float, distance: float) -> float:
    """Rest to rest over ``distance`` (m) with ``|kf i| <= force`` (N) and Coulomb friction
    ``Fc``: full force, then full reverse force until the speed is 0 (one switch)."""
    tau = p.M / p.beta
    v_up = (force - p.Fc) / p.beta  # the speeds each phase tends to
    v_down = (-force - p.Fc) / p.beta

    def covered(t1: float) -> float:
        vs = v_up * (1 - math.exp(-t1 / tau))
        x1 = v_up * (t1 - tau * (1 - math.exp(-t1 / tau)))
        t2 = tau * math.log((vs - v_down) / -v_down)
        x2 = v_down * t2 + tau * (vs - v_down) * (1 - math.exp(-t2 / tau))
        return x1 + x2

    t1 = brentq(lambda t: covered(t) - distance, 1e-6, 100.0)
    vs = v_up * (1 - math.exp(-t1 / tau))
    return t1 + tau * math.log((vs - v_down) / -v_down)


def test_the_physical_bound_with_the_current_limit_against_the_closed_form() -> None:
    plant = dataclasses.replace(P, Fm=P.Fc)  # Coulomb friction only: the closed form's
    fast = DriveConfig(interface="current", current_bandwidth=5e3, current_loop_rate=50e3)
    model = current_model(plant, fast)
    limits = current_limits(Limits(), fast)
    bound = minimum_time(model, limits, (0.1, 0.0, 0.0), 0.0, DT, 20)
    assert bound is not None
    exact = closed_form_minimum_time(plant, plant.kf * fast.max_current, 0.1)
    # On the grid and through a 32 us lag: not faster, and within two periods.
    assert exact - 1e-9 <= bound.time_s <= exact + 2 * DT, (bound.time_s, exact)


@pytest.mark.parametrize("controller", ["fast-sdre", "lqr", "friction-lqr", "pid"])
def test_each_declared_controller_moves_a_current_drive(controller: str, tmp_path) -> None:
    bench = load_bench(current_bench(tmp_path))
    scenario = load_scenario("paper-tf3", bench)
    metrics, _trace = simulate_run(scenario, RunOptions(controller=controller))
    assert metrics["command_interface"] == "current"
    assert metrics["final_position_error_m"] < 0.5e-3
    assert metrics["max_abs_voltage_v"] <= bench.drive.max_current + 1e-9  # (the command, in A)
    assert metrics["energy"]["copper_j"] > 0  # the simulated motor's, behind the current loop
    if controller != "pid":
        assert metrics["cost_ratio"] == pytest.approx(1.0, abs=0.05)  # J/J*


def test_the_run_says_what_it_commands_and_identification_refuses_it(tmp_path) -> None:
    """The summary shows the current set-point and its limit; the run is no voltage data for
    ``hil identify`` (one line, exit 2)."""
    out = tmp_path / "run"
    r = subprocess.run(
        [*HIL, "run", "paper-tf3", "--bench", str(current_bench(tmp_path)), "--no-record", "--out", str(out)],
        capture_output=True, text=True, env=HIL_ENV, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "max |i*|" in r.stdout and "(current limit 10 A)" in r.stdout
    r = subprocess.run(
        [*HIL, "identify", str(out)], capture_output=True, text=True, env=HIL_ENV, timeout=120, cwd=tmp_path
    )
    assert r.returncode == 2 and "a run of a current-commanded drive" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_controller_that_does_not_declare_current_is_refused(tmp_path) -> None:
    @CONTROLLERS.register("voltage-only-test", "a controller of the voltage plant only")
    def _voltage_only(*args: object) -> object:
        return make_controller("pid", *args)  # type: ignore[arg-type]

    try:
        scenario = load_scenario("paper-tf3", load_bench(current_bench(tmp_path)))
        with pytest.raises(
            ConfigError, match="'voltage-only-test' works on voltage drives, and this drive takes current"
        ):
            simulate_run(scenario, RunOptions(controller="voltage-only-test"))
        voltage = load_scenario("paper-tf3", load_bench(BENCH_FILE))
        metrics, _ = simulate_run(voltage, RunOptions(controller="voltage-only-test", analysis=False))
        assert metrics["final_position_error_m"] < 0.5e-3
    finally:
        CONTROLLERS.unregister("voltage-only-test")


def test_model_bench_keeps_the_voltage_bench_as_it_is() -> None:
    bench = load_bench(BENCH_FILE)
    assert model_bench(bench, CommandInterface.VOLTAGE) is bench
    current = model_bench(bench, CommandInterface.CURRENT)
    assert current.drive.interface == "current"
    assert current.controller.R[0, 0] == bench.plant.R  # i*^2 R: the copper loss it costs

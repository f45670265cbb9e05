"""The actuator model against independent references: scipy's Radau at tight tolerances and
closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from reference import TABLE1, open_loop_step
from scipy.integrate import solve_ivp

from drivers.plant import Limits, PlantIntegrator, PlantParams
from drivers.simulated import SimulatedDrive
from hil.bench.clock import VirtualClock

DT = 1e-3


def simulate(p: PlantParams, lim: Limits, x0, u_of_t, steps: int, load: float = 0.0, substeps: int = 20):
    plant = PlantIntegrator(p, lim, DT, substeps)
    xs = [x0]
    x = x0
    for k in range(steps):
        x = plant.step(x, u_of_t(k * DT), load_force=load)
        xs.append(x)
    return np.array(xs)


def test_table1_is_the_default():
    assert {k: getattr(PlantParams(), k) for k in TABLE1} == TABLE1


def test_open_loop_step_matches_fine_step_reference_within_10_um(quiet_bench):
    """The paper's Fig. 4-6 experiment through the simulated drive, 3 s at 1 kHz."""
    b = quiet_bench
    clock = VirtualClock(DT)
    drive = SimulatedDrive(b.plant, b.limits, b.sensor, DT, clock.now, (0.1, 0.0, 0.0), b.substeps)
    drive.open()
    drive.enable()
    states = [drive.true_state()]
    for k in range(3000):
        drive.command(-24.0)
        clock.wait_tick(k + 1)
        states.append(drive.true_state())
    xs = np.array(states)
    ref = open_loop_step(-24.0, 0.1, 3.0)(np.arange(3001) * DT)
    assert np.max(np.abs(xs[:, 0] - ref[0])) < 10e-6
    assert np.max(np.abs(xs[:, 1] - ref[1])) < 1e-4
    assert np.max(np.abs(xs[:, 2] - ref[2])) < 1e-2
    # The figure the docs quote: at -24 V the stroke only reaches 0.0205 m in 3 s.
    assert xs[-1, 0] == pytest.approx(0.0205, abs=1e-4)


def test_linear_part_matches_radau_under_random_voltage_steps():
    """Without Coulomb/Stribeck friction the model is linear: compare with Radau. Speed
    reversals go through the stick-slip switch (the crossing is located by interpolation),
    hence a tolerance looser than the exact discretisation alone would need."""
    p = PlantParams(Fc=0.0, Fm=0.0)
    rng = np.random.default_rng(3)
    volts = rng.uniform(-24, 24, size=50)  # a new level every 20 ms

    def u_of_t(t):
        return volts[min(int(t / 0.02 + 1e-9), 49)]

    xs = simulate(p, Limits(-10, 10, 24, 1e3), (0.0, 0.0, 0.0), u_of_t, 1000)
    A = np.array([[0, 1, 0], [0, -p.beta / p.M, p.kf / p.M], [0, -p.ke / p.L, -p.R / p.L]])
    y = np.zeros(3)
    for n in range(50):
        b = np.array([0, 0, volts[n] / p.L])
        sol = solve_ivp(lambda t, y, b=b: A @ y + b, [0, 0.02], y, method="Radau", rtol=1e-11, atol=1e-14)
        y = sol.y[:, -1]
        np.testing.assert_allclose(xs[20 * (n + 1)], y, rtol=1e-5, atol=1e-9)


def test_below_breakaway_the_mass_sticks_and_current_follows_closed_form():
    p = PlantParams()
    u = 0.9 * p.Fm * p.R / p.kf  # steady force 90 % of breakaway
    xs = simulate(p, Limits(), (0.05, 0.0, 0.0), lambda t: u, 200)
    assert np.all(xs[:, 0] == 0.05) and np.all(xs[:, 1] == 0.0)
    t = np.arange(201) * DT
    np.testing.assert_allclose(xs[:, 2], u / p.R * (1 - np.exp(-p.R * t / p.L)), rtol=1e-9, atol=1e-12)


def test_motion_reverses_without_chattering():
    """A slow sine drives the stroke back and forth: each reversal sticks at most briefly and
    the speed changes sign once per half period (no chatter around v = 0)."""
    p = PlantParams()
    xs = simulate(p, Limits(), (0.05, 0.0, 0.0), lambda t: 10.0 * np.sin(2 * np.pi * t), 3000)
    v = xs[:, 1]
    moving = v[np.abs(v) > 1e-6]
    sign_changes = np.count_nonzero(np.diff(np.sign(moving)))
    assert sign_changes == 5  # half periods in 3 s of 1 Hz, less the start
    assert np.all(np.isfinite(xs))


def test_end_stop_holds_the_stroke_inside():
    p = PlantParams()
    lim = Limits(stroke_min=0.0, stroke_max=0.15, supply_voltage=24.0, clutch_current=10.0)
    xs = simulate(p, lim, (0.02, 0.0, 0.0), lambda t: -24.0, 2000)
    assert xs[:, 0].min() >= 0.0
    assert xs[-1, 0] == 0.0 and xs[-1, 1] == 0.0
    # The current settles at the stall value u / R.
    assert xs[-1, 2] == pytest.approx(-24.0 / p.R, rel=1e-6)


def test_slip_clutch_limits_transmitted_force():
    """A load larger than the clutch's force pushes the stroke back despite full voltage.
    Reference: Radau on eq. (5) with the transmitted force clipped at kf * clutch_current."""
    p = PlantParams()
    lim = Limits(-1.0, 1.0, 100.0, clutch_current=2.0)
    load = 1.5 * p.kf * lim.clutch_current
    xs = simulate(p, lim, (0.0, 0.0, 5.0), lambda t: 100.0, 1000, load=load)

    def rhs(t, y):
        _x, v, i = y
        fcm = p.Fc + (p.Fm - p.Fc) * np.exp(-p.alpha * abs(v))
        f_tx = p.kf * np.clip(i, -lim.clutch_current, lim.clutch_current)
        return [v, (f_tx - fcm * np.sign(v) - p.beta * v - load) / p.M, (100.0 - p.ke * v - p.R * i) / p.L]

    # The load wins at once (v < 0 from the first instant): one smooth branch.
    sol = solve_ivp(rhs, [1e-6, 1.0], [0.0, -1e-9, 5.0], method="Radau", rtol=1e-10, atol=1e-13)
    assert xs[-1, 1] < 0
    assert xs[-1, 0] == pytest.approx(sol.y[0, -1], abs=5e-6)


def test_disabled_drive_brake_holds_position(quiet_bench):
    b = quiet_bench
    clock = VirtualClock(DT)
    drive = SimulatedDrive(b.plant, b.limits, b.sensor, DT, clock.now, (0.07, 0.0, 1.0), b.substeps)
    drive.open()  # never enabled: the brake is on
    drive.load_force = 0.5  # 50x the breakaway force
    drive.command(24.0)  # ignored while disabled
    clock.wait_tick(500)
    x, v, i = drive.true_state()
    assert (x, v) == (0.07, 0.0)
    assert abs(i) < 1e-6  # the current decays through the off bridge
    assert drive.applied_voltage == 0.0


def test_supply_saturates_the_command(quiet_bench):
    b = quiet_bench
    clock = VirtualClock(DT)
    drive = SimulatedDrive(b.plant, b.limits, b.sensor, DT, clock.now, (0.07, 0.0, 0.0), b.substeps)
    drive.open()
    drive.enable()
    drive.command(-500.0)
    assert drive.applied_voltage == -b.limits.supply_voltage


def test_sensor_latency_noise_and_quantisation(bench):
    import dataclasses

    sensor = dataclasses.replace(bench.sensor, noise_std=0.0, resolution=1e-4, latency=0.005)
    clock = VirtualClock(DT)
    drive = SimulatedDrive(bench.plant, bench.limits, sensor, DT, clock.now, (0.1, 0.0, 0.0))
    drive.open()
    drive.enable()
    positions = []
    for k in range(300):
        drive.command(-24.0)
        clock.wait_tick(k + 1)
        positions.append((drive.read(), drive.true_state()[0]))
    m, _ = positions[-1]
    assert m.age == pytest.approx(0.005)
    assert m.position == pytest.approx(round(positions[-6][1] / 1e-4) * 1e-4, abs=1e-12)

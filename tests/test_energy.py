"""Energy that balances: the plant's exact integrals against quadrature and against an
independent fine-step solution, and the balance closed on every packaged simulated scenario."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from reference import open_loop_step
from scipy.integrate import quad

from drivers.plant import (
    ENERGY_TERMS,
    PlantParams,
    energy_weights,
    held_coefficients,
    held_input_matrix,
    held_step_values,
    linear_matrices,
)
from hil.bench.runner import RunOptions, run_scenario
from hil.config import load_bench, load_scenario, scenario_names


def _held_trajectory(p: PlantParams):
    """z(t) = expm(Ab t) z0 for z = [x, v, i, u, a] with u and a held, built from A1 and B."""
    A1, B = linear_matrices(p)
    Ab = np.zeros((5, 5))
    Ab[:3, :3], Ab[:3, 3], Ab[1, 4] = A1, B[:, 0], 1.0
    return lambda z0, t: scipy.linalg.expm(Ab * t) @ z0


def _quadrature_terms(p: PlantParams, z0: np.ndarray, h: float) -> list[float]:
    """The integrals of ENERGY_TERMS over [0, h], by adaptive quadrature of the trajectory."""
    z = _held_trajectory(p)

    def terms(t: float) -> np.ndarray:
        _x, v, i, u, a = z(z0, t)
        return np.array([u * i, p.R * i * i, (p.ke - p.kf) * v * i, p.beta * v * v, -p.M * a * v])

    return [quad(lambda t, n=n: terms(t)[n], 0.0, h, epsabs=1e-16, epsrel=1e-12)[0] for n in range(5)]


def test_step_integrals_match_quadrature():
    p = PlantParams()
    z0 = np.array([0.05, -0.02, 1.3, -24.0, 0.04])
    W = energy_weights(p, 1e-3)
    for n, reference in enumerate(_quadrature_terms(p, z0, 1e-3)):
        assert (W[n] @ z0) @ z0 == pytest.approx(reference, rel=1e-9, abs=1e-18), ENERGY_TERMS[n]


@pytest.mark.parametrize("h", [1e-3, 3.7e-5, 2e-7])
def test_a_fractional_step_and_its_integrals_match_the_trajectory_and_quadrature(h):
    """held_step_values, the one exponential of an event's fractional step: its end against
    expm of the held-input matrix, its energy terms against quadrature of that trajectory."""
    p = PlantParams(M=0.3, R=8.0, L=3e-3, kf=0.05)
    z0 = np.array([0.07, 0.03, -0.8, 12.0, -0.02])
    values = held_step_values(held_input_matrix(p), held_coefficients(p), h, z0)
    end, terms = values[:3], values[3:]
    assert end == pytest.approx(_held_trajectory(p)(z0, h)[:3], rel=1e-12, abs=1e-15)
    for n, reference in enumerate(_quadrature_terms(p, z0, h)):
        assert terms[n] == pytest.approx(reference, rel=1e-9, abs=1e-20), ENERGY_TERMS[n]


def test_open_loop_energy_matches_a_fine_step_solution(tmp_path):
    """u = -24 V for 3 s: delivered = u * integral of i, copper = R * integral of i^2, from
    scipy's Radau solution of eq. (5) (tests/reference.py), against the run's figures."""
    m = run_scenario(
        load_scenario("paper-open-loop", load_bench()), RunOptions(out=tmp_path, record=False)
    ).metrics
    ref = open_loop_step(-24.0, 0.1, 3.0)
    t = np.linspace(0.0, 3.0, 300_001)
    i = ref(t)[2]
    delivered = -24.0 * np.trapezoid(i, t)
    copper = 9.75 * np.trapezoid(i * i, t)
    assert m["energy_delivered_j"] == pytest.approx(delivered, rel=1e-5)
    assert m["copper_loss_j"] == pytest.approx(copper, rel=1e-5)
    assert m["copper_loss_j"] < m["energy_delivered_j"]  # (the rectangle rule had 100.4 %)


@pytest.mark.parametrize("name", scenario_names())
def test_the_energy_balance_closes_on_every_packaged_scenario(tmp_path, name):
    m = run_scenario(
        load_scenario(name, load_bench()), RunOptions(out=tmp_path, record=False, analysis=False)
    ).metrics
    e = m["energy"]
    losses = e["copper_j"] + e["screw_loss_j"] + e["friction_j"] + e["load_work_j"] + e["impact_j"]
    assert e["delivered_j"] == pytest.approx(losses + e["stored_change_j"], rel=1e-3, abs=1e-9)
    # Exact integrals over every step, fractional ones at events included: 1e-12 J here.
    assert abs(e["residual_j"]) < 1e-10 * max(1.0, e["delivered_j"]), e


@pytest.mark.parametrize("lag", [1, 2, 3])
def test_energy_from_sampled_current_finds_the_samples_lag(lag):
    """A current that is the quasi-static (u - ke v) / R of each period's command, sampled
    ``lag`` periods late: the lag is found and the energies are the periods' exact sums."""
    from hil.data.metrics import measured_energy

    R, ke, dt = 9.75, 0.75, 1e-3
    k = np.arange(3000)
    u = 20.0 * np.sin(2 * np.pi * k / 1000.0) + 5.0
    v = 0.01 * np.cos(2 * np.pi * k / 700.0)
    during = (u - ke * v) / R  # the current during period k
    sampled = np.concatenate((np.full(lag, np.nan), during[:-lag]))  # read `lag` periods later
    delivered, copper, found = measured_energy(k * dt, u, sampled, v, R, ke, dt)
    assert found == lag
    n = len(k) - lag  # (the last periods' samples were never read)
    assert delivered == pytest.approx(np.sum(u[:n] * during[:n]) * dt, rel=1e-12)
    assert copper == pytest.approx(np.sum(R * during[:n] ** 2) * dt, rel=1e-12)


@pytest.mark.parametrize("rows", range(8))
def test_energy_of_a_run_stopped_in_its_first_periods(rows):
    """A run ended after a few periods (a sweep's worker stopped by Ctrl-C) has fewer rows
    than the lags tried: each lag pairs samples with commands, never with nothing, and the
    energies are the exact sums of the periods it pairs (a 3-row trace raised a ValueError)."""
    from hil.data.metrics import measured_energy

    R, ke, dt = 9.75, 0.75, 1e-3
    k = np.arange(rows)
    u = 12.0 + k
    during = u / R  # (at rest: v = 0)
    sampled = np.concatenate(([np.nan], during[:-1]))[:rows]
    delivered, copper, lag = measured_energy(k * dt, u, sampled, np.zeros(rows), R, ke, dt)
    assert 0 <= lag < max(rows, 1)
    n = rows - lag
    paired = sampled[lag:]
    assert delivered == pytest.approx(np.nansum(u[:n] * paired) * dt, rel=1e-12, abs=1e-15)
    assert copper == pytest.approx(np.nansum(R * paired**2) * dt, rel=1e-12, abs=1e-15)


def test_energy_from_sampled_current_holds_the_command_through_skipped_periods():
    """A stall: the loop skipped 40 periods (no rows) while the drive held its command. The
    row before the gap lasts until the next one; the energies are the periods' exact sums."""
    from hil.data.metrics import measured_energy

    R, ke, dt = 9.75, 0.75, 1e-3
    k = np.arange(3000)
    applied = 20.0 * np.sin(2 * np.pi * k / 1000.0) + 5.0
    applied[1000:1040] = applied[999]  # held through the skipped periods
    v = 0.01 * np.cos(2 * np.pi * k / 700.0)
    during = (applied - ke * v) / R
    sampled = np.concatenate(([np.nan], during[:-1]))  # each sample: the period before it
    rows = np.ones(len(k), dtype=bool)
    rows[1000:1040] = False
    delivered, copper, lag = measured_energy(k[rows] * dt, applied[rows], sampled[rows], v[rows], R, ke, dt)
    assert lag == 1
    # (the last row's period has no sample after it)
    assert delivered == pytest.approx(np.sum(applied[:-1] * during[:-1]) * dt, rel=1e-6)
    assert copper == pytest.approx(np.sum(R * during[:-1] ** 2) * dt, rel=1e-6)


@pytest.mark.realtime
def test_a_can_runs_energy_from_the_measured_current_agrees_with_the_exact_ledger(tmp_path):
    """Over CAN there is no ledger: the figures come from the measured current. On the paper
    move they agree with the simulated drive's exact integrals to 1 %, and the copper loss stays
    below the energy delivered (it was above it: 337.9 J of 337.5 J)."""
    from helpers import CI_BENCH

    bench = load_bench(CI_BENCH)
    scenario = load_scenario("paper-tf3", bench)
    options = {"record": False, "analysis": False}
    can = run_scenario(
        scenario, RunOptions(out=tmp_path / "can", drive="can", bus="virtual:energy", **options)
    )
    sim = run_scenario(scenario, RunOptions(out=tmp_path / "sim", **options))
    c, s = can.metrics, sim.metrics
    assert c["energy"] is None and s["energy"] is not None
    assert c["current_lag_periods"] >= 1
    if c["loop"]["skipped_periods"] == 0:
        # (A stall of the shared machine changes the move itself, and the samples' lag with
        # it: the simulated run is then no reference for this one.)
        assert c["copper_loss_j"] < c["energy_delivered_j"]
        assert c["energy_delivered_j"] == pytest.approx(s["energy_delivered_j"], rel=0.01)
        assert c["copper_loss_j"] == pytest.approx(s["copper_loss_j"], rel=0.01)

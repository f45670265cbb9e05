"""The Kalman filters against references: filterpy's full filter, and the true plant."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from drivers.plant import PlantIntegrator, zoh_matrices
from estimators.kalman import LinearKF, NonlinearUKF, process_noise

DT = 1e-3


@pytest.mark.parametrize(
    "skipped",
    [
        (),
        tuple(range(10, 21)),  # samples lost while the gain is still settling
        tuple(range(500, 521)),  # ... and after it has converged
    ],
    ids=["every-sample", "dropout-while-settling", "dropout-when-steady"],
)
def test_scheduled_gains_match_filterpys_full_filter(bench, skipped):
    """Every period's estimate equals filterpy's full covariance filter on the same data, with
    updates skipped where the loop would skip them. After convergence filterpy's steady-state
    filter is the reference (a skipped update does not grow P there either)."""
    p, e = bench.plant, bench.estimator
    r = 1e-10
    ours = LinearKF(p, DT, np.array([0.1, 0, 0]), e.P0, e.process_noise, r)
    full = KalmanFilter(dim_x=3, dim_z=1, dim_u=2)
    Ad, Bd, Ed = zoh_matrices(p, DT)
    full.F, full.B, full.H = Ad, np.column_stack([Bd, Ed]), np.array([[1.0, 0, 0]])
    full.x, full.P = np.array([[0.1], [0], [0]]), np.diag(e.P0)
    full.Q, full.R = process_noise(e.process_noise, DT), np.array([[r]])
    rng = np.random.default_rng(5)
    plant = PlantIntegrator(p, bench.limits, DT)
    x = (0.1, 0.0, 0.0)
    steady_reference = False
    for k in range(1000):
        u = -20.0 if k < 600 else 5.0
        z = x[0] + 1e-5 * rng.standard_normal()
        if k not in skipped:
            ours.update(z)
            full.update_steadystate(z) if steady_reference else full.update(z)
        np.testing.assert_allclose(ours.state, full.x[:, 0], rtol=1e-6, atol=1e-9, err_msg=f"k={k}")
        v = float(full.x[1, 0])
        friction = -(p.Fc + (p.Fm - p.Fc) * np.exp(-p.alpha * abs(v))) * np.tanh(v / 1e-3) / p.M
        ours.predict(u)
        uu = np.array([[u], [friction]])
        full.predict_steadystate(u=uu) if steady_reference else full.predict(u=uu)
        steady_reference = ours.steady
        x = plant.step(x, u)
    assert ours.steady and ours.steady_after < 200


def test_ukf_tracks_speed_through_stick_slip(bench):
    p, e = bench.plant, bench.estimator
    ukf = NonlinearUKF(p, bench.limits, DT, np.array([0.05, 0, 0]), e.P0, e.process_noise, 1e-10)
    plant = PlantIntegrator(p, bench.limits, DT)
    rng = np.random.default_rng(2)
    x = (0.05, 0.0, 0.0)
    errors = []
    for k in range(2000):
        u = 15.0 * np.sin(2 * np.pi * k * DT)  # reverses, sticks, breaks away
        ukf.update(x[0] + 1e-5 * rng.standard_normal())
        if k > 100:
            errors.append(ukf.state[1] - x[1])
        ukf.predict(u)
        x = plant.step(x, u)
    assert np.sqrt(np.mean(np.square(errors))) < 2e-3  # m/s, against peaks of ~20 mm/s

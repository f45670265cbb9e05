"""Riccati numerics and the fast SDRE against scipy's own solvers and closed forms."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from drivers.plant import PlantParams, linear_matrices
from hil.config import Move, Weights
from hil.control import FastSDRE, FiniteHorizonLQR, SDCModel, actuator_sdc, linear_sdc
from hil.control.riccati import (
    DesignError,
    care,
    check_controllable,
    check_weights,
    dre_backward,
    input_gain_matrix,
    k2_gain,
)

P = PlantParams()
A1, B = linear_matrices(P)
Q = np.diag([0.0, P.beta, P.R])
R = np.array([[1.0 / P.R]])
S = np.diag([1e9, 1e6, 0.0])
DT = 1e-3


def dre_reference(A, G, Qw, K_final, tau):
    """The DRE integrated backwards by scipy's Radau in time-to-go: dK/dtau = A'K + KA - KGK + Q."""
    n = A.shape[0]

    def rhs(t, k):
        K = k.reshape(n, n)
        return (A.T @ K + K @ A - K @ G @ K + Qw).ravel()

    sol = solve_ivp(rhs, [0, tau], K_final.ravel(), method="Radau", rtol=1e-10, atol=1e-6, dense_output=True)
    return lambda t: sol.sol(t).reshape(n, n)


def test_dre_table_matches_radau_on_the_paper_plant():
    G = input_gain_matrix(B, R)
    table = dre_backward(A1, G, Q, S, 2.0, DT)
    ref = dre_reference(A1, G, Q, S, 2.0)
    for j in (1, 10, 100, 1000, 2000):
        K_ref = ref(j * DT)
        np.testing.assert_allclose(table[j], K_ref, rtol=1e-5, atol=1e-6 * np.abs(K_ref).max())


def test_long_horizon_converges_to_scipy_care():
    Qpd = np.diag([1e4, P.beta, P.R])
    G = input_gain_matrix(B, R)
    # Slowest closed-loop pole -0.32 1/s: 40 s of time-to-go is converged to 1e-11.
    table = dre_backward(A1, G, Qpd, np.zeros((3, 3)), 40.0, DT)
    np.testing.assert_allclose(table[-1], scipy.linalg.solve_continuous_are(A1, B, Qpd, R), rtol=1e-6)


def test_scalar_dre_closed_form():
    """x' = a x + b u: K(tau) = closed form of the scalar Riccati equation."""
    a, b, q, r, s = -1.0, 2.0, 3.0, 0.5, 0.2
    A, Bm = np.array([[a]]), np.array([[b]])
    G = input_gain_matrix(Bm, np.array([[r]]))
    table = dre_backward(A, G, np.array([[q]]), np.array([[s]]), 1.0, 1e-2)
    g = b * b / r
    root = np.sqrt(a * a + g * q)
    p_plus, p_minus = (a + root) / g, (a - root) / g
    tau = np.arange(table.shape[0]) * 1e-2
    c = (s - p_plus) / (s - p_minus)
    e = np.exp(-2 * root * tau)
    closed = (p_plus - c * p_minus * e) / (1 - c * e)
    np.testing.assert_allclose(table[:, 0, 0], closed, rtol=1e-10)


def test_controllability_check():
    check_controllable(A1, B)
    with pytest.raises(DesignError, match="not controllable"):
        check_controllable(*linear_matrices(PlantParams(kf=0.0)))
    with pytest.raises(DesignError, match="not controllable"):
        check_controllable(np.diag([-1.0, -2.0]), np.array([[1.0], [0.0]]))


def test_weights_checks_flag_the_printed_S_and_reject_bad_R():
    printed = np.array([[0.1, 0, 10], [0, 0, 0], [10, 0, 0]])
    warnings = check_weights(Q, R, printed)
    assert len(warnings) == 1 and "S is indefinite" in warnings[0]
    assert check_weights(Q, R, S) == []
    with pytest.raises(DesignError, match="positive definite"):
        check_weights(Q, np.array([[0.0]]), S)
    with pytest.raises(DesignError, match="Q is indefinite"):  # (it warned, and ran)
        check_weights(np.diag([0.0, -1.0, 9.75]), R, S)
    with pytest.raises(DesignError, match="positive definite"):
        check_weights(Q, np.array([[-1.0]]), S)


def test_k2_vanishes_for_the_actuator_friction():
    """Friction sits in the speed row; G^+ keeps only the current row: K2 = 0 (eq. 24)."""
    G = input_gain_matrix(B, R)
    sdc = actuator_sdc(P)
    for v in (-0.1, -1e-4, 0.0, 0.05):
        assert not np.any(k2_gain(G, sdc.A2(np.array([0.0, v, 1.0]))))
    ctrl = FastSDRE(sdc, Weights(Q, R, S), DT, 2.0)
    assert not ctrl.k2_active


def test_fast_sdre_equals_finite_horizon_lqr_on_this_plant():
    w = Weights(Q, R, S)
    fast = FastSDRE(actuator_sdc(P), w, DT, 2.0)
    lqr = FiniteHorizonLQR(linear_sdc(P), w, DT, 2.0)
    rng = np.random.default_rng(0)
    move = Move(0.0, 0.02, 2.0)
    fast.plan(move, np.zeros(3))
    lqr.plan(move, np.zeros(3))
    for t in np.linspace(0, 2.5, 40):
        x = rng.normal(size=3) * [0.05, 0.05, 2.0]
        assert fast.command(t, x) == pytest.approx(lqr.command(t, x), rel=1e-12)


def matched_plant():
    """A test plant with a *matched* nonlinearity: a cubic term in the input row,
    x' = A1 x + B (u + c x3^3 L) / L, i.e. A2(x) has row 2 = [0, 0, c x3^2]."""
    c = 40.0

    def A2(x):
        out = np.zeros((3, 3))
        out[2, 2] = c * x[2] ** 2
        return out

    return SDCModel(A1, B, A2, a2_rows=(2,)), A2


def test_k2_cancels_a_matched_nonlinearity():
    """With K2 = G^+ A2 the closed loop (18) becomes (A1 - G K1) x exactly; compare the
    nonlinear closed loop under fast SDRE with the linear closed loop, both by Radau."""
    sdc, A2 = matched_plant()
    w = Weights(Q, R, S)
    ctrl = FastSDRE(sdc, w, DT, 1.0)
    assert ctrl.k2_active
    G = input_gain_matrix(B, R)
    # K2 term: R^-1 B^T G^+ A2(x) x equals (A2 x)[2] / B[2] (the cancelling input).
    x = np.array([0.01, 0.02, 1.5])
    np.testing.assert_allclose(
        (np.linalg.solve(R, B.T) @ k2_gain(G, A2(x)) @ x)[0], (A2(x) @ x)[2] / B[2, 0], rtol=1e-9
    )
    # Closed loops over 50 ms with K1 held at its value for time-to-go 1 s.
    move = Move(0.0, 0.0, 1.0)
    ctrl.plan(move, x)
    K1 = dre_backward(A1, G, Q, ctrl.terminal_condition(np.zeros(3)), 1.0, DT)[-1]

    def nonlinear(t, y):
        u = ctrl.command(0.0, y)
        return A1 @ y + A2(y) @ y + B[:, 0] * u

    def linear(t, y):
        return (A1 - G @ K1) @ y

    y0 = np.array([0.01, 0.0, 1.5])
    a = solve_ivp(nonlinear, [0, 0.05], y0, method="Radau", rtol=1e-10, atol=1e-12)
    b = solve_ivp(linear, [0, 0.05], y0, method="Radau", rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(a.y[:, -1], b.y[:, -1], rtol=1e-6, atol=1e-10)
    # Without K2 the cubic term is not cancelled and the loops differ.
    ctrl.k2_active = False
    c = solve_ivp(nonlinear, [0, 0.05], y0, method="Radau", rtol=1e-10, atol=1e-12)
    assert abs(c.y[2, -1] - b.y[2, -1]) > 1e-3


def test_care_reports_a_missing_stabilising_solution():
    # Q without a position weight leaves the integrator undetectable.
    with pytest.raises(DesignError):
        care(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.eye(1))


def test_zoh_lq_optimum_matches_a_direct_quadratic_programme():
    """The exact grid optimum by the Riccati recursion against the same cost minimised directly
    over the input sequence (its Hessian and gradient built from impulse responses), and the
    printed weights' finite minimum (the runaway is the optimum, not an unbounded cost)."""
    from hil.control.riccati import zoh_lq

    p = PlantParams()
    A1, B = linear_matrices(p)
    Q, R = np.diag([0.0, p.beta, p.R]), np.array([[1.0 / p.R]])
    S = np.array([[0.1, 0, 10], [0, 0, 0], [10, 0, 0]])  # as printed
    dt, N = 1e-3, 150
    P0, gains, Ad, Bd = zoh_lq(A1, B, Q, R, S, dt, N)
    x0 = np.array([0.1, 0.0, 2.5])
    # Direct: z = [x_0..x_N, u] is affine in u; J(u) = 1/2 u^T H u + g^T u + c.
    n = 3
    Ab = np.zeros((4, 4))
    Ab[:3, :3], Ab[:3, 3] = A1, B[:, 0]
    big = np.zeros((8, 8))
    big[:4, :4], big[:4, 4:], big[4:, 4:] = -Ab.T, scipy.linalg.block_diag(Q, R), Ab
    F = scipy.linalg.expm(big * dt)
    W = F[4:, 4:].T @ F[:4, 4:]
    X_u = np.zeros((N + 1, n, N))  # d x_k / d u
    X_0 = np.zeros((N + 1, n))
    X_0[0] = x0
    for k in range(N):
        X_0[k + 1] = Ad @ X_0[k]
        X_u[k + 1] = Ad @ X_u[k]
        X_u[k + 1][:, k] += Bd[:, 0]
    H = X_u[N].T @ S @ X_u[N]
    g = X_u[N].T @ S @ X_0[N]
    c = 0.5 * X_0[N] @ S @ X_0[N]
    for k in range(N):
        Z = np.vstack([X_u[k], np.eye(N)[k]])
        z0 = np.append(X_0[k], 0.0)
        H += Z.T @ W @ Z
        g += Z.T @ W @ z0
        c += 0.5 * z0 @ W @ z0
    assert np.linalg.eigvalsh(0.5 * (H + H.T)).min() > 0  # a finite minimum exists
    u_star = np.linalg.solve(H, -g)
    J_direct = 0.5 * u_star @ H @ u_star + g @ u_star + c
    assert 0.5 * x0 @ P0 @ x0 == pytest.approx(J_direct, rel=1e-8)
    u_first = -(gains[0] @ x0)[0]
    assert u_first == pytest.approx(u_star[0], rel=1e-6)

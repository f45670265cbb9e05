"""Riccati numerics for the fast finite-time SDRE controller, as plain functions.

Equation numbers are the paper's. ``G = B R^-1 B^T`` throughout.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg


class DesignError(ValueError):
    """A controller cannot be designed from the given matrices."""


def controllability_matrix(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``[B, A B, ..., A^(n-1) B]`` of eq. (10) / (12).

    Parameters
    ----------
    A : (n, n) ndarray
        State matrix.
    B : (n, m) ndarray
        Input matrix.

    Returns
    -------
    (n, n m) ndarray
    """
    n = A.shape[0]
    blocks = [B]
    for _ in range(n - 1):
        blocks.append(A @ blocks[-1])
    return np.hstack(blocks)


def check_controllable(A: np.ndarray, B: np.ndarray) -> None:
    """Raise :class:`DesignError` unless ``(A, B)`` has a full-rank controllability matrix.

    The rank is taken on the matrix with its rows scaled to unit norm, since the plant's
    entries span nine decades (``1/L`` against ``1``).
    """
    C = controllability_matrix(A, B)
    norms = np.linalg.norm(C, axis=1, keepdims=True)
    if np.any(norms == 0.0):
        raise DesignError("the pair (A1, B) is not controllable: a state is not reached by u")
    rank = np.linalg.matrix_rank(C / norms)
    if rank < A.shape[0]:
        raise DesignError(f"the pair (A1, B) is not controllable: rank {rank} < {A.shape[0]}")


def check_weights(Q: np.ndarray, R: np.ndarray, S: np.ndarray | None = None) -> list[str]:
    """Check the weights of cost (7); raise on a non-positive-definite R or an indefinite Q.

    Returns
    -------
    list of str
        Warnings (an indefinite ``S`` is allowed but stated: the paper's printed ``S`` is
        indefinite, and ``paper-printed-weights`` shows what it does).

    Raises
    ------
    DesignError
        ``R`` not positive definite, or ``Q`` indefinite (a running cost that rewards an error
        has no paper behind it: ``Q = diag(0, beta, R)`` there).
    """
    if not np.allclose(R, R.T) or np.linalg.eigvalsh(0.5 * (R + R.T)).min() <= 0.0:
        raise DesignError("R must be symmetric positive definite")
    warnings = []
    for name, W in (("Q", Q), ("S", S)):
        if W is None:
            continue
        eig = np.linalg.eigvalsh(0.5 * (W + W.T))
        if name == "Q" and eig.min() < -1e-12 * max(1.0, abs(eig).max()):
            raise DesignError(
                f"Q is indefinite (eigenvalues {np.array2string(eig, precision=3)}): the running cost "
                "would reward an error; Q must be positive semidefinite"
            )
        if eig.min() < -1e-12 * max(1.0, abs(eig).max()):
            warnings.append(
                f"{name} is indefinite (eigenvalues {np.array2string(eig, precision=3)}): "
                "the cost (7) rewards ending away from the target, so its minimum (which exists "
                "over a finite horizon) is a move that runs away"
            )
    return warnings


def input_gain_matrix(B: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``G = B R^-1 B^T``, the matrix whose pseudoinverse gives ``K2`` in eq. (24)."""
    return B @ np.linalg.solve(R, B.T)


def k2_gain(G: np.ndarray, A2: np.ndarray) -> np.ndarray:
    """State-dependent gain ``K2(x) = [B R^-1 B^T]^+ A2(x)`` of eq. (24).

    ``G`` is singular (rank m < n), hence the Moore-Penrose pseudoinverse. Only the part of
    ``A2`` that lies in the range of ``B`` (a *matched* nonlinearity) survives: for this
    actuator, whose friction sits in the speed row, ``K2 = 0``.
    """
    return np.linalg.pinv(G) @ A2


def dre_backward(
    A: np.ndarray,
    G: np.ndarray,
    Q: np.ndarray,
    K_final: np.ndarray,
    horizon: float,
    dt: float,
) -> np.ndarray:
    """Solve the differential Riccati equation (23) backwards from ``K1(t_f) = K_final``.

    ``K1' = -A^T K1 - K1 A + K1 G K1 - Q``. Each step of length ``dt`` is exact: with the
    Hamiltonian ``H = [[A, -G], [-Q, -A^T]]`` and ``Phi = expm(-H dt)``, the solution one step
    earlier is ``K1 = (Phi21 + Phi22 K1+) (Phi11 + Phi12 K1+)^-1``. Stepping (rather than one
    ``expm`` over the whole horizon) keeps the 4000 1/s electrical mode from overflowing.

    Parameters
    ----------
    A : (n, n) ndarray
        The state matrix (``A1``).
    G : (n, n) ndarray
        ``B R^-1 B^T``.
    Q : (n, n) ndarray
        The state weight.
    K_final : (n, n) ndarray
        The terminal condition.
    horizon : float
        Longest time-to-go to tabulate (s).
    dt : float
        Step (s), the control period.

    Returns
    -------
    (N + 1, n, n) array
        ``table[j] = K1`` at time-to-go ``j dt``; ``table[0] = K_final``. The equation is
        time-invariant, so the table serves every move with this terminal condition and
        ``t_f <= N dt``.
    """
    n = A.shape[0]
    steps = int(np.ceil(horizon / dt - 1e-9))
    H = np.block([[A, -G], [-Q, -A.T]])
    Phi = scipy.linalg.expm(-H * dt)
    P11, P12, P21, P22 = Phi[:n, :n], Phi[:n, n:], Phi[n:, :n], Phi[n:, n:]
    table = np.empty((steps + 1, n, n))
    table[0] = K_final
    K = np.asarray(K_final, dtype=float)
    for j in range(1, steps + 1):
        X = P11 + P12 @ K
        Y = P21 + P22 @ K
        K = np.linalg.solve(X.T, Y.T).T
        if not np.all(np.isfinite(K)):
            raise DesignError(
                f"the Riccati solution escapes to infinity {j * dt:.3f} s before t_f "
                "(an indefinite terminal weight S, or weights far from the plant's scale)"
            )
        table[j] = K
    return table


def care(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Stabilising solution of the algebraic Riccati equation ``A^T P + P A - P G P + Q = 0``.

    Raises
    ------
    DesignError
        When scipy finds no stabilising solution (e.g. a zero position weight leaves the
        integrator undetectable).
    """
    try:
        return scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"no stabilising ARE solution: {exc}") from None


def zoh_lq(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S: np.ndarray, dt: float, N: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The exact optimum of cost (7) on the control grid: ``u`` held over each period ``dt``,
    the running cost integrated exactly over it (Van Loan), ``N`` periods, linear plant.

    Parameters
    ----------
    A, B : (n, n), (n, 1) ndarray
        The continuous plant (``A1``, ``B``).
    Q, R, S : ndarray
        The weights of cost (7).
    dt : float
        The period (s).
    N : int
        Periods to the horizon.

    Returns
    -------
    P0 : (n, n) ndarray
        ``J* = x0^T P0 x0 / 2`` from any initial state.
    gains : (N, 1, n) ndarray
        ``u_k = -gains[k] x_k``.
    Ad, Bd : ndarray
        The ZOH model the optimum is for.

    Raises
    ------
    DesignError
        Where the problem has no minimum (the input's Hessian is not positive at some step).
    """
    n = A.shape[0]
    Ab = np.zeros((n + 1, n + 1))
    Ab[:n, :n], Ab[:n, n] = A, B[:, 0]
    C = scipy.linalg.block_diag(Q, R)
    big = np.zeros((2 * n + 2, 2 * n + 2))
    big[: n + 1, : n + 1], big[: n + 1, n + 1 :], big[n + 1 :, n + 1 :] = -Ab.T, C, Ab
    F = scipy.linalg.expm(big * dt)
    W = F[n + 1 :, n + 1 :].T @ F[: n + 1, n + 1 :]
    Ad, Bd = F[n + 1 :, n + 1 :][:n, :n], F[n + 1 :, n + 1 :][:n, n:]
    W11, W12, W22 = W[:n, :n], W[:n, n:], W[n:, n:]
    P = np.asarray(S, dtype=float)
    gains = np.empty((N, 1, n))
    for k in range(N - 1, -1, -1):
        Huu = W22 + Bd.T @ P @ Bd
        if Huu[0, 0] <= 0.0:
            raise DesignError(
                f"the cost (7) has no minimum: the input's Hessian is {Huu[0, 0]:.3g} at step {k}"
            )
        Hux = W12.T + Bd.T @ P @ Ad
        gains[k] = np.linalg.solve(Huu, Hux)
        P = W11 + Ad.T @ P @ Ad - Hux.T @ gains[k]
        P = 0.5 * (P + P.T)
    return P, gains, Ad, Bd


def riccati_gains(
    Ad: np.ndarray, Bd: np.ndarray, Qd: np.ndarray, Rd: float, S: np.ndarray, N: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The discrete finite-horizon LQR of the grid cost: for ``k = 0 .. N - 1`` the gain ``K_k``
    (``u_k = -K_k e_k``), ``H_k = Rd + Bd^T P_{k+1} Bd``, ``P_{k+1}`` and ``Ad - Bd K_k``, from
    the backward recursion from ``P_N = S``."""
    K, H = np.empty((N, 3)), np.empty(N)
    P_next, closed = np.empty((N, 3, 3)), np.empty((N, 3, 3))
    P = S.astype(float).copy()
    for k in range(N - 1, -1, -1):
        PB = P @ Bd
        H[k] = Rd + Bd @ PB
        K[k] = (PB @ Ad) / H[k]
        P_next[k] = P
        closed[k] = Ad - np.outer(Bd, K[k])
        P = Qd + Ad.T @ P @ closed[k]
        P = 0.5 * (P + P.T)
    return K, H, P_next, closed

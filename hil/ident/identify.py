"""Parameter identification against a measured experiment, with scipy.

Two methods:

- ``inverse`` (IDIM-LS, the EMPS benchmark's): the inverse dynamic model
  ``F = M q'' + beta q' + sign(q') (Fc + (Fm - Fc) exp(-alpha |q'|)) + offset`` (eq. 2-3,
  ``alpha`` held) is linear in the parameters. Position and
  force are low-pass filtered with the same zero-phase Butterworth filter (so their delays
  match), differentiated (``np.gradient``), and the parameters found by linear least
  squares. Needs the drive's force: a force-mode drive (``F = gain u``) or a measured current
  (``F = kf i``). Standard deviations: HAC (the filtered residuals are coloured).
- ``output-error``: simulate the experiment (open or closed loop, :func:`hil.ident.validation.simulate`)
  and minimise the weighted position and current errors with ``scipy.optimize.least_squares``
  within the bounds, the initial state fitted too; HAC standard deviations of the linearised
  fit. Any model parameter may be fitted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.optimize
import scipy.signal

from hil.config.toml import ConfigError
from hil.ident.experiment import Experiment
from hil.ident.validation import initial_state, score, simulate

INVERSE_PARAMETERS = ("M", "beta", "Fc", "Fm", "offset")
_EDGE = 100  # samples dropped at each end, where the zero-phase filter is not settled
#: The instruments' friction sign is ``tanh(q' / v_s)``, with ``v_s`` this share of the
#: simulated peak speed (see :func:`inverse_fit`).
INSTRUMENT_SIGN_SPEED = 0.05
#: IDIM-IV's refinements at most; an estimate still moving after them is not converged.
IV_ITERATIONS = 10


@dataclass
class Identified:
    parameters: dict[str, float]
    std: dict[str, float]
    converged: bool
    message: str
    method: str
    evaluations: int = 0
    extra: dict[str, float | str] = field(default_factory=dict)


def identify(exp: Experiment, params: tuple[str, ...] | None = None, method: str | None = None) -> Identified:
    """Fit ``params`` (default: the experiment's) by ``method`` (default: the experiment's)."""
    params = params or exp.identify.params
    method = method or exp.identify.method
    if method == "inverse":
        return inverse_fit(exp, params)
    return output_error_fit(exp, params)


def inverse_fit(exp: Experiment, params: tuple[str, ...]) -> Identified:
    """IDIM-IV of the chosen subset of ``M, beta, Fc, Fm, offset`` (the rest held at their
    values), started from IDIM-LS.

    Least squares on measured regressors is biased: the twice-differentiated position carries
    the sensor's noise into ``q''``, and noise in a regressor shrinks its coefficient (errors
    in variables; on a simulated run M came out 8 % low). The instruments are the same
    regressors computed from the model's simulated, noise-free position (Gautier et al.'s
    IDIM-IV), refined until the estimate settles.

    In the instruments the friction's ``sign(q')`` is ``tanh(q' / v_s)``, ``v_s`` =
    :data:`INSTRUMENT_SIGN_SPEED` of the simulated peak speed (m/s). With the bare sign, the
    simulated speed's dither about zero at each reversal made the instruments jump with the
    parameters' last digits: the refinement wandered over beta 1.36-1.43 (truth 1.40) without
    settling, and where it stopped depended on the CPU's BLAS kernel. Any instrument
    uncorrelated with the sensors' noise keeps the estimate consistent; a smooth one makes
    the refinement a contraction.
    """
    unknown = [p for p in params if p not in INVERSE_PARAMETERS]
    if unknown:
        raise ConfigError(
            f"{exp.source}: the inverse method identifies {', '.join(INVERSE_PARAMETERS)} only, "
            f"not {', '.join(unknown)}: use method = output-error"
        )
    force = exp.measured_force()
    if force is None:
        raise ConfigError(
            f"{exp.source}: the inverse method needs the force: a force-mode drive or a current column"
        )
    nyquist = 0.5 / exp.dt
    if exp.identify.filter_hz >= nyquist:
        raise ConfigError(f"{exp.source}: identify.filter_hz must be below {nyquist:g} Hz")
    b, a = scipy.signal.butter(4, exp.identify.filter_hz / nyquist)
    body = slice(_EDGE, len(exp.t) - _EDGE)
    f = scipy.signal.filtfilt(b, a, force)[body]

    def regression(
        position: np.ndarray, values: dict[str, float], instruments: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """The regressors of ``params`` and the force less the held parameters' part; with
        ``instruments``, of a simulated position, the friction's sign smoothed."""
        q = scipy.signal.filtfilt(b, a, position)
        qd = np.gradient(q, exp.dt)
        qdd = np.gradient(qd, exp.dt)
        v = {**exp.model, **values}
        # The Stribeck part sign(v) (Fm - Fc) exp(-alpha |v|), alpha held, is linear in Fc and
        # Fm; left out, it biases every parameter where the model has Fm > Fc (the paper's).
        decay = np.exp(-v["alpha"] * np.abs(qd)) if v.get("Fm", 0.0) > v.get("Fc", 0.0) else 0.0 * qd
        peak = float(np.max(np.abs(qd[body]))) if instruments else 0.0
        sign = np.tanh(qd / (INSTRUMENT_SIGN_SPEED * peak)) if peak > 0.0 else np.sign(qd)
        columns = {
            "M": qdd,
            "beta": qd,
            "Fc": sign * (1.0 - decay),
            "Fm": sign * decay,
            "offset": np.ones_like(qd),
        }
        held = sum((v.get(n, 0.0) * columns[n] for n in INVERSE_PARAMETERS if n not in params), 0.0 * qd)
        return np.column_stack([columns[p] for p in params])[body], held[body]

    X, held = regression(exp.position, {})
    y = f - held
    theta, _, rank, _ = np.linalg.lstsq(X, y, rcond=None)
    if rank < len(params):
        return Identified(
            {},
            {},
            False,
            f"regressor rank {rank} < {len(params)}: the data do not excite every parameter",
            "inverse",
        )
    iterations, Z, settled = 0, X, False
    while iterations < IV_ITERATIONS and not settled:
        iterations += 1
        values = dict(zip(params, theta.tolist(), strict=True))
        try:
            Z, _ = regression(simulate(exp, values).position, values, instruments=True)
        except ValueError:  # the LS start is one the model refuses (Fc > Fm): keep LS
            settled = True
            break
        X, held = regression(exp.position, values)
        y = f - held
        new = np.linalg.solve(Z.T @ X, Z.T @ y)
        settled = np.allclose(new, theta, rtol=1e-6, atol=0.0)
        theta = new
    residual = y - X @ theta
    # Filtered, differentiated data leave coloured residuals: a HAC covariance of the IV
    # estimate, (Z'X)^-1 S (X'Z)^-1 with S the Newey-West sum of the moments z_t e_t.
    from statsmodels.stats.sandwich_covariance import S_hac_simple

    lag = _correlation_length(residual, len(residual))
    A = np.linalg.inv(Z.T @ X)
    cov = A @ S_hac_simple(Z * residual[:, None], nlags=lag) @ A.T
    std = np.sqrt(np.abs(np.diag(cov)))
    return Identified(
        dict(zip(params, theta.tolist(), strict=True)),
        dict(zip(params, std.tolist(), strict=True)),
        settled,
        f"instrumental variables from the simulated model, {iterations} iterations"
        + ("" if settled else f": still moving after {IV_ITERATIONS} (relative change > 1e-6)"),
        "inverse",
        evaluations=iterations,  # (one simulation each)
        extra={
            "force_relative_error_percent": float(100 * np.linalg.norm(residual) / np.linalg.norm(y)),
            "std_method": (
                f"Newey-West (HAC) sandwich of the IV estimate, Bartlett kernel, {lag} lags (statsmodels)"
            ),
        },
    )


def output_error_fit(exp: Experiment, params: tuple[str, ...]) -> Identified:
    """Output-error fit of any model parameters by simulation (the maximum-likelihood estimate
    for white measurement noise, if the model is right).

    The outputs are the position and, where measured, the current, each weighted by its own
    residual RMS (a first pass from the start values, a second from the first fit). The initial
    state ``[x0, v0, i0]`` is fitted with the parameters: taken from noisy first samples it
    would bias them. Standard deviations: the Newey-West (HAC) sandwich covariance of the
    linearised problem (statsmodels), so that coloured residuals, as a model error leaves them,
    widen them honestly; the Bartlett lag is the residuals' own correlation length.
    """
    n_p = len(params)
    start = np.array([exp.model[p] for p in params], dtype=float)
    x_start = np.array(initial_state(exp))
    bounds = exp.identify.bounds
    friction_cap = exp.model.get("Fm", np.inf) if "Fc" in params and "Fm" not in params else np.inf
    low = np.array([bounds.get(p, (-np.inf if p == "offset" else 0.0, np.inf))[0] for p in params])
    high = np.array([bounds.get(p, (0.0, friction_cap if p == "Fc" else np.inf))[1] for p in params])
    scale = np.concatenate([np.where(np.abs(start) > 0, np.abs(start), 1.0), [1e-3, 1e-2, 1e-1]])
    theta0 = np.concatenate([np.clip(start, low + 1e-9 * scale[:n_p], high - 1e-9 * scale[:n_p]), x_start])
    lo = np.concatenate([low, [-np.inf] * 3])
    hi = np.concatenate([high, [np.inf] * 3])
    measured = [exp.position] + ([exp.current] if exp.current is not None else [])
    names = ["position"] + (["current"] if exp.current is not None else [])

    def outputs(theta: np.ndarray) -> list[np.ndarray]:
        values = dict(zip(params, theta[:n_p].tolist(), strict=True))
        try:
            sim = simulate(exp, values, (float(theta[n_p]), float(theta[n_p + 1]), float(theta[n_p + 2])))
        except ValueError:  # a combination the model refuses (Fc > Fm): far from the data
            return [np.full_like(y, 1e3) for y in measured]
        return [sim.position] + ([sim.current] if exp.current is not None else [])

    def residual(theta: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        r = np.concatenate(
            [(y_hat - y) / s for y_hat, y, s in zip(outputs(theta), measured, sigma, strict=True)]
        )
        return np.where(np.isfinite(r), r, 1e6)

    def rms(theta: np.ndarray) -> np.ndarray:
        return np.array(
            [
                max(float(np.sqrt(np.mean((a - b) ** 2))), 1e-12)
                for a, b in zip(outputs(theta), measured, strict=True)
            ]
        )

    sigma = rms(theta0)
    evaluations = 0
    result = None
    for _ in range(2):  # weights from the start values, then from the first fit
        result = scipy.optimize.least_squares(
            residual,
            theta0,
            bounds=(lo, hi),
            x_scale=scale,
            args=(sigma,),
            max_nfev=exp.identify.max_evaluations,
            method="trf",
        )
        evaluations += int(result.nfev)
        theta0, sigma = result.x, rms(result.x)
    assert result is not None
    values = dict(zip(params, result.x[:n_p].tolist(), strict=True))
    converged = bool(result.success and result.status > 0)
    r = residual(result.x, sigma)
    lag = _correlation_length(r, len(exp.t))
    std_all = _hac_std(result.jac, r, lag)
    std = dict(zip(params, std_all[:n_p].tolist(), strict=True))
    message = (
        result.message if converged else f"did not converge after {evaluations} evaluations: {result.message}"
    )
    n = len(exp.t)
    extra: dict[str, float | str] = {
        "x0_m": float(result.x[n_p]),
        "v0_m_per_s": float(result.x[n_p + 1]),
        "i0_a": float(result.x[n_p + 2]),
        "std_method": (
            f"Newey-West (HAC) sandwich of the linearised fit, Bartlett kernel, {lag} lags (statsmodels)"
        ),
        **{f"residual_rms_{name}": float(s) for name, s in zip(names, sigma, strict=True)},
        **{
            f"residual_lag1_autocorrelation_{name}": _lag1(r[k * n : (k + 1) * n])
            for k, name in enumerate(names)
        },
    }
    return Identified(values, std, converged, message, "output-error", evaluations=evaluations, extra=extra)


def _lag1(r: np.ndarray) -> float:
    r = r - r.mean()
    return float(r[1:] @ r[:-1] / (r @ r)) if r @ r > 0 else 0.0


def _correlation_length(r: np.ndarray, n: int) -> int:
    """The first lag at which the residuals' autocorrelation (per output, worst of them) falls
    inside the white-noise band ``2 / sqrt(n)``: the Bartlett window must span it."""
    lags = []
    for k in range(len(r) // n):
        e = r[k * n : (k + 1) * n] - r[k * n : (k + 1) * n].mean()
        spectrum = np.fft.rfft(e, 2 * n)
        acf = np.fft.irfft(spectrum * np.conj(spectrum))[:n]
        acf = acf / acf[0] if acf[0] > 0 else acf
        inside = np.flatnonzero(np.abs(acf[1:]) < 2.0 / np.sqrt(n))
        lags.append(int(inside[0]) + 1 if inside.size else n // 10)
    return max(1, min(max(lags), n // 10))


def _hac_std(jac: np.ndarray, r: np.ndarray, lag: int) -> np.ndarray:
    """Standard deviations of a least-squares estimate from its Jacobian and residuals, by the
    HAC covariance of the linearised regression ``r ~ J`` (whose scores are those of the fit)."""
    import statsmodels.api as sm

    fit = sm.OLS(r, np.asarray(jac)).fit(cov_type="HAC", cov_kwds={"maxlags": lag})
    return np.sqrt(np.abs(np.diag(fit.cov_params())))


def fit_of(exp: Experiment, values: dict[str, float]) -> dict[str, float]:
    """Fit % per scored signal of the model with ``values`` on ``exp`` (empty: values the model
    refuses, such as an estimate with Fc > Fm)."""
    try:
        return {name: s["fit_percent"] for name, s in score(exp, simulate(exp, values)).items()}
    except ValueError:
        return {}


def report_of(exp: Experiment, result: Identified, holdout: Experiment | None = None) -> dict[str, Any]:
    """``identified.json``: the fit, and (if it converged) the fit % before, after and held out."""
    report: dict[str, Any] = {
        "experiment": exp.source,
        "method": result.method,
        "converged": result.converged,
        "message": result.message,
        "parameters": result.parameters,
        "std": result.std,
        **({"extra": result.extra} if result.extra else {}),
    }
    if result.converged:
        fits = {"before": fit_of(exp, {}), "after": fit_of(exp, result.parameters)}
        if holdout is not None:
            fits["holdout"] = fit_of(holdout, result.parameters)
        report["fit_percent"] = fits
    return report


def undetermined(result: Identified) -> list[str]:
    """The parameters the data do not determine: a standard deviation as large as the value."""
    return [n for n, v in result.parameters.items() if not result.std.get(n, math.inf) < abs(v)]


def bench_fragment(result: Identified) -> str:
    """A ``bench.toml`` fragment with the identified plant parameters, to paste; those the data
    do not determine (:func:`undetermined`) only as comments, never as values."""
    from drivers.plant import PlantParams

    vague = undetermined(result)
    lines = [f"# identified by hil identify ({result.method}); std in comments", "[plant]"]
    for name, value in result.parameters.items():
        line = f"{name} = {value:.6g}  # +- {result.std.get(name, float('nan')):.3g}"
        if name in vague:
            lines.append(f"# {line}  (not determined by the data: left out)")
        else:
            lines.append(line if name in PlantParams.names() else f"# {line}  (not a bench parameter)")
    return "\n".join(lines) + "\n"

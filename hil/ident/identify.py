"""Parameter identification against a measured experiment, with scipy.

Two methods:

- ``inverse`` (IDIM-LS, the EMPS benchmark's): the inverse dynamic model
  ``F = M q'' + beta q' + Fc sign(q') + offset`` is linear in the parameters. Position and
  force are low-pass filtered with the same zero-phase Butterworth filter (so their delays
  match), differentiated (``np.gradient``), and the parameters found by linear least
  squares. Needs the drive's force: a force-mode drive (``F = gain u``) or a measured current
  (``F = kf i``). Standard deviations assume white residuals, so they are optimistic.
- ``output-error``: simulate the experiment (open or closed loop, :func:`hil.ident.validation.simulate`)
  and minimise the position error with ``scipy.optimize.least_squares`` within the bounds;
  standard deviations from the Jacobian at the solution. Any model parameter may be fitted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.optimize
import scipy.signal

from hil.config.toml import ConfigError
from hil.ident.experiment import Experiment
from hil.ident.validation import score, simulate

INVERSE_PARAMETERS = ("M", "beta", "Fc", "offset")
_EDGE = 100  # samples dropped at each end, where the zero-phase filter is not settled


@dataclass
class Identified:
    parameters: dict[str, float]
    std: dict[str, float]
    converged: bool
    message: str
    method: str
    evaluations: int = 0
    extra: dict[str, float] = field(default_factory=dict)


def identify(exp: Experiment, params: tuple[str, ...] | None = None, method: str | None = None) -> Identified:
    """Fit ``params`` (default: the experiment's) by ``method`` (default: the experiment's)."""
    params = params or exp.identify.params
    method = method or exp.identify.method
    if method == "inverse":
        return inverse_fit(exp, params)
    return output_error_fit(exp, params)


def inverse_fit(exp: Experiment, params: tuple[str, ...]) -> Identified:
    """IDIM-LS of the chosen subset of ``M, beta, Fc, offset`` (the rest held at their values)."""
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
    q = scipy.signal.filtfilt(b, a, exp.position)
    f = scipy.signal.filtfilt(b, a, force)
    qd = np.gradient(q, exp.dt)
    qdd = np.gradient(qd, exp.dt)
    body = slice(_EDGE, len(q) - _EDGE)
    regressors = {"M": qdd, "beta": qd, "Fc": np.sign(qd), "offset": np.ones_like(qd)}
    lhs = f.copy()
    for name in INVERSE_PARAMETERS:
        if name not in params:
            lhs -= exp.model[name] * regressors[name]
    X = np.column_stack([regressors[p] for p in params])[body]
    y = lhs[body]
    theta, _, rank, _ = np.linalg.lstsq(X, y, rcond=None)
    if rank < len(params):
        return Identified(
            {},
            {},
            False,
            f"regressor rank {rank} < {len(params)}: the data do not excite every parameter",
            "inverse",
        )
    residual = y - X @ theta
    sigma2 = residual @ residual / (len(y) - len(params))
    std = np.sqrt(np.diag(sigma2 * np.linalg.inv(X.T @ X)))
    return Identified(
        dict(zip(params, theta.tolist(), strict=True)),
        dict(zip(params, std.tolist(), strict=True)),
        True,
        "linear least squares",
        "inverse",
        extra={"force_relative_error_percent": float(100 * np.linalg.norm(residual) / np.linalg.norm(y))},
    )


def output_error_fit(exp: Experiment, params: tuple[str, ...]) -> Identified:
    """Output-error fit of any model parameters by simulation."""
    x0 = np.array([exp.model[p] for p in params], dtype=float)
    scale = np.where(np.abs(x0) > 0, np.abs(x0), 1.0)
    low = np.array(
        [exp.identify.bounds.get(p, (0.0 if p != "offset" else -np.inf, np.inf))[0] for p in params]
    )
    high = np.array([exp.identify.bounds.get(p, (0.0, np.inf))[1] for p in params])
    x0 = np.clip(x0, low + 1e-12 * scale, high - 1e-12 * scale)
    y_scale = float(np.std(exp.position)) or 1.0

    def residual(x: np.ndarray) -> np.ndarray:
        sim = simulate(exp, dict(zip(params, x.tolist(), strict=True)))
        r = (sim.position - exp.position) / y_scale
        return np.where(np.isfinite(r), r, 1e6)

    result = scipy.optimize.least_squares(
        residual, x0, bounds=(low, high), x_scale=scale, max_nfev=exp.identify.max_evaluations, method="trf"
    )
    values = dict(zip(params, result.x.tolist(), strict=True))
    converged = bool(result.success and result.status > 0)
    try:
        J = result.jac
        dof = max(len(result.fun) - len(params), 1)
        cov = np.linalg.inv(J.T @ J) * (2 * result.cost / dof)
        std = dict(zip(params, np.sqrt(np.diag(cov)).tolist(), strict=True))
    except np.linalg.LinAlgError:
        std = {p: float("nan") for p in params}
    message = (
        result.message if converged else f"did not converge after {result.nfev} evaluations: {result.message}"
    )
    return Identified(values, std, converged, message, "output-error", evaluations=int(result.nfev))


def fit_of(exp: Experiment, values: dict[str, float]) -> dict[str, float]:
    """Fit % per scored signal of the model with ``values`` on ``exp``."""
    return {name: s["fit_percent"] for name, s in score(exp, simulate(exp, values)).items()}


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


def bench_fragment(result: Identified) -> str:
    """A ``bench.toml`` fragment with the identified plant parameters, to paste."""
    from drivers.plant import PlantParams

    lines = [f"# identified by hil identify ({result.method}); std in comments", "[plant]"]
    for name, value in result.parameters.items():
        line = f"{name} = {value:.6g}  # +- {result.std.get(name, float('nan')):.3g}"
        lines.append(line if name in PlantParams.names() else f"# {line}  (not a bench parameter)")
    return "\n".join(lines) + "\n"

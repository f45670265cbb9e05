"""Measured experiments: a small TOML file describing a data file and how it was recorded.

Data files: CSV with named columns, MATLAB ``.mat``, a run folder or ``.rrd`` of this toolkit,
or a python-can log (``.asc``, ``.blf``) decoded with the drive's DBC. Everything is parsed
and checked here, once; the rest of the toolkit receives an :class:`Experiment` in SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from drivers.plant import PlantParams
from hil.tomlcheck import ConfigError, Table, load_toml, resolve_packaged

#: Unit -> (quantity, factor to SI).
UNITS: dict[str, tuple[str, float]] = {
    "s": ("time", 1.0),
    "ms": ("time", 1e-3),
    "m": ("length", 1.0),
    "mm": ("length", 1e-3),
    "um": ("length", 1e-6),
    "V": ("input", 1.0),
    "mV": ("input", 1e-3),
    "A": ("current", 1.0),
    "mA": ("current", 1e-3),
    "N": ("input", 1.0),
}
SIGNAL_QUANTITY = {
    "time": "time",
    "position": "length",
    "reference": "length",
    "input": "input",
    "current": "current",
}
#: Model parameters an experiment may set or identify: the paper's symbols, the force offset
#: (N, opposing +x) and the gain of a force-mode drive (N per input unit).
MODEL_PARAMETERS = (*PlantParams.names(), "offset", "drive_gain")
#: The current loop of a force-mode drive, modelled as the voltage model with this inductance
#: and R = 1 ohm, ke = 0: exact discretisation makes it a 1 us lag (s).
FORCE_MODE_L = 1e-6


@dataclass(frozen=True)
class PDController:
    """The closed loop of the experiment: ``u = kp kv (r - q) - kv q'``, ``q'`` by a 2-tap FIR
    on the position, saturated at ``+-saturation``."""

    kp: float
    kv: float
    saturation: float


@dataclass(frozen=True)
class IdentifySettings:
    params: tuple[str, ...]
    method: str  # "inverse" | "output-error"
    filter_hz: float
    bounds: dict[str, tuple[float, float]]
    max_evaluations: int = 200


@dataclass(frozen=True)
class Experiment:
    """A measured experiment in SI units, uniformly sampled.

    Attributes
    ----------
    t, u, position : time (s), input (V, or the force-mode drive's unit), position (m).
    reference, current : the closed loop's reference (m), the measured current (A), or None.
    drive_mode : ``"voltage"`` (the paper's motor, eq. 4) or ``"force"`` (a current-mode drive:
        force = drive_gain * u).
    closed_loop : ``None`` (open loop: the measured input drives the model) or the controller.
    model : parameter values (start values for identification).
    """

    name: str
    source: str
    t: np.ndarray
    u: np.ndarray
    position: np.ndarray
    reference: np.ndarray | None
    current: np.ndarray | None
    drive_mode: str
    closed_loop: PDController | None
    model: dict[str, float]
    identify: IdentifySettings
    description: str = ""
    notes: tuple[str, ...] = field(default=())

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])

    def plant(self, values: dict[str, float]) -> tuple[PlantParams, float]:
        """The model's plant and constant force offset (N) for parameter ``values``."""
        v = {**self.model, **values}
        kw = {n: v[n] for n in PlantParams.names() if n in v}
        if self.drive_mode == "force":
            kw.update(kf=v["drive_gain"], ke=0.0, R=1.0, L=FORCE_MODE_L)
            kw.setdefault("Fm", kw.get("Fc", 0.0))
            kw["Fm"] = max(kw["Fm"], kw.get("Fc", 0.0))
        return PlantParams(**kw), v.get("offset", 0.0)

    def measured_force(self) -> np.ndarray | None:
        """Force (N) the drive applied, where the data tell it: force mode, or a measured current."""
        if self.drive_mode == "force":
            return self.model["drive_gain"] * self.u
        if self.current is not None:
            return self.model.get("kf", PlantParams().kf) * self.current
        return None


def experiment_dir() -> Path:
    return Path(str(resources.files("scenarios").joinpath("experiments")))


def resolve_experiment(name_or_path: str) -> Path:
    return resolve_packaged(name_or_path, experiment_dir(), "experiment")


def load_experiment(name_or_path: str) -> Experiment:
    path = resolve_experiment(name_or_path)
    top = Table(load_toml(path), path)
    description = top.string("description", "")
    data_t = top.table("data")
    data_file = (path.parent / data_t.string("file")).resolve()
    columns = {key: data_t.raw(key) for key in ("time", "input", "position", "reference", "current")}
    for key in ("time", "input", "position"):
        if not isinstance(columns[key], str):
            raise data_t.error(data_t.key_name(key), "names the data column and is required")
    window = data_t.numbers("window", length=2) if data_t.has("window") else [-math.inf, math.inf]
    data_t.done()
    units_t = top.table("units")
    units = {}
    for key in SIGNAL_QUANTITY:
        unit = units_t.string(
            key, {"time": "s", "position": "m", "reference": "m", "input": "V", "current": "A"}[key]
        )
        if unit not in UNITS or UNITS[unit][0] != SIGNAL_QUANTITY[key]:
            allowed = ", ".join(u for u, (q, _) in UNITS.items() if q == SIGNAL_QUANTITY[key])
            raise units_t.error(units_t.key_name(key), f"unit {unit!r} is not understood (use {allowed})")
        units[key] = UNITS[unit][1]
    units_t.done()

    table = read_data(data_file, {k: v for k, v in columns.items() if isinstance(v, str)}, path)
    scalars = table.pop("__scalars__", {})
    signals = {k: table[v] * units[k] for k, v in columns.items() if isinstance(v, str)}
    t = signals["time"]
    _check_signals(data_file, signals, columns)
    keep = (t >= window[0]) & (t <= window[1])
    if keep.sum() < 10:
        raise data_t.error(data_t.key_name("window"), "leaves fewer than 10 samples")
    signals = {k: v[keep] for k, v in signals.items()}

    def value(t_: Table, key: str, default: float | None = None) -> float:
        raw = t_.raw(key, default)
        if isinstance(raw, str):
            if raw not in scalars:
                raise t_.error(t_.key_name(key), f"no scalar {raw!r} in {data_file.name}")
            return scalars[raw]
        return t_.number(key, default)

    drive_t = top.table("drive")
    drive_mode = drive_t.string("mode", "voltage", ("voltage", "force"))
    model: dict[str, float] = {}
    if drive_mode == "force":
        model["drive_gain"] = value(drive_t, "gain")
    drive_t.done()
    loop_t = top.table("loop")
    loop_mode = loop_t.string("mode", "open", ("open", "closed"))
    loop_t.done()
    closed = None
    ctl_t = top.table("controller")
    if loop_mode == "closed":
        ctl_t.string("kind", "pd", ("pd",))
        closed = PDController(value(ctl_t, "kp"), value(ctl_t, "kv"), value(ctl_t, "saturation", math.inf))
        if signals.get("reference") is None:
            raise data_t.error(
                data_t.key_name("reference"), "a closed-loop experiment needs the reference column"
            )
    ctl_t.done()
    model_t = top.table("model")
    defaults = PlantParams()
    for name in MODEL_PARAMETERS:
        if model_t.has(name):
            model[name] = model_t.number(name, nonnegative=name != "offset")
        elif hasattr(defaults, name) and name not in model:
            model[name] = getattr(defaults, name)
    model.setdefault("offset", 0.0)
    model_t.done()
    ident = _parse_identify(top.table("identify"), model)
    raw_notes = top.raw("notes", [])
    if not isinstance(raw_notes, list) or not all(isinstance(n, str) for n in raw_notes):
        raise top.error("notes", "must be a list of strings")
    notes = tuple(raw_notes)
    top.done()
    return Experiment(
        name=path.stem,
        source=str(path),
        t=signals["time"],
        u=signals["input"],
        position=signals["position"],
        reference=signals.get("reference"),
        current=signals.get("current"),
        drive_mode=drive_mode,
        closed_loop=closed,
        model=model,
        identify=ident,
        description=description,
        notes=notes,
    )


def _parse_identify(t: Table, model: dict[str, float]) -> IdentifySettings:
    params = t.raw("params", ["M", "beta", "Fc", "offset"])
    if not isinstance(params, list) or not all(isinstance(p, str) for p in params):
        raise t.error(t.key_name("params"), "must be a list of parameter names")
    for p in params:
        if p not in MODEL_PARAMETERS:
            raise t.error(
                t.key_name("params"), f"unknown parameter {p!r} (known: {', '.join(MODEL_PARAMETERS)})"
            )
    method = t.string("method", "inverse", ("inverse", "output-error"))
    filter_hz = t.number("filter_hz", 20.0, positive=True)
    bounds_t = t.table("bounds")
    bounds = {}
    for name in list(bounds_t.data):
        if name not in MODEL_PARAMETERS:
            raise bounds_t.error(bounds_t.key_name(name), "unknown parameter")
        low, high = bounds_t.numbers(name, length=2)
        if not low < high:
            raise bounds_t.error(bounds_t.key_name(name), "needs [low, high] with low < high")
        bounds[name] = (low, high)
    bounds_t.done()
    max_evaluations = t.integer("max_evaluations", 200, minimum=1)
    t.done()
    return IdentifySettings(tuple(params), method, filter_hz, bounds, max_evaluations)


def _check_signals(path: Path, signals: dict[str, np.ndarray], columns: dict[str, object]) -> None:
    lengths = {k: len(v) for k, v in signals.items()}
    if len(set(lengths.values())) != 1:
        raise ConfigError(f"{path}: columns have mismatched lengths {lengths}")
    for key, values in signals.items():
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            raise ConfigError(
                f"{path}: column {columns[key]!r} has {bad.size} NaN/inf samples (first at row {bad[0]})"
            )
    t = signals["time"]
    if len(t) < 10:
        raise ConfigError(f"{path}: fewer than 10 samples")
    steps = np.diff(t)
    if np.any(steps <= 0):
        k = int(np.flatnonzero(steps <= 0)[0])
        kind = "duplicated" if steps[k] == 0 else "non-monotonic"
        raise ConfigError(f"{path}: {kind} time stamp at row {k + 1} (t = {t[k + 1]:g} s)")
    median = float(np.median(steps))
    if np.max(np.abs(steps - median)) > 0.05 * median:
        raise ConfigError(
            f"{path}: time is not uniformly sampled (steps from {steps.min():g} to {steps.max():g} s)"
        )


# ------------------------------------------------------------------------------- readers


def read_data(path: Path, columns: dict[str, str], experiment: Path) -> dict[str, np.ndarray]:
    """Columns by name from any supported data file (and ``__scalars__`` from a .mat)."""
    if not path.exists():
        raise ConfigError(f"{experiment}: data file {path} does not exist")
    try:
        if path.is_dir():
            table = _read_run_folder(path)
        elif path.suffix == ".mat":
            table = _read_mat(path)
        elif path.suffix == ".csv":
            table = _read_csv(path)
        elif path.suffix == ".rrd":
            table = _read_rrd(path)
        elif path.suffix in (".asc", ".blf"):
            table = _read_can_log(path)
        else:
            raise ConfigError(
                f"{path}: unknown data format {path.suffix!r} (csv, mat, rrd, asc, blf, run folder)"
            )
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    for key, name in columns.items():
        if name not in table:
            have = ", ".join(sorted(k for k in table if not k.startswith("__")))
            raise ConfigError(f"{path}: no column {name!r} for {key} (has: {have})")
    return table


def _read_mat(path: Path) -> dict[str, np.ndarray]:
    import scipy.io

    raw = scipy.io.loadmat(path)
    table: dict = {"__scalars__": {}}
    for name, value in raw.items():
        if name.startswith("__") or not isinstance(value, np.ndarray) or value.dtype.kind not in "fiu":
            continue
        if value.size == 1:
            table["__scalars__"][name] = float(value.item())
        else:
            table[name] = value.astype(float).ravel()
    return table


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    import csv

    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = [[float(v) if v.strip() else math.nan for v in row] for row in reader if row]
    if any(len(r) != len(header) for r in rows):
        raise ConfigError(f"{path}: rows of different lengths")
    data = np.array(rows, dtype=float).reshape(-1, len(header))
    return {name.strip(): data[:, n] for n, name in enumerate(header)}


def _read_run_folder(path: Path) -> dict[str, np.ndarray]:
    """``trace.csv`` of a run, less its final row (the stop: 0 V, no measurement)."""
    table = _read_csv(path / "trace.csv")
    if len(table["t"]) > 1 and np.isnan(table["x_meas"][-1]):
        table = {k: v[:-1] for k, v in table.items()}
    return table


def _read_rrd(path: Path) -> dict[str, np.ndarray]:
    """Series of a recording on the time of ``/control/u`` (the command grid); ``time`` column."""
    from hil.recording import read_rrd

    series = read_rrd(path)
    if "/control/u" not in series:
        raise ConfigError(f"{path}: the recording has no /control/u")
    t = series["/control/u"][0]
    table = {"time": t}
    for entity, (te, v) in series.items():
        table[entity] = np.interp(t, te, v) if len(te) > 1 else np.full_like(t, np.nan)
    return table


def _read_can_log(path: Path) -> dict[str, np.ndarray]:
    """Status frames (position, current) on their time stamps, each paired with the command
    that followed it (the one computed from it, applied until the next status). Columns
    ``time``, ``position``, ``current``, ``voltage_setpoint``."""
    import can

    from drivers.can_protocol import COMMAND, STATUS, database

    db = database()
    status, command = db.get_message_by_name(STATUS), db.get_message_by_name(COMMAND)
    t, pos, cur, t_cmd, volts = [], [], [], [], []
    for msg in can.LogReader(str(path)):
        base = msg.arbitration_id & ~0x7F  # node IDs occupy the low 7 bits
        if base == command.frame_id and len(msg.data) == command.length:
            t_cmd.append(msg.timestamp)
            volts.append(command.decode(bytes(msg.data))["voltage_setpoint"])
        elif base == status.frame_id and len(msg.data) == status.length:
            values = status.decode(bytes(msg.data))
            t.append(msg.timestamp)
            pos.append(values["position"])
            cur.append(values["current"])
    t_arr = np.asarray(t, dtype=float)
    if not volts:
        raise ConfigError(f"{path}: no command frames in the log")
    following = np.minimum(np.searchsorted(np.asarray(t_cmd), t_arr), len(volts) - 1)
    return {
        "time": t_arr - (t_arr[0] if t_arr.size else 0.0),
        "position": np.asarray(pos),
        "current": np.asarray(cur),
        "voltage_setpoint": np.asarray(volts)[following],
    }

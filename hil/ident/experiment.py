"""Measured experiments: a small TOML file describing a data file and how it was recorded.

Data files: CSV with named columns, MATLAB ``.mat``, a run folder or ``.rrd`` of this toolkit,
or a python-can log (``.asc``, ``.blf``) decoded with the drive's DBC. Everything is parsed
and checked here, once; the rest of the toolkit receives an :class:`Experiment` in SI units.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Annotated, ClassVar, Literal, cast

import numpy as np
from pydantic import Field

from drivers.plant import Limits, PlantParams
from drivers.units import FORBID_EXTRA, FieldError, count, quantity
from hil.config.schema import Real
from hil.config.toml import ConfigError, load_toml, resolve_packaged, validate
from hil.data.readers import read_data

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
    #: The stroke, supply and clutch of the bench that produced the data (a run of this
    #: toolkit), else ``None``: the model then has no end stops or clutch.
    limits: Limits | None = None
    substeps: int = 20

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


def check_values(values: Mapping[str, object], where: str) -> None:
    """Model parameter values within the model's bounds (:class:`PlantParams`; ``offset`` any
    finite force, ``drive_gain`` positive), else a :class:`ConfigError` naming ``where``."""
    for name, value in values.items():
        if name not in MODEL_PARAMETERS:
            raise ConfigError(f"{where}: unknown parameter {name!r} (known: {', '.join(MODEL_PARAMETERS)})")
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ConfigError(f"{where}: {name} = {value!r} is not a finite number")
    plant = {k: float(v) for k, v in values.items() if k in PlantParams.names()}  # type: ignore[arg-type]
    for name, value in plant.items():
        defaults = {k: getattr(PlantParams(), k) for k in PlantParams.names()}
        try:
            validate(
                PlantParams, {**defaults, "Fm": max(defaults["Fm"], plant.get("Fc", 0.0)), name: value}, where
            )
        except ConfigError as exc:
            raise ConfigError(f"{where}: {str(exc).split(': ', 2)[-1]}") from None
    gain = values.get("drive_gain")
    if isinstance(gain, float | int) and gain <= 0:
        raise ConfigError(f"{where}: drive_gain = {gain!r} must be positive")


def experiment_dir() -> Path:
    """Where the packaged experiments are."""
    return Path(str(resources.files("scenarios").joinpath("experiments")))


def resolve_experiment(name_or_path: str) -> Path:
    """An experiment by packaged name (``emps``) or by file path."""
    return resolve_packaged(name_or_path, experiment_dir(), "experiment")


@dataclass(frozen=True, slots=True)
class DataTable:
    """``[data]``: the data file (relative to the experiment file) and its columns by name.

    ``window`` ``[t0, t1]`` (s) keeps only that part of the record.
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    file: Annotated[str, Field(strict=True)]
    time: Annotated[str, Field(strict=True)]
    input: Annotated[str, Field(strict=True)]
    position: Annotated[str, Field(strict=True)]
    reference: Annotated[str, Field(strict=True)] | None = None
    current: Annotated[str, Field(strict=True)] | None = None
    window: tuple[Real, Real] | None = None


@dataclass(frozen=True, slots=True)
class UnitsTable:
    """``[units]`` of each signal, one of :data:`UNITS` for its quantity."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    time: str = "s"
    input: str = "V"
    position: str = "m"
    reference: str = "m"
    current: str = "A"

    def __post_init__(self) -> None:
        for key, quantity_name in SIGNAL_QUANTITY.items():
            unit = getattr(self, key)
            if unit not in UNITS or UNITS[unit][0] != quantity_name:
                allowed = ", ".join(u for u, (q, _) in UNITS.items() if q == quantity_name)
                raise FieldError(key, f"unit {unit!r} is not understood (use {allowed})")


#: A number, or the name of a scalar in the data file (a .mat's gain).
NumberOrScalar = Annotated[float, quantity("")] | Annotated[str, Field(strict=True)]


@dataclass(frozen=True, slots=True)
class DriveTable:
    """``[drive]``: ``voltage`` (the paper's motor) or ``force`` (force = ``gain`` * input)."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    mode: Literal["voltage", "force"] = "voltage"
    gain: NumberOrScalar | None = None


@dataclass(frozen=True, slots=True)
class LoopTable:
    """``[loop]``: ``open`` (the measured input drives the model) or ``closed``."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    mode: Literal["open", "closed"] = "open"


@dataclass(frozen=True, slots=True)
class PDTable:
    """``[controller]`` of a closed-loop experiment (:class:`PDController`)."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    kind: Literal["pd"] = "pd"
    kp: NumberOrScalar | None = None
    kv: NumberOrScalar | None = None
    saturation: NumberOrScalar = math.inf


NonNegative = Annotated[float, quantity("", ge=0)]


@dataclass(frozen=True, slots=True)
class ModelTable:
    """``[model]``: parameter values (start values for identification), SI units."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    M: NonNegative | None = None
    kf: NonNegative | None = None
    ke: NonNegative | None = None
    R: NonNegative | None = None
    L: NonNegative | None = None
    beta: NonNegative | None = None
    Fc: NonNegative | None = None
    Fm: NonNegative | None = None
    alpha: NonNegative | None = None
    offset: Annotated[float, quantity("N")] | None = None
    drive_gain: NonNegative | None = None


@dataclass(frozen=True, slots=True)
class IdentifyTable:
    """``[identify]``: which parameters, by which method, with which filter and bounds."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    params: tuple[Annotated[str, Field(strict=True)], ...] = ("M", "beta", "Fc", "offset")
    method: Literal["inverse", "output-error"] = "inverse"
    filter_hz: Annotated[float, quantity("Hz", gt=0)] = 20.0
    bounds: dict[str, tuple[Real, Real]] = field(default_factory=dict)
    max_evaluations: Annotated[int, count(ge=1)] = 200

    def __post_init__(self) -> None:
        for name in (*self.params, *self.bounds):
            if name not in MODEL_PARAMETERS:
                key = "params" if name in self.params else f"bounds.{name}"
                raise FieldError(key, f"unknown parameter {name!r} (known: {', '.join(MODEL_PARAMETERS)})")
        for name, (low, high) in self.bounds.items():
            if not low < high:
                raise FieldError(f"bounds.{name}", "needs [low, high] with low < high")


@dataclass(frozen=True, slots=True)
class ExperimentFile:
    """An experiment file: the tables above, ``description`` and ``notes``."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    data: DataTable
    description: Annotated[str, Field(strict=True)] = ""
    notes: tuple[Annotated[str, Field(strict=True)], ...] = ()
    units: UnitsTable = field(default_factory=UnitsTable)
    drive: DriveTable = field(default_factory=DriveTable)
    loop: LoopTable = field(default_factory=LoopTable)
    controller: PDTable = field(default_factory=PDTable)
    model: ModelTable = field(default_factory=ModelTable)
    identify: IdentifyTable = field(default_factory=IdentifyTable)


#: The files of a run that are data of their own (:func:`~hil.ident.run_data.experiment_from_run`):
#: the trace (``trace.csv``, ``trace.mf4``) and the CAN log (``.asc``, ``.blf``, ``can.mf4``).
RUN_DATA_SUFFIXES = (".csv", ".mf4", ".asc", ".blf")


def load_experiment(name_or_path: str) -> Experiment:
    """Read an experiment file and its data, checked, in SI units; or, directly, the bench's
    own data: a run folder, its trace or its CAN log (:data:`RUN_DATA_SUFFIXES`).

    Raises
    ------
    ConfigError
        One line naming the file and the key, or the data file and what is wrong in it.
    """
    direct = Path(name_or_path)
    if direct.is_dir() or (direct.is_file() and direct.suffix in RUN_DATA_SUFFIXES):
        from hil.ident.run_data import experiment_from_run

        return experiment_from_run(direct)
    path = resolve_experiment(name_or_path)
    doc = validate(ExperimentFile, load_toml(path), path)
    data = doc.data
    data_file = (path.parent / data.file).resolve()
    columns = {k: getattr(data, k) for k in SIGNAL_QUANTITY if getattr(data, k) is not None}
    table = read_data(data_file, columns, path)
    scalars = cast(dict[str, float], table.pop("__scalars__", {}))
    signals = {k: np.asarray(table[v]) * UNITS[getattr(doc.units, k)][1] for k, v in columns.items()}
    _check_signals(data_file, signals, columns)
    t = signals["time"]
    low, high = data.window if data.window is not None else (-math.inf, math.inf)
    keep = (t >= low) & (t <= high)
    if keep.sum() < 10:
        raise ConfigError(f"{path}: data.window: leaves fewer than 10 samples")
    signals = {k: v[keep] for k, v in signals.items()}

    def value(table_name: str, key: str, raw: float | str | None) -> float:
        if raw is None:
            raise ConfigError(f"{path}: {table_name}.{key}: is required")
        if isinstance(raw, str):
            if raw not in scalars:
                raise ConfigError(f"{path}: {table_name}.{key}: no scalar {raw!r} in {data_file.name}")
            return scalars[raw]
        return raw

    model: dict[str, float] = {}
    if doc.drive.mode == "force":
        model["drive_gain"] = value("drive", "gain", doc.drive.gain)
    closed = None
    if doc.loop.mode == "closed":
        c = doc.controller
        closed = PDController(
            value("controller", "kp", c.kp),
            value("controller", "kv", c.kv),
            value("controller", "saturation", c.saturation),
        )
        if "reference" not in signals:
            raise ConfigError(f"{path}: data.reference: a closed-loop experiment needs the reference column")
    defaults = PlantParams()
    for name in MODEL_PARAMETERS:
        given = getattr(doc.model, name)
        if given is not None:
            model[name] = given
        elif hasattr(defaults, name) and name not in model:
            model[name] = getattr(defaults, name)
    model.setdefault("offset", 0.0)
    ident = doc.identify
    return Experiment(
        name=path.stem,
        source=str(path),
        t=signals["time"],
        u=signals["input"],
        position=signals["position"],
        reference=signals.get("reference"),
        current=signals.get("current"),
        drive_mode=doc.drive.mode,
        closed_loop=closed,
        model=model,
        identify=IdentifySettings(
            ident.params, ident.method, ident.filter_hz, dict(ident.bounds), ident.max_evaluations
        ),
        description=doc.description,
        notes=doc.notes,
    )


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

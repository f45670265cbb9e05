"""The configuration schema: frozen dataclasses, one field per key with its unit, default and bounds.

Bench files (``bench.toml``) and scenario files are validated against these by pydantic
(:func:`hil.config.toml.validate`). The tables of the drivers (``[plant]``, ``[limits]``,
``[sensor]``, ``[can]``) are the drivers' own dataclasses. This module imports nothing of the
bench: the layers above receive these objects, never dicts.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import AfterValidator, BeforeValidator, Field, PlainValidator, ValidationInfo

from drivers.can_config import CanConfig
from drivers.cia402_config import Cia402Config
from drivers.current_loop import DriveConfig
from drivers.map_files import inline_map_table
from drivers.plant import Limits, PlantParams
from drivers.simulated import SensorConfig
from drivers.units import FORBID_EXTRA, FieldError, count, quantity, text_problem
from hil.config.assessments import Assessment, Reporting, RequirementId

Real = Annotated[float, quantity("")]
Triple = tuple[Real, Real, Real]


@dataclass(frozen=True, slots=True)
class LoopConfig:
    """``[loop]``: the fixed-rate loop.

    Attributes
    ----------
    rate_hz : float
        Control rate (Hz).
    spin_s : float
        Busy-wait before each real-time tick (s).
    max_stall_s : float
        A tick later than this (s) is a fault (``loop-stall``, safe stop); shorter stalls are
        overruns: counted, skipped, and the loop resumes on the grid.
    priority : int
        Real-time priority (SCHED_FIFO, 1-99, with the memory locked); 0 for the ordinary
        scheduler. Where the OS refuses it, the run says so in one line and goes on.
    skipped_max : float
        The loop's health, a measurement of every run: the share of its periods the loop may
        skip after stalls (0-1).
    overruns_max : float
        The share of its periods that may come late (0-1).
    longest_stall_max_s : float
        The longest stall that passes (s); ``max_stall_s`` is where a stall stops the run.
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    rate_hz: Annotated[float, quantity("Hz", ge=10.0, le=100e3)] = 1000.0
    spin_s: Annotated[float, quantity("s", ge=0, le=0.01)] = 200e-6
    max_stall_s: Annotated[float, quantity("s", gt=0, le=10.0)] = 0.05
    priority: Annotated[int, Field(strict=True, ge=0, le=99)] = 0
    skipped_max: Annotated[float, quantity("1", ge=0, le=1.0)] = 0.01
    overruns_max: Annotated[float, quantity("1", ge=0, le=1.0)] = 0.01
    longest_stall_max_s: Annotated[float, quantity("s", ge=0, le=10.0)] = 0.01

    def __post_init__(self) -> None:
        if self.spin_s >= self.dt:
            raise FieldError("spin_s", f"must be shorter than the period ({self.dt:g} s)")

    @property
    def dt(self) -> float:
        """The control period (s)."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True, slots=True)
class SimulationConfig:
    """``[simulation]``.

    Attributes
    ----------
    substeps : int
        Sub-steps per period around stick-slip, end stops and the clutch.
    plant : dict of str to float
        The simulated actuator's parameters where they differ from ``[plant]``, the model the
        controller and estimator are designed on (a production spread: the truth varies, the
        design does not). Empty: the simulated actuator is ``[plant]``.
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    substeps: Annotated[int, count(ge=1, le=1000)] = 20
    plant: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """``[estimator]``: Kalman filter tuning.

    Attributes
    ----------
    P0 : (float, float, float)
        Initial covariance diagonal (m^2, (m/s)^2, A^2), positive.
    process_noise : (float, float, float)
        Continuous process noise intensities of ``x, v, i`` (per second), non-negative.
    measurement_noise : float or None
        Position measurement variance (m^2); ``None`` takes the sensor's noise plus
        quantisation (``noise_std^2 + resolution^2 / 12``).
    initial_state : (float, float, float) or None
        ``[x, v, i]``; ``None`` starts at the first measured position, at rest.
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    P0: Triple = (1e-8, 1e-4, 4.0)
    process_noise: Triple = (1e-12, 1e-5, 1e1)
    measurement_noise: Annotated[float, quantity("m^2", gt=0, le=1e-2)] | None = None
    initial_state: Triple | None = None

    def __post_init__(self) -> None:
        if min(self.P0) <= 0:
            raise FieldError("P0", "covariances must be positive")
        if min(self.process_noise) < 0:
            raise FieldError("process_noise", "intensities must not be negative")
        if max(self.P0) > 1e6:
            raise FieldError("P0", "covariances must be at most 1e6")
        if max(self.process_noise) > 1e6:
            raise FieldError("process_noise", "intensities must be at most 1e6")
        if self.initial_state is not None and not abs(self.initial_state[0]) <= 10.0:
            raise FieldError("initial_state", "the position must be within +-10 m")


def _matrix(n: int) -> Any:
    """A validator of an ``n x n`` matrix given as rows or as its diagonal; an entry may name a
    plant symbol (``"beta"``) or its inverse (``"1/R"``), from the validation context."""

    def parse(value: Any, info: ValidationInfo) -> np.ndarray:
        symbols: dict[str, float] = (info.context or {}).get("symbols", {})

        def number(v: Any) -> float:
            if isinstance(v, str):
                text = v.replace(" ", "")
                inverse = text.startswith("1/")
                name = text[2:] if inverse else text
                if name not in symbols:
                    raise ValueError(f"unknown symbol {v!r} (use a number, a plant symbol or '1/symbol')")
                return 1.0 / symbols[name] if inverse else symbols[name]
            if isinstance(v, bool) or not isinstance(v, int | float | np.floating):
                raise ValueError(f"must be a number, got {type(v).__name__} {v!r}")
            if not math.isfinite(v):
                raise ValueError(f"must be finite, got {v}")
            return float(v)

        shape = f"must be {n} rows of {n} numbers, or a diagonal of {n}"
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not isinstance(value, list) or len(value) != n:
            raise ValueError(shape)
        if all(not isinstance(v, list) for v in value):
            return np.diag([number(v) for v in value])
        if not all(isinstance(r, list) and len(r) == n for r in value):
            raise ValueError(shape)
        return np.array([[number(v) for v in row] for row in value])

    return PlainValidator(parse)


@dataclass(frozen=True, slots=True)
class Weights:
    """The weights of cost (7) and of the holding controller, SI units of the state and input.

    Attributes
    ----------
    Q : (3, 3) ndarray
        State weight of the running cost.
    R : (1, 1) ndarray
        Input weight; must be positive definite.
    S : (3, 3) ndarray
        Terminal weight.
    hold_position_weight : float
        Position weight (1/m^2) added to ``Q`` for the infinite-horizon gain that holds a
        reached target.
    """

    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray
    hold_position_weight: float = 1e6


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    """``[controller]``: the weights of cost (7), the classic SDRE's position weight, PID gains.

    Attributes
    ----------
    Q, S : (3, 3) ndarray
        Running and terminal state weights, as rows or a diagonal; entries may name plant
        symbols (``"beta"``, ``"1/R"``).
    R : (1, 1) ndarray
        Input weight.
    hold_position_weight : float
        Position weight (1/m^2) added to ``Q`` for the gain that holds a reached target.
    sdre_position_weight : float
        The classic SDRE minimises an infinite-horizon cost, which needs a position weight
        (1/m^2) in ``Q`` to move at all.
    pid : (float, float, float)
        ``(kp (V/m), ki (V/(m s)), kd (V s/m))`` on the position error to a smooth reference.
    sdc_v_min : float
        Speed (m/s) below which the friction SDC entry is frozen
        (:func:`drivers.plant.friction_sdc`).
    arrival_tolerance : float
        A move is feasible when its nominal run ends this close (m) to the target at ``t_f``.
    current_R : (1, 1) ndarray or None
        The input weight when the drive takes a current (``[drive]``, CiA 402): ``None`` weighs
        the set-point by the copper loss it costs, ``R i*^2`` (the plant's ``R``), as the
        paper's ``1/R`` weighs a voltage by ``u^2 / R``.
    """

    __pydantic_config__: ClassVar = {**FORBID_EXTRA, "arbitrary_types_allowed": True}

    Q: Annotated[np.ndarray, _matrix(3)]
    R: Annotated[np.ndarray, _matrix(1)]
    S: Annotated[np.ndarray, _matrix(3)]
    hold_position_weight: Annotated[float, quantity("1/m^2", gt=0, le=1e15)] = 1e6
    sdre_position_weight: Annotated[float, quantity("1/m^2", gt=0, le=1e15)] = 1e6
    pid: Triple = (12000.0, 20000.0, 1500.0)
    sdc_v_min: Annotated[float, quantity("m/s", gt=0, le=1.0)] = 1e-3
    arrival_tolerance: Annotated[float, quantity("m", gt=0, le=0.1)] = 0.5e-3
    current_R: Annotated[np.ndarray, _matrix(1)] | None = None

    def __post_init__(self) -> None:
        if min(self.pid) < 0:
            raise FieldError("pid", "gains must not be negative")

    @property
    def weights(self) -> Weights:
        """The weights of cost (7) and the holding weight."""
        return Weights(self.Q, self.R, self.S, self.hold_position_weight)


def paper_controller(p: PlantParams) -> ControllerConfig:
    """The weights of the paper's Section 5 (``Q = diag(0, beta, R)``, ``R = 1/R``) with the
    positive semidefinite ``S = diag(1e9, 1e7, 0)`` (the printed S is indefinite)."""
    return ControllerConfig(
        Q=np.diag([0.0, p.beta, p.R]), R=np.array([[1.0 / p.R]]), S=np.diag([1e9, 1e7, 0.0])
    )


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    """``[safety]``: the supervisor (:mod:`hil.bench.safety`).

    Attributes
    ----------
    dropout_time : float
        No new position sample for longer than this (s) is sensor loss, a fault. Judged by the
        sample's age, so a stall of the loop (skipped periods) does not count.
    spike_gate : float
        A sample this far (m) from the estimator's prediction is rejected.
    implausible_periods : int
        Rejected samples in a row before the sensor is a fault.
    stall_time : float
        Pushing this long (s) without moving is a stall.
    stall_voltage_fraction : float
        What counts as pushing: this fraction of the supply (1).
    stall_motion : float
        Moving less than this (m) while pushing is a stall.
    soft_margin : float
        No outward command this close (m) to an end stop.
    on_sensor_loss : {"brake", "retreat"}
        The reaction to sensor loss.
    retreat_position : float or None
        Where ``"retreat"`` dead-reckons to (m); required with it.
    retreat_tf : float
        The retreat's t_f (s).
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    dropout_time: Annotated[float, quantity("s", gt=0, le=10.0)] = 0.02
    spike_gate: Annotated[float, quantity("m", gt=0, le=1.0)] = 2e-3
    implausible_periods: Annotated[int, count(ge=1, le=1_000_000)] = 20
    stall_time: Annotated[float, quantity("s", gt=0, le=100.0)] = 0.1
    stall_voltage_fraction: Annotated[float, quantity("1", gt=0, le=1.0)] = 0.3
    stall_motion: Annotated[float, quantity("m", gt=0, le=0.1)] = 0.2e-3
    soft_margin: Annotated[float, quantity("m", ge=0, le=0.1)] = 1e-3
    on_sensor_loss: Literal["brake", "retreat"] = "brake"
    retreat_position: Annotated[float, quantity("m", ge=-10.0, le=10.0)] | None = None
    retreat_tf: Annotated[float, quantity("s", gt=0, le=60.0)] = 1.5

    def __post_init__(self) -> None:
        if self.on_sensor_loss == "retreat" and self.retreat_position is None:
            raise FieldError("retreat_position", 'is required with on_sensor_loss = "retreat"')


def _record_text(value: str) -> str:
    problem = text_problem(value)
    if problem is not None:
        raise ValueError(problem)
    return value


#: A record's text (a serial, a name): at most 200 characters, no control character.
Text = Annotated[str, Field(strict=True), AfterValidator(_record_text)]


def _iso_date(value: Any) -> Any:
    """A TOML date as its ``YYYY-MM-DD`` text (a datetime is refused by the text type)."""
    return value.isoformat() if type(value) is datetime.date else value


@dataclass(frozen=True, slots=True)
class DutConfig:
    """``[dut]``: the device under test, as every report and the JUnit properties name it.

    Attributes
    ----------
    name : str
        What it is (``"spreading-width actuator"``).
    serial : str
        Its serial number.
    part_number, hardware_revision, firmware : str
        Its part number, hardware revision and firmware version.
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    name: Text = ""
    serial: Text = ""
    part_number: Text = ""
    hardware_revision: Text = ""
    firmware: Text = ""


@dataclass(frozen=True, slots=True)
class Instrument:
    """One instrument of the station: what it is, its serial, when its calibration is due
    (a TOML date or ``"YYYY-MM-DD"``, kept as that text; ``""``: not stated)."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    name: Annotated[str, Field(strict=True, min_length=1), AfterValidator(_record_text)]
    model: Text = ""
    serial: Text = ""
    calibration_due: Annotated[
        str, BeforeValidator(_iso_date), Field(strict=True), AfterValidator(_record_text)
    ] = ""

    def __post_init__(self) -> None:
        if self.calibration_due:
            try:
                datetime.date.fromisoformat(self.calibration_due)
            except ValueError:
                raise FieldError(
                    "calibration_due", f"{self.calibration_due!r} is not a date (YYYY-MM-DD)"
                ) from None

    def expired_on(self, today: datetime.date) -> bool:
        """Whether its calibration was due before ``today``."""
        return bool(self.calibration_due) and datetime.date.fromisoformat(self.calibration_due) < today


@dataclass(frozen=True, slots=True)
class StationConfig:
    """``[station]``: the test station and its instruments (``[[station.instruments]]``)."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    name: Text = ""
    location: Text = ""
    instruments: tuple[Instrument, ...] = ()
    #: An instrument past its calibration date: the run is MARGINAL, or refused before it starts.
    expired_calibration: Literal["marginal", "refuse"] = "marginal"


@dataclass(frozen=True, slots=True)
class Bench:
    """The whole bench: plant, limits, sensor, loop, estimator, controller, CAN and safety.

    Attributes
    ----------
    source : str
        The file it was read from (or ``"(built-in)"``).
    substeps : int
        ``[simulation] substeps``.
    true_plant : PlantParams or None
        ``[plant]`` with ``[simulation] plant`` over it: the simulated actuator, where it
        differs from the design model.
    drive : DriveConfig
        ``[drive]``: the command interface of the simulated drive, the current loop and limit.
    cia402 : Cia402Config
        ``[cia402]``: a CiA 402 drive's EDS, scaling, heartbeats and timeouts.
    dut, station : DutConfig, StationConfig
        ``[dut]`` and ``[station]``: what is tested, and where (into provenance and reports).
    """

    source: str
    plant: PlantParams
    limits: Limits
    sensor: SensorConfig
    loop: LoopConfig
    estimator: EstimatorConfig
    controller: ControllerConfig
    can: CanConfig = field(default_factory=CanConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    substeps: int = 20
    true_plant: PlantParams | None = None
    drive: DriveConfig = field(default_factory=DriveConfig)
    cia402: Cia402Config = field(default_factory=Cia402Config)
    dut: DutConfig = field(default_factory=DutConfig)
    station: StationConfig = field(default_factory=StationConfig)

    @property
    def command_unit(self) -> str:
        """The unit of the command ``u``: V, or A where the drive closes its own current loop."""
        return "A" if self.drive.interface == "current" else "V"

    @property
    def simulated_plant(self) -> PlantParams:
        """The parameters of the simulated actuator (``[plant]`` unless overridden)."""
        return self.true_plant or self.plant

    def replace(self, **changes: Any) -> Bench:
        """A copy with some tables replaced."""
        return dataclasses.replace(self, **changes)

    def without_records(self) -> Bench:
        """This bench without what only records the test (its file, ``[dut]``, ``[station]``):
        what a result computed from the bench depends on."""
        return dataclasses.replace(self, source="", dut=DutConfig(), station=StationConfig())

    def document(self) -> dict[str, Any]:
        """The bench as TOML tables (the form a scenario's overrides are applied to)."""
        return {
            "plant": _table(self.plant),
            "limits": _table(self.limits),
            "sensor": _table(self.sensor),
            "loop": _table(self.loop),
            "simulation": {
                "substeps": self.substeps,
                **({"plant": _table(self.true_plant)} if self.true_plant is not None else {}),
            },
            "estimator": _table(self.estimator),
            "controller": _table(self.controller),
            "can": {
                **_table(self.can),
                "options": dict(self.can.options),
                # An inline [can.map] as the table it was (its dbc made absolute).
                **({"map": table} if (table := inline_map_table(str(self.can.map))) else {}),
            },
            "safety": _table(self.safety),
            "drive": _table(self.drive),
            "cia402": _table(self.cia402),
            "dut": _table(self.dut),
            "station": _table(self.station),
        }


def _table(obj: Any) -> dict[str, Any]:
    """A config dataclass as a TOML table: arrays and tuples as lists, ``None`` left out."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if value is None or dataclasses.is_dataclass(value):
            continue
        if isinstance(value, np.ndarray):
            value = value.tolist()
        elif isinstance(value, tuple):
            value = [_table(v) if dataclasses.is_dataclass(v) else v for v in value]
        out[f.name] = value
    return out


#: The tables of a bench file; a scenario may override any of them.
BENCH_TABLES = (
    "plant", "limits", "sensor", "loop", "estimator", "controller", "simulation", "can", "safety", "drive",
    "cia402", "dut", "station",
)  # fmt: skip


@dataclass(frozen=True, slots=True)
class Move:
    """Go to ``target`` (m), starting at ``t_start`` (s), arriving ``tf`` (s) later.

    ``minimum_time``: the move asked for ``tf = "min"``; ``tf`` is then the bench's fastest move
    (the physical bound of the model from the move's planned start, plus a margin for the
    feedback), and a controller that can plans a minimum-time move.
    """

    t_start: float
    target: float
    tf: float
    minimum_time: bool = False

    @property
    def t_end(self) -> float:
        """When the move must have arrived (s)."""
        return self.t_start + self.tf


@dataclass(frozen=True, slots=True)
class PositionCheck:
    """The stroke must be within ``tolerance`` (m) of ``target`` (m) at ``t`` (s); within
    ``marginal_tolerance`` (m) it passes clearly, between the two it is MARGINAL."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    t: Annotated[float, quantity("s", ge=0)]
    target: Annotated[float, quantity("m", ge=-10.0, le=10.0)]
    tolerance: Annotated[float, quantity("m", gt=0, le=1.0)]
    marginal_tolerance: Annotated[float, quantity("m", gt=0, le=1.0)] | None = None
    description: Annotated[str, Field(strict=True, max_length=2000)] = ""
    requirements: tuple[RequirementId, ...] = ()

    def __post_init__(self) -> None:
        if self.marginal_tolerance is not None and self.marginal_tolerance > self.tolerance:
            raise FieldError(
                "marginal_tolerance",
                f"{self.marginal_tolerance:g} m is outside the limits (tolerance = {self.tolerance:g} m)",
            )


#: The kinds of fault the supervisor detects (:mod:`hil.bench.safety`), which
#: ``[criteria] fault_detected`` may name, and ``"any"``.
DETECTED_FAULTS = (
    "any",
    "drive-fault",
    "loop-stall",
    "overcurrent",
    "retreat-done",
    "sensor-dropout",
    "sensor-implausible",
    "software",
    "stall",
)


@dataclass(frozen=True, slots=True)
class Criteria:
    """``[criteria]``: what a scenario must achieve to pass (unset ones are not checked).

    Attributes
    ----------
    final_error_max : float or None
        ``|position - target|`` at each move's t_f, for moves ending before any detected fault (m).
    peak_current_max : float or None
        Max ``|i|`` (A).
    peak_voltage_max : float or None
        Max ``|u|`` applied (V).
    no_overrun : bool
        No late real-time tick.
    fault_detected : str or None
        A fault of this kind must be detected (``"any"`` for any kind).
    fault_detected_within : float or None
        ... within this time (s) of the first injected fault's start.
    no_fault : bool
        No fault may be detected (e.g. spikes must be rejected, not tripped on).
    safe_state : bool
        From the first detected fault on, every command is 0 V and the run ends at 0 V.
    positions : tuple of PositionCheck
        Position checks.
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    final_error_max: Annotated[float, quantity("m", gt=0, le=1.0)] | None = None
    peak_current_max: Annotated[float, quantity("A", gt=0, le=1e4)] | None = None
    peak_voltage_max: Annotated[float, quantity("V", gt=0, le=1e4)] | None = None
    no_overrun: Annotated[bool, Field(strict=True)] = False
    fault_detected: Annotated[str, Field(strict=True)] | None = None
    fault_detected_within: Annotated[float, quantity("s", gt=0, le=1e4)] | None = None
    no_fault: Annotated[bool, Field(strict=True)] = False
    safe_state: Annotated[bool, Field(strict=True)] = False
    positions: tuple[PositionCheck, ...] = ()

    def __post_init__(self) -> None:
        if self.fault_detected is not None and self.fault_detected not in DETECTED_FAULTS:
            raise FieldError(
                "fault_detected",
                f"{self.fault_detected!r} is not a kind the supervisor detects "
                f"(one of {', '.join(DETECTED_FAULTS)})",
            )
        if self.fault_detected_within is not None and self.fault_detected is None:
            raise FieldError("fault_detected_within", "needs fault_detected")
        if self.no_fault and self.fault_detected is not None:
            raise FieldError("no_fault", "contradicts fault_detected")


@dataclass(frozen=True, slots=True)
class FaultEvent:
    """One injected fault (``[[faults]]``), SI units.

    Attributes
    ----------
    kind : str
        A registered fault kind (:data:`hil.bench.faults.FAULT_KINDS`).
    t : float
        Start (s).
    duration : float
        How long it lasts (s; ``inf``: to the end).
    params : dict of str to float
        The kind's parameters.
    when_position_below, when_position_above : float or None
        A position trigger (m) instead of ``t``.
    """

    kind: str
    t: float = 0.0
    duration: float = math.inf
    params: dict[str, float] = field(default_factory=dict)
    when_position_below: float | None = None
    when_position_above: float | None = None

    @property
    def triggered_by_position(self) -> bool:
        return self.when_position_below is not None or self.when_position_above is not None


@dataclass(frozen=True, slots=True)
class Scenario:
    """A bench scenario.

    Attributes
    ----------
    name, description : str
        Shown by ``hil list``.
    duration : float
        Run length (s).
    initial_state : (float, float, float)
        True initial ``[x, v, i]`` of the plant.
    moves : tuple of Move
        Closed-loop set-points in start order; a move that starts before the previous one
        ends re-plans it.
    open_loop : tuple of (float, float)
        ``(t, u)`` voltage steps (s, V) held until the next; non-empty means the run is open
        loop and ``moves`` is empty.
    bench : Bench
        The bench with the scenario's overrides applied.
    notes : tuple of str
        What the scenario changed about the bench, and why (printed with the run).
    faults : tuple of FaultEvent
        Injected faults.
    criteria : Criteria
        Pass/fail criteria.
    source : str
        The scenario file.
    reporting : dict of str to Reporting
        The requirement IDs, descriptions and marginal bands of criteria given as tables.
    assessments : tuple of Assessment
        Signal assessments over the trace (``[[assessments]]``).
    default_controller : str or None
        The controller the scenario runs with when the command names none.
    """

    name: str
    description: str
    duration: float
    initial_state: tuple[float, float, float]
    moves: tuple[Move, ...]
    open_loop: tuple[tuple[float, float], ...]
    bench: Bench
    notes: tuple[str, ...] = field(default=())
    faults: tuple[FaultEvent, ...] = field(default=())
    criteria: Criteria = field(default_factory=Criteria)
    source: str = ""
    reporting: dict[str, Reporting] = field(default_factory=dict)
    assessments: tuple[Assessment, ...] = field(default=())
    default_controller: str | None = None

    @property
    def is_open_loop(self) -> bool:
        return bool(self.open_loop)

    @property
    def path(self) -> Path | None:
        return Path(self.source) if self.source else None

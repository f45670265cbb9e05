"""Bench and scenario configuration: parsed once, at the edge, into frozen dataclasses.

Everything inside the toolkit receives these objects, never dicts. Every error names the
file and the key (:class:`~hil.tomlcheck.ConfigError`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from drivers.can_protocol import CanConfig, parse_bus_spec
from drivers.plant import Limits, PlantParams
from drivers.simulated import SensorConfig
from hil.faults import FaultEvent, parse_faults
from hil.riccati import DesignError, check_controllable, check_weights, input_gain_matrix
from hil.safety import SafetyConfig
from hil.tomlcheck import ConfigError as ConfigError  # re-exported: the error of every loader
from hil.tomlcheck import Table, load_toml, resolve_packaged

CONTROLLERS = ("fast-sdre", "sdre", "lqr", "pid")
ESTIMATORS = ("kf", "ukf", "none")


@dataclass(frozen=True, slots=True)
class LoopConfig:
    """The fixed-rate loop: ``rate_hz`` (Hz); ``spin_s``, the busy-wait before each tick (s)."""

    rate_hz: float = 1000.0
    spin_s: float = 200e-6

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """Kalman filter tuning.

    Attributes
    ----------
    P0 : initial covariance diagonal (m^2, (m/s)^2, A^2).
    process_noise : continuous process noise intensities of ``x, v, i`` (per second).
    measurement_noise : position measurement variance (m^2); ``None`` takes the sensor's
        noise plus quantisation (``noise_std^2 + resolution^2 / 12``).
    initial_state : ``[x, v, i]``; ``None`` starts at the first measured position, at rest.
    """

    P0: tuple[float, float, float] = (1e-8, 1e-4, 4.0)
    process_noise: tuple[float, float, float] = (1e-12, 1e-3, 1e2)
    measurement_noise: float | None = None
    initial_state: tuple[float, float, float] | None = None


@dataclass(frozen=True, slots=True)
class Weights:
    """The weights of cost (7) and the holding controller, SI units of the state and input.

    ``Q`` and ``S`` are (3, 3), ``R`` is (1, 1). ``hold_position_weight`` is the position
    weight (1/m^2) added to ``Q`` for the infinite-horizon gain that holds a reached target.
    """

    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray
    hold_position_weight: float = 1e6


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    """Controller settings: ``weights``; classic SDRE's position weight; PID gains.

    Attributes
    ----------
    weights : cost (7) and holding weights.
    sdre_position_weight : the classic SDRE minimises an infinite-horizon cost, which needs a
        position weight (1/m^2) in ``Q`` to move at all.
    pid : ``(kp (V/m), ki (V/(m s)), kd (V s/m))`` on the position error to a smooth
        reference trajectory.
    sdc_v_min : speed (m/s) below which the friction SDC entry is frozen (see
        :func:`drivers.plant.friction_sdc`).
    arrival_tolerance : a move is feasible when its nominal run ends this close (m) to the
        target at ``t_f`` (see :mod:`hil.feasibility`).
    """

    weights: Weights
    sdre_position_weight: float = 1e6
    pid: tuple[float, float, float] = (12000.0, 20000.0, 1500.0)
    sdc_v_min: float = 1e-3
    arrival_tolerance: float = 0.5e-3


@dataclass(frozen=True, slots=True)
class Bench:
    """The whole bench: plant, limits, sensor, loop, estimator and controller settings."""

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

    def replace(self, **changes: object) -> Bench:
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True, slots=True)
class Move:
    """Go to ``target`` (m), starting at ``t_start`` (s), arriving ``tf`` (s) later."""

    t_start: float
    target: float
    tf: float

    @property
    def t_end(self) -> float:
        return self.t_start + self.tf


@dataclass(frozen=True, slots=True)
class PositionCheck:
    """The stroke must be within ``tolerance`` (m) of ``target`` (m) at ``t`` (s)."""

    t: float
    target: float
    tolerance: float


@dataclass(frozen=True, slots=True)
class Criteria:
    """What a scenario must achieve to pass (``[criteria]``; unset ones are not checked).

    Attributes
    ----------
    final_error_max : |position - target| at each move's t_f, for moves ending before any
        detected fault (m).
    peak_current_max : max |i| (A); peak_voltage_max : max |u| applied (V).
    no_overrun : no late real-time tick.
    fault_detected : a fault of this kind must be detected (``"any"`` for any kind).
    fault_detected_within : ... within this time of the first injected fault's start (s).
    no_fault : no fault may be detected (e.g. spikes must be rejected, not tripped on).
    safe_state : from the first detected fault on, every command is 0 V (after a retreat,
        from its end) and the run ends at 0 V.
    positions : position checks.
    """

    final_error_max: float | None = None
    peak_current_max: float | None = None
    peak_voltage_max: float | None = None
    no_overrun: bool = False
    fault_detected: str | None = None
    fault_detected_within: float | None = None
    no_fault: bool = False
    safe_state: bool = False
    positions: tuple[PositionCheck, ...] = ()


@dataclass(frozen=True, slots=True)
class Scenario:
    """A bench scenario.

    Attributes
    ----------
    name, description : shown by ``hil list``.
    duration : run length (s).
    initial_state : true initial ``[x, v, i]`` of the plant.
    moves : closed-loop set-points in start order; a move that starts before the previous
        one ends re-plans it.
    open_loop : ``(t, u)`` voltage steps (s, V) held until the next; non-empty means the run
        is open loop and ``moves`` is empty.
    bench : the bench with the scenario's overrides applied.
    notes : what the scenario changed about the bench, and why (printed with the run).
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
    criteria: Criteria = field(default_factory=lambda: Criteria())

    @property
    def is_open_loop(self) -> bool:
        return bool(self.open_loop)

    def move_at(self, t: float) -> Move | None:
        """The move in force at ``t`` (the latest one started), or ``None`` before the first."""
        current = None
        for move in self.moves:
            if move.t_start <= t + 1e-12:
                current = move
        return current


# ---------------------------------------------------------------------------- bench files


def default_bench_path() -> Path:
    """``bench.toml`` of the current folder, else the packaged default."""
    local = Path("bench.toml")
    if local.is_file():
        return local
    packaged = Path(str(resources.files("hil").joinpath("default_bench.toml")))
    if packaged.is_file():
        return packaged
    return Path(__file__).resolve().parent.parent / "bench.toml"  # an editable install


#: The tables of a bench file; a scenario may override any of them.
BENCH_TABLES = ("plant", "limits", "sensor", "loop", "estimator", "controller", "simulation", "can", "safety")


def load_bench(path: Path | None = None) -> Bench:
    """Parse and validate a bench file (default: :func:`default_bench_path`)."""
    path = path or default_bench_path()
    return parse_bench(Table(load_toml(path), path))


def parse_bench(top: Table, base: Bench | None = None) -> Bench:
    """Read the bench tables of ``top`` over ``base`` (a scenario overrides only some keys)."""
    base = base or _builtin_bench()
    plant_t = top.table("plant")
    # kf = 0 is physical (a broken coupling) and is then caught as an uncontrollable pair.
    may_be_zero = ("Fc", "kf")
    plant = PlantParams(
        **{
            n: plant_t.number(n, getattr(base.plant, n), positive=n not in may_be_zero, nonnegative=True)
            for n in PlantParams.names()
        }
    )
    plant_t.done()
    if plant.Fc < 0 or plant.Fm < plant.Fc:
        raise plant_t.error(plant_t.key_name("Fm"), "needs 0 <= Fc <= Fm (breakaway >= Coulomb)")

    lim_t = top.table("limits")
    limits = Limits(
        stroke_min=lim_t.number("stroke_min", base.limits.stroke_min),
        stroke_max=lim_t.number("stroke_max", base.limits.stroke_max),
        supply_voltage=lim_t.number("supply_voltage", base.limits.supply_voltage, positive=True),
        clutch_current=lim_t.number("clutch_current", base.limits.clutch_current, positive=True),
    )
    lim_t.done()
    if limits.stroke_max <= limits.stroke_min:
        raise lim_t.error(lim_t.key_name("stroke_max"), "must exceed stroke_min")

    s_t = top.table("sensor")
    sensor = SensorConfig(
        noise_std=s_t.number("noise_std", base.sensor.noise_std, nonnegative=True),
        resolution=s_t.number("resolution", base.sensor.resolution, nonnegative=True),
        latency=s_t.number("latency", base.sensor.latency, nonnegative=True),
        current_noise_std=s_t.number("current_noise_std", base.sensor.current_noise_std, nonnegative=True),
        measure_current=s_t.boolean("measure_current", base.sensor.measure_current),
        seed=s_t.integer("seed", base.sensor.seed),
    )
    s_t.done()

    l_t = top.table("loop")
    loop = LoopConfig(
        rate_hz=l_t.number("rate_hz", base.loop.rate_hz, positive=True),
        spin_s=l_t.number("spin_s", base.loop.spin_s, nonnegative=True),
    )
    l_t.done()
    substeps = top.table("simulation")
    n_sub = substeps.integer("substeps", base.substeps, minimum=1)
    substeps.done()

    e_t = top.table("estimator")
    est = base.estimator
    x0 = e_t.raw("initial_state", None)
    estimator = EstimatorConfig(
        P0=tuple(e_t.numbers("P0", list(est.P0), length=3)),  # type: ignore[arg-type]
        process_noise=tuple(e_t.numbers("process_noise", list(est.process_noise), length=3)),  # type: ignore[arg-type]
        measurement_noise=(
            e_t.number("measurement_noise", positive=True)
            if e_t.has("measurement_noise")
            else est.measurement_noise
        ),
        initial_state=(
            tuple(e_t.numbers("initial_state", length=3))  # type: ignore[arg-type]
            if x0 is not None
            else est.initial_state
        ),
    )
    e_t.done()
    if min(estimator.P0) <= 0 or min(estimator.process_noise) < 0:
        raise e_t.error(e_t.key_name("P0"), "covariances must be positive")

    controller = parse_controller(top.table("controller"), base.controller, plant)
    can = parse_can(top.table("can"), base.can)
    safety = parse_safety(top.table("safety"), base.safety)
    bench = Bench(
        source=str(top.file),
        plant=plant,
        limits=limits,
        sensor=sensor,
        loop=loop,
        estimator=estimator,
        controller=controller,
        can=can,
        safety=safety,
        substeps=n_sub,
    )
    _check_design(bench, top)
    return bench


def parse_controller(t: Table, base: ControllerConfig, plant: PlantParams) -> ControllerConfig:
    """The ``[controller]`` table; weights may name plant symbols (``"beta"``, ``"1/R"``)."""
    symbols = {n: getattr(plant, n) for n in PlantParams.names()}
    w = base.weights
    weights = Weights(
        Q=np.array(t.matrix("Q", 3, symbols)) if t.has("Q") else w.Q,
        R=np.array(t.matrix("R", 1, symbols)) if t.has("R") else w.R,
        S=np.array(t.matrix("S", 3, symbols)) if t.has("S") else w.S,
        hold_position_weight=t.number("hold_position_weight", w.hold_position_weight, positive=True),
    )
    config = ControllerConfig(
        weights=weights,
        sdre_position_weight=t.number("sdre_position_weight", base.sdre_position_weight, positive=True),
        pid=tuple(t.numbers("pid", list(base.pid), length=3)),  # type: ignore[arg-type]
        sdc_v_min=t.number("sdc_v_min", base.sdc_v_min, positive=True),
        arrival_tolerance=t.number("arrival_tolerance", base.arrival_tolerance, positive=True),
    )
    t.done()
    return config


def parse_can(t: Table, base: CanConfig) -> CanConfig:
    """The ``[can]`` table; ``[can.options]`` passes further arguments to python-can."""
    bus = t.string("bus", base.bus)
    try:
        parse_bus_spec(bus)
    except ValueError as exc:
        raise t.error(t.key_name("bus"), str(exc)) from None
    options_t = t.table("options")
    options = tuple(sorted((k, options_t.raw(k)) for k in options_t.data)) if options_t.data else base.options
    config = CanConfig(
        bus=bus,
        options=options,
        node_id=t.integer("node_id", base.node_id),
        command_base_id=t.integer("command_base_id", base.command_base_id),
        status_base_id=t.integer("status_base_id", base.status_base_id),
        status_period=t.number("status_period", base.status_period, positive=True),
        watchdog_timeout=t.number("watchdog_timeout", base.watchdog_timeout, positive=True),
        status_timeout=t.number("status_timeout", base.status_timeout, positive=True),
        bitrate=t.integer("bitrate", base.bitrate, minimum=1),
    )
    t.done()
    for key, can_id in (("command_base_id", config.command_id), ("status_base_id", config.status_id)):
        if can_id > 0x7FF:
            raise t.error(t.key_name(key), f"ID {can_id:#x} (base + node_id) exceeds 11 bits")
    if config.command_id == config.status_id:
        raise t.error(t.key_name("status_base_id"), "command and status frames need different IDs")
    return config


def parse_safety(t: Table, base: SafetyConfig) -> SafetyConfig:
    """The ``[safety]`` table (see :mod:`hil.safety`)."""
    config = SafetyConfig(
        dropout_periods=t.integer("dropout_periods", base.dropout_periods, minimum=1),
        spike_gate=t.number("spike_gate", base.spike_gate, positive=True),
        implausible_periods=t.integer("implausible_periods", base.implausible_periods, minimum=1),
        stall_time=t.number("stall_time", base.stall_time, positive=True),
        stall_voltage_fraction=t.number("stall_voltage_fraction", base.stall_voltage_fraction, positive=True),
        stall_motion=t.number("stall_motion", base.stall_motion, positive=True),
        soft_margin=t.number("soft_margin", base.soft_margin, nonnegative=True),
        on_sensor_loss=t.string("on_sensor_loss", base.on_sensor_loss, ("brake", "retreat")),
        retreat_position=(
            t.number("retreat_position") if t.has("retreat_position") else base.retreat_position
        ),
        retreat_tf=t.number("retreat_tf", base.retreat_tf, positive=True),
    )
    t.done()
    if config.on_sensor_loss == "retreat" and config.retreat_position is None:
        raise t.error(t.key_name("retreat_position"), 'is required with on_sensor_loss = "retreat"')
    return config


def _check_design(bench: Bench, top: Table) -> None:
    """Design-time checks of (12) and of the weights, reported against the file."""
    from drivers.plant import linear_matrices

    A1, B = linear_matrices(bench.plant)
    w = bench.controller.weights
    try:
        check_controllable(A1, B)
        check_weights(w.Q, w.R, w.S)
        input_gain_matrix(B, w.R)
    except DesignError as exc:
        raise top.error("controller", str(exc)) from None


def _builtin_bench() -> Bench:
    p = PlantParams()
    return Bench(
        source="(built-in)",
        plant=p,
        limits=Limits(),
        sensor=SensorConfig(),
        loop=LoopConfig(),
        estimator=EstimatorConfig(),
        controller=ControllerConfig(
            weights=Weights(
                Q=np.diag([0.0, p.beta, p.R]),
                R=np.array([[1.0 / p.R]]),
                S=np.diag([1e9, 1e7, 0.0]),
            )
        ),
    )


# ------------------------------------------------------------------------------ scenarios


def scenario_dir() -> Path:
    return Path(str(resources.files("scenarios")))


def scenario_names() -> list[str]:
    return sorted(p.stem for p in scenario_dir().glob("*.toml"))


def resolve_scenario(name_or_path: str) -> Path:
    """A scenario by packaged name (``paper-tf2``) or by file path."""
    return resolve_packaged(name_or_path, scenario_dir(), "scenario")


def load_scenario(name_or_path: str, bench: Bench) -> Scenario:
    """Parse a scenario, applying its bench overrides (``[plant]``, ``[limits]``, ...)."""
    path = resolve_scenario(name_or_path)
    top = Table(load_toml(path), path)
    return parse_scenario(top, path.stem, bench)


def parse_scenario(top: Table, name: str, bench: Bench) -> Scenario:
    description = top.string("description", "")
    raw_notes = top.raw("notes", [])
    if not isinstance(raw_notes, list) or not all(isinstance(n, str) for n in raw_notes):
        raise top.error("notes", "must be a list of strings")
    notes = tuple(raw_notes)
    overrides = {k: top.data[k] for k in BENCH_TABLES if k in top.data}
    sub = Table(overrides, top.file)
    scenario_bench = parse_bench(sub, bench) if overrides else bench
    for k in overrides:
        top.raw(k)
    duration = top.number("duration", positive=True)
    x0 = top.numbers("initial_state", [0.0, 0.0, 0.0], length=3)
    lim = scenario_bench.limits
    if not lim.stroke_min <= x0[0] <= lim.stroke_max:
        raise top.error("initial_state", f"position {x0[0]:g} m is outside the stroke")

    moves = [_parse_move(m, lim) for m in top.tables("moves")]
    if top.has("passing_car"):
        moves.extend(_passing_car_moves(top.table("passing_car"), lim))
    moves.sort(key=lambda m: m.t_start)

    open_loop: list[tuple[float, float]] = []
    if top.has("open_loop"):
        ol = top.table("open_loop")
        if ol.has("voltage"):
            open_loop.append((0.0, ol.number("voltage")))
        steps = ol.raw("steps", [])
        if not isinstance(steps, list):
            raise ol.error("open_loop.steps", "must be a list of [t, u] pairs (s, V)")
        for n, step in enumerate(steps):
            if not (isinstance(step, list) and len(step) == 2):
                raise ol.error(f"open_loop.steps[{n}]", "must be [t, u] (s, V)")
            t_step, u_step = (ol._to_number(f"open_loop.steps[{n}]", v, None) for v in step)
            open_loop.append((t_step, u_step))
        ol.done()
        if not open_loop:
            raise ol.error("open_loop", "needs voltage = ... or steps = [[t, u], ...]")
        if moves:
            raise top.error("open_loop", "a scenario is open loop or has moves, not both")
    elif not moves:
        raise top.error("moves", "a scenario needs [[moves]], [passing_car] or [open_loop]")
    faults = parse_faults(top.tables("faults"))
    criteria = _parse_criteria(top.table("criteria"))
    top.done()
    return Scenario(
        name=name,
        description=description,
        duration=duration,
        initial_state=(x0[0], x0[1], x0[2]),
        moves=tuple(moves),
        open_loop=tuple(sorted(open_loop)),
        bench=scenario_bench,
        notes=notes,
        faults=faults,
        criteria=criteria,
    )


def _parse_criteria(t: Table) -> Criteria:
    positions = []
    for p in t.tables("positions"):
        positions.append(
            PositionCheck(
                p.number("t", nonnegative=True), p.number("target"), p.number("tolerance", positive=True)
            )
        )
        p.done()
    detected = t.raw("fault_detected", None)
    if detected is not None and not isinstance(detected, str):
        raise t.error(t.key_name("fault_detected"), 'must be a fault kind or "any"')
    criteria = Criteria(
        final_error_max=t.number("final_error_max", positive=True) if t.has("final_error_max") else None,
        peak_current_max=t.number("peak_current_max", positive=True) if t.has("peak_current_max") else None,
        peak_voltage_max=t.number("peak_voltage_max", positive=True) if t.has("peak_voltage_max") else None,
        no_overrun=t.boolean("no_overrun", False),
        fault_detected=detected,
        fault_detected_within=(
            t.number("fault_detected_within", positive=True) if t.has("fault_detected_within") else None
        ),
        no_fault=t.boolean("no_fault", False),
        safe_state=t.boolean("safe_state", False),
        positions=tuple(positions),
    )
    t.done()
    return criteria


def _parse_move(t: Table, lim: Limits) -> Move:
    move = Move(
        t_start=t.number("t", 0.0, nonnegative=True),
        target=t.number("target"),
        tf=t.number("tf", positive=True),
    )
    t.done()
    _check_target(t, "target", move.target, lim)
    return move


def _check_target(t: Table, key: str, target: float, lim: Limits) -> None:
    if not lim.stroke_min < target < lim.stroke_max:
        raise t.error(
            t.key_name(key),
            f"target {target:g} m is outside the stroke ({lim.stroke_min:g}, {lim.stroke_max:g})",
        )


def _passing_car_moves(t: Table, lim: Limits) -> list[Move]:
    """Retract before an approaching car reaches the spreader, spread again once it passed.

    ``t_f = distance / speed``: the car is ``car_distance`` (m) away at ``t_detect`` (s) and
    closes at ``car_speed`` (m/s). A ``[[passing_car.speed_updates]]`` entry (``t``,
    ``car_speed``) re-plans the retract with the remaining distance at the new speed.
    """
    spread = t.number("spread_position")
    retract = t.number("retract_position")
    t0 = t.number("t_detect", 0.0, nonnegative=True)
    distance = t.number("car_distance", positive=True)
    speed = t.number("car_speed", positive=True)
    car_length = t.number("car_length", 5.0, positive=True)
    return_tf = t.number("return_tf", 2.0, positive=True)
    for key, value in (("spread_position", spread), ("retract_position", retract)):
        _check_target(t, key, value, lim)
    moves = [Move(t0, retract, distance / speed)]
    arrival = t0 + distance / speed
    for n, upd in enumerate(t.tables("speed_updates")):
        tu = upd.number("t", nonnegative=True)
        new_speed = upd.number("car_speed", positive=True)
        upd.done()
        remaining = distance - speed * (tu - t0)
        if not t0 < tu < arrival or remaining <= 0:
            raise upd.error(f"passing_car.speed_updates[{n}].t", "must fall while the car approaches")
        t0, distance, speed = tu, remaining, new_speed
        arrival = tu + remaining / new_speed
        moves.append(Move(tu, retract, remaining / new_speed))
    t.done()
    moves.append(Move(arrival + car_length / speed, spread, return_tf))
    return moves

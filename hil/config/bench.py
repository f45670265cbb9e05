"""Bench files (``bench.toml``): the tables of :data:`~hil.config.schema.BENCH_TABLES`."""

from __future__ import annotations

import dataclasses
import difflib
import functools
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import CommandInterface
from drivers.can_config import CanConfig
from drivers.cia402_config import PACKAGED_EDS, Cia402Config, eds_path
from drivers.current_loop import DriveConfig, current_limits, current_model
from drivers.map_files import MapError, inline_map_name, map_names, resolve_map
from drivers.plant import Limits, PlantParams
from drivers.simulated import SensorConfig
from hil.config.schema import (
    BENCH_TABLES,
    Bench,
    ControllerConfig,
    DutConfig,
    EstimatorConfig,
    LoopConfig,
    SafetyConfig,
    SimulationConfig,
    StationConfig,
    paper_controller,
)
from hil.config.toml import ConfigError, load_toml, validate


def default_bench_path() -> Path:
    """``bench.toml`` of the current folder, else the packaged default."""
    local = Path("bench.toml")
    if local.is_file():
        return local
    packaged = Path(str(resources.files("hil").joinpath("default_bench.toml")))
    if packaged.is_file():
        return packaged
    return Path(__file__).resolve().parents[2] / "bench.toml"  # an editable install


LOCAL_BENCH = "./bench.toml of the current folder (no --bench given)"


def bench_origin(given: Path | None) -> str:
    """How :func:`load_bench` chooses its file: ``--bench``, a ``./bench.toml`` found in the
    current folder (said out loud: a stray one changes every run), or the packaged default."""
    if given is not None:
        return "--bench"
    return LOCAL_BENCH if default_bench_path() == Path("bench.toml") else "the packaged default"


def load_bench(path: Path | None = None) -> Bench:
    """Parse and validate a bench file (default: :func:`default_bench_path`).

    Raises
    ------
    ConfigError
        One line naming the file and the key.
    """
    path = path or default_bench_path()
    document = load_toml(path)
    if not document:
        # An empty file would silently run on the built-in defaults, whatever the user meant.
        raise ConfigError(f"{path}: the bench file is empty; leave out --bench for the packaged default")
    return parse_bench(document, path)


def builtin_bench() -> Bench:
    """Table 1 of the paper with the defaults of every table, as if from an empty file."""
    p = PlantParams()
    return Bench(
        source="(built-in)",
        plant=p,
        limits=Limits(),
        sensor=SensorConfig(),
        loop=LoopConfig(),
        estimator=EstimatorConfig(),
        controller=paper_controller(p),
    )


def check_tables(document: dict[str, Any], file: Path | str, allowed: tuple[str, ...]) -> None:
    """Refuse a top-level key that is not in ``allowed`` (a misspelt ``[safty]`` would run on
    the defaults), with a did-you-mean."""
    for key in document:
        if key not in allowed:
            close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.5)
            hint = f"; did you mean {close[0]!r}?" if close else f" (known: {', '.join(allowed)})"
            raise ConfigError(f"{file}: {key}: unknown table or key{hint}")


def check_safety(safety: SafetyConfig, limits: Limits, file: Path | str) -> None:
    """Every position the supervisor may command lies inside the stroke, and the soft margins
    leave room to move.

    Raises
    ------
    ConfigError
        One line naming the key.
    """
    lo, hi = limits.stroke_min, limits.stroke_max
    if 2 * safety.soft_margin >= hi - lo:
        raise ConfigError(
            f"{file}: safety.soft_margin: {safety.soft_margin:g} m on each side leaves no stroke "
            f"(limits {lo:g} to {hi:g} m)"
        )
    r = safety.retreat_position
    if r is not None and not lo < r < hi:
        raise ConfigError(
            f"{file}: safety.retreat_position: {r:g} m is outside the stroke ({lo:g}, {hi:g}) m"
        )


def _with_map(can: CanConfig, given: bool, file: Path | str) -> CanConfig:
    """``[can]`` with its signal map resolved (a map file beside the bench file) and checked,
    before any bus is opened. A packaged map is not read here: the tests check each, and
    reading one (cantools, python-can) would cost a simulated run half a second.

    Raises
    ------
    ConfigError
        The map or its DBC cannot be used.
    """
    beside = Path(str(file)).parent if given else None
    name = can.map
    try:
        if isinstance(name, dict):  # an inline [can.map] table
            name = inline_map_name(name, beside or Path.cwd())
        path = resolve_map(name, beside)
        if name not in map_names():
            from drivers.signal_map import load_signal_map

            load_signal_map(path)
    except MapError as exc:
        raise ConfigError(f"{file}: can.map: {exc}") from None
    if isinstance(path, Path) and name not in map_names():
        name = str(path.resolve())
    return dataclasses.replace(can, map=name)


def parse_bench(document: dict[str, Any], file: Path | str, base: Bench | None = None) -> Bench:
    """The bench tables of ``document`` over ``base`` (a scenario overrides only some keys).

    Parameters
    ----------
    document : dict
        Parsed TOML with only bench tables (:data:`BENCH_TABLES`).
    file : Path or str
        Where it came from, for messages and ``Bench.source``.
    base : Bench, optional
        The bench whose values the document's keys override (default: the built-in one).

    Raises
    ------
    ConfigError
        One line naming the file and the key.
    """
    check_tables(document, file, BENCH_TABLES)
    base_doc = (base or builtin_bench()).document()
    merged: dict[str, dict[str, Any]] = {}
    for table in BENCH_TABLES:
        given = document.get(table, {})
        if not isinstance(given, dict):
            raise ConfigError(f"{file}: {table}: must be a table")
        merged[table] = {**base_doc[table], **given}
    plant = validate(PlantParams, merged["plant"], file, "plant")
    symbols = {n: getattr(plant, n) for n in PlantParams.names()}
    simulation = validate(SimulationConfig, merged["simulation"], file, "simulation")
    true_plant = (
        validate(PlantParams, {**merged["plant"], **simulation.plant}, file, "simulation.plant")
        if simulation.plant
        else None
    )
    limits = validate(Limits, merged["limits"], file, "limits")
    safety = validate(SafetyConfig, merged["safety"], file, "safety")
    check_safety(safety, limits, file)
    can = _with_map(validate(CanConfig, merged["can"], file, "can"), "can" in document, file)
    return Bench(
        source=str(file),
        plant=plant,
        limits=limits,
        sensor=validate(SensorConfig, merged["sensor"], file, "sensor"),
        loop=validate(LoopConfig, merged["loop"], file, "loop"),
        estimator=validate(EstimatorConfig, merged["estimator"], file, "estimator"),
        controller=validate(ControllerConfig, merged["controller"], file, "controller", {"symbols": symbols}),
        can=can,
        safety=safety,
        substeps=simulation.substeps,
        true_plant=true_plant,
        drive=validate(DriveConfig, merged["drive"], file, "drive"),
        cia402=_with_eds(validate(Cia402Config, merged["cia402"], file, "cia402"), document, can, file),
        dut=validate(DutConfig, merged["dut"], file, "dut"),
        station=validate(StationConfig, merged["station"], file, "station"),
    )


def _with_eds(
    config: Cia402Config, document: dict[str, Any], can: CanConfig, file: Path | str
) -> Cia402Config:
    """``[cia402]`` with its EDS found (a file beside the bench file) and read, before any bus
    is opened.

    Raises
    ------
    ConfigError
        The EDS cannot be read or is not a drive the bench can map.
    """
    if "eds" not in document.get("cia402", {}):
        return config  # the packaged EDS, or one a bench below this scenario checked
    beside = Path(str(file)).parent
    path = eds_path(config.eds, beside)
    try:
        stat = path.stat()
        _check_eds(str(path), min(can.node_id, 127), stat.st_mtime_ns, stat.st_size)
    except (OSError, ValueError) as exc:
        why = exc if isinstance(exc, ValueError) else f"{path}: no such EDS or DCF file"
        raise ConfigError(f"{file}: cia402.eds: {why}") from None
    name = config.eds if config.eds in PACKAGED_EDS else str(path.resolve())
    return dataclasses.replace(config, eds=name)


@functools.lru_cache(maxsize=32)
def _check_eds(path: str, node_id: int, mtime_ns: int, size: int) -> None:
    """An EDS read and checked once per file version in a process: a sweep's points each
    carry the bench's EDS, and canopen reads one in 5 ms (1,000 points: 5 s)."""
    from drivers.cia402 import load_eds  # (canopen: only for a drive's own EDS)

    load_eds(Path(path), node_id)


def model_bench(bench: Bench, interface: CommandInterface) -> Bench:
    """The bench as the controller, estimator and supervisor see a drive of ``interface``.

    For the voltage interface it is ``bench``. A drive that closes its own current loop is the
    mechanics with the current loop as a lag, and its current limit in place of the supply
    (:func:`~drivers.current_loop.current_model`); the simulated actuator behind it stays
    ``bench``'s.
    """
    if interface is CommandInterface.VOLTAGE:
        return bench
    c = bench.controller
    weight = c.current_R if c.current_R is not None else np.array([[bench.plant.R]])
    return bench.replace(
        plant=current_model(bench.plant, bench.drive),
        limits=current_limits(bench.limits, bench.drive),
        controller=dataclasses.replace(c, R=weight),
        true_plant=None,
        drive=dataclasses.replace(bench.drive, interface=interface.value),
    )

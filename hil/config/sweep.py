"""Sweep files: a base scenario, the axes to vary, and every point of the sweep, checked.

A sweep file (``scenarios/sweeps/*.toml``)::

    scenario = "paper-tf2"          # packaged name or path; bench = "..." optional
    samples = 100                   # draws of the [random] axes per grid point (default 1)
    seed = 1                        # the draws' seed: the same seed, the same sweep
    controller = "fast-sdre"        # default: the scenario's, else fast-sdre; estimator: kf; both may be axes
    analysis = false                # per-move bound and fastest t_f (slow; the map needs it)

    [set]                           # fixed overrides
    duration = 7.0
    [grid]                          # a run for every combination
    "limits.supply_voltage" = [24.0, 48.0, 100.0]
    "moves.tf" = {start = 0.5, stop = 6.0, num = 12}
    "controller.name" = ["fast-sdre", "lqr"]
    [random]                        # drawn per sample
    "plant.M" = {normal = [0.25, 0.025]}
    "plant.Fc" = {uniform = [0.004, 0.006]}
    "sensor.seed" = {integers = [1, 1000000]}
    [criteria]                      # replaces the scenario's pass/fail criteria
    final_error_max = 0.5e-3

Keys: ``TABLE.KEY`` of any bench table (``plant.M``, ``limits.supply_voltage``); ``moves.tf``,
``moves.target`` (every move of the scenario); ``duration``; ``controller.name`` and
``estimator.name`` (registry names). Every point is parsed through the scenario and bench
schema before anything runs, so a value the schema refuses is one line naming the sweep file.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import Field

from drivers.units import FORBID_EXTRA, FieldError, count
from hil.config.assessments import split_criteria
from hil.config.bench import load_bench, parse_bench
from hil.config.packaged import sweep_dir
from hil.config.scenario import DEFAULT_CONTROLLER, load_scenario, parse_scenario, scenario_document
from hil.config.schema import BENCH_TABLES, Criteria, Real, Scenario
from hil.config.toml import ConfigError, load_toml, resolve_packaged, validate

OPTION_KEYS = ("controller.name", "estimator.name")
MOVE_KEYS = ("moves.tf", "moves.target")
#: The most points a sweep may have: each is parsed and held in memory before anything runs
#: (a few kB each), and 100,000 runs take hours here.
MAX_POINTS = 100_000


@dataclass(frozen=True, slots=True)
class Range:
    """``{start, stop, num}``: ``num`` evenly spaced values, both ends included."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    start: Real
    stop: Real
    num: Annotated[int, count(ge=1, le=MAX_POINTS)]

    def values(self) -> list[float]:
        return np.linspace(self.start, self.stop, self.num).tolist()


@dataclass(frozen=True, slots=True)
class Draw:
    """One of ``{normal = [mean, std]}``, ``{uniform = [low, high]}``, ``{integers = [low, high]}``
    (``high`` included)."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    normal: tuple[Real, Real] | None = None
    uniform: tuple[Real, Real] | None = None
    integers: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        given = [k for k in ("normal", "uniform", "integers") if getattr(self, k) is not None]
        if len(given) != 1:
            raise FieldError("normal", "give one of normal, uniform or integers")
        if self.normal is not None and not self.normal[1] > 0:
            raise FieldError("normal", "needs [mean, std] with std > 0")
        for key in ("uniform", "integers"):
            pair = getattr(self, key)
            if pair is not None and not pair[0] < pair[1]:
                raise FieldError(key, "needs [low, high] with low < high")
        if self.integers is not None and not -(2**63) <= self.integers[0] < self.integers[1] < 2**63 - 1:
            # (numpy draws them as int64: beyond it, "high is out of bounds for int64")
            raise FieldError("integers", f"low and high must lie within int64 ({-(2**63)} to {2**63 - 2})")

    def draw(self, rng: np.random.Generator, n: int) -> list[Any]:
        if self.normal is not None:
            return rng.normal(self.normal[0], self.normal[1], n).tolist()
        if self.uniform is not None:
            return rng.uniform(self.uniform[0], self.uniform[1], n).tolist()
        assert self.integers is not None
        return rng.integers(self.integers[0], self.integers[1], n, endpoint=True).tolist()


@dataclass(frozen=True, slots=True)
class _SweepFile:
    __pydantic_config__: ClassVar = FORBID_EXTRA

    scenario: Annotated[str, Field(strict=True)]
    bench: Annotated[str, Field(strict=True)] | None = None
    description: Annotated[str, Field(strict=True)] = ""
    samples: Annotated[int, count(ge=1, le=MAX_POINTS)] = 1
    seed: Annotated[int, count()] = 0
    controller: Annotated[str, Field(strict=True)] | None = None
    estimator: Annotated[str, Field(strict=True)] = "kf"
    analysis: Annotated[bool, Field(strict=True)] = False
    set: dict[str, Any] = field(default_factory=dict)
    grid: dict[str, list[Any] | Range] = field(default_factory=dict)
    random: dict[str, Draw] = field(default_factory=dict)
    # As a scenario's [criteria]: plain values or inline tables {limit, marginal_high, ...}.
    criteria: dict[str, Any] | None = None


@dataclass(frozen=True)
class Point:
    """One run of a sweep: its index, the values of its axes, and what it runs."""

    index: int
    values: dict[str, Any]
    scenario: Scenario
    controller: str
    estimator: str


@dataclass(frozen=True)
class Sweep:
    """A parsed sweep: its file, axes and every point; ``digest`` identifies what it runs
    (the file's settings, the base scenario and bench as resolved), for ``--resume``."""

    name: str
    source: str
    description: str
    axes: tuple[str, ...]
    grid_axes: tuple[str, ...]
    points: tuple[Point, ...]
    analysis: bool
    seed: int
    samples: int
    digest: str = ""


def load_sweep(name_or_path: str, samples: int | None = None) -> Sweep:
    """Parse a sweep file and every one of its points (``samples`` overrides the file's).

    Raises
    ------
    ConfigError
        One line naming the sweep file and the key (a value the schema refuses names the point).
    """
    path = resolve_packaged(name_or_path, sweep_dir(), "sweep")
    spec = validate(_SweepFile, load_toml(path), path)
    if spec.criteria is not None:  # (checked as a scenario's; each point's scenario takes the table)
        plain, _ = split_criteria(spec.criteria, path)
        validate(Criteria, plain, path, "criteria")
    n_samples = samples if samples is not None else spec.samples
    base_bench = load_bench(_beside(path, spec.bench) if spec.bench else None)
    name = str(_beside(path, spec.scenario)) if spec.scenario.endswith(".toml") else spec.scenario
    try:
        base = load_scenario(name, base_bench)
    except ConfigError as exc:
        raise ConfigError(f"{path}: scenario: {exc}") from None
    tables = (("set", spec.set), ("grid", spec.grid), ("random", spec.random))
    for n, (table, keys) in enumerate(tables):
        for key in keys:
            _check_key(path, table, key)
            for other, other_keys in tables[n + 1 :]:
                if key in other_keys:
                    raise ConfigError(f"{path}: {other}.{key}: also in [{table}]; a key is set in one table")
    sizes = {k: (v.num if isinstance(v, Range) else len(v)) for k, v in spec.grid.items()}
    for key, size in sizes.items():
        if not size:
            raise ConfigError(f"{path}: grid.{key}: needs at least one value")
    n_points = math.prod(sizes.values()) * n_samples
    if n_points > MAX_POINTS:
        raise ConfigError(
            f"{path}: {n_points:,} points ({' x '.join(map(str, [*sizes.values(), n_samples]))} samples), "
            f"more than {MAX_POINTS:,}; split the sweep"
        )
    grid_values = {k: (v.values() if isinstance(v, Range) else list(v)) for k, v in spec.grid.items()}
    rng = np.random.default_rng(spec.seed)
    draws = {k: d.draw(rng, n_samples) for k, d in spec.random.items()}
    bench_doc = base.bench.document()
    scen_doc = scenario_document(base)
    if spec.criteria is not None:
        scen_doc["criteria"] = dict(spec.criteria)
    points = []
    combos = list(itertools.product(*grid_values.values())) if grid_values else [()]
    for g, combo in enumerate(combos):
        for s in range(n_samples):
            values = {**spec.set, **dict(zip(grid_values, combo, strict=True))}
            values.update({k: v[s] for k, v in draws.items()})
            index = g * n_samples + s
            points.append(_point(path, index, values, bench_doc, scen_doc, base.name, spec))
    settings = {
        **{k: v for k, v in dataclasses.asdict(spec).items() if k not in ("scenario", "bench")},
        "samples": n_samples,
        "base": {"scenario": scen_doc, "bench": bench_doc},
    }
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True, default=repr).encode()).hexdigest()
    return Sweep(
        name=path.stem,
        source=str(path),
        description=spec.description,
        axes=(*spec.grid, *spec.random),
        grid_axes=tuple(spec.grid),
        points=tuple(points),
        analysis=spec.analysis,
        seed=spec.seed,
        samples=n_samples,
        digest=digest,
    )


def _beside(sweep: Path, name: str) -> Path:
    candidate = sweep.parent / name
    return candidate if candidate.exists() else Path(name)


def _check_key(path: Path, table: str, key: str) -> None:
    head, _, rest = key.partition(".")
    if key == "duration" or key in OPTION_KEYS or key in MOVE_KEYS:
        return
    if head in BENCH_TABLES and rest:
        return  # the schema checks the key itself, on the first point
    known = ", ".join(("duration", *OPTION_KEYS, *MOVE_KEYS, *(f"{t}.KEY" for t in BENCH_TABLES)))
    raise ConfigError(f"{path}: {table}.{key}: not a sweep key (known: {known})")


def _point(
    path: Path,
    index: int,
    values: dict[str, Any],
    bench_doc: dict[str, Any],
    scen_doc: dict[str, Any],
    name: str,
    spec: _SweepFile,
) -> Point:
    bench = copy.deepcopy(bench_doc)
    scen = copy.deepcopy(scen_doc)
    controller, estimator = spec.controller, spec.estimator
    for key, value in values.items():
        if key == "controller.name":
            controller = value
        elif key == "estimator.name":
            estimator = value
        elif key == "duration":
            scen["duration"] = value
        elif key in MOVE_KEYS:
            for move in scen.get("moves", []):
                move[key.split(".")[1]] = value
        else:
            table, *parents, last = key.split(".")
            node = bench[table]
            for part in parents:  # simulation.plant.M
                node = node.setdefault(part, {})
            node[last] = value
    where = f"{path} (point {index}: {', '.join(f'{k} = {v!r}' for k, v in values.items())})"
    scenario = parse_scenario(scen, Path(where), parse_bench(bench, where), name=name)
    if controller is None:  # (as hil run: the scenario's own, else the default)
        controller = scenario.default_controller or DEFAULT_CONTROLLER
    for kind, chosen in (("controller", controller), ("estimator", estimator)):
        if not isinstance(chosen, str):
            raise ConfigError(f"{where}: {kind}.name: must be a registry name (a string)")
    return Point(index, values, scenario, str(controller), str(estimator))

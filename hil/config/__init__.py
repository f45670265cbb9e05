"""Configuration, parsed once at the edge: bench files, scenario files, their schema.

The lowest layer of ``hil``: it imports only ``drivers`` (whose dataclasses are the tables
``[plant]``, ``[limits]``, ``[sensor]`` and ``[can]``). Everything above receives the frozen
dataclasses of :mod:`hil.config.schema`, never dicts.

The names below are imported when first used (PEP 562): ``from hil.config.toml import
ConfigError`` then does not parse the schema's dataclasses, which a process that only reports
errors or writes a recording does not need.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from hil.config.bench import bench_origin, default_bench_path, load_bench, model_bench, parse_bench
    from hil.config.faults import FAULT_KINDS, parse_faults
    from hil.config.packaged import resolve_scenario, scenario_dir, scenario_names
    from hil.config.scenario import SCENARIO_KINDS, load_scenario, parse_scenario
    from hil.config.schema import (
        BENCH_TABLES,
        Bench,
        ControllerConfig,
        Criteria,
        EstimatorConfig,
        FaultEvent,
        LoopConfig,
        Move,
        PositionCheck,
        SafetyConfig,
        Scenario,
        Weights,
    )
    from hil.config.toml import ConfigError, load_toml

#: Where each name is defined.
_WHERE = {
    "BENCH_TABLES": "hil.config.schema",
    "FAULT_KINDS": "hil.config.faults",
    "SCENARIO_KINDS": "hil.config.scenario",
    "Bench": "hil.config.schema",
    "ConfigError": "hil.config.toml",
    "ControllerConfig": "hil.config.schema",
    "Criteria": "hil.config.schema",
    "EstimatorConfig": "hil.config.schema",
    "FaultEvent": "hil.config.schema",
    "LoopConfig": "hil.config.schema",
    "Move": "hil.config.schema",
    "PositionCheck": "hil.config.schema",
    "SafetyConfig": "hil.config.schema",
    "Scenario": "hil.config.schema",
    "Weights": "hil.config.schema",
    "bench_origin": "hil.config.bench",
    "default_bench_path": "hil.config.bench",
    "load_bench": "hil.config.bench",
    "load_scenario": "hil.config.scenario",
    "load_toml": "hil.config.toml",
    "model_bench": "hil.config.bench",
    "parse_bench": "hil.config.bench",
    "parse_faults": "hil.config.faults",
    "parse_scenario": "hil.config.scenario",
    "resolve_scenario": "hil.config.packaged",
    "scenario_dir": "hil.config.packaged",
    "scenario_names": "hil.config.packaged",
}

__all__ = [
    "BENCH_TABLES",
    "FAULT_KINDS",
    "SCENARIO_KINDS",
    "Bench",
    "ConfigError",
    "ControllerConfig",
    "Criteria",
    "EstimatorConfig",
    "FaultEvent",
    "LoopConfig",
    "Move",
    "PositionCheck",
    "SafetyConfig",
    "Scenario",
    "Weights",
    "bench_origin",
    "default_bench_path",
    "load_bench",
    "load_scenario",
    "load_toml",
    "model_bench",
    "parse_bench",
    "parse_faults",
    "parse_scenario",
    "resolve_scenario",
    "scenario_dir",
    "scenario_names",
]


def __getattr__(name: str) -> object:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'hil.config' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})

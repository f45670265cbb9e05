"""Configuration, parsed once at the edge: bench files, scenario files, their schema.

The lowest layer of ``hil``: it imports only ``drivers`` (whose dataclasses are the tables
``[plant]``, ``[limits]``, ``[sensor]`` and ``[can]``). Everything above receives the frozen
dataclasses of :mod:`hil.config.schema`, never dicts.
"""

from hil.config.bench import bench_origin, default_bench_path, load_bench, model_bench, parse_bench
from hil.config.faults import FAULT_KINDS, parse_faults
from hil.config.scenario import (
    SCENARIO_KINDS,
    load_scenario,
    parse_scenario,
    resolve_scenario,
    scenario_dir,
    scenario_names,
)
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

"""``hil list``: the packaged scenarios, and what each registry holds."""

from __future__ import annotations

from typing import Any

import click

from drivers.base import DRIVES
from drivers.registry import Registry
from drivers.signal_map import CHECKSUMS, map_names, maps_dir
from estimators.base import ESTIMATORS
from hil.cli.options import bad_input_exits_2, main
from hil.config import FAULT_KINDS, SCENARIO_KINDS, load_toml, resolve_scenario, scenario_names
from hil.config.assessments import ASSESSMENT_KINDS
from hil.control import CONTROLLERS
from hil.data.readers import READERS
from hil.data.reports import REPORTS

#: What ``hil list KIND`` shows: every pluggable kind's registry.
REGISTRIES: dict[str, Registry[Any]] = {
    "controllers": CONTROLLERS,
    "estimators": ESTIMATORS,
    "drives": DRIVES,
    "faults": FAULT_KINDS,
    "scenario-kinds": SCENARIO_KINDS,
    "data-formats": READERS,
    "checksums": CHECKSUMS,
    "assessments": ASSESSMENT_KINDS,
    "reports": REPORTS,
}


@main.command("list")
@click.argument("kind", type=click.Choice(["scenarios", "sweeps", "maps", *REGISTRIES]), default="scenarios")
@bad_input_exits_2
def list_things(kind: str) -> None:
    """List the packaged scenarios, sweeps or signal maps, or the registered KIND (controllers, ...)."""
    if kind == "scenarios":
        rows = [(n, str(load_toml(resolve_scenario(n)).get("description", ""))) for n in scenario_names()]
    elif kind == "sweeps":
        from hil.config.sweep import sweep_dir

        paths = sorted(sweep_dir().glob("*.toml"))
        rows = [(p.stem, str(load_toml(p).get("description", ""))) for p in paths]
    elif kind == "maps":
        rows = [(n, str(load_toml(maps_dir() / f"{n}.toml").get("description", ""))) for n in map_names()]
    elif kind in ("controllers", "estimators"):  # and the drives' command interfaces each works on
        rows = [(e.name, f"{e.summary}  [{', '.join(e.interfaces)}]") for e in REGISTRIES[kind].entries()]
    else:
        rows = [(e.name, e.summary) for e in REGISTRIES[kind].entries()]
    width = max(len(name) for name, _ in rows)
    for name, summary in rows:
        click.echo(f"{name:<{width}}  {summary}")

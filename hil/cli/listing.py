"""``hil list``: the packaged scenarios, and what each registry holds."""

from __future__ import annotations

import click

from drivers.map_files import map_names, maps_dir
from drivers.registry import registry_at
from hil.cli.options import bad_input_exits_2, main

#: What ``hil list KIND`` shows: every pluggable kind's registry (imported when listed).
REGISTRIES = {
    "controllers": "hil.control:CONTROLLERS",
    "estimators": "estimators.base:ESTIMATORS",
    "drives": "drivers.base:DRIVES",
    "faults": "hil.config:FAULT_KINDS",
    "scenario-kinds": "hil.config:SCENARIO_KINDS",
    "data-formats": "hil.data.readers:READERS",
    "checksums": "drivers.signal_map:CHECKSUMS",
    "assessments": "hil.config.assessments:ASSESSMENT_KINDS",
    "reports": "hil.data.reports:REPORTS",
}


@main.command("list")
@click.argument("kind", type=click.Choice(["scenarios", "sweeps", "maps", *REGISTRIES]), default="scenarios")
@bad_input_exits_2
def list_things(kind: str) -> None:
    """List the packaged scenarios, sweeps or signal maps, or the registered KIND (controllers, ...)."""
    from hil.config.packaged import resolve_scenario, scenario_names, sweep_dir
    from hil.config.toml import load_toml

    if kind == "scenarios":
        rows = [(n, str(load_toml(resolve_scenario(n)).get("description", ""))) for n in scenario_names()]
    elif kind == "sweeps":
        paths = sorted(sweep_dir().glob("*.toml"))
        rows = [(p.stem, str(load_toml(p).get("description", ""))) for p in paths]
    elif kind == "maps":
        rows = [(n, str(load_toml(maps_dir() / f"{n}.toml").get("description", ""))) for n in map_names()]
    elif kind in ("controllers", "estimators"):  # and the drives' command interfaces each works on
        rows = [
            (e.name, f"{e.summary}  [{', '.join(e.interfaces)}]")
            for e in registry_at(REGISTRIES[kind]).entries()
        ]
    else:
        rows = [(e.name, e.summary) for e in registry_at(REGISTRIES[kind]).entries()]
    width = max(len(name) for name, _ in rows)
    for name, summary in rows:
        click.echo(f"{name:<{width}}  {summary}")

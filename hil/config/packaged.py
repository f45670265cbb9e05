"""Where the packaged scenarios and sweeps are, by name: what ``hil list`` and a name's
resolution need, without parsing a bench (no schema, no numpy)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from hil.config.toml import resolve_packaged


def scenario_dir() -> Path:
    """Where the packaged scenarios are."""
    return Path(str(resources.files("scenarios")))


def scenario_names() -> list[str]:
    """The packaged scenarios' names."""
    return sorted(p.stem for p in scenario_dir().glob("*.toml"))


def resolve_scenario(name_or_path: str) -> Path:
    """A scenario by packaged name (``paper-tf2``) or by file path."""
    return resolve_packaged(name_or_path, scenario_dir(), "scenario")


def sweep_dir() -> Path:
    """Where the packaged sweeps are."""
    return scenario_dir() / "sweeps"

"""The architecture the folders promise: layers that import only downwards, registries that a
new part joins with one registration, and tests that run against the installed package."""

from __future__ import annotations

import ast
import importlib.metadata
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from helpers import ROOT

import drivers
import estimators
import hil
from drivers.base import DRIVES
from estimators.base import ESTIMATORS
from hil.config import FAULT_KINDS, SCENARIO_KINDS
from hil.config.assessments import ASSESSMENT_KINDS
from hil.control import CONTROLLERS
from hil.data.readers import READERS
from hil.data.reports import REPORTS

#: Layers from the bottom. A module may import its own layer and the ones below, never above.
#: (Registries find their plug-ins by package name at first use, as python-can finds its
#: interfaces: that is not an import of the layer above.)
LAYERS = [
    ("drivers",),
    ("estimators", "hil", "hil.net"),
    ("hil.config",),
    ("hil.control",),
    ("hil.data",),
    ("hil.bench", "hil.ident"),
    ("hil.cli", "hil.__main__", "hil.pytest_plugin"),
]


def layer_of(module: str) -> int | None:
    """The layer of the longest package prefix of ``module`` (``None``: not ours)."""
    matches = [
        (len(prefix), rank)
        for rank, prefixes in enumerate(LAYERS)
        for prefix in prefixes
        if module == prefix or module.startswith(prefix + ".")
    ]
    return max(matches)[1] if matches else None


def modules() -> list[tuple[str, Path]]:
    found = []
    for package in (drivers, estimators, hil):
        base = Path(package.__file__).parent
        for path in sorted(base.rglob("*.py")):
            parts = path.relative_to(base.parent).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found.append((name, path))
    return found


def test_no_module_imports_a_layer_above_it() -> None:
    wrong = []
    for name, path in modules():
        rank = layer_of(name)
        assert rank is not None, f"{name} belongs to no layer"
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module]
            for target in targets:
                other = layer_of(target)
                if other is not None and other > rank:
                    wrong.append(f"{name} imports {target}")
    assert wrong == []


def test_every_registry_is_populated_from_its_package() -> None:
    assert set(CONTROLLERS.names()) == {"fast-sdre", "lqr", "sdre", "pid", "friction-lqr"}
    assert set(ESTIMATORS.names()) == {"kf", "ukf", "none"}
    assert set(DRIVES.names()) == {"sim", "can", "cia402"}
    assert set(SCENARIO_KINDS.names()) == {"moves", "passing_car", "open_loop"}
    assert {".csv", ".mat", ".rrd", ".asc", ".blf", "folder"} <= set(READERS.names())
    assert len(FAULT_KINDS.names()) == 19
    assert set(ASSESSMENT_KINDS.names()) == {"bounds", "trigger_response", "baseline", "settle"}
    assert set(REPORTS.names()) == {"run", "suite", "sweep"}
    for kind in FAULT_KINDS.entries():
        assert kind.factory.category in ("sensor", "timing", "plant", "software"), kind.name
        assert kind.summary


def test_a_misspelt_name_gets_a_did_you_mean() -> None:
    with pytest.raises(KeyError, match="did you mean 'fast-sdre'"):
        CONTROLLERS.get("fast-sdr")


class HoldStill:
    """A controller that commands 0 V: enough to see it run."""

    name = "hold-still"

    def plan(self, move: object, x_hat: np.ndarray) -> None:
        pass

    def command(self, t: float, x_hat: np.ndarray) -> float:
        return 0.0


def test_a_new_controller_is_one_registration_and_the_cli_offers_it(tmp_path: Path) -> None:
    from hil.cli import main

    CONTROLLERS.register("hold-still", "test controller")(lambda *args: HoldStill())
    try:
        r = CliRunner().invoke(
            main, ["run", "paper-tf2", "--controller", "hold-still", "--out", str(tmp_path / "r")]
        )
        metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
        assert metrics["controller"] == "hold-still", r.output
        assert metrics["max_abs_voltage_v"] == 0.0
    finally:
        CONTROLLERS.unregister("hold-still")
    assert "hold-still" not in CONTROLLERS


def test_tests_run_against_the_installed_package() -> None:
    """The checkout is not on the path: ``hil`` is what ``pip install .`` installed (or an
    editable install of this checkout, which is an install too)."""
    direct = importlib.metadata.distribution("hil").read_text("direct_url.json") or "{}"
    editable = json.loads(direct).get("dir_info", {}).get("editable", False)
    location = Path(hil.__file__).resolve().parent
    if not editable:
        assert location != (ROOT / "hil").resolve(), location  # (a venv may sit inside the checkout)
        assert "site-packages" in location.parts, location
        assert (location / "default_bench.toml").is_file()
    assert (location / "py.typed").is_file()
    assert (Path(drivers.__file__).parent / "actuator.dbc").is_file()


def test_every_command_is_listed_where_the_group_finds_it() -> None:
    """The group imports a command's module when the command is asked for: every command the
    CLI's modules define is in ``COMMAND_MODULES``, under the module that defines it."""
    import importlib
    import pkgutil

    import hil.cli
    from hil.cli.options import COMMAND_MODULES, main

    for info in pkgutil.iter_modules(hil.cli.__path__, "hil.cli."):
        if info.name != "hil.cli.__main__":  # (it starts the CLI)
            importlib.import_module(info.name)
    defined = {
        name: command.callback.__module__ for name, command in main.commands.items() if command.callback
    }
    assert defined == COMMAND_MODULES


def test_the_configurations_lazy_names_are_its_exports() -> None:
    """``hil.config`` imports a name where it is first used: every exported name has a module,
    and each module defines it."""
    import importlib

    import hil.config

    assert set(hil.config._WHERE) == set(hil.config.__all__)
    for name, module in hil.config._WHERE.items():
        assert getattr(hil.config, name) is getattr(importlib.import_module(module), name)

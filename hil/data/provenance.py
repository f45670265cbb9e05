"""What made a run: its resolved inputs as TOML, the command line, versions, seeds, sources.

Every output folder the CLI writes starts with ``provenance.json``; it also marks the folder
as one of ours, which ``--force`` may replace (:func:`hil.data.files.claim_folder`).
"""

from __future__ import annotations

import dataclasses
import platform
import shlex
import shutil
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import tomli_w

from hil.data.files import PROVENANCE, claim_folder, write_json, write_text
from hil.version import package_version, source_commit, version_line

if TYPE_CHECKING:  # (``hil --version`` reads this module and should not parse a config)
    from hil.config import Scenario

BENCH_RESOLVED = "bench.resolved.toml"
SCENARIO_RESOLVED = "scenario.resolved.toml"


def command_line() -> str:
    """The command as the user typed it (``hil`` for however the CLI was started)."""
    return shlex.join(["hil", *sys.argv[1:]])


def operator_record(given: str | None = None) -> dict[str, str]:
    """Who ran it: ``--operator``, else ``$HIL_OPERATOR``, else the login name, and which."""
    import getpass
    import os

    if given:
        return {"name": given, "from": "--operator"}
    if os.environ.get("HIL_OPERATOR"):
        return {"name": os.environ["HIL_OPERATOR"], "from": "$HIL_OPERATOR"}
    try:
        return {"name": getpass.getuser(), "from": "login name"}
    except (KeyError, OSError):
        return {"name": "", "from": "unknown"}


def records(bench: Any, operator: str | None = None) -> dict[str, Any]:
    """The device-under-test, station and operator records of a bench, as reports show them."""
    return {
        "dut": dataclasses.asdict(bench.dut),
        "station": dataclasses.asdict(bench.station),
        "operator": operator_record(operator),
    }


def provenance(
    scenario: Scenario | None,
    bench_origin: str,
    bench_file: str = "",
    operator: str | None = None,
    **details: Any,
) -> dict[str, Any]:
    """What made this output: command, versions, time, the bench file and how it was chosen,
    the scenario file (which may override bench tables), the DUT, station and operator, plus
    ``details`` (options)."""
    import numpy
    import scipy

    bench = scenario.bench if scenario is not None else None
    info: dict[str, Any] = {
        "command": command_line(),
        "cwd": str(Path.cwd()),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "hil": package_version(),
        "git_commit": source_commit(),
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "host": platform.node(),
    }
    if bench is not None:
        info["bench"] = {"file": _absolute(bench_file or bench.source), "chosen_by": bench_origin}
        info.update(records(bench, operator))
    else:
        info["operator"] = operator_record(operator)
    if scenario is not None:
        info["scenario"] = {"name": scenario.name, "file": _absolute(scenario.source)}
        info["seed"] = bench.sensor.seed if bench is not None else None
        info["files"] = {BENCH_RESOLVED: "the bench as run", SCENARIO_RESOLVED: "the scenario as run"}
    info.update(details)
    return info


def start_folder(
    folder: Path,
    force: bool,
    scenario: Scenario | None,
    bench_origin: str,
    bench_file: str = "",
    **details: Any,
) -> Path:
    """Claim the output folder (:func:`hil.data.files.claim_folder`) and write its
    ``provenance.json`` first: every output folder of hil starts so, or is not left at all.

    Raises
    ------
    ConfigError
        The folder exists (without ``force``), is not ours, or cannot be written.
    """
    claim_folder(folder, force)
    try:
        write_json(folder / PROVENANCE, provenance(scenario, bench_origin, bench_file, **details))
    except BaseException:  # a signal or a full disk while starting it: no half-started folder
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return folder


def write_resolved(folder: Path, scenario: Scenario) -> None:
    """``bench.resolved.toml`` and ``scenario.resolved.toml``: rerun the run with
    ``hil run scenario.resolved.toml --bench bench.resolved.toml``."""
    head = f"# {scenario.name}, resolved by {version_line()}: {command_line()}\n"
    write_text(folder / BENCH_RESOLVED, head + tomli_w.dumps(scenario.bench.document()))
    from hil.config.scenario import scenario_document

    write_text(folder / SCENARIO_RESOLVED, head + tomli_w.dumps(scenario_document(scenario)))


def _absolute(source: str) -> str:
    return str(Path(source).resolve()) if source and not source.startswith("(") else source

"""What made a run: its resolved inputs as TOML, the command line, versions, seeds, sources.

Every output folder the CLI writes starts with ``provenance.json``; it also marks the folder
as one of ours, which ``--force`` may replace (:func:`hil.data.files.claim_folder`).
"""

from __future__ import annotations

import dataclasses
import functools
import platform
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import tomli_w

from hil.config import Scenario
from hil.config.scenario import scenario_document
from hil.data.files import PROVENANCE, claim_folder, write_json, write_text

BENCH_RESOLVED = "bench.resolved.toml"
SCENARIO_RESOLVED = "scenario.resolved.toml"


def package_version() -> str:
    """The installed ``hil`` version."""
    from hil import __version__

    return __version__


@functools.lru_cache(maxsize=1)
def source_commit() -> str | None:
    """The git commit of the checkout ``hil`` runs from (``+dirty`` with local changes), or
    ``None`` for an installed package."""
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists() or shutil.which("git") is None:
        return None

    def git(*args: str) -> str:
        run = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=5)
        run.check_returncode()
        return run.stdout.strip()

    try:
        head = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")


def version_line() -> str:
    """``hil 0.1.0`` and the checkout's commit, if any."""
    commit = source_commit()
    return f"hil {package_version()}" + (f" (git {commit})" if commit else "")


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
    write_text(folder / SCENARIO_RESOLVED, head + tomli_w.dumps(scenario_document(scenario)))


def _absolute(source: str) -> str:
    return str(Path(source).resolve()) if source and not source.startswith("(") else source

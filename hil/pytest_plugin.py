"""pytest as the way to script bench tests: scenario files as test items, and fixtures.

Registered under the ``pytest11`` entry point, so an installed ``hil`` is a pytest plugin:

- **Scenario files are test items.** A TOML file whose name matches the ini option
  ``hil_scenario_files`` (default ``scenario_*.toml *.scenario.toml``) is collected as one
  item; ``--hil-scenarios`` collects every scenario file under the paths given, and
  ``--hil-suite`` the packaged scenarios. An item runs its scenario on the bench
  (``--hil-bench``, ``--hil-drive``, ``--hil-controller``, ...) into a folder of pytest's
  temporary directory (``--hil-keep DIR``: in ``DIR``, kept), passes unless a measurement
  fails, and records the verdict, the requirement IDs, the DUT serial and every measurement
  with ``record_property`` (``--junitxml`` writes them as ``<properties>``). A MARGINAL run
  passes as ``MARGINAL`` on the terminal (``-v``) and in the ``verdict`` property, or fails
  with ``--hil-marginal=fail``; a bad scenario is one line with its file's name.
- **Fixtures.** ``hil_bench`` (the bench, once a session) and ``hil_run(scenario,
  **overrides)``, which runs a scenario (a packaged name or a path) with run options
  (``controller``, ``estimator``, ``drive``, ``bus``, ``realtime``) and overrides of its tables
  or keys (``duration=2.0``, ``limits={"supply_voltage": 48.0}``, ``criteria={...}``) and
  returns a :class:`HilResult`: measurements, metrics, trace and verdict.
- **Markers.** Every scenario item, and every test that uses ``hil_run``, is marked ``hil``;
  a scenario item also ``hil_<drive>`` (``hil_sim``,
  ``hil_cia402``, ...), and ``realtime`` where it runs on the wall clock; ``@pytest.mark.hil(
  drive=..., controller=..., ...)`` on a test sets ``hil_run``'s defaults (and marks it
  ``realtime`` where that runs on the wall clock). ``-k`` and ``-m`` select as usual; a rerun
  (pytest-rerunfailures) runs the scenario again into a new folder.

This module imports only pytest at start-up: the bench is imported when a test needs it.
"""

from __future__ import annotations

import copy
import dataclasses
import fnmatch
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

#: Run options ``hil_run`` and ``@pytest.mark.hil`` take (the rest are scenario overrides).
RUN_OPTIONS = ("controller", "estimator", "drive", "bus", "realtime", "analysis", "record", "mf4")
DEFAULT_FILES = "scenario_*.toml *.scenario.toml"


def pytest_addoption(parser: pytest.Parser) -> None:
    """The ``--hil-*`` options and the ``hil_scenario_files`` ini option."""
    group = parser.getgroup("hil", "hil bench scenarios")
    group.addoption(
        "--hil-bench", default=None, help="hil: the bench file (default: ./bench.toml, else packaged)."
    )
    group.addoption("--hil-drive", default="sim", help="hil: the drive of scenario items (default: sim).")
    group.addoption("--hil-bus", default=None, help="hil: INTERFACE:CHANNEL of a bus drive.")
    group.addoption("--hil-controller", default="", help="hil: the controller (default: the scenario's own).")
    group.addoption("--hil-estimator", default="kf", help="hil: the estimator (default: kf).")
    group.addoption("--hil-realtime", action="store_true", help="hil: run scenario items on the wall clock.")
    group.addoption("--hil-dut-serial", default=None, help="hil: the DUT serial, over [dut] serial.")
    group.addoption("--hil-operator", default=None, help="hil: who runs the tests.")
    group.addoption(
        "--hil-scenarios",
        action="store_true",
        help="hil: collect every scenario .toml under the paths given.",
    )
    group.addoption("--hil-suite", action="store_true", help="hil: collect the packaged scenarios.")
    group.addoption(
        "--hil-keep",
        default=None,
        metavar="DIR",
        help="hil: write the run folders under DIR and keep them (default: pytest's temporary folder).",
    )
    group.addoption(
        "--hil-marginal",
        choices=("pass", "fail"),
        default="pass",
        help="hil: a MARGINAL run passes, shown as MARGINAL (default), or fails.",
    )
    parser.addini(
        "hil_scenario_files", "hil: glob patterns of scenario files to collect", default=DEFAULT_FILES
    )


def pytest_configure(config: pytest.Config) -> None:
    """The markers, and with ``--hil-suite`` the packaged scenarios' folder among the paths."""
    config.addinivalue_line("markers", "hil(**options): a hil bench test; options are hil_run's defaults")
    config.addinivalue_line("markers", "realtime: runs on the wall clock or over a bus")
    for drive in ("sim", "can", "cia402"):
        config.addinivalue_line("markers", f"hil_{drive}: a hil scenario on the {drive} drive")
    if config.getoption("hil_suite"):
        from hil.config import scenario_dir

        config.args.append(str(scenario_dir()))


def _is_scenario_file(path: Path, config: pytest.Config) -> bool:
    if path.suffix != ".toml":
        return False
    patterns = str(config.getini("hil_scenario_files")).split()
    if any(fnmatch.fnmatch(path.name, p) for p in patterns):
        return True
    if not (config.getoption("hil_scenarios") or config.getoption("hil_suite")):
        return False
    if config.getoption("hil_suite"):
        from hil.config import scenario_dir

        if path.parent != scenario_dir() and not config.getoption("hil_scenarios"):
            return False  # the packaged experiments and sweeps are not scenarios
    return _looks_like_a_scenario(path)


def _looks_like_a_scenario(path: Path) -> bool:
    """A TOML file with a ``duration`` and a scenario kind's table (not a bench, sweep or experiment)."""
    import tomllib

    try:
        document = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return True  # a scenario the user named that does not parse: its item says why
    from hil.config import SCENARIO_KINDS

    return "duration" in document and any(k in document for k in SCENARIO_KINDS.names())


def pytest_collect_file(file_path: Path, parent: pytest.Collector) -> pytest.Collector | None:
    """A scenario file (:func:`_is_scenario_file`) as a :class:`ScenarioFile`."""
    if _is_scenario_file(file_path, parent.config):
        return ScenarioFile.from_parent(parent, path=file_path)
    return None


class ScenarioFile(pytest.File):
    """A scenario file: one item, its scenario."""

    def collect(self) -> Iterator[pytest.Item]:
        yield ScenarioItem.from_parent(self, name=self.path.stem)


class ScenarioFailedError(Exception):
    """A scenario item's failed measurements (reported as lines, without a traceback)."""


class ScenarioItem(pytest.Item):
    """One scenario run on the bench of the session's options."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        drive = self.config.getoption("hil_drive")
        self.add_marker("hil")
        self.add_marker(f"hil_{drive.replace('-', '_')}")
        if self.config.getoption("hil_realtime") or _drive_is_realtime(drive):
            self.add_marker("realtime")

    def runtest(self) -> None:
        options = {
            "controller": self.config.getoption("hil_controller"),
            "estimator": self.config.getoption("hil_estimator"),
            "drive": self.config.getoption("hil_drive"),
            "bus": self.config.getoption("hil_bus"),
            "realtime": self.config.getoption("hil_realtime"),
        }
        result = _run(self.config, str(self.path), options, {}, self)
        if not result.passed:
            raise ScenarioFailedError(
                "\n".join(result.failures) or result.metrics.get("end_reason", "failed")
            )

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException], style: Any = None) -> str:
        from hil.cli.options import is_bad_input

        if isinstance(excinfo.value, ScenarioFailedError):
            return str(excinfo.value)
        if is_bad_input(excinfo.value):  # (a bad map, a design that fails: one line, its file)
            return f"{self.path}: {excinfo.value}"
        return str(super().repr_failure(excinfo))

    def reportinfo(self) -> tuple[Path, int, str]:
        return self.path, 0, f"hil scenario {self.name}"


def _drive_is_realtime(drive: str) -> bool:
    from drivers.base import DRIVES

    try:
        return bool(DRIVES.get(drive).realtime)
    except Exception:
        return False  # an unknown drive: the run says so


@dataclasses.dataclass(repr=False)
class HilResult:
    """What ``hil_run`` returns.

    Attributes
    ----------
    folder : Path
        The run folder (``metrics.json``, ``trace.csv``, ...).
    metrics : dict
        ``metrics.json``.
    measurements : dict of str to dict
        Each measurement by name: ``value``, ``unit``, ``low``, ``high``, ``outcome``, ...
    trace : dict of str to ndarray
        ``trace.csv`` by column (SI units).
    """

    folder: Path
    metrics: dict[str, Any]
    measurements: dict[str, dict[str, Any]]
    trace: dict[str, Any]

    @property
    def verdict(self) -> str:
        """PASS, MARGINAL or FAIL."""
        return str(self.metrics.get("verdict", "FAIL"))

    @property
    def passed(self) -> bool:
        return bool(self.metrics.get("passed"))

    @property
    def failures(self) -> list[str]:
        """Each failed measurement as one line."""
        from hil.data.measurements import describe

        return [describe(m) for m in self.measurements.values() if not m["passed"]]

    @property
    def marginal(self) -> list[str]:
        """Each marginal measurement as one line."""
        from hil.data.measurements import MARGINAL, describe

        return [describe(m) for m in self.measurements.values() if m["outcome"] == MARGINAL]

    def __repr__(self) -> str:
        """One line (an assertion on a result shows it: the metrics and the trace were 771
        characters of a JUnit failure)."""
        failed = f", failed: {'; '.join(self.failures)}" if self.failures else ""
        return f"<HilResult {self.verdict} {self.folder}{failed}>"


_BENCHES: dict[str | None, Any] = {}


def _bench(config: pytest.Config) -> Any:
    from hil.config import load_bench

    name = config.getoption("hil_bench")
    if name not in _BENCHES:
        _BENCHES[name] = load_bench(Path(name) if name else None)
    return _BENCHES[name]


def _merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``overrides`` over the scenario document: tables merge key by key, the rest replace."""
    out = copy.deepcopy(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _run(
    config: pytest.Config,
    scenario: str,
    options: dict[str, Any],
    overrides: dict[str, Any],
    node: pytest.Item,
) -> HilResult:
    """Run ``scenario`` with ``options`` and document ``overrides``, record its properties on
    ``node``, and read the run folder back."""
    from hil.bench.runner import RunOptions, run_scenario
    from hil.cli.options import with_dut
    from hil.config import load_toml, parse_scenario, resolve_scenario
    from hil.control import check_design
    from hil.data.report import read_run

    path = resolve_scenario(scenario)
    bench = _bench(config)
    scen = parse_scenario(_merge(load_toml(path), overrides), path, bench)
    scen = with_dut(scen, config.getoption("hil_dut_serial"), None)
    check_design(scen.bench)  # (as hil run does: a design that fails is bad input, before any run)
    folder = _run_folder(config, node, scen.name)
    run_options = RunOptions(
        out=folder,
        bench_file=bench.source,
        operator=config.getoption("hil_operator"),
        **{k: v for k, v in options.items() if v is not None},
    )
    outcome = run_scenario(scen, run_options)
    run = read_run(outcome.out)
    measured = {m["name"]: m for m in outcome.metrics.get("measurements", [])}
    _record(node, outcome.metrics, outcome.out)
    result = HilResult(outcome.out, outcome.metrics, measured, run.trace)
    node.stash.setdefault(_VERDICTS, []).append(result)
    return result


#: The runs of a test, for its report (MARGINAL on the terminal, ``--hil-marginal=fail``).
_VERDICTS = pytest.StashKey[list[HilResult]]()


def _run_folder(config: pytest.Config, node: pytest.Item, scenario: str) -> Path:
    """A new run folder: under ``--hil-keep DIR`` (``DIR/<test>/<scenario>-N``, kept), else in
    pytest's own temporary directory (kept for the last few sessions); a rerun gets a new one."""
    keep = config.getoption("hil_keep")
    if keep is None:
        factory: pytest.TempPathFactory = config._tmp_path_factory  # type: ignore[attr-defined]
        return factory.mktemp(f"hil-{scenario}", numbered=True) / "run"
    import re

    base = Path(keep).expanduser().resolve() / re.sub(r"[^\w.\-\[\]]+", "_", node.name)
    n = 0
    while (base / f"{scenario}-{n}").exists():
        n += 1
    return base / f"{scenario}-{n}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    """A test whose runs were MARGINAL: failed with ``--hil-marginal=fail``."""
    outcome = yield
    report: pytest.TestReport = outcome.get_result()  # type: ignore[attr-defined]
    runs = item.stash.get(_VERDICTS, [])
    marginal = [line for r in runs if r.verdict == "MARGINAL" for line in r.marginal]
    if report.when == "call" and report.passed and marginal:
        if item.config.getoption("hil_marginal") == "fail":
            report.outcome = "failed"
            report.longrepr = "MARGINAL (--hil-marginal=fail):\n" + "\n".join(marginal)
        else:
            report.user_properties.append(("hil_outcome", "MARGINAL"))


def pytest_report_teststatus(report: pytest.TestReport, config: pytest.Config) -> tuple[str, str, str] | None:
    """A passed test whose runs were MARGINAL says so: ``M`` and ``MARGINAL``."""
    if report.when == "call" and report.passed and ("hil_outcome", "MARGINAL") in report.user_properties:
        return "marginal", "M", "MARGINAL"
    return None


def _record(node: pytest.Item, metrics: dict[str, Any], folder: Path) -> None:
    """The run's verdict, requirements, DUT and measurements as the test's properties."""
    from hil.bench.suite import run_properties

    description = (metrics.get("provenance") or {}).get("description", "")
    for name, value in run_properties(metrics, str(metrics.get("verdict", "FAIL")), description):
        node.user_properties.append((name, value))
    node.user_properties.append(("run_folder", str(folder)))


@pytest.fixture(scope="session")
def hil_bench(pytestconfig: pytest.Config) -> Any:
    """The bench (``--hil-bench``, else ``./bench.toml``, else the packaged one)."""
    return _bench(pytestconfig)


@pytest.fixture
def hil_run(request: pytest.FixtureRequest) -> Callable[..., HilResult]:
    """``hil_run(scenario, **overrides)``: run a scenario, return its :class:`HilResult`.

    ``overrides`` are run options (:data:`RUN_OPTIONS`) or keys and tables of the scenario
    (``duration=2.0``, ``limits={"supply_voltage": 48.0}``); the test's ``@pytest.mark.hil``
    gives the options' defaults. The measurements become the test's properties.
    """
    marker = request.node.get_closest_marker("hil")
    defaults = dict(marker.kwargs) if marker else {}

    def run(scenario: str, **overrides: Any) -> HilResult:
        merged = {**defaults, **overrides}
        options = {k: merged.pop(k) for k in RUN_OPTIONS if k in merged}
        return _run(request.config, scenario, options, merged, request.node)

    return run


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """A test marked ``@pytest.mark.hil(drive=..., realtime=...)`` that runs on the wall clock
    is ``realtime`` too (so that ``-m "not realtime"`` leaves it out)."""
    for item in items:
        if "hil_run" in getattr(item, "fixturenames", ()) and item.get_closest_marker("hil") is None:
            item.add_marker("hil")  # (pytest -m hil selects the README's own example)
        marker = item.get_closest_marker("hil")
        if marker is not None and not isinstance(item, ScenarioItem):
            drive = marker.kwargs.get("drive", "sim")
            if marker.kwargs.get("realtime") or _drive_is_realtime(drive):
                item.add_marker("realtime")

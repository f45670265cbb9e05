"""``hil suite``: many scenarios, one run folder each, a summary and JUnit XML for CI systems."""

from __future__ import annotations

import platform
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from hil.bench.runner import RunOptions, run_scenario
from hil.config import Scenario
from hil.data.criteria import describe


@dataclass
class CaseResult:
    scenario: str
    started_utc: str
    passed: bool
    failed: list[str]
    wall_s: float
    out: Path
    error: str | None = None
    interrupted: bool = False  # ended by Ctrl-C or SIGTERM


def run_case(scenario: Scenario, options: RunOptions) -> CaseResult:
    """Run one scenario of a suite; an exception becomes the case's error, not the suite's end."""
    t0 = time.perf_counter()
    started = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime())
    try:
        outcome = run_scenario(scenario, options)
    except Exception as exc:
        return CaseResult(
            scenario.name,
            started,
            False,
            [],
            time.perf_counter() - t0,
            options.out or Path(),
            f"{type(exc).__name__}: {exc}",
        )
    failed = [describe(c) for c in outcome.metrics["criteria"] if not c["passed"]]
    return CaseResult(
        scenario.name,
        started,
        not failed,
        failed,
        time.perf_counter() - t0,
        outcome.out,
        interrupted=outcome.result.reason.startswith("interrupted"),
    )


def junit_xml(results: list[CaseResult], path: Path, suite_name: str = "hil", classname: str = "hil") -> None:
    """One ``testcase`` per scenario; failed criteria as ``failure``, exceptions as ``error``.

    ``classname`` names what ran (``hil.fast-sdre.kf.sim``), so that CI systems tell apart the
    same scenario under two controllers; ``timestamp`` is the first case's start (UTC).
    """
    failures = sum(1 for r in results if not r.passed and r.error is None)
    errors = sum(1 for r in results if r.error is not None)
    root = ET.Element(
        "testsuites", name=suite_name, tests=str(len(results)), failures=str(failures), errors=str(errors)
    )
    suite = ET.SubElement(
        root,
        "testsuite",
        name=suite_name,
        tests=str(len(results)),
        failures=str(failures),
        errors=str(errors),
        time=f"{sum(r.wall_s for r in results):.3f}",
        timestamp=results[0].started_utc if results else "",
        hostname=platform.node(),
    )
    for r in results:
        case = ET.SubElement(
            suite,
            "testcase",
            classname=classname,
            name=r.scenario,
            time=f"{r.wall_s:.3f}",
            timestamp=r.started_utc,
        )
        if r.error is not None:
            ET.SubElement(case, "error", message=r.error).text = r.error
        elif not r.passed:
            ET.SubElement(case, "failure", message="; ".join(r.failed)).text = "\n".join(r.failed)
        ET.SubElement(case, "system-out").text = f"run folder: {r.out}"
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)

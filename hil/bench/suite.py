"""``hil suite``: many scenarios, one run folder each, a summary and JUnit XML for CI systems."""

from __future__ import annotations

import platform
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.bench.runner import DEFAULT_CONTROLLER, RunOptions, run_scenario
from hil.config import Scenario
from hil.data.measurements import describe, limits_text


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
    metrics: dict[str, Any] = field(default_factory=dict)
    description: str = ""
    classname: str = "hil"

    @property
    def verdict(self) -> str:
        if self.error is not None:
            return "ERROR"
        return str(self.metrics.get("verdict") or ("PASS" if self.passed else "FAIL"))


def run_case(scenario: Scenario, options: RunOptions) -> CaseResult:
    """Run one scenario of a suite; an exception becomes the case's error, not the suite's end."""
    t0 = time.perf_counter()
    started = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime())
    controller = options.controller or scenario.default_controller or DEFAULT_CONTROLLER
    classname = f"hil.{controller}.{options.estimator}.{options.drive}"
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
            description=scenario.description,
            classname=classname,
        )
    failed = [describe(c) for c in outcome.metrics["measurements"] if not c["passed"]]
    return CaseResult(
        scenario.name,
        started,
        not failed,
        failed,
        time.perf_counter() - t0,
        outcome.out,
        interrupted=outcome.signal is not None or outcome.result.reason.startswith("interrupted"),
        metrics=outcome.metrics,
        description=scenario.description,
        classname=classname,
    )


def case_properties(r: CaseResult) -> list[tuple[str, str]]:
    """A case's ``<properties>`` (:func:`run_properties` of its run)."""
    return run_properties(r.metrics, r.verdict, r.description)


def run_properties(m: dict[str, Any], verdict: str, description: str) -> list[tuple[str, str]]:
    """A run's JUnit properties: what Xray's and TestRail's importers read (``requirements``,
    comma-separated; ``test_description``), the verdict, the DUT, station and operator records,
    and each measurement as ``measurement:NAME`` = ``value unit (OUTCOME; limit ...)``."""
    measured = m.get("measurements", [])
    reqs = list(dict.fromkeys(req for x in measured for req in x.get("requirements", [])))
    prov = m.get("provenance", {})
    props = [("verdict", verdict)]
    if reqs:
        props.append(("requirements", ",".join(reqs)))
    if description:
        props.append(("test_description", description))
    for key, value in (prov.get("dut") or {}).items():
        if value:
            props.append((f"dut_{key}", str(value)))
    station = prov.get("station") or {}
    if station.get("name"):
        props.append(("station", station["name"]))
    for inst in station.get("instruments", []):
        due = f"calibration due {inst['calibration_due']}" if inst.get("calibration_due") else ""
        props.append(
            (
                f"instrument:{inst['name']}",
                " ".join(v for v in (inst.get("model"), inst.get("serial"), due) if v),
            )
        )
    if (prov.get("operator") or {}).get("name"):
        props.append(("operator", prov["operator"]["name"]))
    for key in ("controller", "estimator", "drive"):
        if key in m:
            props.append((key, str(m[key])))
    for x in measured:
        value = x["value"]
        shown = f"{value:.6g}" if isinstance(value, float) else str(value)
        unit = f" {x['unit']}" if x.get("unit") else ""
        props.append((f"measurement:{x['name']}", f"{shown}{unit} ({x['outcome']}; limit {limits_text(x)})"))
    return props


def junit_xml(results: list[CaseResult], path: Path, suite_name: str = "hil") -> None:
    """One ``testcase`` per scenario; failed measurements as ``failure``, exceptions as ``error``.

    Each case's ``classname`` names what ran (``hil.fast-sdre.kf.sim``), so that CI systems
    tell apart the same scenario under two controllers; ``timestamp`` is the first case's
    start (UTC); ``<properties>`` are :func:`case_properties`.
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
            classname=r.classname,
            name=r.scenario,
            time=f"{r.wall_s:.3f}",
            timestamp=r.started_utc,
        )
        properties = ET.SubElement(case, "properties")
        for name, value in case_properties(r):
            ET.SubElement(properties, "property", name=name, value=value)
        if r.error is not None:
            ET.SubElement(case, "error", message=r.error).text = r.error
        elif not r.passed:
            ET.SubElement(case, "failure", message="; ".join(r.failed)).text = "\n".join(r.failed)
        ET.SubElement(case, "system-out").text = f"run folder: {r.out}"
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)

"""The report of a suite folder: its verdict, an index of one row per case, each case's run."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from hil.config import ConfigError
from hil.data.reports import REPORTS, Raw, ReportKind, esc, provenance_table, read_json, records_table, table
from hil.data.reports.run import run_sections


@REPORTS.register("suite", "a suite folder: junit.xml and a run folder per case")
class SuiteReport(ReportKind):
    """Index (case, verdict, time, requirements, failed measurements), then every case."""

    what = "suite"

    @classmethod
    def detect(cls, folder: Path) -> bool:
        return (folder / "junit.xml").is_file()

    @classmethod
    def render(cls, folder: Path) -> str:
        try:
            cases = ET.parse(folder / "junit.xml").getroot().iter("testcase")
        except ET.ParseError as exc:
            raise ConfigError(f"{folder / 'junit.xml'}: cannot read: {exc}") from None
        prov = read_json(folder / "provenance.json") if (folder / "provenance.json").is_file() else {}
        index, classes, sections = [], [], []
        for n, case in enumerate(cases):
            name = case.get("name", "")
            props = {p.get("name"): p.get("value") for p in case.iter("property")}
            failure = case.find("failure") if case.find("failure") is not None else case.find("error")
            verdict = props.get("verdict") or ("PASS" if failure is None else failure.tag.upper())
            anchor = f"case-{n}"
            message = failure.get("message", "-") if failure is not None else "-"
            link = Raw(f'<a href="#{anchor}">{esc(name)}</a>')
            index.append(
                [link, verdict, float(case.get("time", "nan")), props.get("requirements", "-"), message]
            )
            classes.append(verdict)
            run = folder / name
            body = (
                run_sections(run, read_json(run / "metrics.json"), level=3, dpi=70)
                if (run / "metrics.json").is_file()
                else f"<p>{esc(failure.get('message') if failure is not None else 'no run folder')}</p>"
            )
            sections.append(f'<section class="case" id="{anchor}"><h2>{esc(name)}</h2>{body}</section>')
        failed = sum(c in ("FAIL", "ERROR") for c in classes)
        marginal = sum(c == "MARGINAL" for c in classes)
        verdict = "FAIL" if failed else "MARGINAL" if marginal else "PASS"
        return (
            f"<h1>Suite {esc(folder.name)}</h1>"
            f'<p><span class="verdict {verdict}" id="verdict">{verdict}</span> {len(classes)} cases: '
            f"{len(classes) - failed - marginal} pass, {marginal} marginal, {failed} fail or error</p>"
            f"<h2>Cases</h2>"
            + table(
                ("case", "verdict", "time (s)", "requirements", "failed"), index, id="index", classes=classes
            )
            + f"<h2>Device, station, operator</h2>{records_table(prov)}"
            + f"<h2>Provenance</h2>{provenance_table(prov)}"
            + "".join(sections)
        )

"""The report of one run folder: verdict, measurements, plots, figures, faults, records, provenance."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hil.data.measurements import marginal_text
from hil.data.reports import (
    REPORTS,
    ReportKind,
    esc,
    figure,
    provenance_table,
    read_json,
    records_table,
    table,
)

#: The measurement table's columns.
MEASUREMENT_HEADERS = (
    "measurement", "value", "unit", "low", "high", "marginal band", "margin", "outcome",
    "requirements", "where", "limit from",
)  # fmt: skip


#: The summary's verdict rows: in the report, the measurement table says them.
VERDICT_ROWS = {"PASS", "MARGINAL", "FAIL", "verdict"}


def measurement_rows(metrics: dict[str, Any]) -> tuple[list[list[Any]], list[str]]:
    """Each measurement as a table row, and its outcome (the row's class). A measurement that
    is not a number has its expected value in the ``low`` column."""
    rows, classes = [], []
    for m in metrics.get("measurements", []):
        band = marginal_text(m).removeprefix("marginal ") or "-"
        value = m["value"]
        at = f"at {m['at_s']:.4g} s" if m.get("at_s") is not None else ""
        where = " ".join(x for x in (at, m.get("detail") or "") if x)
        numeric = m.get("low") is not None or m.get("high") is not None
        rows.append(
            [
                m["name"] + (f" - {m['description']}" if m.get("description") else ""),
                value if isinstance(value, int | float) else str(value),
                m.get("unit") or "",
                m.get("low") if numeric else m.get("limit", "-"),
                m.get("high"),
                band,
                m.get("margin"),
                m["outcome"],
                ", ".join(m.get("requirements", [])) or "-",
                where or "-",
                m.get("source") or "-",
            ]
        )
        classes.append(m["outcome"])
    return rows, classes


def run_sections(folder: Path, metrics: dict[str, Any], level: int = 2, dpi: int = 90) -> str:
    """The sections of one run: verdict, measurements, the plot, figures, faults, records."""
    from hil.data.report import Run, read_run, run_figure
    from hil.data.summary import summary_rows

    h = f"h{level}"
    verdict = metrics.get("verdict") or ("PASS" if metrics.get("passed") else "FAIL")
    prov = metrics.get("provenance", {})
    parts = [
        f'<p><span class="verdict {esc(verdict)}" id="verdict">{esc(verdict)}</span> '
        f"{esc(metrics.get('scenario'))}: {esc(prov.get('description') or '')}</p>",
        f"<p>{esc(metrics.get('controller'))} + {esc(metrics.get('estimator'))} on drive "
        f"{esc(metrics.get('drive'))}; ended: {esc(metrics.get('end_reason'))}</p>",
        f"<{h}>Measurements</{h}>",
    ]
    rows, classes = measurement_rows(metrics)
    parts.append(table(MEASUREMENT_HEADERS, rows, id="measurements", classes=classes))
    run: Run = read_run(folder)
    if len(run.trace["t"]):
        parts += [f"<{h}>Plots</{h}>", figure(run_figure(run), f"{folder.name}: the run against time", dpi)]
    parts += [
        f"<{h}>Figures</{h}>",
        table(
            ("figure", "value"),
            [r for r in summary_rows({**_defaults(), **metrics}) if r[0] not in VERDICT_ROWS],
            id="figures",
        ),
    ]
    events = metrics.get("safety", {}).get("events", [])
    injected = metrics.get("safety", {}).get("injected", [])
    if events or injected:
        rows2 = [
            [e["t"], "detected", e["kind"], f"{e.get('cause', '')} -> {e.get('reaction', '')}"]
            for e in events
        ]
        rows2 += [[e["t"], "injected", e["kind"], e["edge"]] for e in injected]
        parts += [
            f"<{h}>Faults</{h}>",
            table(("t (s)", "", "kind", "what"), sorted(rows2, key=lambda r: r[0]), id="faults"),
        ]
    parts += [f"<{h}>Device, station, operator</{h}>", records_table(prov)]
    return "\n".join(parts)


def _defaults() -> dict[str, Any]:
    """Keys the summary reads that an older metrics.json may lack."""
    return {"provenance": {"bench": "-", "bench_chosen_by": "-"}}


@REPORTS.register("run", "a run folder: metrics.json and trace.csv")
class RunReport(ReportKind):
    """One run: verdict, measurement table, plots with limits and marks, figures, provenance."""

    what = "run"

    @classmethod
    def detect(cls, folder: Path) -> bool:
        return (folder / "metrics.json").is_file() and (folder / "trace.csv").is_file()

    @classmethod
    def render(cls, folder: Path) -> str:
        metrics = read_json(folder / "metrics.json")
        prov = read_json(folder / "provenance.json")  # (every run writes one: its absence is damage)
        inputs = "".join(
            f"<details><summary>{esc(n)}</summary><pre>{esc((folder / n).read_text())}</pre></details>"
            for n in ("scenario.resolved.toml", "bench.resolved.toml")
            if (folder / n).is_file()
        )
        return (
            f"<h1>Run {esc(metrics.get('scenario'))}</h1>\n{run_sections(folder, metrics)}\n"
            f"<h2>Provenance</h2>{provenance_table(prov)}{inputs}"
        )

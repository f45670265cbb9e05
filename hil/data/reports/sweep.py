"""The report of a sweep folder: its pass rate, percentiles, worst runs and maps."""

from __future__ import annotations

from pathlib import Path

from hil.data.reports import (
    REPORTS,
    ReportKind,
    esc,
    image,
    provenance_table,
    read_json,
    records_table,
    table,
)


@REPORTS.register("sweep", "a sweep folder: summary.json, results.parquet and its plots")
class SweepReport(ReportKind):
    """Summary (pass rate, percentiles), the worst runs with their parameters, every plot."""

    what = "sweep"

    @classmethod
    def detect(cls, folder: Path) -> bool:
        return (folder / "summary.json").is_file() and (folder / "sweep.json").is_file()

    @classmethod
    def render(cls, folder: Path) -> str:
        summary = read_json(folder / "summary.json")
        spec = read_json(folder / "sweep.json")
        prov = read_json(folder / "provenance.json") if (folder / "provenance.json").is_file() else {}
        rate = summary.get("pass_rate")
        verdict = "PASS" if rate == 1.0 else "FAIL"
        head = [
            ("runs planned", summary.get("runs_planned")),
            ("runs done", summary.get("runs_done")),
            ("passed", summary.get("passed")),
            ("pass rate", f"{rate:.1%}" if isinstance(rate, float) else "-"),
            ("errors", summary.get("errors")),
        ]
        pct = summary.get("percentiles", {})
        pct_rows = [
            [name, p.get("unit", ""), p["p5"], p["p50"], p["p95"], p["p99"], p["max"]]
            for name, p in pct.items()
        ]
        worst = summary.get("worst_runs", [])
        worst_keys = sorted({k for w in worst for k in w})
        plots = "".join(image(png.read_bytes(), png.stem) for png in sorted(folder.glob("*.png")))
        return (
            f"<h1>Sweep {esc(Path(spec.get('sweep', folder.name)).stem)}</h1>"
            f'<p><span class="verdict {verdict}" id="verdict">{verdict}</span> '
            f"{esc(spec.get('points'))} points over {esc(', '.join(spec.get('axes', [])) or '-')}</p>"
            + table(("", "value"), head, id="summary")
            + "<h2>Percentiles</h2>"
            + table(("metric", "unit", "p5", "p50", "p95", "p99", "max"), pct_rows, id="percentiles")
            + "<h2>Worst runs</h2>"
            + table(worst_keys, [[w.get(k) for k in worst_keys] for w in worst], id="worst")
            + f"<h2>Maps and plots</h2>{plots or '<p>none</p>'}"
            + f"<h2>Device, station, operator</h2>{records_table(prov)}"
            + f"<h2>Provenance</h2>{provenance_table(prov)}"
        )

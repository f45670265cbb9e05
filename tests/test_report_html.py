"""``hil report``: one self-contained HTML file, opened in a real headless browser (Debian's
Chromium), whose tables hold the folder's own numbers."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from helpers import run_hil

CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)
#: CI installs Chromium (.ci/run); elsewhere a machine without one skips these. Chromium runs
#: several processes: beside the real-time tests it would be their CPU hog (a CAN run stalled
#: 166 ms), so these run in their worker, one after another (conftest.py).
pytestmark = [
    pytest.mark.skipif(
        CHROMIUM is None and not os.environ.get("CI"),
        reason="no headless Chromium (apt-get install chromium)",
    ),
    pytest.mark.xdist_group("realtime"),
]
#: As the probe of this machine starts it: no sandbox (root), no network beyond the file.
FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
)  # fmt: skip


def chromium(tmp_path: Path, *args: str) -> str:
    assert CHROMIUM is not None, "CI must have Chromium (.ci/run installs it)"
    profile = tmp_path / f"profile-{len(list(tmp_path.glob('profile-*')))}"
    r = subprocess.run(
        [CHROMIUM, *FLAGS, f"--user-data-dir={profile}", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


class Tables(HTMLParser):
    """The tables of a document by id: rows of cell texts."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: dict[str, list[list[str]]] = {}
        self.images: list[str] = []
        self._id: str | None = None
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag == "table":
            self._id = a.get("id") or f"table{len(self.tables)}"
            self.tables[self._id] = []
        elif tag == "tr" and self._id is not None:
            self.tables[self._id].append([])
        elif tag in ("td", "th") and self._id is not None:
            self._cell = []
        elif tag == "img":
            self.images.append(a.get("src") or "")

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._cell is not None and self._id is not None:
            self.tables[self._id][-1].append("".join(self._cell).strip())
            self._cell = None
        elif tag == "table":
            self._id = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


def rendered(tmp_path: Path, report: Path) -> Tables:
    """The report as the browser's DOM after loading it."""
    dom = chromium(tmp_path, "--dump-dom", report.as_uri())
    assert "<table" in dom
    parsed = Tables()
    parsed.feed(dom)
    return parsed


def self_contained(report: Path) -> None:
    text = report.read_text()
    assert not re.search(r"(src|href)\s*=\s*[\"']?(https?:|//)", text), "an external resource"
    assert "http://" not in text and "https://" not in text
    assert '<meta name="generator" content="hil' in text


def test_run_report_renders_and_holds_the_runs_own_numbers(tmp_path):
    scenario = tmp_path / "s.toml"
    scenario.write_text(
        (Path(__file__).parent.parent / "scenarios" / "paper-tf3.toml").read_text()
        + '\n[[assessments]]\nkind = "bounds"\nsignal = "u"\nlow = -60.0\nhigh = 55.0\n'
        + 'requirements = ["SPR-9"]\n'
    )
    assert (
        run_hil(
            "run", str(scenario), "--out", str(tmp_path / "run"), "--dut-serial", "SN-5", cwd=tmp_path
        ).returncode
        == 0
    )
    r = run_hil("report", str(tmp_path / "run"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    report = tmp_path / "run" / "report.html"
    self_contained(report)
    page = rendered(tmp_path, report)
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    header, *rows = page.tables["measurements"]
    assert header[:3] == ["measurement", "value", "unit"]
    assert len(rows) == len(metrics["measurements"])
    for row, m in zip(rows, metrics["measurements"], strict=True):
        assert row[0].startswith(m["name"]) and row[7] == m["outcome"]
        if isinstance(m["value"], float):
            assert float(row[1]) == pytest.approx(m["value"], rel=1e-5), (row, m)
            assert row[2] == m["unit"]
        if m.get("high") is not None:
            assert float(row[4]) == pytest.approx(m["high"], rel=1e-5)
    assert "SPR-9" in {r[8] for r in rows}
    records = dict(page.tables["records"][1:])
    assert records["DUT serial"] == "SN-5"
    figures = dict(page.tables["figures"][1:])
    assert figures["final position error"] == f"{metrics['final_position_error_m'] * 1e3:.4g} mm"
    assert page.images and all(src.startswith("data:image/png;base64,") for src in page.images)
    # It renders (a picture that is not blank) and it prints.
    shot = tmp_path / "shot.png"
    chromium(tmp_path, f"--screenshot={shot}", "--window-size=1200,1600", report.as_uri())
    import matplotlib.image

    pixels = matplotlib.image.imread(shot)
    assert pixels.shape[0] >= 1000 and float(np.std(pixels)) > 0.05
    pdf = tmp_path / "report.pdf"
    chromium(tmp_path, f"--print-to-pdf={pdf}", "--no-pdf-header-footer", report.as_uri())
    data = pdf.read_bytes()
    assert data.startswith(b"%PDF") and len(re.findall(rb"/Type\s*/Page\b", data)) >= 2


def test_suite_and_sweep_reports_render_with_an_index_and_maps(tmp_path):
    r = run_hil("suite", "paper-tf3", "fault-sensor-dropout", "--out", str(tmp_path / "suite"), cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    report = tmp_path / "suite" / "report.html"  # written by the suite beside junit.xml
    self_contained(report)
    page = rendered(tmp_path, report)
    _, *index = page.tables["index"]
    assert [row[0] for row in index] == ["paper-tf3", "fault-sensor-dropout"]
    assert {row[1] for row in index} == {"PASS"}
    assert sum(1 for t in page.tables if t.startswith("measurements")) or "measurements" in page.tables
    assert len(page.images) == 2  # each case's plot
    sweep = tmp_path / "tiny.toml"
    sweep.write_text(
        'scenario = "paper-tf2"\nanalysis = true\n[set]\nduration = 3.5\n'
        '[grid]\n"moves.tf" = [1.0, 2.5]\n"limits.supply_voltage" = [24.0, 100.0]\n'
    )
    r = run_hil(
        "sweep", str(sweep), "--out", str(tmp_path / "sweep"), "--workers", "1", cwd=tmp_path, timeout=600
    )
    assert r.returncode in (0, 1), r.stdout + r.stderr
    assert run_hil("report", str(tmp_path / "sweep"), cwd=tmp_path).returncode == 0
    page = rendered(tmp_path, tmp_path / "sweep" / "report.html")
    summary = dict(page.tables["summary"][1:])
    data = json.loads((tmp_path / "sweep" / "summary.json").read_text())
    assert int(summary["runs done"]) == data["runs_done"] == 4
    assert any("feasibility-map" in src or src.startswith("data:image/png") for src in page.images)
    assert len(page.images) == len(list((tmp_path / "sweep").glob("*.png")))

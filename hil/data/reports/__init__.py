"""``hil report``: one self-contained HTML file of a run, a suite or a sweep folder.

Each kind of folder is one module here, registered in :data:`REPORTS` with how it recognises
its folder and how it renders it. A report has no external URL: its figures are PNGs inlined
as ``data:`` URIs and its style sheet is inline. It prints (one section a page where it
helps), and every table holds the folder's own numbers, formatted, with their units.
"""

from __future__ import annotations

import base64
import html
import io
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, ClassVar

from drivers.registry import Registry
from hil.config import ConfigError


class ReportKind:
    """A kind of output folder and its report (subclasses set :attr:`what` and implement both)."""

    #: What the folder is (``"run"``), for messages.
    what: ClassVar[str] = ""

    @classmethod
    def detect(cls, folder: Path) -> bool:
        """``folder`` is one of this kind."""
        raise NotImplementedError

    @classmethod
    def render(cls, folder: Path) -> str:
        """The report's body (HTML, without the page around it).

        Raises
        ------
        ConfigError
            The folder is incomplete or unreadable.
        """
        raise NotImplementedError


REPORTS: Registry[type[ReportKind]] = Registry("report", discover=("hil.data.reports",))

#: Marks a file as one hil wrote (``--force`` may replace it): :func:`hil.data.files.claim_file`.
GENERATOR = '<meta name="generator" content="hil'

STYLE = """
body { font: 13px/1.4 system-ui, sans-serif; margin: 2em; color: #111; max-width: 1200px; }
h1 { font-size: 1.5em; margin-bottom: 0.2em; } h2 { font-size: 1.2em; margin-top: 1.6em;
border-bottom: 1px solid #ccc; } h3 { font-size: 1.05em; }
table { border-collapse: collapse; margin: 0.6em 0; } th, td { border: 1px solid #ccc;
padding: 2px 6px; text-align: left; vertical-align: top; } th { background: #f2f2f2; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
.PASS { background: #d9f2d9; } .MARGINAL { background: #fff0c2; } .FAIL, .ERROR { background: #f8d0d0; }
.verdict { display: inline-block; padding: 0.2em 0.8em; font-weight: bold; font-size: 1.3em;
border: 1px solid #888; } img { max-width: 100%; } pre { background: #f7f7f7; padding: 0.5em;
overflow-x: auto; font-size: 11px; } .muted { color: #666; }
@media print { body { margin: 0; } section.case { page-break-before: always; }
details { display: block; } details > summary { display: none; } a { color: inherit; } }
"""


def esc(value: Any) -> str:
    """``value`` as HTML text (quotes escaped too: it may sit in an attribute)."""
    return html.escape(str(value), quote=True)


def number(value: Any, digits: int = 6) -> str:
    """A value as a table shows it (``-`` for none)."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    if isinstance(value, list):
        return ", ".join(map(str, value)) or "none"
    return str(value)


def table(
    headers: Sequence[str], rows: Iterable[Sequence[Any]], id: str = "", classes: Sequence[str] | None = None
) -> str:
    """An HTML table; a cell that is a number is right-aligned; ``classes`` colour rows."""
    head = "".join(f"<th>{esc(h)}</th>" for h in headers)
    body = []
    for n, row in enumerate(rows):
        cls = f' class="{esc(classes[n])}"' if classes and classes[n] else ""
        cells = "".join(
            f'<td class="num">{esc(number(v))}</td>' if isinstance(v, int | float) and not isinstance(v, bool)
            else f"<td>{v.html if isinstance(v, Raw) else esc(number(v))}</td>"
            for v in row
        )  # fmt: skip
        body.append(f"<tr{cls}>{cells}</tr>")
    ident = f' id="{esc(id)}"' if id else ""
    return f"<table{ident}><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


class Raw:
    """HTML that a table cell holds as it is (a link)."""

    def __init__(self, html_text: str) -> None:
        self.html = html_text


def figure(fig: Any, alt: str, dpi: int = 90) -> str:
    """A matplotlib figure as an inline PNG (``data:`` URI), closed after."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    try:
        fig.savefig(buffer, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    return image(buffer.getvalue(), alt)


def image(png: bytes, alt: str) -> str:
    """A PNG inline (a ``data:`` URI: no file beside the report, no URL), with its caption."""
    data = base64.b64encode(png).decode("ascii")
    return (
        f'<figure><img alt="{esc(alt)}" src="data:image/png;base64,{data}">'
        f"<figcaption>{esc(alt)}</figcaption></figure>"
    )


def records_table(prov: dict[str, Any]) -> str:
    """The device under test, the station and its instruments, the operator."""
    dut = prov.get("dut") or {}
    station = prov.get("station") or {}
    operator = prov.get("operator") or {}
    rows = [(f"DUT {k.replace('_', ' ')}", v or "-") for k, v in dut.items()]
    rows += [("station", station.get("name") or "-"), ("location", station.get("location") or "-")]
    rows += [
        (f"instrument {i['name']}", " ".join(v for v in (i.get("model"), i.get("serial")) if v) + (
            f" (calibration due {i['calibration_due']})" if i.get("calibration_due") else ""))
        for i in station.get("instruments", [])
    ]  # fmt: skip
    rows.append(("operator", f"{operator.get('name') or '-'} ({operator.get('from', '-')})"))
    return table(("record", "value"), rows, id="records")


def provenance_table(prov: dict[str, Any]) -> str:
    """What made the folder: command, time, versions, host, bench and scenario files."""
    keys = ("command", "started_utc", "hil", "git_commit", "python", "numpy", "scipy", "host", "cwd")
    rows = [(k, prov.get(k)) for k in keys if prov.get(k) is not None]
    for key in ("bench", "scenario"):
        if isinstance(prov.get(key), dict):
            rows += [(f"{key} {k}", v) for k, v in prov[key].items()]
    return table(("provenance", "value"), rows, id="provenance")


def page(title: str, body: str) -> str:
    """The whole self-contained document."""
    from hil.version import version_line

    made = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f'{GENERATOR} {esc(version_line())}">'
        f"<title>{esc(title)}</title><style>{STYLE}</style></head><body>\n"
        f'{body}\n<p class="muted">Report made {made} by {esc(version_line())}.</p>\n</body></html>\n'
    )


def kind_of(folder: Path) -> type[ReportKind]:
    """The report kind of ``folder``.

    Raises
    ------
    ConfigError
        Not a folder, or not one hil reports on.
    """
    if not folder.is_dir():
        raise ConfigError(f"{folder}: no such folder")
    for entry in REPORTS.entries():
        if entry.factory.detect(folder):
            return entry.factory
    kinds = ", ".join(e.factory.what for e in REPORTS.entries())
    raise ConfigError(f"{folder}: not a folder hil reports on ({kinds})")


def render(folder: Path) -> str:
    """The report of ``folder``, a whole HTML document."""
    kind = kind_of(folder)
    return page(f"{kind.what} {folder.name}", kind.render(folder))


def read_json(path: Path) -> dict[str, Any]:
    """A JSON file of an output folder, or a :class:`ConfigError` in one line."""
    import json

    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path.parent}: not a complete output folder (no {path.name})") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: not an object")
    if path.name == "metrics.json" and (path.parent / "trace.csv").exists():  # (a run's)
        from hil.data.run_metrics import check_run_metrics

        return check_run_metrics(data, path)
    return data

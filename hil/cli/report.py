"""``hil plot`` and ``hil compare``: run folders as figures and tables, without a viewer."""

from __future__ import annotations

from pathlib import Path

import click

from hil.cli.options import bad_input_exits_2, force_option, main
from hil.config import ConfigError


@main.command()
@click.argument("run", type=click.Path(path_type=Path))
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    default=None,
    help="The figure, .png, .pdf or .svg (default: plot.png in the run folder).",
)
@force_option
@bad_input_exits_2
def plot(run: Path, out: Path | None, force: bool) -> None:
    """Plot RUN: position, speed, current and voltage against time, faults marked."""
    from hil.data.files import claim_file
    from hil.data.report import plot_run, read_run

    loaded = read_run(run)
    figure = claim_file(check_figure(out or run / "plot.png", "--out"), force, "--out")
    plot_run(loaded, figure)
    click.echo(f"  figure {figure}")


#: The figure formats the plots are written in, by suffix.
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")


def check_figure(path: Path, option: str) -> Path:
    """``path`` if its suffix is a figure format, else a one-line :class:`ConfigError`."""
    if path.suffix.lower() not in FIGURE_SUFFIXES:
        raise ConfigError(
            f"{option} {path}: a figure is {', '.join(FIGURE_SUFFIXES)}, not {path.suffix or 'no suffix'!r}"
        )
    return path


@main.command()
@click.argument("folder", type=click.Path(path_type=Path))
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    default=None,
    help="The HTML file (default: report.html in the folder).",
)
@force_option
@bad_input_exits_2
def report(folder: Path, out: Path | None, force: bool) -> None:
    """Report FOLDER (a run, suite or sweep folder) as one self-contained, printable HTML file:
    the verdict, the measurement table, the plots, the DUT and station records, provenance."""
    from hil.data.files import check_writable, claim_file, write_atomic
    from hil.data.reports import kind_of, render

    kind_of(folder)  # a folder it can report on, before anything else
    target = claim_file(out or folder / "report.html", force, "--out")
    if target.suffix.lower() not in (".html", ".htm"):
        raise ConfigError(f"--out {target}: a report is an .html file")
    check_writable(target, "--out")
    write_atomic(target, render(folder))
    click.echo(f"  report {target}")


@main.command()
@click.argument("runs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "--format", "fmt", type=click.Choice(["table", "csv", "json"]), default="table", show_default=True
)
@click.option(
    "--plot", "figure", type=click.Path(path_type=Path), default=None, help="Also overlay the traces here."
)
@force_option
@bad_input_exits_2
def compare(runs: tuple[Path, ...], fmt: str, figure: Path | None, force: bool) -> None:
    """Compare RUNS: their metrics side by side (differences to the first) and, with --plot, traces."""
    from hil.data.files import claim_file
    from hil.data.report import comparison, format_comparison, plot_comparison, read_run

    if len(runs) < 2:
        raise ConfigError("compare: give two run folders or more")
    if figure is not None:  # (before the table: a figure refused after it printed the table, then the error)
        claim_file(check_figure(figure, "--plot"), force, "--plot")
    loaded = [read_run(r) for r in runs]
    click.echo(format_comparison(loaded, comparison(loaded), fmt), nl=False)
    if figure is not None:
        plot_comparison(loaded, figure)
        click.echo(f"  figure {figure}", err=True)

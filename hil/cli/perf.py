"""``hil perf``: the benchmarks, side by side in one run."""

from __future__ import annotations

import sys

import click

from drivers.base import DriveError
from hil.cli.options import POSITIVE, bad_input_exits_2, main


@main.command()
@click.option(
    "--seconds", type=POSITIVE, default=10.0, show_default=True, help="Length of the real-time loop run."
)
@click.option(
    "--repeats",
    type=click.IntRange(min=1),
    default=2000,
    show_default=True,
    help="Samples per micro-benchmark.",
)
@click.option(
    "--runs", type=click.IntRange(min=1), default=7, show_default=True, help="Simulation runs per case."
)
@click.option(
    "--can",
    "can_seconds",
    type=POSITIVE,
    default=None,
    help="Instead: a CAN exchange over remote for this long.",
)
@bad_input_exits_2
def perf(seconds: float, repeats: int, runs: int, can_seconds: float | None) -> None:
    """Benchmarks, side by side in one run: step times, simulation speed, real-time jitter."""
    from hil.bench.perf import can_benchmark, run_benchmarks

    if can_seconds is None:
        run_benchmarks(seconds=seconds, repeats=repeats, sim_runs=runs)
        return
    click.echo(f"1 kHz cyclic exchange over remote (python-can-remote), two processes, {can_seconds:g} s:")
    try:
        figures = can_benchmark(can_seconds)
    except (DriveError, TimeoutError) as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(1)
    for key, value in figures.items():
        click.echo(f"  {key:<20} {value}")

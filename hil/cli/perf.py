"""``hil perf``: the benchmarks, side by side in one run."""

from __future__ import annotations

import sys
from typing import Any

import click

from drivers.base import DriveError
from hil.cli.options import POSITIVE, bad_input_exits_2, main
from hil.config import ConfigError


def _count(name: str, default: int, help: str) -> Any:
    """A ``--NAME`` option of a positive count, its default shown."""
    return click.option(name, type=click.IntRange(min=1), default=default, show_default=True, help=help)


@main.command()
@click.option(
    "--seconds", type=POSITIVE, default=10.0, show_default=True, help="Length of the real-time loop run."
)
@_count("--repeats", 2000, "Samples per micro-benchmark.")
@_count("--runs", 7, "Simulation runs per case.")
@_count("--starts", 5, "Rounds of the start-up cases (each a process).")
@click.option(
    "--can",
    "can_seconds",
    type=POSITIVE,
    default=None,
    help="Instead: a CAN exchange over remote for this long.",
)
@click.option(
    "--protocols",
    "protocol_list",
    default="actuator,spreader-ecu,cia402",
    show_default=True,
    help="With --can: the protocols, side by side (signal maps of the can drive, and cia402).",
)
@click.option(
    "--pass-rate",
    "pass_runs",
    type=click.IntRange(min=1),
    default=None,
    help="With --can: also run the paper move over CiA 402 across three processes this many times, "
    "and report how many completed.",
)
@click.option(
    "--batch",
    "batch_sizes",
    default="1,10,100,1000",
    show_default=True,
    metavar="N,N,...",
    help="Batch sizes of the sweep's batch path, against the protocol loop.",
)
@click.option("--batch-only", is_flag=True, help="Only the batch path's cases: batch sizes, sweep workers.")
@_count("--rounds", 2, "Rounds of the batch and workers cases.")
@_count("--realtime-rounds", 5, "Rounds of the real-time cases (--seconds split among them).")
@click.option(
    "--sweep-samples",
    type=click.IntRange(min=1),
    default=None,
    help="Points of the workers case's sweep (default: all of production-spread's 1,000).",
)
@bad_input_exits_2
def perf(
    seconds: float,
    repeats: int,
    runs: int,
    starts: int,
    can_seconds: float | None,
    protocol_list: str,
    pass_runs: int | None,
    batch_sizes: str,
    batch_only: bool,
    rounds: int,
    realtime_rounds: int,
    sweep_samples: int | None,
) -> None:
    """Benchmarks, side by side in one run: step times, simulation speed, real-time jitter."""
    from hil.bench.perf import (
        CAN_PROTOCOLS,
        batch_benchmark,
        can_benchmark,
        can_summary,
        cia402_pass_rate,
        run_benchmarks,
        workers_benchmark,
    )

    try:
        sizes = tuple(sorted({int(n) for n in batch_sizes.split(",")}))
    except ValueError:
        raise ConfigError(f"--batch: {batch_sizes!r} is not a list of batch sizes (1,10,100,1000)") from None
    if not sizes or sizes[0] < 1:
        raise ConfigError("--batch: batch sizes are whole numbers of runs, at least 1")
    if can_seconds is None:
        if not batch_only:
            run_benchmarks(seconds, repeats, runs, starts, realtime_rounds)
        _print_batch(batch_benchmark(sizes, rounds), rounds)
        _print_workers(workers_benchmark(rounds, samples=sweep_samples), rounds, sweep_samples)
        return
    protocols = [p.strip() for p in protocol_list.split(",") if p.strip()]
    unknown = [p for p in protocols if p not in CAN_PROTOCOLS]
    if unknown or not protocols:
        raise ConfigError(
            f"--protocols: {', '.join(unknown) or 'none'}: not one of {', '.join(CAN_PROTOCOLS)}"
        )
    click.echo(
        f"1 kHz cyclic exchange over remote (python-can-remote), bench and drive in two processes, "
        f"{can_seconds:g} s each, one after the other:"
    )
    summaries: dict[str, dict[str, Any]] = {}
    for protocol in protocols:
        try:
            figures = can_benchmark(can_seconds, protocol)
        except (DriveError, TimeoutError) as exc:
            click.echo(f"error: {protocol}: {exc}", err=True)
            sys.exit(1)
        click.echo(f"{protocol}:")
        for key, value in figures.items():
            click.echo(f"  {key:<20} {value}")
        summaries[protocol] = can_summary(figures)
    click.echo("side by side (latency: command -> status for a map, SYNC -> TPDO1 for cia402):")
    click.echo(f"  {'':<24}" + "".join(f"{p:>14}" for p in summaries))
    for key in next(iter(summaries.values())):
        cells = "".join(f"{_cell(s[key]):>14}" for s in summaries.values())
        click.echo(f"  {key:<24}{cells}")
    if pass_runs is not None:
        _print_pass_rate(cia402_pass_rate(pass_runs))


def _print_pass_rate(rate: dict[str, Any]) -> None:
    import numpy as np

    click.echo(
        f"paper-tf3 over CiA 402 at 1 kHz, three processes (the packaged bench), {rate['runs']} runs: "
        f"{rate['completed']} of {rate['runs']} completed"
    )
    for key in ("tpdo_lost", "tpdo_late", "latency_p50_us", "latency_p99_us"):
        values = np.asarray(rate[key], dtype=float)
        if values.size:
            median, top, total = np.median(values), values.max(), values.sum()
            click.echo(f"  {key:<16} median {median:9.4g}, max {top:9.4g}, total {total:9.4g}")
    for n, end in enumerate(rate["ends"]):
        if end != "completed":
            click.echo(f"  run {n}: {end}")


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _print_batch(rows: list[dict[str, Any]], rounds: int) -> None:
    click.echo(
        "batch path vs protocol loop, production-spread (passing-car, 8 s at 1 kHz), "
        f"median of {rounds} rounds:"
    )
    click.echo(
        f"  {'case':<26} {'period median':>14} {'p99':>10} {'run-periods/s':>14} {'overall':>10} {'ratio':>7}"
    )
    base = next(r for r in rows if r["case"] == "protocol loop")
    for r in rows:
        click.echo(
            f"  {r['case']:<26} {r['median_us']:11.1f} us {r['p99_us']:7.0f} us {r['median_rate']:14.3g}"
            f" {r['overall_rate']:10.3g} {r['overall_rate'] / base['overall_rate']:6.1f}x"
        )
    click.echo(
        "  (run-periods/s: runs / median period; overall: all run-periods / the time stepping them,"
        " event periods included; ratio: overall against the protocol loop's)"
    )


def _print_workers(walls: dict[int, tuple[float, float]], rounds: int, samples: int | None) -> None:
    from hil.bench.perf import WORKERS_SWEEP

    points = f"{samples} points" if samples else "all its points"
    click.echo(
        f"sweep workers, hil sweep {WORKERS_SWEEP} ({points}, the batch path), {rounds} rounds "
        "alternating (the sweep's wall_s, median / p99, s):"
    )
    one = walls[min(walls)][0]
    for n, (med, p99) in walls.items():
        label = f"{n} worker{'s' if n > 1 else ''}"
        click.echo(f"  {label:<10} {med:9.2f} / {p99:9.2f}   {one / med:5.2f}x one worker")

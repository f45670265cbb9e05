"""The ``hil`` command line."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import can
import click

from drivers.can_protocol import parse_bus_spec
from hil.config import (
    CONTROLLERS,
    ESTIMATORS,
    ConfigError,
    load_bench,
    load_scenario,
    resolve_scenario,
    scenario_names,
)
from hil.loop import StopRunError
from hil.riccati import DesignError, check_weights
from hil.tomlcheck import Table, load_toml

F = TypeVar("F", bound=Callable[..., Any])


def bad_input_exits_2(func: F) -> F:
    """Bad input becomes one line on stderr and exit status 2, never a traceback."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except (ConfigError, DesignError) as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)

    return wrapper  # type: ignore[return-value]


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """Hardware-in-the-loop bench for a road spreader's spreading-width actuator."""


@main.command("list")
@bad_input_exits_2
def list_scenarios() -> None:
    """List the packaged scenarios."""
    names = scenario_names()
    width = max(map(len, names))
    for name in names:
        path = resolve_scenario(name)
        description = Table(load_toml(path), path).raw("description", "")
        click.echo(f"{name:<{width}}  {description}")


def _bench_option(func: F) -> F:
    return click.option(
        "--bench",
        "bench_file",
        type=click.Path(path_type=Path),
        default=None,
        help="Bench file (default: ./bench.toml, else the packaged one).",
    )(func)


@main.command()
@click.argument("scenario")
@_bench_option
@click.option("--controller", type=click.Choice(CONTROLLERS), default="fast-sdre", show_default=True)
@click.option("--estimator", type=click.Choice(ESTIMATORS), default="kf", show_default=True)
@click.option("--realtime", is_flag=True, help="Run on the wall clock instead of virtual time.")
@click.option(
    "--drive",
    type=click.Choice(["sim", "can"]),
    default="sim",
    show_default=True,
    help="The simulated actuator, or a drive on a CAN bus (real time).",
)
@click.option(
    "--bus", default=None, help="INTERFACE:CHANNEL for --drive can (default: [can] bus of the bench)."
)
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    default=None,
    help="Run folder (default: a new one under runs/).",
)
@bad_input_exits_2
def run(
    scenario: str,
    bench_file: Path | None,
    controller: str,
    estimator: str,
    realtime: bool,
    drive: str,
    bus: str | None,
    out: Path | None,
) -> None:
    """Run SCENARIO (a packaged name or a .toml path) on the simulated actuator or a CAN drive."""
    from hil.runner import RunOptions, run_scenario
    from hil.summary import print_summary

    bench = load_bench(bench_file)
    scen = load_scenario(scenario, bench)
    for note in scen.notes:
        click.echo(f"note: {note}")
    w = scen.bench.controller.weights
    for warning in check_weights(w.Q, w.R, w.S):
        click.echo(f"warning: {warning}")
    options = RunOptions(
        controller=controller, estimator=estimator, realtime=realtime, out=out, drive=drive, bus=bus
    )
    realtime = realtime or drive == "can"
    if drive == "can":
        _check_bus(scen.bench.can.with_bus(bus).bus)
    n_steps = round(scen.duration * scen.bench.loop.rate_hz)
    if realtime:
        with click.progressbar(length=n_steps, label=f"{scen.name} (real time)", file=sys.stderr) as bar:
            last = [0]

            def progress(k: int) -> None:
                bar.update(k - last[0])
                last[0] = k

            outcome = run_scenario(scen, options, on_progress=progress)
    else:
        outcome = run_scenario(scen, options)
    print_summary(outcome.metrics, outcome.out)
    if outcome.result.faults:
        sys.exit(1)


def _check_bus(spec: str) -> None:
    try:
        parse_bus_spec(spec)
    except ValueError as exc:
        raise ConfigError(f"--bus: {exc}") from None


@main.command()
@_bench_option
@click.option("--bus", default=None, help="INTERFACE:CHANNEL (default: [can] bus of the bench).")
@click.option(
    "--scenario", default=None, help="Take the initial state and bench overrides from this scenario."
)
@click.option(
    "--duration", type=float, default=None, help="Stop after this many seconds (default: run until killed)."
)
@bad_input_exits_2
def emulate(bench_file: Path | None, bus: str | None, scenario: str | None, duration: float | None) -> None:
    """Serve the simulated actuator as a drive on a CAN bus, in real time, until stopped."""
    import threading

    from drivers.emulator import DriveEmulator
    from hil.runner import stop_on_signals

    bench = load_bench(bench_file)
    x0: tuple[float, float, float] = (0.0, 0.0, 0.0)
    if scenario is not None:
        scen = load_scenario(scenario, bench)
        bench, x0 = scen.bench, scen.initial_state
    config = bench.can.with_bus(bus)
    _check_bus(config.bus)
    emulator = DriveEmulator(bench.plant, bench.limits, bench.sensor, config, x0, bench.substeps)
    stop = threading.Event()
    click.echo(
        f"emulating node {config.node_id} on {config.bus}: commands {config.command_id:#x}, "
        f"status {config.status_id:#x} every {config.status_period * 1e3:g} ms",
        err=True,
    )
    try:
        with stop_on_signals():
            emulator.serve(stop, duration)
    except StopRunError:
        pass
    except can.CanError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    s = emulator.stats
    click.echo(
        f"stopped: {s.status_sent} status sent, {s.commands_applied} commands applied, "
        f"{dict(emulator.receiver.rejected)} rejected, {s.watchdog_trips} watchdog trips",
        err=True,
    )


@main.command()
@click.option("--seconds", default=10.0, show_default=True, help="Length of the real-time loop run.")
@click.option("--repeats", default=2000, show_default=True, help="Samples per micro-benchmark.")
@click.option(
    "--can",
    "can_seconds",
    type=float,
    default=None,
    help="Instead: a CAN exchange over remote for this long.",
)
def perf(seconds: float, repeats: int, can_seconds: float | None) -> None:
    """Benchmarks, side by side in one run: step times, simulation speed, real-time jitter."""
    from hil.perf import can_benchmark, run_benchmarks

    if can_seconds is None:
        run_benchmarks(seconds=seconds, repeats=repeats)
        return
    click.echo(f"1 kHz cyclic exchange over remote (python-can-remote), two processes, {can_seconds:g} s:")
    for key, value in can_benchmark(can_seconds).items():
        click.echo(f"  {key:<20} {value}")


if __name__ == "__main__":
    main()

"""``hil emulate``: the simulated actuator served as a drive on a CAN bus."""

from __future__ import annotations

import sys
from pathlib import Path

import can
import click

from hil.bench.signals import StopRunError
from hil.cli.options import (
    POSITIVE,
    bad_input_exits_2,
    bench_option,
    bus_option,
    check_bus,
    force_option,
    main,
)
from hil.config import load_bench, load_scenario


@main.command()
@bench_option
@bus_option
@click.option(
    "--scenario", default=None, help="Take the initial state and bench overrides from this scenario."
)
@click.option(
    "--duration",
    type=POSITIVE,
    default=None,
    help="Stop after this many seconds (default: run until killed).",
)
@bad_input_exits_2
def emulate(bench_file: Path | None, bus: str | None, scenario: str | None, duration: float | None) -> None:
    """Serve the simulated actuator as a drive on a CAN bus, in real time, until stopped."""
    import threading

    from drivers.emulator import DriveEmulator
    from hil.bench.signals import stop_on_signals

    bench = load_bench(bench_file)
    x0: tuple[float, float, float] = (0.0, 0.0, 0.0)
    if scenario is not None:
        scen = load_scenario(scenario, bench)
        bench, x0 = scen.bench, scen.initial_state
    check_bus(bus or bench.can.bus)
    config = bench.can.with_bus(bus)
    emulator = DriveEmulator(bench.plant, bench.limits, bench.sensor, config, x0, bench.substeps)
    stop = threading.Event()

    def announce() -> None:  # scripts and tests wait for this line: the drive is on the bus
        click.echo(
            f"emulating node {config.node_id} on {config.bus}: commands {config.command_id:#x}, "
            f"status {config.status_id:#x} every {config.status_period * 1e3:g} ms",
            err=True,
        )

    try:
        with stop_on_signals():
            emulator.serve(stop, duration, on_ready=announce)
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
@bench_option
@click.option("--node", type=click.IntRange(0, 0x7FF), default=None, help="Node ID (default: [can] node_id).")
@click.option("--out", type=click.Path(path_type=Path), default=None, help="Write here (default: stdout).")
@force_option
@bad_input_exits_2
def dbc(bench_file: Path | None, node: int | None, out: Path | None, force: bool) -> None:
    """The drive's DBC with the frame IDs of one node, as they appear on the bus."""
    import dataclasses

    from drivers.can_protocol import node_database
    from hil.config.toml import ConfigError
    from hil.data.files import claim_file, write_text

    config = load_bench(bench_file).can
    if node is not None:
        try:
            config = dataclasses.replace(config, node_id=node)
        except ValueError as exc:
            raise ConfigError(f"--node {node}: {exc}") from None
    text = node_database(config).as_dbc_string()
    if out is None:
        click.echo(text, nl=False)
        return
    write_text(claim_file(out, force, "--out"), text)
    click.echo(
        f"node {config.node_id}: commands {config.command_id:#x}, status {config.status_id:#x} -> {out}"
    )

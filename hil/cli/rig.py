"""``hil emulate``, ``hil dbc`` and ``hil wire``: a drive served on a CAN bus, its DBC, and a cable
between bench and drive that misbehaves on purpose."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import can
import click

from drivers.can_protocol import BusGoneError, CanConfig
from hil.bench.rig import EMULATOR_READY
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
from hil.config import Bench, ConfigError, load_bench, load_scenario


@main.command()
@bench_option
@bus_option
@click.option(
    "--drive",
    "kind",
    type=click.Choice(["can", "cia402"]),
    default="can",
    show_default=True,
    help="What to serve: the [can] map's drive, or a CiA 402 node with the [cia402] EDS.",
)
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
def emulate(
    bench_file: Path | None, bus: str | None, kind: str, scenario: str | None, duration: float | None
) -> None:
    """Serve the simulated actuator as a drive on a CAN bus, in real time, until stopped."""
    import threading

    from hil.bench.signals import stop_on_signals

    bench = load_bench(bench_file)
    x0: tuple[float, float, float] = (0.0, 0.0, 0.0)
    if scenario is not None:
        scen = load_scenario(scenario, bench)
        bench, x0 = scen.bench, scen.initial_state
    check_bus(bus or bench.can.bus)
    config = bench.can.with_bus(bus)
    emulator = _emulator(kind, bench, config, x0)
    stop = threading.Event()

    def announce() -> None:  # scripts and tests wait for this line: the drive is on the bus
        click.echo(f"{EMULATOR_READY} {config.node_id} on {config.bus}: {emulator.describe()}", err=True)

    try:
        with stop_on_signals():
            emulator.serve(stop, duration, on_ready=announce)
    except StopRunError:
        pass
    except BusGoneError as exc:  # (it served, then lost its bus: not bad input)
        click.echo(f"error: {exc}; stopped: {emulator.describe()}", err=True)
        sys.exit(1)
    except can.CanError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    click.echo(f"stopped: {emulator.describe()}", err=True)


def _emulator(kind: str, bench: Bench, config: CanConfig, x0: tuple[float, float, float]) -> Any:
    """The emulator ``hil emulate --drive KIND`` serves.

    Raises
    ------
    ConfigError
        A bench the emulator cannot serve (a CANopen node ID beyond 127).
    """
    if kind == "cia402":
        from drivers.cia402 import eds_path
        from drivers.cia402_emulator import Cia402Emulator

        if config.node_id > 127:
            raise ConfigError(f"[can] node_id {config.node_id}: a CANopen node ID is 1 to 127")
        return Cia402Emulator(
            bench.simulated_plant, bench.limits, bench.sensor, config, bench.cia402, bench.drive,
            eds_path(bench.cia402.eds), bench.loop.dt, x0, bench.substeps,
        )  # fmt: skip
    from drivers.emulator import OWN_PROCESS_SPIN, DriveEmulator

    return DriveEmulator(
        bench.simulated_plant, bench.limits, bench.sensor, config, x0, bench.substeps, bench.drive,
        spin=OWN_PROCESS_SPIN,
    )  # fmt: skip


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


@main.command()
@click.option(
    "--bus", "bench_bus", required=True, help="The bench's bus, INTERFACE:CHANNEL (remote:ws://127.0.0.1:P/)."
)
@click.option(
    "--port",
    type=click.IntRange(1, 65535),
    required=True,
    help="Serve the drive's side as python-can-remote on 127.0.0.1:PORT.",
)
@click.option(
    "--plan",
    type=click.Path(path_type=Path, dir_okay=False),
    default=None,
    help="The faults, a TOML file of [[fault]] tables (default: none, a good cable).",
)
@bad_input_exits_2
def wire(bench_bus: str, port: int, plan: Path | None) -> None:
    """Stand between the bench's bus and a drive as a CAN cable that misbehaves on purpose:
    drop, delay, reorder or corrupt frames, pull the cable, cut the drive's power."""
    import threading

    from hil.bench.signals import stop_on_signals
    from hil.bench.wire import load_plan, serve_wire
    from hil.net import listens

    check_bus(bench_bus)
    faults = load_plan(plan) if plan is not None else ()
    if listens(port):
        raise ConfigError(f"--port {port}: in use on 127.0.0.1")
    stop = threading.Event()
    try:
        with stop_on_signals():
            serve_wire(bench_bus, port, faults, stop)
    except StopRunError:
        stop.set()
    except can.CanError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)

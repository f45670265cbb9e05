"""``hil run``, ``hil suite``, ``hil soak``: scenarios on the bench."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

import click

from hil.bench.compiled_path import LOOPS
from hil.bench.signals import StopRunError, stop_on_signals
from hil.cli.options import (
    POSITIVE,
    FiniteFloat,
    bad_input_exits_2,
    bench_option,
    bus_option,
    check_drive,
    controller_option,
    drive_option,
    estimator_option,
    main,
    out_dir,
    out_option,
    record_options,
    with_dut,
)

# (each command imports the configuration and what runs it: ``hil run --help`` parses nothing)
from hil.config.toml import ConfigError

if TYPE_CHECKING:
    from hil.config import Bench, Scenario

T = TypeVar("T")


def load_checked(bench_file: Path | None, names: list[str]) -> tuple[Bench, list[Scenario], list[str]]:
    """The bench and the scenarios, parsed and design-checked before anything runs; returns the
    design warnings too (an indefinite weight).

    Raises
    ------
    ConfigError, DesignError
        One line naming the file and the key.
    """
    from hil.config import bench_origin, load_bench, load_scenario
    from hil.config.bench import LOCAL_BENCH

    bench = load_bench(bench_file)
    if bench_origin(bench_file) == LOCAL_BENCH:
        click.echo(f"note: bench {bench.source}: {LOCAL_BENCH}", err=True)
    scenarios = [load_scenario(name, bench) for name in names]
    # (the files first: a bad one is refused before the design's imports, scipy's linalg)
    from hil.control import check_design
    from hil.data.criteria import refuse_expired

    warnings = check_design(bench)
    for scen in scenarios:
        refuse_expired(scen)
        if scen.bench is not bench:
            warnings = check_design(scen.bench)
    return bench, scenarios, warnings


@main.command()
@click.argument("scenario")
@bench_option
@controller_option
@estimator_option
@click.option("--realtime", is_flag=True, help="Run on the wall clock instead of virtual time.")
@drive_option
@bus_option
@click.option("--spawn", is_flag=True, help="Open the rerun viewer and stream the run to it live.")
@click.option(
    "--connect", default=None, metavar="URL", help="Stream to a running rerun viewer (rerun+http://...)."
)
@click.option(
    "--rrd",
    type=click.Path(path_type=Path),
    default=None,
    help="Save the recording here (default: run.rrd in the run folder).",
)
@click.option(
    "--no-record",
    is_flag=True,
    help="Write no recording (run.rrd): trace.csv and metrics.json only, and no recording process "
    "(rerun's import: about 0.4 s of CPU). Not with --rrd, --spawn or --connect.",
)
@click.option(
    "--optimum",
    is_flag=True,
    help="Also the optimal trajectory of each move (J*): optimal.csv, /optimal/x and /optimal/u in run.rrd.",
)
@click.option(
    "--mf4",
    is_flag=True,
    help="Also write trace.mf4 (MDF 4.10, units, the resolved inputs attached) and, over CAN, can.mf4.",
)
@click.option(
    "--no-analysis",
    is_flag=True,
    help="Skip each move's analysis after the run (the physical bound, whether t_f is feasible, the "
    "fastest feasible t_f, J*; null in metrics.json). A real drive's run starts from its own measured "
    "state, so its analysis is computed anew each run (0.5-1 s a move).",
)
@click.option(
    "--loop",
    "loop",
    type=click.Choice(LOOPS),
    default="auto",
    show_default=True,
    help="In virtual time, step the run on the protocol loop or on the batch path's compiled periods "
    "(the same run to 1e-9; auto: compiled from 30,000 periods on, where numba's start-up pays).",
)
@record_options
@out_option("Run folder")
@bad_input_exits_2
def run(
    scenario: str,
    bench_file: Path | None,
    controller: str,
    estimator: str,
    realtime: bool,
    drive: str,
    bus: str | None,
    spawn: bool,
    connect: str | None,
    rrd: Path | None,
    no_record: bool,
    optimum: bool,
    mf4: bool,
    no_analysis: bool,
    dut_serial: str | None,
    dut_firmware: str | None,
    operator: str | None,
    out: Path | None,
    force: bool,
    loop: str,
) -> None:
    """Run SCENARIO (a packaged name or a .toml path) on the simulated actuator or a CAN drive."""
    from hil.config import bench_origin
    from hil.data.recorder import NO_DISPLAY, has_display

    recording = [o for o, v in (("--rrd", rrd), ("--spawn", spawn), ("--connect", connect)) if v]
    if no_record and recording:
        raise ConfigError(f"--no-record: {' and '.join(recording)} would record the run")
    if spawn and not has_display():
        raise ConfigError(
            f"--spawn: {NO_DISPLAY}; keep the recording (run.rrd) and open it with `hil view FILE --web`"
        )
    # (the inputs first: bad input is refused before the runner's imports, 0.3 s)
    bench, (scen,), warnings = load_checked(bench_file, [scenario])
    from hil.bench.compiled_path import CompiledLoop
    from hil.bench.runner import RunOptions, drive_kind, run_scenario, with_controller
    from hil.data.summary import print_summary

    scen = with_dut(scen, dut_serial, dut_firmware)
    controller = with_controller(RunOptions(controller=controller), scen).controller
    for note in scen.notes:
        click.echo(f"note: {note}")
    for warning in warnings:
        click.echo(f"warning: {warning}")
    options = RunOptions(
        controller=controller,
        estimator=estimator,
        realtime=realtime,
        out=out,
        drive=drive,
        bus=bus,
        rrd=rrd,
        spawn=spawn,
        connect=connect,
        record=not no_record,
        force=force,
        optimum=optimum,
        mf4=mf4,
        analysis=not no_analysis,
        bench_file=bench.source,
        bench_origin=bench_origin(bench_file),
        operator=operator,
        loop=loop,
    )
    kind = drive_kind(drive)
    realtime = realtime or kind.realtime
    check_drive(drive, scen.bench, bus)
    n_steps = round(scen.duration * scen.bench.loop.rate_hz)
    if realtime and sys.stderr.isatty():  # (a log file gets no bar)
        with click.progressbar(length=n_steps, label=f"{scen.name} (real time)", file=sys.stderr) as bar:
            last = [0]

            def progress(k: int) -> None:
                bar.update(k - last[0])
                last[0] = k

            outcome = _interruptible(
                lambda: run_scenario(scen, options, on_progress=progress, compiled=CompiledLoop())
            )
    else:
        outcome = _interruptible(lambda: run_scenario(scen, options, compiled=CompiledLoop()))
    print_summary(outcome.metrics, outcome.out)
    if not outcome.metrics["passed"]:
        sys.exit(1)


def _interruptible(start: Callable[[], T]) -> T:
    """A run stopped by a signal before its loop began (nothing ran, nothing to keep): one
    line and exit status 1. Once the loop runs, a signal ends it through its safe stop."""
    try:
        return start()
    except StopRunError as exc:
        click.echo(f"interrupted by {exc} before the run started", err=True)
        sys.exit(1)


@main.command()
@click.argument("scenarios", nargs=-1)
@bench_option
@drive_option
@bus_option
@controller_option
@estimator_option
@record_options
@out_option("Suite folder")
@bad_input_exits_2
def suite(
    scenarios: tuple[str, ...],
    bench_file: Path | None,
    drive: str,
    bus: str | None,
    controller: str,
    estimator: str,
    dut_serial: str | None,
    dut_firmware: str | None,
    operator: str | None,
    out: Path | None,
    force: bool,
) -> None:
    """Run SCENARIOS (default: all packaged) as bench tests; write junit.xml and a folder each."""
    from hil.config import bench_origin, scenario_names

    # bad input stops here, before any run (and before the runner's imports)
    bench, parsed, _ = load_checked(bench_file, list(scenarios) or scenario_names())
    from hil.bench.runner import RunOptions, drive_kind, with_controller
    from hil.bench.suite import junit_xml, run_case

    parsed = [with_dut(s, dut_serial, dut_firmware) for s in parsed]
    for scen in parsed:
        with_controller(RunOptions(controller=controller), scen)  # refused before any run
    drive_kind(drive)  # (an unknown one is refused first)
    check_drive(drive, bench, bus)
    origin = bench_origin(bench_file)
    from hil.data.provenance import records

    dut_and_station = {
        k: v for k, v in records(parsed[0].bench if parsed else bench).items() if k != "operator"
    }
    folder = out_dir(
        out,
        "suite",
        force,
        bench_origin=origin,
        bench_file=bench.source,
        scenarios=[s.name for s in parsed],
        operator=operator,
        **dut_and_station,
    )
    results = []
    interrupted = False
    # A signal in a case is the case's (its run stops safely) and then the suite's; one between
    # cases is noted and stops the suite before the next (raised there, it lost the case that
    # had just ended); one in a case's set-up ends that case without a run.
    try:
        with (
            stop_on_signals() as between,
            click.progressbar(
                parsed, label="suite", file=sys.stderr, item_show_func=lambda s: s.name if s else ""
            ) as bar,
        ):
            between.poll()
            for scen in bar:
                if between.requested:
                    interrupted = True
                    break
                options = RunOptions(
                    controller=controller,
                    estimator=estimator,
                    drive=drive,
                    bus=bus,
                    out=folder / scen.name,
                    bench_file=bench.source,
                    bench_origin=origin,
                    operator=operator,
                )
                results.append(run_case(scen, options))
                if results[-1].interrupted or between.requested:
                    interrupted = True
                    break  # Ctrl-C or SIGTERM stops the suite, not only the case it hit
    except StopRunError:  # a signal outside a case's loop (a case stopped in set-up left no folder)
        interrupted = True
    if not results:
        click.echo("interrupted before the first run started", err=True)
        sys.exit(1)
    junit_xml(results, folder / "junit.xml")
    if interrupted:  # a stop is quick: the report (seconds a case) is hil report's to write
        click.echo(f"report: not written, the suite was stopped (hil report {folder})", err=True)
    else:
        try:
            from hil.data.files import write_atomic
            from hil.data.reports import render

            write_atomic(folder / "report.html", render(folder))
        except ConfigError as exc:  # the JUnit file and the run folders stand without it
            click.echo(f"report: {exc}", err=True)
    width = max(len(r.scenario) for r in results)
    for r in results:
        detail = r.error or "; ".join(r.failed)
        click.echo(f"  {r.scenario:<{width}}  {r.verdict:<8} {r.wall_s:6.2f} s  {detail}")
    failed = sum(not r.passed for r in results)
    click.echo(f"{len(results) - failed} passed, {failed} failed")
    if len(results) < len(parsed):
        click.echo(f"interrupted: {len(parsed) - len(results)} of {len(parsed)} scenarios not run", err=True)
    elif interrupted:
        click.echo("interrupted (every scenario had run)", err=True)
    click.echo(f"  junit {folder / 'junit.xml'}")
    if (folder / "report.html").is_file():
        click.echo(f"  report {folder / 'report.html'}")
    if failed or interrupted:
        sys.exit(1)


@main.command()
@bench_option
@click.option(
    "--hours", type=POSITIVE, default=1.0, show_default=True, help="Simulated operation (virtual time)."
)
@click.option("--no-trace", is_flag=True, help="Do not write trace.csv (about 630 MB per simulated hour).")
@click.option(
    "--memory-bound-mb",
    type=FiniteFloat(inclusive=True),
    default=50.0,
    show_default=True,
    help="Allowed RSS growth after warm-up.",
)
@out_option()
@bad_input_exits_2
def soak(
    bench_file: Path | None,
    hours: float,
    no_trace: bool,
    memory_bound_mb: float,
    out: Path | None,
    force: bool,
) -> None:
    """Hours of simulated operation with a random set-point every few seconds."""
    from hil.bench.soak import soak as run_soak
    from hil.bench.soak import soak_passed
    from hil.config import bench_origin, load_bench
    from hil.data.files import write_json

    bench = load_bench(bench_file)
    origin = bench_origin(bench_file)
    folder = out_dir(out, "soak", force, bench_origin=origin, bench_file=bench.source, hours=hours)
    report = run_soak(bench, hours * 3600.0, folder, write_trace=not no_trace)
    report["memory_bound_mb"] = memory_bound_mb
    report["passed"] = soak_passed(report, memory_bound_mb)
    write_json(folder / "soak.json", report)
    for key, value in report.items():
        click.echo(f"  {key:<28} {value:.4g}" if isinstance(value, float) else f"  {key:<28} {value}")
    if not report["passed"]:
        sys.exit(1)

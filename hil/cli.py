"""The ``hil`` command line."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import can
import click

from drivers.base import DriveError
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
T = TypeVar("T")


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
    spawn: bool,
    connect: str | None,
    rrd: Path | None,
    out: Path | None,
) -> None:
    """Run SCENARIO (a packaged name or a .toml path) on the simulated actuator or a CAN drive."""
    from hil.recording import NO_DISPLAY, has_display
    from hil.runner import RunOptions, run_scenario
    from hil.summary import print_summary

    if spawn and not has_display():
        raise ConfigError(
            f"--spawn: {NO_DISPLAY}; keep the recording (run.rrd) and open it with `hil view FILE --web`"
        )
    bench = load_bench(bench_file)
    scen = load_scenario(scenario, bench)
    for note in scen.notes:
        click.echo(f"note: {note}")
    w = scen.bench.controller.weights
    for warning in check_weights(w.Q, w.R, w.S):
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

            outcome = _interruptible(lambda: run_scenario(scen, options, on_progress=progress))
    else:
        outcome = _interruptible(lambda: run_scenario(scen, options))
    print_summary(outcome.metrics, outcome.out)
    if not outcome.metrics["passed"]:
        sys.exit(1)


def _interruptible(start: Callable[[], T]) -> T:
    """A run stopped by a signal before its loop began (nothing ran, nothing to keep): one
    line and exit status 1. Once the loop runs, a signal ends it through its safe stop."""
    try:
        return start()
    except StopRunError as exc:
        click.echo(f"interrupted ({exc}) before the run started", err=True)
        sys.exit(1)


def _values(identified: Path | None, settings: tuple[str, ...]) -> dict[str, float]:
    """Parameter values from an ``identified.json`` and ``--set NAME=VALUE`` options."""
    import json

    from hil.experiment import MODEL_PARAMETERS

    values: dict[str, float] = {}
    if identified is not None:
        try:
            values.update(json.loads(identified.read_text())["parameters"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"{identified}: not an identified.json: {exc}") from None
    for item in settings:
        name, sep, number = item.partition("=")
        if not sep or name not in MODEL_PARAMETERS:
            raise ConfigError(
                f"--set {item}: expected NAME=VALUE with NAME one of {', '.join(MODEL_PARAMETERS)}"
            )
        try:
            values[name] = float(number)
        except ValueError:
            raise ConfigError(f"--set {item}: {number!r} is not a number") from None
    return values


def _out_dir(out: Path | None, label: str) -> Path:
    from hil.runner import new_run_dir

    path = out or new_run_dir(Path("runs"), label)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot create the output folder: {exc}") from None
    return path


def _print_scores(scores: dict[str, dict[str, float]]) -> None:
    click.echo(f"  {'signal':<10} {'fit %':>10} {'rel. error %':>14}")
    for name, s in scores.items():
        click.echo(f"  {name:<10} {s['fit_percent']:>10.3f} {s['relative_error_percent']:>14.4g}")


@main.command()
@click.argument("experiment")
@click.option(
    "--identified",
    type=click.Path(path_type=Path),
    default=None,
    help="Use the parameters of an identified.json.",
)
@click.option(
    "--set", "settings", multiple=True, metavar="NAME=VALUE", help="Set a model parameter (repeatable)."
)
@click.option(
    "--out", type=click.Path(path_type=Path), default=None, help="Output folder (default: under runs/)."
)
@bad_input_exits_2
def validate(experiment: str, identified: Path | None, settings: tuple[str, ...], out: Path | None) -> None:
    """Simulate the model through a measured EXPERIMENT and score it (fit %, relative error %)."""
    from hil.experiment import load_experiment
    from hil.runner import write_json
    from hil.validation import log_validation, plot_validation, score, simulate

    exp = load_experiment(experiment)
    values = _values(identified, settings)
    folder = _out_dir(out, f"validate-{exp.name}")
    sim = simulate(exp, values)
    scores = score(exp, sim)
    write_json(
        folder / "validation.json",
        {"experiment": exp.source, "parameters": {**exp.model, **values}, "signals": scores},
    )
    log_validation(folder / "validation.rrd", exp, sim)
    plot_validation(folder / "validation.png", exp, sim, scores)
    click.echo(f"{exp.name}: {exp.description}")
    _print_scores(scores)
    click.echo(f"  output folder {folder}")


@main.command()
@click.argument("experiment")
@click.option("--params", default=None, help="Comma-separated parameters to fit (default: the experiment's).")
@click.option("--method", type=click.Choice(["inverse", "output-error"]), default=None)
@click.option(
    "--holdout", default=None, help="A second experiment to validate the fit on (data it did not fit)."
)
@click.option(
    "--out", type=click.Path(path_type=Path), default=None, help="Output folder (default: under runs/)."
)
@bad_input_exits_2
def identify(
    experiment: str, params: str | None, method: str | None, holdout: str | None, out: Path | None
) -> None:
    """Fit model parameters to a measured EXPERIMENT; write identified.json and a bench fragment."""
    from hil.experiment import MODEL_PARAMETERS, load_experiment
    from hil.identify import bench_fragment, fit_of
    from hil.identify import identify as run_identify
    from hil.runner import write_json

    exp = load_experiment(experiment)
    chosen = tuple(p.strip() for p in params.split(",")) if params else None
    for p in chosen or ():
        if p not in MODEL_PARAMETERS:
            raise ConfigError(f"--params: unknown parameter {p!r} (known: {', '.join(MODEL_PARAMETERS)})")
    held = load_experiment(holdout) if holdout else None
    folder = _out_dir(out, f"identify-{exp.name}")
    result = run_identify(exp, chosen, method)
    report: dict[str, object] = {
        "experiment": exp.source,
        "method": result.method,
        "converged": result.converged,
        "message": result.message,
        "parameters": result.parameters,
        "std": result.std,
        **({"extra": result.extra} if result.extra else {}),
    }
    if not result.converged:
        write_json(folder / "identified.json", report)
        click.echo(
            f"identification did not converge: {result.message}; stopped at {result.parameters}", err=True
        )
        click.echo(f"  no bench fragment written; see {folder / 'identified.json'}", err=True)
        sys.exit(1)
    fits: dict[str, dict[str, float]] = {"before": fit_of(exp, {}), "after": fit_of(exp, result.parameters)}
    if held is not None:
        fits["holdout"] = fit_of(held, result.parameters)
    report["fit_percent"] = fits
    write_json(folder / "identified.json", report)
    (folder / "bench-fragment.toml").write_text(bench_fragment(result))
    click.echo(f"{exp.name}: {result.method}, {result.message}")
    for name, value in result.parameters.items():
        std = result.std[name]
        relative = 100 * std / abs(value) if value else float("nan")
        click.echo(f"  {name:<8} {value:12.6g}  +- {std:.3g} ({relative:.2f} %)")
    for label, per_signal in fits.items():
        click.echo(f"  fit % {label:<8} " + ", ".join(f"{k} {v:.3f}" for k, v in per_signal.items()))
    click.echo(f"  output folder {folder}")


@main.command()
@click.argument("recording", type=click.Path(path_type=Path))
@click.option("--web", is_flag=True, help="Serve the web viewer on 127.0.0.1 instead (no display needed).")
@click.option("--port", default=9090, show_default=True, help="HTTP port of the web viewer (--web).")
@click.option(
    "--grpc-port", default=9877, show_default=True, help="gRPC port the web viewer reads from (--web)."
)
@bad_input_exits_2
def view(recording: Path, web: bool, port: int, grpc_port: int) -> None:
    """Open a saved recording (.rrd) in the rerun viewer (native, or --web in a browser)."""
    import subprocess
    from urllib.parse import quote

    from hil.recording import NO_DISPLAY, has_display, read_rrd, viewer_command
    from hil.rig import stop_process_group
    from hil.runner import stop_on_signals

    if not recording.is_file():
        raise ConfigError(f"{recording}: no such file")
    read_rrd(recording)  # a clear error for a file that is not a recording
    if web:
        args = viewer_command("--serve-web", "--web-viewer-port", str(port), str(recording), port=grpc_port)
        source = quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
        click.echo(f"web viewer on http://127.0.0.1:{port}/?url={source}  (Ctrl-C to stop)")
    elif has_display():
        args = viewer_command(str(recording))
    else:
        raise ConfigError(f"{recording}: {NO_DISPLAY}; use --web")
    with stop_on_signals() as signals:
        try:
            # Its own process group: ``python -m rerun`` starts the viewer binary as its child.
            viewer = subprocess.Popen(args, start_new_session=True, stderr=subprocess.PIPE, text=True)
        except OSError as exc:
            raise ConfigError(f"cannot start the rerun viewer: {exc}") from None
        try:
            _, stderr = viewer.communicate()
        except StopRunError:
            signals.defer()  # a second Ctrl-C must not leave the viewer behind
            stop_process_group(viewer)
            return
    if viewer.returncode != 0:
        last = (stderr.strip().splitlines() or ["(no output)"])[-1]
        click.echo(f"error: the rerun viewer exited with status {viewer.returncode}: {last}", err=True)
        sys.exit(1)


def _check_bus(spec: str) -> None:
    try:
        parse_bus_spec(spec)
    except ValueError as exc:
        raise ConfigError(f"--bus: {exc}") from None


@main.command()
@click.argument("scenarios", nargs=-1)
@_bench_option
@click.option("--drive", type=click.Choice(["sim", "can"]), default="sim", show_default=True)
@click.option(
    "--bus", default=None, help="INTERFACE:CHANNEL for --drive can (default: [can] bus of the bench)."
)
@click.option("--controller", type=click.Choice(CONTROLLERS), default="fast-sdre", show_default=True)
@click.option("--estimator", type=click.Choice(ESTIMATORS), default="kf", show_default=True)
@click.option(
    "--out", type=click.Path(path_type=Path), default=None, help="Suite folder (default: under runs/)."
)
@bad_input_exits_2
def suite(
    scenarios: tuple[str, ...],
    bench_file: Path | None,
    drive: str,
    bus: str | None,
    controller: str,
    estimator: str,
    out: Path | None,
) -> None:
    """Run SCENARIOS (default: all packaged) as bench tests; write junit.xml and a folder each."""
    from hil.runner import RunOptions
    from hil.suite import junit_xml, run_case

    bench = load_bench(bench_file)
    names = list(scenarios) or scenario_names()
    parsed = [load_scenario(name, bench) for name in names]  # bad input stops here, before any run
    if drive == "can":
        _check_bus(bench.can.with_bus(bus).bus)
    folder = _out_dir(out, "suite")
    results = []
    with click.progressbar(
        parsed, label="suite", file=sys.stderr, item_show_func=lambda s: s.name if s else ""
    ) as bar:
        for scen in bar:
            options = RunOptions(
                controller=controller,
                estimator=estimator,
                drive=drive,
                bus=bus,
                out=folder / scen.name,
                record=False,
            )
            try:
                results.append(run_case(scen, options))
            except StopRunError:  # a signal before that case's loop began
                break
            if results[-1].interrupted:
                break  # Ctrl-C or SIGTERM stops the suite, not only the case it hit
    if not results:
        click.echo("interrupted before the first run started", err=True)
        sys.exit(1)
    junit_xml(results, folder / "junit.xml")
    width = max(len(r.scenario) for r in results)
    for r in results:
        verdict = "pass" if r.passed else ("ERROR" if r.error else "FAIL")
        detail = r.error or "; ".join(r.failed)
        click.echo(f"  {r.scenario:<{width}}  {verdict:<5} {r.wall_s:6.2f} s  {detail}")
    failed = sum(not r.passed for r in results)
    click.echo(f"{len(results) - failed} passed, {failed} failed")
    if len(results) < len(parsed):
        click.echo(f"interrupted: {len(parsed) - len(results)} of {len(parsed)} scenarios not run", err=True)
    click.echo(f"  junit {folder / 'junit.xml'}")
    if failed:
        sys.exit(1)


@main.command()
@_bench_option
@click.option(
    "--hours", type=float, default=1.0, show_default=True, help="Simulated operation (virtual time)."
)
@click.option("--no-trace", is_flag=True, help="Do not write trace.csv (about 630 MB per simulated hour).")
@click.option(
    "--memory-bound-mb", type=float, default=50.0, show_default=True, help="Allowed RSS growth after warm-up."
)
@click.option(
    "--out", type=click.Path(path_type=Path), default=None, help="Output folder (default: under runs/)."
)
@bad_input_exits_2
def soak(
    bench_file: Path | None, hours: float, no_trace: bool, memory_bound_mb: float, out: Path | None
) -> None:
    """Hours of simulated operation with a random set-point every few seconds."""
    from hil.runner import write_json
    from hil.soak import soak as run_soak

    bench = load_bench(bench_file)
    folder = _out_dir(out, "soak")
    report = run_soak(bench, hours * 3600.0, folder, write_trace=not no_trace)
    report["memory_bound_mb"] = memory_bound_mb
    report["passed"] = bool(
        report["rows"] == report["rows_expected"]
        and report["time_gaps"] == 0
        and report["moves_reached"] == report["moves_checked"] == report["moves"]
        and report["rss_growth_after_warmup_mb"] <= memory_bound_mb
        and not report["faults"]
    )
    write_json(folder / "soak.json", report)
    for key, value in report.items():
        click.echo(f"  {key:<28} {value:.4g}" if isinstance(value, float) else f"  {key:<28} {value}")
    if not report["passed"]:
        sys.exit(1)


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
@click.option("--seconds", default=10.0, show_default=True, help="Length of the real-time loop run.")
@click.option("--repeats", default=2000, show_default=True, help="Samples per micro-benchmark.")
@click.option("--runs", default=7, show_default=True, help="Simulation runs per case.")
@click.option(
    "--can",
    "can_seconds",
    type=float,
    default=None,
    help="Instead: a CAN exchange over remote for this long.",
)
def perf(seconds: float, repeats: int, runs: int, can_seconds: float | None) -> None:
    """Benchmarks, side by side in one run: step times, simulation speed, real-time jitter."""
    from hil.perf import can_benchmark, run_benchmarks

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


if __name__ == "__main__":
    main()

"""The ``hil`` command line."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click

from hil.config import (
    CONTROLLERS,
    ESTIMATORS,
    ConfigError,
    load_bench,
    load_scenario,
    resolve_scenario,
    scenario_names,
)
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
    "--out",
    type=click.Path(path_type=Path),
    default=None,
    help="Run folder (default: a new one under runs/).",
)
@bad_input_exits_2
def run(
    scenario: str, bench_file: Path | None, controller: str, estimator: str, realtime: bool, out: Path | None
) -> None:
    """Run SCENARIO (a packaged name or a .toml path) on the simulated actuator."""
    from hil.runner import RunOptions, run_scenario
    from hil.summary import print_summary

    bench = load_bench(bench_file)
    scen = load_scenario(scenario, bench)
    for note in scen.notes:
        click.echo(f"note: {note}")
    w = scen.bench.controller.weights
    for warning in check_weights(w.Q, w.R, w.S):
        click.echo(f"warning: {warning}")
    options = RunOptions(controller=controller, estimator=estimator, realtime=realtime, out=out)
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


@main.command()
@click.option("--seconds", default=10.0, show_default=True, help="Length of the real-time loop run.")
@click.option("--repeats", default=2000, show_default=True, help="Samples per micro-benchmark.")
def perf(seconds: float, repeats: int) -> None:
    """Benchmarks, side by side in one run: step times, simulation speed, real-time jitter."""
    from hil.perf import run_benchmarks

    run_benchmarks(seconds=seconds, repeats=repeats)


if __name__ == "__main__":
    main()
